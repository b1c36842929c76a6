"""Mission Control: the server that keeps the shared pheromone field for real robots.

This module is its lifecycle (start, recovery, the tick loop, stop) and the routing of one port
to the robot endpoint, the dashboard stream and the page; the parts live in the other modules
of :mod:`stigmax.mission`. How it all works, the wire protocol and the measured load are in
docs/mission.md. Every name this module exported before the split is still importable here.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time
from collections import Counter, deque
from collections.abc import Callable, Coroutine
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from stigmax.mission.cli import (
    OPERATOR_TOKEN_ENV,
    build_parser,
    config_from_args,
    main_mission_control,
)
from stigmax.mission.config import MissionConfig, load_tokens
from stigmax.mission.connection import RobotRegistry
from stigmax.mission.dashboard import (
    DASHBOARD_PATHS,
    DASHBOARD_WS_PATH,
    DashboardEndpoint,
    dashboard_html,
    host_allowed,
    page_response,
)
from stigmax.mission.field import MissionField, TickSchedule
from stigmax.mission.journal import EventLog, Journal
from stigmax.mission.robot_endpoint import MAX_HELLO_ATTEMPTS, ROBOT_PATH, RobotEndpoint
from stigmax.mission.store import MissionStore, StoredDeposit

__all__ = [
    "DASHBOARD_PATHS",
    "DASHBOARD_WS_PATH",
    "MAX_HELLO_ATTEMPTS",
    "OPERATOR_TOKEN_ENV",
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


class MissionControl:
    """The Mission Control server.

    Use ``async with MissionControl(config) as mc:`` (or :meth:`start` / :meth:`stop`). Robots
    connect to :attr:`url`, browsers open :attr:`dashboard_url`.

    ``clock`` (seconds, ``time.monotonic`` by default) paces the field tick and drives every
    rate limit and the hello timeout: tests pass a simulated clock and advance it.
    """

    def __init__(
        self, config: MissionConfig, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.config = config
        self.limits = config.limits()
        self._clock = clock
        self._store: MissionStore | None = None
        self._server: Server | None = None
        self._field = MissionField(config)
        self._running = True
        self._stats: Counter[str] = Counter()
        self._background: set[asyncio.Task[None]] = set()
        self._events = EventLog(self._stats, self._current_tick, clock)
        self._journal = Journal(self._stats, self._events, self._current_tick, self._spawn)
        self._events.journal = self._journal  # events join the group commit while it runs
        self._registry = RobotRegistry(config, clock)
        self._robots = RobotEndpoint(
            config,
            self._field,
            self._registry,
            self._journal,
            self._events,
            self._stats,
            self._spawn,
            clock,
        )
        self._dashboard = DashboardEndpoint(
            config,
            self._field,
            self._registry,
            self._events,
            self._stats,
            self.control,
            lambda: self._running,
            clock,
        )
        self._controls: deque[tuple[str, asyncio.Future[None]]] = deque()
        self._step_event = asyncio.Event()
        self._stopping = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._port: int | None = None
        self._started = False

    def _current_tick(self) -> int:
        return self._field.tick

    def _spawn(self, coro: Coroutine[Any, Any, None]) -> None:
        """Runs ``coro`` in the background, keeping a reference until it is done."""
        task = asyncio.create_task(coro)
        self._background.add(task)
        task.add_done_callback(self._background.discard)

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
        """WebSocket URL of the robot endpoint (``wss://`` with TLS)."""
        return f"{'wss' if self.config.tls else 'ws'}://{self._url_host}:{self.port}{ROBOT_PATH}"

    @property
    def dashboard_url(self) -> str:
        """HTTP URL of the dashboard page (``https://`` with TLS)."""
        return f"{'https' if self.config.tls else 'http'}://{self._url_host}:{self.port}/"

    @property
    def dashboard_ws_url(self) -> str:
        """WebSocket URL of the dashboard stream (``wss://`` with TLS)."""
        scheme = "wss" if self.config.tls else "ws"
        return f"{scheme}://{self._url_host}:{self.port}{DASHBOARD_WS_PATH}"

    @property
    def tick(self) -> int:
        """Field ticks so far (it stands still while the mission is stopped)."""
        return self._field.tick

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
        return self._field.host.copy()

    def total_mass(self) -> float:
        """Sum of the field (accumulated in float64, so tests can compare tightly)."""
        return self._field.total_mass()

    @property
    def stats(self) -> dict[str, int]:
        """Server-wide counters (messages, errors by code, acks, drops, ...)."""
        return dict(self._stats)

    def session_stats(self, robot_id: str) -> dict[str, Any] | None:
        """Counters of the robot's live connection, or None when it is not connected."""
        s = self._registry.sessions.get(robot_id)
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
        """Waits until ``n`` more loop steps have run (also while stopped): for tests/tools.

        ``timeout`` is in real seconds, whatever the clock.
        """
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
        self._store = MissionStore(cfg.data_dir / "mission.sqlite", clock=self._clock)
        try:
            self._check_geometry()
            tls = cfg.tls_context()  # before the recovery: a bad certificate fails at once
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
                ssl=tls,
            )
        except BaseException:
            self._store.close()
            self._store = None
            raise
        self._events.store = self._journal.store = self._store
        self._port = int(next(iter(self._server.sockets)).getsockname()[1])
        self._started = True
        self._stopping.clear()
        self._tasks = [
            asyncio.create_task(self._tick_loop(), name="mission-tick"),
            asyncio.create_task(self._dashboard.run(self._stopping), name="mission-dashboard"),
        ]
        self._journal.start()
        await self._events(
            "start",
            detail={
                "config": self.config.summary(),
                "tick": self.tick,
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
            await self._journal.drain()
            await self._step(advance=False, force_snapshot=True)
        except Exception:
            log.exception("final step failed")
            await closing
        await self._events("stop", detail={"tick": self.tick, "stats": self.stats})
        await asyncio.to_thread(self._store.close)
        self._events.store = self._journal.store = self._store = None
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
        self._field.load(field, tick, [(d.x, d.y, d.amount) for d in replay])
        return len(replay)

    # ------------------------------------------------------------------ the tick

    async def _tick_loop(self) -> None:
        schedule = TickSchedule(1.0 / self.config.tick_hz, self._clock)
        while not self._stopping.is_set():
            try:
                await self._step(advance=self._running)
            except Exception as e:
                self._stats["exceptions"] += 1
                log.exception("field tick failed")
                await self._events("exception", detail={"where": "tick", "error": repr(e)[:300]})
            schedule.ticked()
            while True:  # waits at least once: the other tasks run between two ticks
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(self._stopping.wait(), schedule.wait_s())
                if self._stopping.is_set() or schedule.due():
                    break

    async def _step(self, *, advance: bool, force_snapshot: bool = False) -> None:
        """Controls, deposits, field update, patches, snapshot — in that order."""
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
            advance and (self._field.tick + 1) % self.config.snapshot_every == 0
        )
        async with self._journal.lock:
            batch = self._journal.take_pending()
            last_id = await asyncio.to_thread(lambda: store.last_deposit_id) if snapshot_due else 0
        self._field.apply(batch, advance=advance)
        if advance:
            self._stats["ticks"] += 1
        self._stats["deposits_applied"] += len(batch)
        self._robots.publish_patches()
        ev, self._step_event = self._step_event, asyncio.Event()
        ev.set()
        if snapshot_due:
            field = np.array(self._field.host)[None]
            await asyncio.to_thread(store.save_snapshot, field, self._field.tick, last_id)
            self._stats["snapshots"] += 1

    async def _do_reset(self) -> None:
        """Zero field; deposits logged so far count as applied (then reset)."""
        store = self._store
        assert store is not None
        async with self._journal.lock:
            self._journal.take_pending()
            last_id = await asyncio.to_thread(lambda: store.last_deposit_id)
        self._field.reset()
        await asyncio.to_thread(
            store.save_snapshot, self._field.host[None], self._field.tick, last_id
        )
        self._stats["resets"] += 1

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
        await self._events("control", detail={"action": action, "running": self._running})

    # ------------------------------------------------------------------ routing

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        """Serves the page over plain HTTP; lets WebSocket upgrades of known paths through."""
        path = request.path.split("?", 1)[0]
        upgrade = "websocket" in request.headers.get("Upgrade", "").lower()
        if path != ROBOT_PATH and not host_allowed(
            self.config.host, request.headers.get("Host", "")
        ):
            return connection.respond(421, "unexpected Host header\n")
        if not upgrade:
            if path in DASHBOARD_PATHS:
                return page_response(connection, request)
            if path == ROBOT_PATH or path == DASHBOARD_WS_PATH:
                return None  # websockets answers 426 Upgrade Required
            return connection.respond(404, "not found\n")
        if path == ROBOT_PATH:
            refusal = self._robots.admission()  # bounded handshakes: see reconnect storms
            if refusal is None:
                return None
            self._stats["hellos_refused_busy"] += 1
            response = connection.respond(503, refusal + "\n")
            response.headers["Retry-After"] = "1"
            return response
        if path == DASHBOARD_WS_PATH:
            origin = request.headers.get("Origin")
            if origin is not None and urlsplit(origin).netloc != request.headers.get("Host"):
                return connection.respond(403, "cross-origin dashboard connections are refused\n")
            return None
        return connection.respond(404, "not found\n")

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
                await self._robots.serve(ws)
            elif path == DASHBOARD_WS_PATH:
                await self._dashboard.serve(ws)
            else:
                await ws.close(1008, "unknown path")
        except ConnectionClosed:
            pass
        except Exception as e:
            self._stats["exceptions"] += 1
            log.exception("connection handler failed (%s)", path)
            await self._events(
                "exception",
                detail={"where": path, "error": repr(e)[:300]},
                noisy=True,
            )
            with contextlib.suppress(Exception):
                await ws.close(1011, "internal error")
