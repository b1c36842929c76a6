"""Mission Control: the server that keeps the shared pheromone field for real robots.

How it works
------------
One asyncio process, one TCP port (``127.0.0.1`` by default), served by ``websockets``:

* ``ws://HOST:PORT/robot`` — the robot endpoint; the protocol is that of
  :mod:`stigmax.mission.messages` (hello → welcome, telemetry, deposit → ack, patch_request,
  bye; patches and errors from the server).
* ``ws://HOST:PORT/dashboard/ws`` — the dashboard stream: a few frames per second with the
  (downsampled) field and every robot's pose; it accepts ``control`` messages.
* ``http://HOST:PORT/`` (also ``/dashboard``) — a single self-contained HTML page (inline JS,
  a canvas, no external assets) that shows that stream and has the start/stop/reset buttons.
  Served from the same port through the ``process_request`` hook of ``websockets``, so one
  firewall rule or one SSH tunnel covers everything.

The field is the simulator's: a ``(1, grid_size, grid_size)`` float32 grid updated by the core
JAX functions of :mod:`stigmax.core.field` in the simulator's order — deposit (bilinear), then
diffuse, then evaporate — compiled once (:func:`_field_tick`, deposits padded to a fixed batch
of ``deposit_batch`` so the shapes never change). A tick runs ``tick_hz`` times a second:
it applies the deposits logged since the previous tick, advances the field,
hands every robot its patch (the ``(2·patch_radius + 1)²`` cells around its last telemetry
position, the same cells as :func:`stigmax.core.field.sample_patch`) and, every
``snapshot_every`` ticks, writes a snapshot. While the operator has *stopped* the mission the
loop keeps running at the same rate but the field does not evolve: deposits are still logged,
applied and acked, patches still flow, the tick counter and evaporation/diffusion stand still.

Durability
----------
A deposit is acked as soon as it is durable: a writer task collects the deposits (and telemetry)
that arrived since its last write and logs them with one :meth:`MissionStore.log_batch`, one
transaction committed with ``synchronous=FULL`` (a *group commit*: one fsync for the batch, so
thousands of deposits a second cost a few fsyncs, and the ack waits for the disk, not for the next
tick). The next tick applies them to the field. On start the field
is rebuilt with :meth:`MissionStore.recover`: the latest good snapshot plus every deposit logged
after it, so after ``kill -9`` (or a power cut) and a restart on the same ``data_dir`` no
acknowledged deposit is missing. Snapshots record the id of the last deposit they include; that
id is read under the same lock as the deposit log, so a deposit is either in a snapshot or
replayed after it, never neither. What a crash may lose, by design: evaporation and diffusion
since the latest snapshot, and the last batch of telemetry. A resend of a deposit (same robot,
same ``seq``) is acked again and not applied twice. A ``reset`` discards the field and writes a
snapshot of the zero field at once, so recovery does not bring back what was reset.

Slow clients
------------
Nothing a client does can make the server queue without bound:

* Patches (and dashboard frames) go through a *latest-only* slot per connection: a sender task
  writes what is in the slot; a newer patch replaces an unsent one, which is dropped and counted
  (:meth:`MissionControl.session_stats`: ``pending_patches`` is 0 or 1, ``patches_dropped``).
  ``websockets`` makes the sender wait while the transport holds more than its write limit
  (32 KiB), so a client that stops reading costs one patch, that buffer and the kernel's socket
  buffer (``socket_send_buffer`` caps it; the OS default autotunes up to a few MiB).
* Replies that must not be dropped (welcome, acks, errors) wait in an ordered queue; when it
  holds ``max_outbox`` replies (counting acks promised to deposits awaiting their commit) the
  server stops *reading* that connection until the client reads, which pushes back through TCP.
  A client that never reads is eventually closed by the ping timeout (20 s + 20 s).
* Every robot has a token bucket (``rate_hz``, ``rate_burst``) kept across reconnects; messages
  beyond it are answered ``rate_limited`` and dropped without being parsed.

Errors
------
Every refused message is answered with an :class:`~stigmax.mission.messages.Error` naming the
problem (the codes of :data:`~stigmax.mission.messages.ERROR_CODES`). Before authentication a
malformed frame gets its own code (so a robot developer sees what is wrong) and the robot may
try again, at most :data:`MAX_HELLO_ATTEMPTS` frames; a well-formed message other than ``hello``,
an unknown robot id or a wrong token, or running out of attempts or of ``hello_timeout_s`` is
answered ``unauthenticated`` and the connection is closed. After authentication no error closes
the connection (the frame is refused, the connection stays usable); frames longer than the
transport cap (``max(4·max_message_bytes, 64 KiB)``) are closed by ``websockets`` with code 1009
before they are read. An exception inside one connection is logged (event ``exception``) and
closes only that connection with code 1011; an exception in a tick is logged and the next tick
runs. A robot id has one live connection: a new authenticated hello replaces the old one,
which is closed with code :data:`~stigmax.mission.client.REPLACED_CLOSE_CODE` (4001).

Dashboard stream
----------------
Text frames of JSON. Server → dashboard, ``dashboard_hz`` times a second (newest only)::

    {"type": "frame", "tick": int, "running": bool, "arena_size": m, "grid_size": int,
     "mass": float, "connected": int,
     "field": {"width": w, "height": h, "max": float, "data": base64 of w·h uint8},
     "robots": [{"id", "connected", "x", "y", "heading", "carrying", "v", "last_seen_tick"}]}

``field.data`` is row-major with row 0 at y = 0 (the page flips it), each byte
``round(255 · value / max)``; grids wider than ``dashboard_max_cells`` are block-averaged.
``x``/``y`` are null until the robot's first telemetry; robots stay listed after they
disconnect. Dashboard → server: ``control`` messages (:class:`~stigmax.mission.messages.Control`);
answered with ``{"type": "control_ok", "action", "tick", "running"}`` once applied (a reset:
once the zero field is snapshotted), or an ``error`` frame (``unauthenticated`` for a wrong or
unset operator token, or the decoder's codes).

Security model
--------------
* The server binds to ``127.0.0.1`` unless told otherwise. Tokens travel in clear over
  ``ws://``: to reach robots on a network, put it behind a TLS proxy (``wss://``) or a VPN.
* Robots authenticate with a per-robot token (``robot_tokens``, loadable from a YAML/JSON file);
  tokens are compared in constant time, and unknown ids and wrong tokens get the same answer.
* Watching the dashboard needs no token; ``control`` messages need the operator token (none
  configured: every control is refused). Browsers may only open the dashboard stream from the
  page this server serves (the ``Origin`` must match ``Host``), so another web site cannot read
  the field through a visitor's browser; non-browser clients send no ``Origin`` and pass.
  Bound to loopback, the page and the stream also require a loopback ``Host`` (DNS rebinding).
* Tokens are kept out of ``repr(MissionConfig)``, logs and events.

Files under ``data_dir``: ``mission.sqlite`` (+ WAL) and ``mission.snapshots/``, see
:mod:`stigmax.mission.store`.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import dataclasses
import hmac
import ipaddress
import json
import logging
import math
import os
import re
import signal
import socket
import sys
from collections import Counter, deque
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any, Final
from urllib.parse import urlsplit

import jax
import jax.numpy as jnp
import msgspec
import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from stigmax.core import field as fieldops
from stigmax.mission.client import REPLACED_CLOSE_CODE
from stigmax.mission.messages import (
    Ack,
    Bye,
    Control,
    Deposit,
    Error,
    Hello,
    Limits,
    MessageError,
    Patch,
    PatchRequest,
    RateLimiter,
    Telemetry,
    Welcome,
    decode_control_message,
    decode_robot_message,
    encode,
)
from stigmax.mission.store import MissionStore, StoredDeposit, TelemetryRow

__all__ = [
    "DASHBOARD_PATHS",
    "DASHBOARD_WS_PATH",
    "MAX_HELLO_ATTEMPTS",
    "ROBOT_PATH",
    "MissionConfig",
    "MissionControl",
    "build_parser",
    "config_from_args",
    "dashboard_html",
    "load_tokens",
    "main_mission_control",
]

log = logging.getLogger(__name__)

ROBOT_PATH: Final = "/robot"
"""WebSocket path of the robot endpoint."""
DASHBOARD_WS_PATH: Final = "/dashboard/ws"
"""WebSocket path of the dashboard stream."""
DASHBOARD_PATHS: Final = ("/", "/dashboard")
"""HTTP paths that serve the dashboard page."""
MAX_HELLO_ATTEMPTS: Final = 3
"""Frames a connection may send before a successful hello (malformed ones included)."""
OPERATOR_TOKEN_ENV: Final = "STIGMAX_OPERATOR_TOKEN"
"""Environment variable the CLI reads the operator token from (keeps it out of ``ps``)."""

_ROBOT_ID = re.compile(r"[A-Za-z0-9_.:-]{1,64}")
_MAX_TOKEN_LEN = 256


# =========================================================================== configuration


def _bad(name: str, value: Any, allowed: str) -> ValueError:
    shown = repr(value)
    if len(shown) > 60:
        shown = shown[:57] + "..."
    return ValueError(f"MissionConfig.{name} = {shown} is not allowed; allowed: {allowed}")


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_int(name: str, value: Any, lo: int, hi: int | None = None) -> None:
    ok = isinstance(value, int) and not isinstance(value, bool)
    if not ok or value < lo or (hi is not None and value > hi):
        raise _bad(name, value, f"an integer in [{lo}, {'∞' if hi is None else hi}]")


def _check_float(
    name: str, value: Any, lo: float, hi: float = math.inf, *, lo_open: bool = False
) -> None:
    ok = _is_number(value) and math.isfinite(value)
    if ok:
        ok = (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        left = "(" if lo_open else "["
        raise _bad(name, value, f"a finite number in {left}{lo}, {hi}]")


def _check_tokens(name: str, tokens: Any) -> dict[str, str]:
    if not isinstance(tokens, Mapping):
        raise _bad(name, tokens, "a mapping robot_id -> token")
    out: dict[str, str] = {}
    for robot_id, token in tokens.items():
        if not isinstance(robot_id, str) or not _ROBOT_ID.fullmatch(robot_id):
            raise _bad(name, robot_id, "robot ids of 1..64 characters from [A-Za-z0-9_.:-]")
        if not isinstance(token, str) or not 1 <= len(token) <= _MAX_TOKEN_LEN:
            raise ValueError(  # never echo a token
                f"MissionConfig.{name}[{robot_id!r}]: the token is not allowed; "
                f"allowed: a string of 1..{_MAX_TOKEN_LEN} characters"
            )
        out[robot_id] = token
    return out


def _read_yaml_or_json(p: Path, what: str, *, quote_error: bool) -> Any:
    """A ``.json`` file as JSON, anything else as YAML (an empty YAML file reads as ``None``).

    Errors are ``ValueError`` naming ``what`` and the path; ``quote_error`` adds the parser's message.
    """
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"{what} {p}: cannot read it ({e})") from None
    try:
        if p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as e:
        detail = str(e) if quote_error else type(e).__name__
        raise ValueError(f"{what} {p}: not valid YAML/JSON ({detail})") from None
    return data


def load_tokens(path: str | os.PathLike[str]) -> dict[str, str]:
    """Reads a robot-token file: a YAML or JSON mapping ``robot_id: token``.

    Kept out of the main config so the config can be committed and the secrets cannot.
    """
    p = Path(path)
    # The parser's message may quote the file's text, i.e. a token: only its type is shown.
    data = _read_yaml_or_json(p, "tokens file", quote_error=False)
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ValueError(f"tokens file {p}: expected a mapping robot_id -> token")
    return _check_tokens("robot_tokens", data)


@dataclasses.dataclass(frozen=True)
class MissionConfig:
    """Everything Mission Control needs; validated on construction (errors name the field).

    Build it directly, with :meth:`from_mapping` or with :meth:`from_file` (YAML/JSON whose keys
    are these field names, plus ``tokens_file`` to read ``robot_tokens`` from a separate file).
    """

    host: str = "127.0.0.1"
    """Interface to bind; loopback by default (see the security model in the module docs)."""
    port: int = 0
    """TCP port; 0 picks a free one (read it back from :attr:`MissionControl.port`)."""
    arena_size: float = 20.0
    """Side of the square arena in m."""
    grid_size: int = 64
    """Cells per side of the pheromone grid."""
    patch_radius: int = 3
    """Patches are (2·patch_radius + 1)² cells around the robot's cell."""
    tick_hz: float = 10.0
    """Field ticks per second."""
    evaporation: float = 0.01
    """Fraction of every cell lost per tick, in [0, 1]."""
    diffusion: float = 0.05
    """Diffusion coefficient per tick, in [0, 0.25] (the explicit scheme's stability limit)."""
    max_deposit: float = 1.0
    """Largest amount of one deposit."""
    robot_tokens: Mapping[str, str] = dataclasses.field(default_factory=dict, repr=False)
    """robot_id -> token; only these robots may connect."""
    operator_token: str | None = dataclasses.field(default=None, repr=False)
    """Secret for dashboard controls; None refuses every control."""
    data_dir: Path = Path("runs/mission")
    """Where the SQLite store and the snapshots live (relative paths: to the working dir)."""
    snapshot_every: int = 50
    """Ticks between field snapshots."""
    rate_hz: float = 50.0
    """Per-robot sustained message rate (token bucket refill, messages/s)."""
    rate_burst: int = 100
    """Per-robot burst (token bucket size)."""
    max_message_bytes: int = 4096
    """Longest accepted frame; longer ones are answered ``too_large``."""
    max_speed: float = 5.0
    """Largest |telemetry.v| in m/s."""
    max_turn_rate: float = 20.0
    """Largest |telemetry.omega| in rad/s."""
    neighbour_radius: float = 2.0
    """Range in m of the neighbour count and nearest distance sent with each patch (set it to
    the policy's ``SimParams.neighbour_radius``, scaled to the arena, as ``stigmax robot``
    prints it)."""
    dashboard_hz: float = 4.0
    """Dashboard frames per second."""
    dashboard_max_cells: int = 128
    """Dashboard field side at most this many cells (block-averaged when the grid is larger)."""
    deposit_batch: int = 256
    """Deposits per compiled field call (more in one tick are applied in several calls)."""
    max_outbox: int = 256
    """Replies (acks, errors) queued per connection before the server stops reading it."""
    hello_timeout_s: float = 10.0
    """A connection must authenticate within this time."""
    close_timeout_s: float = 2.0
    """How long a close handshake may take before the socket is dropped."""
    socket_send_buffer: int | None = None
    """SO_SNDBUF of each accepted socket in bytes (None: the OS default, autotuned up to
    ``net.ipv4.tcp_wmem``); a small value bounds the kernel memory a client that stops reading
    can pin, at some cost in throughput over long links."""

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise _bad("host", self.host, "a non-empty host name or address")
        _check_int("port", self.port, 0, 65535)
        _check_float("arena_size", self.arena_size, 0.0, lo_open=True)
        _check_int("grid_size", self.grid_size, 1, 8192)
        _check_int("patch_radius", self.patch_radius, 0, self.grid_size)
        _check_float("tick_hz", self.tick_hz, 0.0, 1000.0, lo_open=True)
        _check_float("evaporation", self.evaporation, 0.0, 1.0)
        _check_float("diffusion", self.diffusion, 0.0, 0.25)
        _check_float("max_deposit", self.max_deposit, 0.0, lo_open=True)
        object.__setattr__(
            self, "robot_tokens", MappingProxyType(_check_tokens("robot_tokens", self.robot_tokens))
        )
        tok = self.operator_token
        if tok is not None and (not isinstance(tok, str) or not 1 <= len(tok) <= _MAX_TOKEN_LEN):
            raise ValueError(
                "MissionConfig.operator_token is not allowed; "
                f"allowed: None or a string of 1..{_MAX_TOKEN_LEN} characters"
            )
        if not isinstance(self.data_dir, str | os.PathLike):
            raise _bad("data_dir", self.data_dir, "a path")
        object.__setattr__(self, "data_dir", Path(self.data_dir))
        _check_int("snapshot_every", self.snapshot_every, 1)
        _check_float("rate_hz", self.rate_hz, 0.0, lo_open=True)
        _check_int("rate_burst", self.rate_burst, 1)
        _check_int("max_message_bytes", self.max_message_bytes, 256, 1 << 20)
        _check_float("max_speed", self.max_speed, 0.0, lo_open=True)
        _check_float("max_turn_rate", self.max_turn_rate, 0.0, lo_open=True)
        _check_float("neighbour_radius", self.neighbour_radius, 0.0)
        _check_float("dashboard_hz", self.dashboard_hz, 0.0, 60.0, lo_open=True)
        _check_int("dashboard_max_cells", self.dashboard_max_cells, 8, 2048)
        _check_int("deposit_batch", self.deposit_batch, 1, 1 << 16)
        _check_int("max_outbox", self.max_outbox, 1)
        _check_float("hello_timeout_s", self.hello_timeout_s, 0.0, lo_open=True)
        _check_float("close_timeout_s", self.close_timeout_s, 0.0, lo_open=True)
        if self.socket_send_buffer is not None:
            _check_int("socket_send_buffer", self.socket_send_buffer, 4096, 1 << 26)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> MissionConfig:
        """Builds a config from a mapping of field names (``tokens_file`` reads the tokens)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"mission config must be a mapping, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        values = dict(data)
        tokens_file = values.pop("tokens_file", None)
        unknown = sorted(str(k) for k in values if k not in names)
        if unknown:
            raise ValueError(
                f"mission config: unknown key {unknown[0]!r}; "
                f"allowed: {sorted([*names, 'tokens_file'])}"
            )
        if tokens_file is not None:
            tokens = dict(values.get("robot_tokens") or {})
            tokens.update(load_tokens(tokens_file))
            values["robot_tokens"] = tokens
        return cls(**values)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> MissionConfig:
        """Reads a YAML or JSON config file (see :meth:`from_mapping`)."""
        data = _read_yaml_or_json(Path(path), "mission config", quote_error=True)
        return cls.from_mapping(data or {})

    def limits(self) -> Limits:
        """The decoder limits that follow from this config."""
        return Limits(
            arena_size=float(self.arena_size),
            max_bytes=self.max_message_bytes,
            max_deposit=float(self.max_deposit),
            max_speed=float(self.max_speed),
            max_turn_rate=float(self.max_turn_rate),
        )

    @property
    def cell_size(self) -> float:
        """Side of a grid cell in m."""
        return self.arena_size / self.grid_size

    def summary(self) -> dict[str, Any]:
        """The non-secret settings, for the ``start`` event and the dashboard."""
        skip = {"robot_tokens", "operator_token"}
        out = {
            f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in skip
        }
        out["data_dir"] = str(self.data_dir)
        out["robots"] = sorted(self.robot_tokens)
        out["operator_token_set"] = self.operator_token is not None
        return out


# =========================================================================== the field


@jax.jit
def _field_tick(
    grid: jax.Array,
    points: jax.Array,
    amounts: jax.Array,
    cell_size: jax.Array,
    evaporation: jax.Array,
    diffusion: jax.Array,
) -> jax.Array:
    """One field tick in the simulator's order (see ``scenarios/foraging.py``).

    Deposits are padded with zero amounts to a fixed batch, so this compiles once per grid size;
    rates are traced, so stopping the mission (rates 0, an exact no-op) needs no recompile.
    """
    grid = fieldops.deposit(grid, points, amounts, cell_size)
    grid = fieldops.diffuse(grid, diffusion)
    return fieldops.evaporate(grid, evaporation)


@jax.jit
def _field_deposit(
    grid: jax.Array, points: jax.Array, amounts: jax.Array, cell_size: jax.Array
) -> jax.Array:
    """Deposits only: the extra batches of a busy tick, and the replay on recovery."""
    return fieldops.deposit(grid, points, amounts, cell_size)


def _patch_values(host: np.ndarray, row: int, col: int, radius: int) -> np.ndarray:
    """The (2r+1)² cells centred on (row, col), zeros outside: :func:`sample_patch` in numpy.

    Done on the host copy of the grid so the number of connected robots never changes a
    compiled shape.
    """
    size = 2 * radius + 1
    out = np.zeros((size, size), np.float32)
    h, w = host.shape
    r0, c0 = row - radius, col - radius
    ra, rb = max(r0, 0), min(r0 + size, h)
    ca, cb = max(c0, 0), min(c0 + size, w)
    if ra < rb and ca < cb:
        out[ra - r0 : rb - r0, ca - c0 : cb - c0] = host[ra:rb, ca:cb]
    return out


def _cell_of(value: float, cell: np.float32, n: int) -> int:
    """Cell index of a coordinate, computed in float32 like :func:`field.point_to_cell`."""
    return min(max(int(np.floor(np.float32(value) / cell)), 0), n - 1)


def _neighbour_summary(dist: np.ndarray, radius: float) -> tuple[int, float | None]:
    """``(count, nearest)`` of the distances within ``radius`` (nearest None when none are)."""
    near = dist[dist <= radius]
    return int(near.size), (float(near.min()) if near.size else None)


def _downsample(host: np.ndarray, max_cells: int) -> np.ndarray:
    """Block mean so the dashboard never gets more than ``max_cells`` per side."""
    n = host.shape[0]
    if n <= max_cells:
        return host
    f = math.ceil(n / max_cells)
    m = math.ceil(n / f) * f
    padded = np.zeros((m, m), np.float32)
    padded[:n, :n] = host
    return padded.reshape(m // f, f, m // f, f).mean(axis=(1, 3))


# =========================================================================== connections


class _Peer:
    """The outgoing side of one connection: ordered replies plus a latest-only slot.

    Replies (welcome, acks, errors) are never dropped; the slot (patches, dashboard frames)
    keeps only the newest item, so a slow reader costs one item, not a queue.
    """

    def __init__(self, ws: ServerConnection, max_outbox: int, stats: Counter[str]) -> None:
        self.ws = ws
        self.max_outbox = max_outbox
        self.replies: deque[bytes] = deque()
        self.latest: bytes | None = None
        self.awaiting = 0  # acks promised to deposits waiting for their group commit
        self.wakeup = asyncio.Event()
        self.room = asyncio.Event()
        self.room.set()
        self.closed = False
        self.replies_sent = 0
        self.latest_sent = 0
        self.latest_dropped = 0
        self._stats = stats
        self.task: asyncio.Task[None] | None = None

    @property
    def backlog(self) -> int:
        """Replies queued or promised: what the read side waits on."""
        return len(self.replies) + self.awaiting

    def _update_room(self) -> None:
        if self.closed or self.backlog < self.max_outbox:
            self.room.set()
        else:
            self.room.clear()

    def reply(self, data: bytes) -> None:
        """Queues a reply that must arrive, in order."""
        if self.closed:
            return
        self.replies.append(data)
        self._update_room()
        self.wakeup.set()

    def promise(self) -> None:
        """One more ack owed (a deposit waiting for its tick)."""
        self.awaiting += 1
        self._update_room()

    def fulfil(self, data: bytes) -> None:
        """Turns a promised ack into a queued reply."""
        self.awaiting = max(0, self.awaiting - 1)
        self.reply(data)
        self._update_room()

    def offer(self, data: bytes) -> None:
        """Puts the newest patch/frame in the slot; an unsent older one is dropped."""
        if self.closed:
            return
        if self.latest is not None:
            self.latest_dropped += 1
            self._stats["latest_dropped"] += 1
        self.latest = data
        self.wakeup.set()

    def start(self) -> None:
        self.task = asyncio.create_task(self._run(), name="mission-sender")

    async def _run(self) -> None:
        """The sender: replies first, then the slot; ``send`` waits while the socket is full."""
        try:
            while True:
                await self.wakeup.wait()
                self.wakeup.clear()
                while self.replies or self.latest is not None:
                    if self.replies:
                        data = self.replies.popleft()
                        self._update_room()
                        await self.ws.send(data, text=True)
                        self.replies_sent += 1
                    else:
                        data, self.latest = self.latest, None
                        await self.ws.send(data, text=True)
                        self.latest_sent += 1
                        self._stats["latest_sent"] += 1
        except ConnectionClosed:
            pass
        finally:
            self.shut()

    def shut(self) -> None:
        """Forgets everything queued (the connection is gone) and unblocks the reader."""
        self.closed = True
        self.replies.clear()
        self.latest = None
        self.room.set()

    async def stop(self) -> None:
        self.shut()
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                await self.task

    async def wait_room(self) -> None:
        """Backpressure: waits until the reply backlog is below ``max_outbox`` or the socket
        closes (then the next ``recv`` raises)."""
        while not self.closed and self.backlog >= self.max_outbox:
            self._stats["backpressure_waits"] += 1
            room = asyncio.ensure_future(self.room.wait())
            closed = asyncio.ensure_future(self.ws.wait_closed())
            try:
                await asyncio.wait({room, closed}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                room.cancel()
                closed.cancel()
            if closed.done() and not closed.cancelled():
                self.shut()


class _RobotSession(_Peer):
    """An authenticated robot connection: its outbox, last pose and error counts."""

    def __init__(
        self, ws: ServerConnection, robot_id: str, max_outbox: int, stats: Counter[str]
    ) -> None:
        super().__init__(ws, max_outbox, stats)
        self.robot_id = robot_id
        self.pose: Telemetry | None = None
        self.want_patch = False
        self.errors: Counter[str] = Counter()


@dataclasses.dataclass
class _RobotView:
    """What the dashboard shows of a robot (kept after it disconnects)."""

    robot_id: str
    connected: bool = True
    x: float | None = None
    y: float | None = None
    heading: float = 0.0
    carrying: bool = False
    v: float = 0.0
    last_seen_tick: int = 0


@dataclasses.dataclass
class _PendingDeposit:
    """A logged (and acked) deposit waiting for the next tick to apply it."""

    x: float
    y: float
    amount: float


def _error(code: str, message: str, field: str | None = None) -> bytes:
    return encode(Error(code=code, message=message, field=field))


def _tokens_equal(expected: str, given: str) -> bool:
    return hmac.compare_digest(expected.encode("utf-8"), given.encode("utf-8"))


# =========================================================================== the server


class MissionControl:
    """The Mission Control server; see the module docstring.

    Use ``async with MissionControl(config) as mc:`` (or :meth:`start` / :meth:`stop`). Robots
    connect to :attr:`url`, browsers open :attr:`dashboard_url`.
    """

    def __init__(self, config: MissionConfig) -> None:
        self.config = config
        self.limits = config.limits()
        self._cell = np.float32(config.cell_size)
        self._store: MissionStore | None = None
        self._server: Server | None = None
        self._grid: jax.Array | None = None
        self._host = np.zeros((config.grid_size, config.grid_size), np.float32)
        self._tick = 0
        self._running = True
        self._pending: list[_PendingDeposit] = []
        self._deposit_queue: list[tuple[_RobotSession, Deposit]] = []
        self._telemetry_queue: list[TelemetryRow] = []
        self._log_wake = asyncio.Event()
        self._writer: asyncio.Task[None] | None = None
        self._writer_done = False
        self._log_lock = asyncio.Lock()
        self._tick_positions: tuple[np.ndarray, np.ndarray] = (
            np.zeros(0, dtype=object),
            np.zeros((0, 2)),
        )
        self._controls: deque[tuple[str, asyncio.Future[None]]] = deque()
        self._sessions: dict[str, _RobotSession] = {}
        self._dashboards: set[_Peer] = set()
        self._robots: dict[str, _RobotView] = {}
        self._limiters: dict[str, RateLimiter] = {}
        self._noisy = RateLimiter(5.0, 20)  # caps durable events a stranger can cause
        self._stats: Counter[str] = Counter()
        self._step_event = asyncio.Event()
        self._stopping = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._background: set[asyncio.Task[None]] = set()
        self._port: int | None = None
        self._started = False
        k = config.deposit_batch
        self._zero_points = np.zeros((k, 2), np.float32)
        self._zero_amounts = np.zeros((k,), np.float32)

    # ------------------------------------------------------------------ public state

    @property
    def port(self) -> int:
        """The bound TCP port (useful with ``port=0``)."""
        if self._port is None:
            raise RuntimeError("MissionControl is not started")
        return self._port

    @property
    def _url_host(self) -> str:
        host = self.config.host
        if host in ("0.0.0.0", "::", ""):
            host = "127.0.0.1"
        return f"[{host}]" if ":" in host else host

    @property
    def url(self) -> str:
        """WebSocket URL of the robot endpoint."""
        return f"ws://{self._url_host}:{self.port}{ROBOT_PATH}"

    @property
    def dashboard_url(self) -> str:
        """HTTP URL of the dashboard page."""
        return f"http://{self._url_host}:{self.port}/"

    @property
    def dashboard_ws_url(self) -> str:
        """WebSocket URL of the dashboard stream."""
        return f"ws://{self._url_host}:{self.port}{DASHBOARD_WS_PATH}"

    @property
    def tick(self) -> int:
        """Field ticks so far (it stands still while the mission is stopped)."""
        return self._tick

    @property
    def running(self) -> bool:
        """False after a ``stop`` control: the field does not evolve."""
        return self._running

    @property
    def store(self) -> MissionStore:
        """The mission's store (for inspection; the server owns it)."""
        if self._store is None:
            raise RuntimeError("MissionControl is not started")
        return self._store

    def field(self) -> np.ndarray:
        """A copy of the field after the latest tick: ``(grid_size, grid_size)`` float32."""
        return self._host.copy()

    def total_mass(self) -> float:
        """Sum of the field (accumulated in float64, so tests can compare tightly)."""
        return float(np.sum(self._host, dtype=np.float64))

    @property
    def stats(self) -> dict[str, int]:
        """Server-wide counters (messages, errors by code, acks, drops, ...)."""
        return dict(self._stats)

    def session_stats(self, robot_id: str) -> dict[str, Any] | None:
        """Counters of the robot's live connection, or None when it is not connected."""
        s = self._sessions.get(robot_id)
        if s is None:
            return None
        transport = s.ws.transport
        return {
            "pending_patches": int(s.latest is not None),
            "patches_sent": s.latest_sent,
            "patches_dropped": s.latest_dropped,
            "replies_queued": len(s.replies),
            "acks_awaiting": s.awaiting,
            "replies_sent": s.replies_sent,
            "errors": dict(s.errors),
            "write_buffer": transport.get_write_buffer_size() if transport is not None else 0,
        }

    async def wait_ticks(self, n: int = 1, timeout: float = 10.0) -> None:
        """Waits until ``n`` more loop steps have run (also while stopped): for tests/tools."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        for _ in range(n):
            remaining = max(0.0, deadline - loop.time())
            await asyncio.wait_for(self._step_event.wait(), remaining)

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> MissionControl:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def start(self) -> None:
        """Opens the store, recovers the field, compiles the tick and starts serving."""
        if self._started:
            raise RuntimeError("MissionControl is already started")
        cfg = self.config
        cfg.data_dir.mkdir(parents=True, exist_ok=True)
        self._store = MissionStore(cfg.data_dir / "mission.sqlite")
        try:
            self._check_geometry()
            replayed = await asyncio.to_thread(self._recover)
            self._server = await serve(
                self._handle,
                cfg.host,
                cfg.port,
                process_request=self._process_request,
                max_size=max(4 * cfg.max_message_bytes, 65536),
                max_queue=16,
                write_limit=2**15,
                close_timeout=cfg.close_timeout_s,
            )
        except BaseException:
            self._store.close()
            self._store = None
            raise
        self._port = int(next(iter(self._server.sockets)).getsockname()[1])
        self._started = True
        self._stopping.clear()
        self._tasks = [
            asyncio.create_task(self._tick_loop(), name="mission-tick"),
            asyncio.create_task(self._dashboard_loop(), name="mission-dashboard"),
        ]
        self._writer_done = False
        self._writer = asyncio.create_task(self._log_writer(), name="mission-log-writer")
        await self._event(
            "start",
            detail={
                "config": self.config.summary(),
                "tick": self._tick,
                "replayed": replayed,
                "mass": self.total_mass(),
                "port": self._port,
            },
        )

    async def stop(self) -> None:
        """Stops serving, applies the deposits already logged, snapshots and closes the store."""
        if not self._started:
            return
        self._started = False
        self._stopping.set()
        assert self._server is not None and self._store is not None
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        # Connections close now; until their handlers are gone, keep stepping (without
        # advancing the field) so a handler waiting for an ack or a reset is not stuck.
        self._server.close()
        closing = asyncio.ensure_future(self._server.wait_closed())
        try:
            while not closing.done():
                await self._step(advance=False)
                await asyncio.wait({closing}, timeout=0.05)
            # Every connection is gone: log (and ack into the void) what they sent last, so
            # the final snapshot holds every deposit that reached the server.
            self._writer_done = True
            self._log_wake.set()
            if self._writer is not None:
                await self._writer
                self._writer = None
            await self._step(advance=False, force_snapshot=True)
        except Exception:
            log.exception("final step failed")
            await closing
        await self._event("stop", detail={"tick": self._tick, "stats": self.stats})
        await asyncio.to_thread(self._store.close)
        self._store = None
        self._server = None

    def _check_geometry(self) -> None:
        """Refuses a data_dir written with another arena or grid: its deposits would land
        in the wrong cells."""
        assert self._store is not None
        starts = self._store.events(kind="start")
        if not starts:
            return
        before = starts[-1].detail.get("config", {})
        for key in ("arena_size", "grid_size"):
            if key in before and before[key] != getattr(self.config, key):
                raise ValueError(
                    f"data_dir {self.config.data_dir} holds a mission with {key}={before[key]}, "
                    f"the config says {key}={getattr(self.config, key)}; use another data_dir"
                )

    def _recover(self) -> int:
        """Snapshot + later deposits (batched through the compiled deposit); warms the JIT."""
        assert self._store is not None
        g = self.config.grid_size
        replay: list[StoredDeposit] = []

        def collect(_field: np.ndarray, deposit: StoredDeposit) -> None:
            replay.append(deposit)

        field, tick = self._store.recover(collect, initial_field=np.zeros((1, g, g), np.float32))
        if field.shape != (1, g, g):
            raise ValueError(
                f"data_dir {self.config.data_dir}: snapshot has shape {field.shape}, "
                f"grid_size={g} needs (1, {g}, {g}); use another data_dir"
            )
        grid = jnp.asarray(field, jnp.float32)
        k = self.config.deposit_batch
        for i in range(0, len(replay), k):
            pts, amts = self._batch_arrays([(d.x, d.y, d.amount) for d in replay[i : i + k]])
            grid = _field_deposit(grid, pts, amts, self._cell)
        # Compile the tick now (a no-op call: zero deposits, zero rates), not at the first tick.
        grid = _field_tick(
            grid, self._zero_points, self._zero_amounts, self._cell, np.float32(0), np.float32(0)
        )
        _field_deposit(grid, self._zero_points, self._zero_amounts, self._cell).block_until_ready()
        self._grid = grid
        self._host = np.asarray(grid)[0]
        self._tick = int(tick)
        return len(replay)

    def _batch_arrays(
        self, items: list[tuple[float, float, float]]
    ) -> tuple[np.ndarray, np.ndarray]:
        pts = self._zero_points.copy()
        amts = self._zero_amounts.copy()
        if items:
            arr = np.asarray(items, np.float32)
            pts[: len(items)] = arr[:, :2]
            amts[: len(items)] = arr[:, 2]
        return pts, amts

    # ------------------------------------------------------------------ events

    async def _event(
        self,
        kind: str,
        robot_id: str | None = None,
        *,
        detail: Mapping[str, Any] | None = None,
        noisy: bool = False,
    ) -> None:
        """Logs an event; never raises. ``noisy`` events (caused by strangers) are capped."""
        if noisy and not self._noisy.allow():
            self._stats["events_suppressed"] += 1
            return
        store = self._store
        if store is None:
            return
        try:
            await asyncio.to_thread(store.log_event, self._tick, kind, robot_id, detail or {})
        except Exception:
            log.exception("could not log event %r", kind)

    # ------------------------------------------------------------------ the tick

    async def _tick_loop(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.config.tick_hz
        next_t = loop.time()
        while not self._stopping.is_set():
            try:
                await self._step(advance=self._running)
            except Exception as e:
                self._stats["exceptions"] += 1
                log.exception("field tick failed")
                await self._event("exception", detail={"where": "tick", "error": repr(e)[:300]})
            next_t += period
            now = loop.time()
            if next_t < now - period:  # far behind (a long snapshot, a loaded host): no burst
                next_t = now
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._stopping.wait(), max(0.0, next_t - now))

    async def _step(self, *, advance: bool, force_snapshot: bool = False) -> None:
        """Controls, deposits, field update, acks, patches, snapshot — in that order."""
        store = self._store
        assert store is not None
        while self._controls:
            action, fut = self._controls.popleft()
            try:
                if action == "reset":
                    await self._do_reset()
                if not fut.done():
                    fut.set_result(None)
            except Exception as e:
                if not fut.done():
                    fut.set_exception(e)
        snapshot_due = force_snapshot or (
            advance and (self._tick + 1) % self.config.snapshot_every == 0
        )
        async with self._log_lock:
            batch, self._pending = self._pending, []
            last_id = await asyncio.to_thread(lambda: store.last_deposit_id) if snapshot_due else 0
        self._apply(batch, advance)
        if advance:
            self._tick += 1
            self._stats["ticks"] += 1
        self._stats["deposits_applied"] += len(batch)
        self._publish_patches()
        ev, self._step_event = self._step_event, asyncio.Event()
        ev.set()
        if snapshot_due:
            field = np.array(self._host)[None]
            await asyncio.to_thread(store.save_snapshot, field, self._tick, last_id)
            self._stats["snapshots"] += 1

    def _apply(self, batch: list[_PendingDeposit], advance: bool) -> None:
        assert self._grid is not None
        grid = self._grid
        k = self.config.deposit_batch
        items = [(d.x, d.y, d.amount) for d in batch]
        chunks = [items[i : i + k] for i in range(0, len(items), k)] or [[]]
        for chunk in chunks[:-1]:
            pts, amts = self._batch_arrays(chunk)
            grid = _field_deposit(grid, pts, amts, self._cell)
        pts, amts = self._batch_arrays(chunks[-1])
        evap = np.float32(self.config.evaporation if advance else 0.0)
        diff = np.float32(self.config.diffusion if advance else 0.0)
        grid = _field_tick(grid, pts, amts, self._cell, evap, diff)
        self._grid = grid
        self._host = np.asarray(grid)[0]

    async def _do_reset(self) -> None:
        """Zero field; deposits logged so far count as applied (then reset)."""
        store = self._store
        assert store is not None
        async with self._log_lock:
            self._pending = []
            last_id = await asyncio.to_thread(lambda: store.last_deposit_id)
        g = self.config.grid_size
        self._grid = jnp.zeros((1, g, g), jnp.float32)
        self._host = np.zeros((g, g), np.float32)
        await asyncio.to_thread(store.save_snapshot, self._host[None], self._tick, last_id)
        self._stats["resets"] += 1

    def _patch_bytes(self, pose: Telemetry, neighbours: int, nearest: float | None) -> bytes:
        g, r = self.config.grid_size, self.config.patch_radius
        col = _cell_of(pose.x, self._cell, g)
        row = _cell_of(pose.y, self._cell, g)
        values = _patch_values(self._host, row, col, r)
        return encode(
            Patch(
                tick=self._tick,
                x0=col - r,
                y0=row - r,
                size=2 * r + 1,
                values=values.ravel().tolist(),
                neighbours=neighbours,
                nearest=nearest,
            )
        )

    def _located(self) -> list[tuple[_RobotSession, Telemetry]]:
        """Open sessions that have sent a pose, with that pose."""
        return [(s, s.pose) for s in self._sessions.values() if s.pose is not None and not s.closed]

    def _neighbours_of(self, session: _RobotSession, me: Telemetry) -> tuple[int, float | None]:
        """One robot's neighbour count and nearest distance, for an on-demand patch: from the
        other robots' positions at the last tick (what the tick's patches used), so a burst of
        requests costs one vectorised distance each, not a pass over every session."""
        ids, xy = self._tick_positions
        if not len(ids):
            return 0, None
        d = np.hypot(xy[:, 0] - me.x, xy[:, 1] - me.y)
        d[ids == session.robot_id] = np.inf
        return _neighbour_summary(d, self.config.neighbour_radius)

    def _publish_patches(self) -> None:
        located = self._located()
        xy = np.array([(p.x, p.y) for _, p in located], np.float64).reshape(-1, 2)
        self._tick_positions = (np.array([s.robot_id for s, _ in located], dtype=object), xy)
        if not located:
            return
        dist = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
        np.fill_diagonal(dist, np.inf)  # a robot is not its own neighbour
        radius = self.config.neighbour_radius
        for (s, pose), row in zip(located, dist, strict=True):
            s.offer(self._patch_bytes(pose, *_neighbour_summary(row, radius)))
            s.want_patch = False

    # ------------------------------------------------------------------ controls

    async def control(self, action: str) -> None:
        """Applies an operator action (``start`` / ``stop`` / ``reset``), already authorised."""
        if action == "start":
            self._running = True
        elif action == "stop":
            self._running = False
        elif action == "reset":
            fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            self._controls.append(("reset", fut))
            await fut  # done by the tick loop, between two ticks
        else:
            raise ValueError(f"control action {action!r}; allowed: 'start', 'stop', 'reset'")
        self._stats[f"control.{action}"] += 1
        await self._event("control", detail={"action": action, "running": self._running})

    # ------------------------------------------------------------------ HTTP

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        """Serves the page over plain HTTP; lets WebSocket upgrades of known paths through."""
        path = request.path.split("?", 1)[0]
        upgrade = "websocket" in request.headers.get("Upgrade", "").lower()
        if path != ROBOT_PATH and not self._host_allowed(request.headers.get("Host", "")):
            return connection.respond(421, "unexpected Host header\n")
        if not upgrade:
            if path in DASHBOARD_PATHS:
                return self._page_response(connection, request)
            if path == ROBOT_PATH or path == DASHBOARD_WS_PATH:
                return None  # websockets answers 426 Upgrade Required
            return connection.respond(404, "not found\n")
        if path == ROBOT_PATH:
            return None
        if path == DASHBOARD_WS_PATH:
            origin = request.headers.get("Origin")
            if origin is not None and urlsplit(origin).netloc != request.headers.get("Host"):
                return connection.respond(403, "cross-origin dashboard connections are refused\n")
            return None
        return connection.respond(404, "not found\n")

    def _host_allowed(self, host_header: str) -> bool:
        """DNS-rebinding guard: bound to loopback, the page and the dashboard stream answer
        only loopback host names (a rebound attacker domain would pass the Origin check)."""
        if not _is_loopback(self.config.host):
            return True
        try:
            name = urlsplit("//" + host_header).hostname or ""
        except ValueError:
            return False
        return _is_loopback(name)

    def _page_response(self, connection: ServerConnection, request: Request) -> Response:
        response = connection.respond(200, dashboard_html())
        host = request.headers.get("Host", "")
        del response.headers["Content-Type"]
        response.headers["Content-Type"] = "text/html; charset=utf-8"
        response.headers["Cache-Control"] = "no-store"
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Content-Security-Policy"] = (
            "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
            f"img-src data:; connect-src 'self' ws://{host} wss://{host}"
        )
        return response

    # ------------------------------------------------------------------ WebSocket handlers

    async def _handle(self, ws: ServerConnection) -> None:
        """Every connection; whatever goes wrong here stays in this connection."""
        path = ws.request.path.split("?", 1)[0] if ws.request is not None else ""
        try:
            if self.config.socket_send_buffer is not None:
                sock = ws.transport.get_extra_info("socket")
                if sock is not None:
                    sock.setsockopt(
                        socket.SOL_SOCKET, socket.SO_SNDBUF, self.config.socket_send_buffer
                    )
            if path == ROBOT_PATH:
                await self._robot_connection(ws)
            elif path == DASHBOARD_WS_PATH:
                await self._dashboard_connection(ws)
            else:
                await ws.close(1008, "unknown path")
        except ConnectionClosed:
            pass
        except Exception as e:
            self._stats["exceptions"] += 1
            log.exception("connection handler failed (%s)", path)
            await self._event(
                "exception",
                detail={"where": path, "error": repr(e)[:300]},
                noisy=True,
            )
            with contextlib.suppress(Exception):
                await ws.close(1011, "internal error")

    async def _refuse(self, ws: ServerConnection, message: str, field: str | None = None) -> None:
        """``unauthenticated`` and close: the only answer a stranger gets."""
        self._stats["auth_failures"] += 1
        self._stats["error.unauthenticated"] += 1
        with contextlib.suppress(ConnectionClosed):
            await ws.send(_error("unauthenticated", message, field), text=True)
        await ws.close(1008, "unauthenticated")

    async def _authenticate(self, ws: ServerConnection) -> str | None:
        """Reads frames until a valid hello (returns the robot id) or refuses and closes."""
        cfg = self.config
        limiter = RateLimiter(cfg.rate_hz, cfg.rate_burst)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + cfg.hello_timeout_s
        for _ in range(MAX_HELLO_ATTEMPTS):
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.0, deadline - loop.time()))
            except asyncio.TimeoutError:
                await self._refuse(ws, f"no hello within hello_timeout_s={cfg.hello_timeout_s}")
                return None
            self._stats["messages"] += 1
            if not limiter.allow():
                self._stats["error.rate_limited"] += 1
                await ws.send(_error("rate_limited", "too many frames before hello"), text=True)
                continue
            try:
                msg = decode_robot_message(frame, self.limits)
            except MessageError as e:
                self._stats[f"error.{e.code}"] += 1
                await ws.send(encode(e.to_error()), text=True)
                continue
            if not isinstance(msg, Hello):
                kind = msg.__struct_config__.tag
                await self._refuse(ws, f"the first message must be hello, got {kind}", "type")
                await self._event("auth_failed", detail={"reason": "no hello"}, noisy=True)
                return None
            expected = cfg.robot_tokens.get(msg.robot_id)
            if expected is None or not _tokens_equal(expected, msg.token):
                await self._refuse(ws, "unknown robot_id or wrong token", "token")
                await self._event(
                    "auth_failed",
                    msg.robot_id,
                    detail={"reason": "unknown robot or wrong token"},
                    noisy=True,
                )
                return None
            return msg.robot_id
        await self._refuse(ws, f"no valid hello in {MAX_HELLO_ATTEMPTS} frames")
        return None

    def _welcome(self, robot_id: str) -> bytes:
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

    async def _robot_connection(self, ws: ServerConnection) -> None:
        robot_id = await self._authenticate(ws)
        if robot_id is None:
            return
        await ws.send(self._welcome(robot_id), text=True)
        session = _RobotSession(ws, robot_id, self.config.max_outbox, self._stats)
        old = self._sessions.get(robot_id)
        if old is not None:  # half-open old link, or a second process with the same id
            old.shut()
            self._stats["replaced"] += 1
            task = asyncio.create_task(
                old.ws.close(REPLACED_CLOSE_CODE, "replaced by a newer connection")
            )
            self._background.add(task)
            task.add_done_callback(self._background.discard)
        self._sessions[robot_id] = session
        view = self._robots.setdefault(robot_id, _RobotView(robot_id))
        view.connected = True
        self._stats["connections"] += 1
        session.start()
        await self._event("connect", robot_id, detail={"remote": str(ws.remote_address)})
        try:
            await self._robot_loop(session)
        finally:
            await session.stop()
            if self._sessions.get(robot_id) is session:
                del self._sessions[robot_id]
                view.connected = False
            await self._event(
                "disconnect",
                robot_id,
                detail={
                    "errors": dict(session.errors),
                    "patches_sent": session.latest_sent,
                    "patches_dropped": session.latest_dropped,
                },
            )

    def _fail(self, session: _Peer, code: str, message: str, field: str | None = None) -> None:
        self._stats[f"error.{code}"] += 1
        if isinstance(session, _RobotSession):
            session.errors[code] += 1
        session.reply(_error(code, message, field))

    async def _robot_loop(self, session: _RobotSession) -> None:
        cfg = self.config
        ws = session.ws
        limiter = self._limiters.get(session.robot_id)
        if limiter is None:
            limiter = self._limiters[session.robot_id] = RateLimiter(cfg.rate_hz, cfg.rate_burst)
        while True:
            await session.wait_room()
            frame = await ws.recv()
            self._stats["messages"] += 1
            if not limiter.allow():
                self._fail(
                    session,
                    "rate_limited",
                    f"robot {session.robot_id} exceeds rate_hz={cfg.rate_hz} "
                    f"(burst {cfg.rate_burst}); message dropped",
                )
                continue
            try:
                msg = decode_robot_message(frame, self.limits)
            except MessageError as e:
                self._fail(session, e.code, e.message, e.field)
                continue
            if isinstance(msg, Telemetry):
                await self._on_telemetry(session, msg)
            elif isinstance(msg, Deposit):
                await self._on_deposit(session, msg)
            elif isinstance(msg, PatchRequest):
                if session.pose is not None:
                    session.offer(
                        self._patch_bytes(session.pose, *self._neighbours_of(session, session.pose))
                    )
                else:  # no position yet: the patch follows the first telemetry
                    session.want_patch = True
            elif isinstance(msg, Bye):
                await ws.close(1000, "bye")
                return
            elif isinstance(msg, Hello):
                expected = cfg.robot_tokens.get(msg.robot_id)
                same = msg.robot_id == session.robot_id
                if same and expected is not None and _tokens_equal(expected, msg.token):
                    session.reply(self._welcome(session.robot_id))  # an idempotent retry
                else:
                    self._fail(
                        session,
                        "bad_value",
                        f"this connection is authenticated as {session.robot_id}; "
                        "open a new connection for another robot",
                        "robot_id",
                    )

    async def _on_telemetry(self, session: _RobotSession, msg: Telemetry) -> None:
        session.pose = msg
        view = self._robots[session.robot_id]
        view.x, view.y, view.heading = msg.x, msg.y, msg.heading
        view.carrying, view.v, view.last_seen_tick = msg.carrying, msg.v, self._tick
        if session.want_patch:
            session.want_patch = False
            session.offer(self._patch_bytes(msg, *self._neighbours_of(session, msg)))
        self._telemetry_queue.append(
            (
                session.robot_id,
                msg.seq,
                self._tick,
                msg.t,
                msg.x,
                msg.y,
                msg.heading,
                msg.carrying,
                msg.v,
                msg.omega,
            )
        )
        if len(self._telemetry_queue) >= 256:
            self._log_wake.set()

    async def _on_deposit(self, session: _RobotSession, msg: Deposit) -> None:
        """Queued for the writer's next group commit, which acks it once it is durable; the
        connection goes on reading meanwhile (its promised ack counts against ``max_outbox``)."""
        session.promise()
        self._deposit_queue.append((session, msg))
        self._log_wake.set()

    async def _log_writer(self) -> None:
        """Group commits: whatever arrived while the previous write ran goes in the next one."""
        while True:
            try:
                await asyncio.wait_for(self._log_wake.wait(), 0.25)
            except TimeoutError:
                pass
            self._log_wake.clear()
            await self._write_log()
            if self._writer_done and not self._deposit_queue and not self._telemetry_queue:
                return

    async def _write_log(self) -> None:
        """One group commit; then acks every deposit in it and queues the new ones for the tick.

        If the store fails, nothing of the batch is durable and nothing is acked: each robot
        with a deposit in it loses its connection (1011) and resends after reconnecting. The
        server and the other robots go on.
        """
        if not self._deposit_queue and not self._telemetry_queue:
            return
        store = self._store
        assert store is not None
        async with self._log_lock:  # the snapshot reads last_deposit_id under the same lock
            deposits, self._deposit_queue = self._deposit_queue, []
            telemetry, self._telemetry_queue = self._telemetry_queue, []
            tick = self._tick + 1
            rows = [(s.robot_id, m.seq, tick, m.x, m.y, m.amount) for s, m in deposits]
            try:
                fresh = await asyncio.to_thread(store.log_batch, telemetry, rows)
            except Exception as e:
                self._stats["exceptions"] += 1
                log.exception("the mission store failed; %d deposits not logged", len(rows))
                for session, _ in deposits:
                    session.awaiting = max(0, session.awaiting - 1)
                for session in {id(s): s for s, _ in deposits}.values():
                    task = asyncio.create_task(session.ws.close(1011, "mission store failed"))
                    self._background.add(task)
                    task.add_done_callback(self._background.discard)
                await self._event(
                    "exception", detail={"where": "store.log_batch", "error": repr(e)[:300]}
                )
                return
            for (session, msg), new in zip(deposits, fresh, strict=True):
                if new:
                    self._pending.append(_PendingDeposit(msg.x, msg.y, msg.amount))
                    self._stats["deposits_logged"] += 1
                else:
                    self._stats["deposits_duplicate"] += 1
                session.fulfil(encode(Ack(seq=msg.seq)))
            self._stats["acks"] += len(deposits)
            self._stats["log_commits"] += 1

    async def _dashboard_connection(self, ws: ServerConnection) -> None:
        cfg = self.config
        peer = _Peer(ws, cfg.max_outbox, self._stats)
        limiter = RateLimiter(cfg.rate_hz, cfg.rate_burst)
        self._dashboards.add(peer)
        peer.start()
        peer.offer(self._dashboard_frame())
        try:
            while True:
                await peer.wait_room()
                frame = await ws.recv()
                if not limiter.allow():
                    self._fail(peer, "rate_limited", "dashboard sends too fast; message dropped")
                    continue
                try:
                    msg = decode_control_message(frame, self.limits)
                except MessageError as e:
                    self._fail(peer, e.code, e.message, e.field)
                    continue
                await self._on_control(peer, msg)
        finally:
            self._dashboards.discard(peer)
            await peer.stop()

    async def _on_control(self, peer: _Peer, msg: Control) -> None:
        expected = self.config.operator_token
        if expected is None or not _tokens_equal(expected, msg.token):
            why = "wrong operator token" if expected is not None else "no operator token is set"
            self._fail(peer, "unauthenticated", f"control refused: {why}", "token")
            await self._event("control_refused", detail={"action": msg.action}, noisy=True)
            return
        await self.control(msg.action)
        peer.reply(
            msgspec.json.encode(
                {
                    "type": "control_ok",
                    "action": msg.action,
                    "tick": self._tick,
                    "running": self._running,
                }
            )
        )

    # ------------------------------------------------------------------ dashboard stream

    def _dashboard_frame(self) -> bytes:
        """One frame: the field as base64 uint8 (scaled by its max) and every robot seen."""
        small = _downsample(self._host, self.config.dashboard_max_cells)
        peak = float(small.max()) if small.size else 0.0
        if peak > 0 and math.isfinite(peak):
            scaled = np.clip(np.rint(small * (255.0 / peak)), 0, 255).astype(np.uint8)
        else:
            scaled = np.zeros(small.shape, np.uint8)
        robots = [
            {
                "id": r.robot_id,
                "connected": r.connected,
                "x": r.x,
                "y": r.y,
                "heading": r.heading,
                "carrying": r.carrying,
                "v": r.v,
                "last_seen_tick": r.last_seen_tick,
            }
            for r in sorted(self._robots.values(), key=lambda r: r.robot_id)
        ]
        return msgspec.json.encode(
            {
                "type": "frame",
                "tick": self._tick,
                "running": self._running,
                "arena_size": float(self.config.arena_size),
                "grid_size": self.config.grid_size,
                "mass": self.total_mass(),
                "field": {
                    "width": int(scaled.shape[1]),
                    "height": int(scaled.shape[0]),
                    "max": peak,
                    "data": base64.b64encode(scaled.tobytes()).decode("ascii"),
                },
                "robots": robots,
                "connected": sum(r.connected for r in self._robots.values()),
            }
        )

    async def _dashboard_loop(self) -> None:
        period = 1.0 / self.config.dashboard_hz
        while not self._stopping.is_set():
            try:
                if self._dashboards:
                    frame = self._dashboard_frame()
                    for peer in list(self._dashboards):
                        peer.offer(frame)
            except Exception:
                self._stats["exceptions"] += 1
                log.exception("dashboard frame failed")
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._stopping.wait(), period)


# =========================================================================== the page

_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>stigmax Mission Control</title>
<style>
body { margin: 0; padding: 16px; background: #101214; color: #dde; display: flex;
       flex-wrap: wrap; gap: 20px; font: 14px system-ui, sans-serif; }
#field { width: min(88vmin, 720px); height: min(88vmin, 720px); background: #000;
         border: 1px solid #444; }
aside { min-width: 260px; max-width: 420px; }
h1 { font-size: 18px; margin: 0 0 12px; }
button { margin: 4px 4px 4px 0; padding: 6px 14px; }
input { width: 100%; box-sizing: border-box; padding: 4px; margin: 4px 0 8px; }
table { border-collapse: collapse; width: 100%; margin-top: 10px; }
td, th { border-bottom: 1px solid #333; padding: 2px 6px; text-align: left; }
.key { display: inline-block; width: 10px; height: 10px; margin: 0 4px 0 10px; }
#message { min-height: 1.3em; color: #fc6; }
</style>
</head>
<body>
<canvas id="field" width="720" height="720"></canvas>
<aside>
<h1>stigmax Mission Control</h1>
<div>Link: <span id="status">connecting</span></div>
<div>Tick <span id="tick">-</span> &middot; <span id="running">-</span>
 &middot; peak <span id="peak">-</span></div>
<div>Robots connected: <span id="robots-count">0</span></div>
<label for="token">Operator token</label>
<input id="token" type="password" autocomplete="off" placeholder="needed for the buttons">
<div>
<button id="btn-start" type="button">Start</button>
<button id="btn-stop" type="button">Stop</button>
<button id="btn-reset" type="button">Reset</button>
</div>
<div id="message"></div>
<div>
<span class="key" style="background:#27e0ff"></span>searching
<span class="key" style="background:#ffb000"></span>carrying
<span class="key" style="background:#777"></span>disconnected
</div>
<table><thead><tr><th>robot</th><th>x</th><th>y</th><th>load</th><th>link</th></tr></thead>
<tbody id="robots"></tbody></table>
</aside>
<script>
"use strict";
(function () {
  const canvas = document.getElementById("field");
  const ctx = canvas.getContext("2d");
  const heat = document.createElement("canvas");
  const hctx = heat.getContext("2d");
  const $ = (id) => document.getElementById(id);
  const palette = new Uint8ClampedArray(256 * 3);
  for (let i = 0; i < 256; i++) {            // black -> purple -> orange -> pale yellow
    const t = i / 255;
    palette[3 * i] = Math.round(255 * Math.min(1, 1.6 * t));
    palette[3 * i + 1] = Math.round(255 * Math.max(0, Math.min(1, 1.6 * t - 0.55)));
    palette[3 * i + 2] = Math.round(255 * Math.max(0, Math.min(1, 0.9 * Math.sin(Math.PI * t)
                                        + Math.max(0, 2.5 * t - 1.6))));
  }
  let ws = null;
  let retry = 500;
  let live = false;                          // a frame is on screen and the link is up
  function say(text) { $("message").textContent = text; }
  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    ws = new WebSocket(proto + "//" + location.host + "/dashboard/ws");
    ws.onopen = () => { $("status").textContent = "connected"; retry = 500; };
    ws.onclose = () => {
      $("status").textContent = "disconnected, retrying";
      if (live) {  // the last frame must not pass for live: grey it out once, blank the readouts
        live = false;
        ctx.fillStyle = "rgba(128, 128, 128, 0.6)";
        ctx.fillRect(0, 0, canvas.width, canvas.height);
        for (const id of ["running", "robots-count"]) $(id).textContent = "-";
      }
      setTimeout(connect, retry);
      retry = Math.min(2 * retry, 5000);
    };
    ws.onmessage = (ev) => {
      let m;
      try { m = JSON.parse(ev.data); } catch (e) { return; }
      if (m.type === "frame") draw(m);
      else if (m.type === "error") say("refused (" + m.code + "): " + m.message);
      else if (m.type === "control_ok") say(m.action + " done at tick " + m.tick);
    };
  }
  function draw(frame) {
    live = true;
    const f = frame.field;
    const raw = atob(f.data);
    if (heat.width !== f.width || heat.height !== f.height) {
      heat.width = f.width; heat.height = f.height;
    }
    const img = hctx.createImageData(f.width, f.height);
    for (let r = 0; r < f.height; r++) {      // row 0 is y = 0: the bottom of the picture
      for (let c = 0; c < f.width; c++) {
        const v = raw.charCodeAt(r * f.width + c);
        const o = 4 * ((f.height - 1 - r) * f.width + c);
        img.data[o] = palette[3 * v]; img.data[o + 1] = palette[3 * v + 1];
        img.data[o + 2] = palette[3 * v + 2]; img.data[o + 3] = 255;
      }
    }
    hctx.putImageData(img, 0, 0);
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(heat, 0, 0, canvas.width, canvas.height);
    const s = canvas.width / frame.arena_size;
    const body = $("robots");
    body.textContent = "";
    for (const r of frame.robots) {
      const row = body.insertRow();
      const cells = [r.id, r.x === null ? "-" : r.x.toFixed(2),
                     r.y === null ? "-" : r.y.toFixed(2), r.carrying ? "carrying" : "-",
                     r.connected ? "up" : "down"];
      for (const text of cells) row.insertCell().textContent = text;
      if (r.x === null || r.y === null) continue;
      ctx.save();
      ctx.translate(r.x * s, canvas.height - r.y * s);
      ctx.rotate(-r.heading);                 // arena y is up, canvas y is down
      ctx.beginPath();
      ctx.moveTo(12, 0); ctx.lineTo(-8, 7); ctx.lineTo(-4, 0); ctx.lineTo(-8, -7);
      ctx.closePath();
      ctx.fillStyle = !r.connected ? "#777" : (r.carrying ? "#ffb000" : "#27e0ff");
      ctx.strokeStyle = "#000";
      ctx.fill(); ctx.stroke();
      ctx.restore();
      ctx.fillStyle = "#fff";
      ctx.font = "12px sans-serif";
      const w = ctx.measureText(r.id).width;   // keep the label inside the canvas
      const lx = Math.min(Math.max(r.x * s + 10, 2), canvas.width - w - 2);
      const ly = Math.min(Math.max(canvas.height - r.y * s - 10, 14), canvas.height - 4);
      ctx.fillText(r.id, lx, ly);
    }
    $("robots-count").textContent = String(frame.connected);
    $("tick").textContent = String(frame.tick);
    $("running").textContent = frame.running ? "running" : "stopped";
    $("peak").textContent = f.max.toPrecision(3);
  }
  function control(action) {
    const token = $("token").value;
    if (!token) {                              // no blocking prompt: point at the field
      say("the buttons need the operator token: type it in the token field");
      $("token").focus();
      return;
    }
    if (!ws || ws.readyState !== WebSocket.OPEN) { say("not connected"); return; }
    if (action === "reset" && !window.confirm("Reset clears the whole pheromone field. Reset?")) {
      say("reset cancelled");
      return;
    }
    ws.send(JSON.stringify({ type: "control", action: action, token: token }));
  }
  for (const action of ["start", "stop", "reset"]) {
    $("btn-" + action).addEventListener("click", () => control(action));
  }
  connect();
})();
</script>
</body>
</html>
"""


