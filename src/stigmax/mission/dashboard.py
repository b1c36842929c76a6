"""Mission Control's dashboard: the page (``static/dashboard.html``) and its HTTP response, the
frame stream (``/dashboard/ws``) and the operator's controls.

The frame format and the security rules are in "Dashboard stream" and "Security model" of
docs/mission.md.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import functools
import logging
import math
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from importlib import resources
from typing import TYPE_CHECKING, Final
from urllib.parse import urlsplit

import msgspec
import numpy as np
from websockets.asyncio.server import ServerConnection
from websockets.http11 import Request, Response

from stigmax.mission.config import MissionConfig, is_loopback, tokens_equal
from stigmax.mission.connection import Peer, RobotRegistry
from stigmax.mission.messages import Control, MessageError, RateLimiter, decode_control_message

if TYPE_CHECKING:
    from stigmax.mission.field import MissionField
    from stigmax.mission.journal import EventLog

__all__ = [
    "DASHBOARD_PATHS",
    "DASHBOARD_WS_PATH",
    "DashboardEndpoint",
    "dashboard_html",
    "downsample",
    "host_allowed",
    "page_response",
]

log = logging.getLogger(__name__)

DASHBOARD_WS_PATH: Final = "/dashboard/ws"
"""WebSocket path of the dashboard stream."""
DASHBOARD_PATHS: Final = ("/", "/dashboard")
"""HTTP paths that serve the dashboard page."""


@functools.cache
def dashboard_html() -> str:
    """The dashboard page: self-contained (inline CSS/JS, a canvas, no external assets).

    Stable element ids for browser tests: ``#field`` (canvas), ``#robots-count``, ``#status``,
    ``#token``, ``#btn-start``, ``#btn-stop``, ``#btn-reset`` (also ``#tick``, ``#running``,
    ``#peak``, ``#message``, ``#robots``).
    """
    page = resources.files("stigmax.mission").joinpath("static", "dashboard.html")
    return page.read_text(encoding="utf-8")


def host_allowed(bound_host: str, host_header: str) -> bool:
    """DNS-rebinding guard: bound to loopback, the page and the dashboard stream answer
    only loopback host names (a rebound attacker domain would pass the Origin check)."""
    if not is_loopback(bound_host):
        return True
    try:
        name = urlsplit("//" + host_header).hostname or ""
    except ValueError:
        return False
    return is_loopback(name)


def page_response(connection: ServerConnection, request: Request) -> Response:
    """The page, with headers that keep it self-contained (CSP) and uncached."""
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


def downsample(host: np.ndarray, max_cells: int) -> np.ndarray:
    """Block mean so the dashboard never gets more than ``max_cells`` per side."""
    n = host.shape[0]
    if n <= max_cells:
        return host
    f = math.ceil(n / max_cells)
    m = math.ceil(n / f) * f
    padded = np.zeros((m, m), np.float32)
    padded[:n, :n] = host
    return padded.reshape(m // f, f, m // f, f).mean(axis=(1, 3))


class DashboardEndpoint:
    """The dashboard stream: frames to every open dashboard, controls from the operator."""

    def __init__(
        self,
        config: MissionConfig,
        field: MissionField,
        registry: RobotRegistry,
        events: EventLog,
        stats: Counter[str],
        control: Callable[[str], Awaitable[None]],
        running: Callable[[], bool],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.limits = config.limits()
        self._field = field
        self._registry = registry
        self._events = events
        self._stats = stats
        self._control = control
        self._running = running
        self._clock = clock
        self.peers: set[Peer] = set()
        """The open dashboard connections."""

    def frame(self) -> bytes:
        """One frame: the field as base64 uint8 (scaled by its max) and every robot seen."""
        small = downsample(self._field.host, self.config.dashboard_max_cells)
        peak = float(small.max()) if small.size else 0.0
        if peak > 0 and math.isfinite(peak):
            scaled = np.clip(np.rint(small * (255.0 / peak)), 0, 255).astype(np.uint8)
        else:
            scaled = np.zeros(small.shape, np.uint8)
        views = self._registry.views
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
            for r in sorted(views.values(), key=lambda r: r.robot_id)
        ]
        return msgspec.json.encode(
            {
                "type": "frame",
                "tick": self._field.tick,
                "running": self._running(),
                "arena_size": float(self.config.arena_size),
                "grid_size": self.config.grid_size,
                "mass": self._field.total_mass(),
                "field": {
                    "width": int(scaled.shape[1]),
                    "height": int(scaled.shape[0]),
                    "max": peak,
                    "data": base64.b64encode(scaled.tobytes()).decode("ascii"),
                },
                "robots": robots,
                "connected": sum(r.connected for r in views.values()),
            }
        )

    async def serve(self, ws: ServerConnection) -> None:
        """One dashboard connection: the current frame at once, then the stream; reads controls."""
        cfg = self.config
        peer = Peer(ws, cfg.max_outbox, self._stats)
        limiter = RateLimiter(cfg.rate_hz, cfg.rate_burst, self._clock)
        self.peers.add(peer)
        peer.start()
        peer.offer(self.frame())
        try:
            while True:
                await peer.wait_room()
                frame = await ws.recv()
                if not limiter.allow():
                    peer.fail("rate_limited", "dashboard sends too fast; message dropped")
                    continue
                try:
                    msg = decode_control_message(frame, self.limits)
                except MessageError as e:
                    peer.fail(e.code, e.message, e.field)
                    if e.code == "unauthenticated":  # a control without a token
                        await self._events("control_refused", detail={"action": None}, noisy=True)
                    continue
                await self._on_control(peer, msg)
        finally:
            self.peers.discard(peer)
            await peer.stop()

    async def _on_control(self, peer: Peer, msg: Control) -> None:
        expected = self.config.operator_token
        if expected is None or not tokens_equal(expected, msg.token):
            why = "wrong operator token" if expected is not None else "no operator token is set"
            peer.fail("unauthenticated", f"control refused: {why}", "token")
            await self._events("control_refused", detail={"action": msg.action}, noisy=True)
            return
        await self._control(msg.action)
        peer.reply(
            msgspec.json.encode(
                {
                    "type": "control_ok",
                    "action": msg.action,
                    "tick": self._field.tick,
                    "running": self._running(),
                }
            )
        )

    async def run(self, stopping: asyncio.Event) -> None:
        """Offers a frame to every dashboard ``dashboard_hz`` times a second until ``stopping``."""
        period = 1.0 / self.config.dashboard_hz
        while not stopping.is_set():
            try:
                if self.peers:
                    frame = self.frame()
                    for peer in list(self.peers):
                        peer.offer(frame)
            except Exception:
                self._stats["exceptions"] += 1
                log.exception("dashboard frame failed")
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stopping.wait(), period)
