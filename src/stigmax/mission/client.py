"""A small asyncio robot client of Mission Control, for tests, simulated robots and real robots.

It keeps every deposit until acked and resends it after a reconnect, never repeats a sequence
number, reconnects by itself and stands down when a newer connection replaces it; see "The
robot client" in docs/mission.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import random
import ssl
import time
from collections import deque
from collections.abc import Awaitable, Callable, Mapping
from types import TracebackType
from typing import Any

import websockets
from websockets.asyncio.client import ClientConnection
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from stigmax.mission.messages import (
    PROTOCOL_VERSION,
    REPLACED_CLOSE_CODE,
    Ack,
    Bye,
    Deposit,
    Error,
    Hello,
    MessageError,
    Patch,
    PatchRequest,
    RateLimiter,
    Telemetry,
    Welcome,
    decode_server_message,
    encode,
)

__all__ = [
    "REPLACED_CLOSE_CODE",
    "AuthenticationError",
    "Backoff",
    "RobotClient",
    "TLSVerificationError",
    "client_tls_context",
]

log = logging.getLogger(__name__)


class AuthenticationError(ConnectionError):
    """The server refused the hello (``code``: unauthenticated, unsupported_protocol, ...)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class TLSVerificationError(ConnectionError):
    """The server's certificate failed verification (another CA, another host name, expired):
    the robot refuses to talk to it, and does not retry (a retry would meet the same server)."""


def client_tls_context(url: str, ca_file: str | os.PathLike[str] | None) -> ssl.SSLContext | None:
    """The TLS context for ``url``: None for ``ws://``; for ``wss://``, one that verifies the
    server's certificate and host name against ``ca_file`` (the system's CAs when None).

    Raises:
        ValueError: a CA file with a ``ws://`` URL, or a CA file that is missing or unreadable.
    """
    scheme = url.split(":", 1)[0].lower()
    if scheme != "wss":
        if ca_file is not None:
            raise ValueError(
                f"a TLS CA file ({ca_file}) was given but the server URL {url!r} is not wss://; "
                "use wss://HOST:PORT/robot with a server started with --tls-cert/--tls-key"
            )
        return None
    ctx = ssl.create_default_context(ssl.Purpose.SERVER_AUTH)
    if ca_file is None:
        return ctx
    try:
        ctx.load_verify_locations(cafile=os.fspath(ca_file))
    except FileNotFoundError:
        raise ValueError(f"TLS CA file {os.fspath(ca_file)!r} does not exist") from None
    except (OSError, ssl.SSLError) as e:
        raise ValueError(
            f"TLS CA file {os.fspath(ca_file)!r} is not a readable PEM certificate: {e}"
        ) from None
    return ctx


class Backoff:
    """Jittered exponential backoff: the waits before reconnect attempts 0, 1, 2, ...

    Attempt ``k`` waits ``d_k · (1 - jitter · u)`` with ``d_k = min(max_s, min_s · 2**k)`` and
    ``u`` uniform in [0, 1) from ``rng``: a fleet that lost its server at the same moment comes
    back spread over time instead of all at once ("Reconnect storms" in docs/mission.md).
    ``jitter`` 0 is the plain doubling, 1 is "full jitter" (a wait anywhere in [0, d_k]).
    """

    def __init__(
        self,
        min_s: float = 0.05,
        max_s: float = 2.0,
        jitter: float = 0.5,
        rng: random.Random | None = None,
    ) -> None:
        for name, value in (("min_backoff_s", min_s), ("max_backoff_s", max_s)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value!r} is not allowed; allowed: a number > 0 (s)")
        if max_s < min_s:
            raise ValueError(
                f"max_backoff_s = {max_s!r} is below min_backoff_s = {min_s!r}; "
                "allowed: max_backoff_s >= min_backoff_s"
            )
        if not (isinstance(jitter, int | float) and 0.0 <= jitter <= 1.0):
            raise ValueError(
                f"backoff_jitter = {jitter!r} is not allowed; allowed: a number in [0, 1]"
            )
        self.min_s = float(min_s)
        self.max_s = float(max_s)
        self.jitter = float(jitter)
        self.rng = rng if rng is not None else random.Random()
        self.attempt = 0
        """Attempts since the last :meth:`reset` (the next wait is for this one)."""

    def ceiling(self, attempt: int) -> float:
        """``d_k``: the longest wait before attempt ``attempt``."""
        return min(self.max_s, self.min_s * 2.0 ** min(attempt, 64))

    def next_delay(self) -> float:
        """The wait before the next attempt (s); counts the attempt."""
        d = self.ceiling(self.attempt)
        self.attempt += 1
        return d * (1.0 - self.jitter * self.rng.random())

    def reset(self) -> None:
        """After a successful connection: the next outage starts from ``min_s`` again."""
        self.attempt = 0