def dashboard_html() -> str:
    """The dashboard page: self-contained (inline CSS/JS, a canvas, no external assets).

    Stable element ids for browser tests: ``#field`` (canvas), ``#robots-count``, ``#status``,
    ``#token``, ``#btn-start``, ``#btn-stop``, ``#btn-reset`` (also ``#tick``, ``#running``,
    ``#peak``, ``#message``, ``#robots``).
    """
    return _PAGE


# =========================================================================== CLI


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``stigmax mission-control``."""
    p = argparse.ArgumentParser(
        prog="stigmax mission-control",
        description="Serve the shared pheromone field to real robots, with a live dashboard.",
    )
    p.add_argument("--config", help="YAML/JSON file with MissionConfig fields")
    p.add_argument("--host", help="interface to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="TCP port (0: pick a free one)")
    p.add_argument("--data-dir", help="directory of the mission store and snapshots")
    p.add_argument("--tokens", metavar="FILE", help="YAML/JSON mapping robot_id -> token")
    p.add_argument(
        "--operator-token",
        help=f"secret for the dashboard buttons (default: ${OPERATOR_TOKEN_ENV})",
    )
    p.add_argument("--log-level", default="WARNING", help="Python logging level")
    return p


def config_from_args(args: argparse.Namespace) -> MissionConfig:
    """The config file, then command-line overrides (re-validated)."""
    cfg = MissionConfig.from_file(args.config) if args.config else MissionConfig()
    overrides: dict[str, Any] = {}
    if args.host is not None:
        overrides["host"] = args.host
    if args.port is not None:
        overrides["port"] = args.port
    if args.data_dir is not None:
        overrides["data_dir"] = Path(args.data_dir)
    if args.tokens is not None:
        overrides["robot_tokens"] = {**cfg.robot_tokens, **load_tokens(args.tokens)}
    token = args.operator_token or os.environ.get(OPERATOR_TOKEN_ENV)
    if token:
        overrides["operator_token"] = token
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


async def _serve(cfg: MissionConfig) -> None:
    loop = asyncio.get_running_loop()
    done = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, done.set)
    async with MissionControl(cfg) as mc:
        if not _is_loopback(cfg.host):
            print(
                f"warning: listening on {cfg.host}; tokens travel in clear over ws://, "
                "use a TLS proxy or a VPN",
                file=sys.stderr,
            )
        if not cfg.robot_tokens:
            print("warning: no robot tokens configured; no robot can connect", file=sys.stderr)
        print(f"Mission Control dashboard: {mc.dashboard_url}", flush=True)
        print(f"robots connect to: {mc.url}", flush=True)
        await done.wait()


def main_mission_control(argv: list[str] | None = None) -> int:
    """``stigmax mission-control``: serve until SIGINT/SIGTERM; prints the dashboard URL."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.WARNING))
    try:
        cfg = config_from_args(args)
    except ValueError as err:
        print(f"stigmax mission-control: error: {err}", file=sys.stderr)
        return 2
    from stigmax.jaxcache import enable_compilation_cache

    enable_compilation_cache()
    try:
        asyncio.run(_serve(cfg))
    except ValueError as err:  # e.g. a data_dir written with another geometry
        print(f"stigmax mission-control: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # port in use, permission denied
        print(f"stigmax mission-control: cannot serve: {err}", file=sys.stderr)
        return 1
    return 0
