"""Mission Control's robot endpoint (``/robot``): the hello (with its timeout on an injectable
clock), then one handler per message type, and the patches robots receive.

The protocol is that of :mod:`stigmax.mission.messages`; "Errors" and "Slow clients" in
docs/mission.md say how refusals and backpressure work.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import Counter
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any, Final

import numpy as np
from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed
from websockets.typing import Data

from stigmax.mission.config import MissionConfig, tokens_equal
from stigmax.mission.connection import RobotRegistry, RobotSession, error_frame
from stigmax.mission.field import MissionField, neighbour_summaries, neighbour_summary
from stigmax.mission.journal import EventLog, Journal
from stigmax.mission.messages import (
    REPLACED_CLOSE_CODE,
    UNSUPPORTED_PROTOCOL_CLOSE_CODE,
    Bye,
    Deposit,
    Hello,
    MessageError,
    PatchRequest,
    RateLimiter,
    RobotMessage,
    Telemetry,
    Welcome,
    decode_robot_message,
    encode,
)

__all__ = ["HELLO_POLL_S", "MAX_HELLO_ATTEMPTS", "ROBOT_PATH", "RobotEndpoint"]

ROBOT_PATH: Final = "/robot"
"""WebSocket path of the robot endpoint."""

MAX_HELLO_ATTEMPTS: Final = 3
"""Frames a connection may send before a successful hello (malformed ones included)."""
HELLO_POLL_S: Final = 0.25
"""While waiting for a hello, the clock is read at least this often (seconds of real time), so
a simulated clock moved past the hello deadline closes the connection within this delay."""

Handler = Callable[[RobotSession, Any], Awaitable[bool]]
"""A message handler: True to go on reading the connection, False to end it."""


class RobotEndpoint:
    """Serves robot connections; the server owns the shared state it is given."""

    def __init__(
        self,
        config: MissionConfig,
        field: MissionField,
        registry: RobotRegistry,
        journal: Journal,
        events: EventLog,
        stats: Counter[str],
        spawn: Callable[[Coroutine[Any, Any, None]], None],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.limits = config.limits()
        self._field = field
        self._registry = registry
        self._journal = journal
        self._events = events
        self._stats = stats
        self._spawn = spawn
        self._clock = clock
        self._tick_xy = np.zeros((0, 2))  # the located robots' positions at the last tick
        self._tick_rows: dict[str, int] = {}  # robot id -> its row in _tick_xy
        self._hello_bucket = RateLimiter(config.hello_rate_hz, config.hello_burst, clock)
        self.pending_hellos = 0
        """Robot connections between their upgrade and the end of their hello, right now."""
        self.handlers: dict[type[RobotMessage], Handler] = {
            Telemetry: self._on_telemetry,
            Deposit: self._on_deposit,
            PatchRequest: self._on_patch_request,
            Bye: self._on_bye,
            Hello: self._on_hello,
        }
        """The handler of each message type after authentication."""

    # ------------------------------------------------------------------ admission

    def admission(self) -> str | None:
        """Whether one more robot handshake may start now: None, or why not (for an HTTP 503).

        At most ``max_pending_hellos`` hellos in flight, at most ``hello_rate_hz`` (burst
        ``hello_burst``) started per second: a reconnect storm is admitted at a bounded rate
        while the robots already connected keep their acks (they pass no such check).
        """
        cfg = self.config
        if self.pending_hellos >= cfg.max_pending_hellos:
            return (
                f"server busy: {self.pending_hellos} robot handshakes in progress "
                f"(max_pending_hellos={cfg.max_pending_hellos}); retry after a backoff"
            )
        if not self._hello_bucket.allow():
            return (
                f"server busy: robot handshakes are admitted at hello_rate_hz={cfg.hello_rate_hz:g} "
                f"(burst {cfg.hello_burst}); retry after a backoff"
            )
        return None

    # ------------------------------------------------------------------ authentication

    async def _recv_by(self, ws: ServerConnection, deadline: float) -> Data | None:
        """The next frame, or None once the clock has reached ``deadline``."""
        recv = asyncio.ensure_future(ws.recv())
        try:
            while not recv.done():
                left = deadline - self._clock()
                if left <= 0:
                    return None
                await asyncio.wait({recv}, timeout=min(left, HELLO_POLL_S))
            return recv.result()
        finally:
            if not recv.done():
                recv.cancel()
                with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                    await recv

    async def _refuse(self, ws: ServerConnection, message: str, field: str | None = None) -> None:
        """``unauthenticated`` and close: the only answer a stranger gets."""
        self._stats["auth_failures"] += 1
        self._stats["error.unauthenticated"] += 1
        with contextlib.suppress(ConnectionClosed):
            await ws.send(error_frame("unauthenticated", message, field), text=True)
        await ws.close(1008, "unauthenticated")

    async def _authenticate(self, ws: ServerConnection) -> str | None:
        """Reads frames until a valid hello (returns the robot id) or refuses and closes."""
        cfg = self.config
        limiter = RateLimiter(cfg.rate_hz, cfg.rate_burst, self._clock)
        deadline = self._clock() + cfg.hello_timeout_s
        for _ in range(MAX_HELLO_ATTEMPTS):
            frame = await self._recv_by(ws, deadline)
            if frame is None:
                await self._refuse(ws, f"no hello within hello_timeout_s={cfg.hello_timeout_s}")
                return None
            self._stats["messages"] += 1
            if not limiter.allow():
                self._stats["error.rate_limited"] += 1
                await ws.send(
                    error_frame("rate_limited", "too many frames before hello"), text=True
                )
                continue
            try:
                msg = decode_robot_message(frame, self.limits)
            except MessageError as e:
                self._stats[f"error.{e.code}"] += 1
                await ws.send(encode(e.to_error()), text=True)
                if e.code == "unsupported_protocol":  # no later frame could succeed: close
                    self._stats["auth_failures"] += 1
                    await ws.close(UNSUPPORTED_PROTOCOL_CLOSE_CODE, "unsupported protocol")
                    await self._events(
                        "auth_failed", detail={"reason": "unsupported protocol"}, noisy=True
                    )
                    return None
                continue
            if not isinstance(msg, Hello):
                kind = msg.__struct_config__.tag
                await self._refuse(ws, f"the first message must be hello, got {kind}", "type")
                await self._events("auth_failed", detail={"reason": "no hello"}, noisy=True)
                return None
            expected = cfg.robot_tokens.get(msg.robot_id)
            if expected is None or not tokens_equal(expected, msg.token):
                await self._refuse(ws, "unknown robot_id or wrong token", "token")
                await self._events(
                    "auth_failed",
                    msg.robot_id,
                    detail={"reason": "unknown robot or wrong token"},
                    noisy=True,
                )
                return None
            return msg.robot_id
        await self._refuse(ws, f"no valid hello in {MAX_HELLO_ATTEMPTS} frames")
        return None

    def welcome(self, robot_id: str) -> bytes:
        cfg = self.config
        return encode(
            Welcome(
                robot_id=robot_id,
                arena_size=float(cfg.arena_size),
                grid_size=cfg.grid_size,
                patch_radius=cfg.patch_radius,
                tick_hz=float(cfg.tick_hz),
                neighbour_radius=float(cfg.neighbour_radius),
            )
        )

    # ------------------------------------------------------------------ the connection

    async def serve(self, ws: ServerConnection) -> None:
        """One robot connection, from the hello to the close."""
        self.pending_hellos += 1
        try:
            robot_id = await self._authenticate(ws)
            if robot_id is None:
                return
            await ws.send(self.welcome(robot_id), text=True)
        finally:
            self.pending_hellos -= 1
        session = RobotSession(ws, robot_id, self.config.max_outbox, self._stats)
        old = self._registry.attach(session)
        if old is not None:  # half-open old link, or a second process with the same id
            self._stats["replaced"] += 1
            self._spawn(old.ws.close(REPLACED_CLOSE_CODE, "replaced by a newer connection"))
        self._stats["connections"] += 1
        session.start()
        await self._events("connect", robot_id, detail={"remote": str(ws.remote_address)})
        try:
            await self._read(session)
        finally:
            await session.stop()
            self._registry.detach(session)
            await self._events(
                "disconnect",
                robot_id,
                detail={
                    "errors": dict(session.errors),
                    "patches_sent": session.latest_sent,
                    "patches_dropped": session.latest_dropped,
                },
            )

    async def _read(self, session: RobotSession) -> None:
        """Reads frames (while the reply backlog has room) and hands each to its handler."""
        cfg = self.config
        limiter = self._registry.limiter(session.robot_id)
        while True:
            await session.wait_room()
            frame = await session.ws.recv()
            self._stats["messages"] += 1
            if not limiter.allow():
                session.fail(
                    "rate_limited",
                    f"robot {session.robot_id} exceeds rate_hz={cfg.rate_hz} "
                    f"(burst {cfg.rate_burst}); message dropped",
                )
                continue
            try:
                msg = decode_robot_message(frame, self.limits)
            except MessageError as e:
                session.fail(e.code, e.message, e.field)
                continue
            if not await self.handlers[type(msg)](session, msg):
                return

    # ------------------------------------------------------------------ one handler per type

    async def _on_telemetry(self, session: RobotSession, msg: Telemetry) -> bool:
        """Records the pose (the next tick's patch is cut there) and queues the row."""
        session.pose = msg
        tick = self._field.tick
        view = self._registry.views[session.robot_id]
        view.x, view.y, view.heading = msg.x, msg.y, msg.heading
        view.carrying, view.v, view.last_seen_tick = msg.carrying, msg.v, tick
        if session.want_patch:
            session.want_patch = False
            session.offer(self._patch_bytes(session, msg))
        self._journal.telemetry(
            (
                session.robot_id,
                msg.seq,
                tick,
                msg.t,
                msg.x,
                msg.y,
                msg.heading,
                msg.carrying,
                msg.v,
                msg.omega,
            )
        )
        return True

    async def _on_deposit(self, session: RobotSession, msg: Deposit) -> bool:
        """Queued for the writer's next group commit, which acks it once it is durable; the
        connection goes on reading meanwhile (its promised ack counts against ``max_outbox``)."""
        self._journal.deposit(session, msg)
        return True

    async def _on_patch_request(self, session: RobotSession, msg: PatchRequest) -> bool:
        """A patch now; with no position yet, the patch follows the first telemetry."""
        if session.pose is not None:
            session.offer(self._patch_bytes(session, session.pose))
        else:
            session.want_patch = True
        return True

    async def _on_bye(self, session: RobotSession, msg: Bye) -> bool:
        await session.ws.close(1000, "bye")
        return False

    async def _on_hello(self, session: RobotSession, msg: Hello) -> bool:
        """A repeated hello of the same robot is an idempotent retry; another id is refused."""
        expected = self.config.robot_tokens.get(msg.robot_id)
        same = msg.robot_id == session.robot_id
        if same and expected is not None and tokens_equal(expected, msg.token):
            session.reply(self.welcome(session.robot_id))
        else:
            session.fail(
                "bad_value",
                f"this connection is authenticated as {session.robot_id}; "
                "open a new connection for another robot",
                "robot_id",
            )
        return True

    # ------------------------------------------------------------------ patches

    def _patch_bytes(self, session: RobotSession, me: Telemetry) -> bytes:
        """An on-demand patch: neighbours from the other robots' positions at the last tick
        (what the tick's patches used), so a burst of requests costs one vectorised distance
        each, not a pass over every session."""
        xy = self._tick_xy
        neighbours: tuple[int, float | None] = (0, None)
        if len(xy):
            d = np.hypot(xy[:, 0] - me.x, xy[:, 1] - me.y)
            row = self._tick_rows.get(session.robot_id)
            if row is not None:  # itself (a dict lookup, not a compare of every id)
                d[row] = np.inf
            neighbours = neighbour_summary(d, self.config.neighbour_radius)
        return encode(self._field.patch(me.x, me.y, *neighbours))

    def publish_patches(self) -> None:
        """After a tick: every located robot's patch, with its neighbours at this tick."""
        located = self._registry.located()
        xy = np.array([(p.x, p.y) for _, p in located], np.float64).reshape(-1, 2)
        self._tick_xy = xy
        self._tick_rows = {s.robot_id: i for i, (s, _) in enumerate(located)}
        if not located:
            return
        dist = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
        np.fill_diagonal(dist, np.inf)  # a robot is not its own neighbour
        counts, nearest = neighbour_summaries(dist, self.config.neighbour_radius)
        patches = self._field.patches(xy, counts, nearest)  # one gather for all of them
        for (s, _), patch in zip(located, patches, strict=True):
            s.offer(encode(patch))
            s.want_patch = False