class RobotClient:
    """One robot's link to Mission Control.

    ``url`` is the robot endpoint (:attr:`MissionControl.url`, ``ws://host:port/robot``, or
    ``wss://`` for a server with TLS, whose certificate is verified against ``tls_ca``, a PEM CA
    file, or the system's CAs when None). Use ``async with RobotClient(...) as robot:`` or
    :meth:`connect` / :meth:`close`.

    After a drop it reconnects with jittered exponential backoff (:class:`Backoff` from
    ``min_backoff_s``, ``max_backoff_s``, ``backoff_jitter`` and ``rng``; a server that is
    admitting too many handshakes answers HTTP 503 and the client backs off the same way).
    ``sleep`` is how it waits (``asyncio.sleep``; tests pass a recorder).

    Un-acked deposits go out again after a reconnect at ``resend_rate_hz`` (``resend_burst`` at
    once; the budget is spent after every ack and every message sent), so a long outage's backlog
    does not burst past the server's per-robot rate limit (``rate_hz`` 50 by default, of which a
    10 Hz robot uses about 22); one not acked within ``ack_timeout_s`` on ``clock`` is sent again
    the same way, the wait doubling with each such resend of it (up to 64x), so an overloaded
    server whose acks come late is not buried under copies (it logs a resend only once).
    """

    def __init__(
        self,
        url: str,
        robot_id: str,
        token: str,
        *,
        seq_start: int | None = None,
        reconnect: bool = True,
        min_backoff_s: float = 0.05,
        max_backoff_s: float = 2.0,
        open_timeout_s: float = 5.0,
        max_errors_kept: int = 256,
        tls_ca: str | os.PathLike[str] | None = None,
        backoff_jitter: float = 0.5,
        rng: random.Random | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        resend_rate_hz: float = 20.0,
        resend_burst: int = 20,
        ack_timeout_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        for name, value in (("resend_rate_hz", resend_rate_hz), ("ack_timeout_s", ack_timeout_s)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value!r} is not allowed; allowed: a number > 0")
        if isinstance(resend_burst, bool) or not isinstance(resend_burst, int) or resend_burst < 1:
            raise ValueError(
                f"resend_burst = {resend_burst!r} is not allowed; allowed: an int >= 1"
            )
        self.url = url
        self._tls = client_tls_context(url, tls_ca)
        self._tls_ca = None if tls_ca is None else os.fspath(tls_ca)
        self.robot_id = robot_id
        self._token = token
        self.reconnect = reconnect
        self.min_backoff_s = min_backoff_s
        self.max_backoff_s = max_backoff_s
        self.backoff = Backoff(min_backoff_s, max_backoff_s, backoff_jitter, rng)
        """The reconnect schedule (its ``attempt`` counts the tries of the current outage)."""
        self._sleep = sleep
        self.ack_timeout_s = float(ack_timeout_s)
        self._clock = clock
        self._resend_budget = RateLimiter(resend_rate_hz, resend_burst, clock)
        self._resend_step_s = 1.0 / float(resend_rate_hz)  # how often a drain retries
        self._sent_at: dict[int, float] = {}  # seq -> when last sent on the current connection
        self._resends: dict[int, int] = {}  # seq -> resends after a timeout (the wait doubles)
        self.open_timeout_s = open_timeout_s
        self._seq = int(seq_start) if seq_start is not None else time.time_ns() // 1000
        self._ws: ClientConnection | None = None
        self._unacked: dict[int, Deposit] = {}
        self._all_acked = asyncio.Event()
        self._all_acked.set()
        self._patch_event = asyncio.Event()
        self._connected = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._closing = False
        self.latest_patch: Patch | None = None
        """The newest patch received (None before the first)."""
        self.welcome: Welcome | None = None
        """The server's welcome of the current (or last) connection."""
        self.errors: deque[Error] = deque(maxlen=max_errors_kept)
        """The server's latest Error replies, oldest first."""
        self.failure: BaseException | None = None
        """Why the client gave up reconnecting (a refused hello), or None."""
        self.connections = 0
        """Successful connections so far (1 + reconnects)."""
        self.acked = 0
        """Acks received (resent deposits may be acked more than once)."""

    # ------------------------------------------------------------------ state

    @property
    def connected(self) -> bool:
        """Whether a welcomed connection is up right now."""
        return self._ws is not None

    @property
    def connection(self) -> ClientConnection | None:
        """The current WebSocket (tests use it to cut the link), or None."""
        return self._ws

    @property
    def unacked(self) -> Mapping[int, Deposit]:
        """Deposits sent (or waiting to be sent) and not acknowledged yet, by seq."""
        return dict(self._unacked)

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> RobotClient:
        await self.connect()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def connect(self) -> Welcome:
        """Opens the link, authenticates and starts the receive/reconnect task.

        Raises :class:`AuthenticationError` when the hello is refused and ``OSError`` /
        ``websockets`` errors when the server cannot be reached (no retry for the first
        connection, so a wrong URL fails fast), :class:`TLSVerificationError` when its
        certificate does not verify.
        """
        if self._task is not None:
            raise RuntimeError("RobotClient.connect() was already called")
        self._closing = False
        welcome = await self._open()
        self._task = asyncio.create_task(self._run(), name=f"robot-client-{self.robot_id}")
        return welcome

    async def close(self) -> None:
        """Says bye and closes; un-acked deposits stay in :attr:`unacked`."""
        self._closing = True
        ws = self._ws
        self._ws = None
        self._connected.clear()
        if ws is not None:
            with contextlib.suppress(ConnectionClosed, OSError):
                await ws.send(encode(Bye()), text=True)
            with contextlib.suppress(ConnectionClosed, OSError):
                await ws.close()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _open(self) -> Welcome:
        """One connection attempt: connect, hello, welcome, resend un-acked deposits."""
        try:
            ws = await websockets.connect(
                self.url, open_timeout=self.open_timeout_s, max_size=2**22, ssl=self._tls
            )
        except ssl.SSLCertVerificationError as e:
            against = self._tls_ca or "the system's CA certificates"
            raise TLSVerificationError(
                f"robot {self.robot_id}: refusing {self.url}: its TLS certificate does not verify "
                f"against {against} ({e.verify_message or e.reason}); check --tls-ca and that "
                "the URL's host name is one the server's certificate names"
            ) from None
        try:
            hello = Hello(robot_id=self.robot_id, token=self._token, protocol=PROTOCOL_VERSION)
            await ws.send(encode(hello), text=True)
            while True:
                raw = await asyncio.wait_for(ws.recv(), self.open_timeout_s)
                msg = decode_server_message(raw)
                if isinstance(msg, Welcome):
                    break
                if isinstance(msg, Error):
                    self.errors.append(msg)
                    raise AuthenticationError(msg.code, msg.message)
        except BaseException:
            with contextlib.suppress(Exception):
                await ws.close()
            raise
        self.welcome = msg
        self._ws = ws
        self._connected.set()
        self.connections += 1
        self._sent_at.clear()  # nothing is in flight on this connection yet
        await self._resend(ws)
        return msg

    def _overdue(self, limit: float) -> list[Deposit]:
        """Up to ``limit`` un-acked deposits, oldest first, not sent on this connection yet or
        sent more than ``ack_timeout_s · 2**resends`` ago (the server dropped it, say
        ``rate_limited``, or is too busy to ack it in time)."""
        now = self._clock()
        out: list[Deposit] = []
        for seq, deposit in self._unacked.items():  # insertion order: seq order
            sent = self._sent_at.get(seq)
            wait = self.ack_timeout_s * 2.0 ** min(self._resends.get(seq, 0), 6)
            if sent is None or now - sent >= wait:
                out.append(deposit)
                if len(out) >= limit:
                    break
        return out

    async def _resend(self, ws: ClientConnection) -> None:
        """Sends the overdue deposits the resend budget allows (``resend_rate_hz``, burst
        ``resend_burst``, on ``clock``). Called after a reconnect, after every ack and after
        every message the robot sends: a long outage's backlog drains at a bounded rate instead
        of one burst past the server's rate limit, and a deposit the server dropped goes out
        again once ``ack_timeout_s`` has passed."""
        budget = self._resend_budget
        if budget.tokens < 1.0:
            return
        due = self._overdue(math.floor(budget.tokens))
        now = self._clock()
        for deposit in due:  # all marked before the first await: no twin sends them too
            budget.allow()
            if deposit.seq in self._sent_at:  # sent on this connection before: a timeout
                self._resends[deposit.seq] = self._resends.get(deposit.seq, 0) + 1
            self._sent_at[deposit.seq] = now
        for deposit in due:
            try:
                await ws.send(encode(deposit), text=True)
            except ConnectionClosed:
                return

    async def _run(self) -> None:
        """Receives until the link drops, then reconnects with backoff (unless closing)."""
        while not self._closing:
            ws = self._ws
            if ws is not None:
                try:
                    async for raw in ws:
                        if self._on_message(raw) and self._unacked:
                            await self._resend(ws)
                except ConnectionClosed:
                    pass
                if self._ws is ws:
                    self._ws = None
                    self._connected.clear()
                if ws.close_code == REPLACED_CLOSE_CODE:
                    self.failure = ConnectionError(
                        f"robot {self.robot_id}: a newer connection with this id replaced us"
                    )
                    log.warning("%s", self.failure)
                    return
            if self._closing or not self.reconnect:
                return
            if not await self._reconnect():
                return

    async def _reconnect(self) -> bool:
        """Tries again after a jittered, growing wait each time (the first one too: a fleet
        dropped at once must not come back at once); False when refused or closing."""
        backoff = self.backoff
        backoff.reset()
        while not self._closing:
            await self._sleep(backoff.next_delay())
            if self._closing:
                return False
            try:
                await self._open()
                return True
            except (AuthenticationError, TLSVerificationError) as e:
                self.failure = e
                log.warning("robot %s: reconnect refused: %s", self.robot_id, e)
                return False
            except (OSError, InvalidHandshake, InvalidURI, ConnectionClosed, MessageError) as e:
                log.debug("robot %s: reconnect failed: %r", self.robot_id, e)
            except asyncio.TimeoutError:
                log.debug("robot %s: reconnect timed out", self.robot_id)
        return False

    def _on_message(self, raw: str | bytes) -> bool:
        """Handles one server frame; True when it was an ack."""
        try:
            msg = decode_server_message(raw)
        except MessageError as e:
            log.warning("robot %s: unreadable server message: %s", self.robot_id, e)
            return False
        if isinstance(msg, Ack):
            self.acked += 1
            self._unacked.pop(msg.seq, None)
            self._sent_at.pop(msg.seq, None)
            self._resends.pop(msg.seq, None)
            if not self._unacked:
                self._all_acked.set()
            return True
        if isinstance(msg, Patch):
            self.latest_patch = msg
            self._patch_event.set()
        elif isinstance(msg, Error):
            self.errors.append(msg)
            log.info("robot %s: server refused a message: %s", self.robot_id, msg.message)
        elif isinstance(msg, Welcome):
            self.welcome = msg
        return False

    async def _send(self, msg: Any) -> bool:
        """Sends ``msg``, then one overdue deposit if there is one (see :meth:`_resend`)."""
        ws = self._ws
        if ws is None:
            return False
        try:
            await ws.send(encode(msg), text=True)
        except ConnectionClosed:
            return False
        if self._unacked:
            await self._resend(ws)
        return True

    # ------------------------------------------------------------------ messages

    async def send_telemetry(
        self,
        x: float,
        y: float,
        heading: float,
        *,
        carrying: bool = False,
        v: float = 0.0,
        omega: float = 0.0,
        t: float | None = None,
    ) -> bool:
        """Sends the robot's state; False when the link is down (the sample is dropped).

        ``t`` defaults to ``time.monotonic()`` (the protocol only orders a robot's own samples).
        """
        msg = Telemetry(
            seq=self._next_seq(),
            t=time.monotonic() if t is None else float(t),
            x=float(x),
            y=float(y),
            heading=float(heading),
            carrying=bool(carrying),
            v=float(v),
            omega=float(omega),
        )
        return await self._send(msg)

    async def deposit(self, x: float, y: float, amount: float) -> int:
        """Lays pheromone at (x, y); returns the seq. Kept and resent until acked."""
        values = {"x": float(x), "y": float(y), "amount": float(amount)}
        for name, value in values.items():
            if not math.isfinite(value):
                raise ValueError(f"deposit {name} = {value!r} is not finite")
        if values["amount"] <= 0:
            raise ValueError(f"deposit amount = {amount!r} must be > 0")
        if self.welcome is not None:
            side = self.welcome.arena_size
            for name in ("x", "y"):
                if not 0.0 <= values[name] <= side:
                    raise ValueError(
                        f"deposit {name} = {values[name]!r} is outside the arena [0, {side}]"
                    )
        msg = Deposit(seq=self._next_seq(), **values)
        self._unacked[msg.seq] = msg
        if self._ws is not None:
            self._sent_at[msg.seq] = self._clock()
        self._all_acked.clear()
        await self._send(msg)  # if the link is down, the reconnect resends it
        return msg.seq

    async def request_patch(self) -> bool:
        """Asks for a patch now (it arrives in :attr:`latest_patch`); False when offline."""
        return await self._send(PatchRequest(seq=self._next_seq()))

    # ------------------------------------------------------------------ waiting

    async def wait_patch(self, newer_than: int | None = None, timeout: float = 5.0) -> Patch:
        """The latest patch once its tick is > ``newer_than`` (any patch when None)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            patch = self.latest_patch
            if patch is not None and (newer_than is None or patch.tick > newer_than):
                return patch
            self._patch_event.clear()
            await asyncio.wait_for(self._patch_event.wait(), max(0.0, deadline - loop.time()))

    async def wait_acked(self, timeout: float = 5.0) -> None:
        """Waits until every deposit so far is acknowledged, resending the overdue ones meanwhile:
        a robot that has stopped sending (draining before it closes) gives the paced resends no
        other occasion, so a backlog larger than ``resend_burst`` would otherwise stay unsent.

        Raises:
            TimeoutError: if some deposit is still un-acked after ``timeout`` seconds.
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while not self._all_acked.is_set():
            left = deadline - loop.time()
            if left <= 0:
                raise TimeoutError(f"{len(self._unacked)} deposits un-acked after {timeout} s")
            with contextlib.suppress(asyncio.TimeoutError, TimeoutError):  # one before 3.11
                await asyncio.wait_for(self._all_acked.wait(), min(left, self._resend_step_s))
            ws = self._ws
            if ws is not None and self._unacked:
                await self._resend(ws)

    async def wait_connected(self, timeout: float = 5.0) -> None:
        """Waits until the link is up (after a reconnect, say)."""
        await asyncio.wait_for(self._connected.wait(), timeout)
