"""Per-connection state of Mission Control: the outgoing side of a connection (ordered replies
plus a latest-only slot, with backpressure), an authenticated robot's session, and the registry
of robots (one live session per id, the dashboard's view, rate limits kept across reconnects).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time
from collections import Counter, deque
from collections.abc import Callable

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed

from stigmax.mission.config import MissionConfig
from stigmax.mission.messages import Error, RateLimiter, Telemetry, encode

__all__ = ["Peer", "RobotRegistry", "RobotSession", "RobotView", "error_frame"]


def error_frame(code: str, message: str, field: str | None = None) -> bytes:
    """An encoded :class:`~stigmax.mission.messages.Error` reply."""
    return encode(Error(code=code, message=message, field=field))


class Peer:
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

    def fail(self, code: str, message: str, field: str | None = None) -> None:
        """Refuses one message: counts ``code`` and queues the :class:`Error` reply."""
        self._stats[f"error.{code}"] += 1
        self.reply(error_frame(code, message, field))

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


class RobotSession(Peer):
    """An authenticated robot connection: its outbox, last pose and error counts."""

    def __init__(
        self, ws: ServerConnection, robot_id: str, max_outbox: int, stats: Counter[str]
    ) -> None:
        super().__init__(ws, max_outbox, stats)
        self.robot_id = robot_id
        self.pose: Telemetry | None = None
        self.want_patch = False
        self.errors: Counter[str] = Counter()

    def fail(self, code: str, message: str, field: str | None = None) -> None:
        """As :meth:`Peer.fail`, also counted in this session's :attr:`errors`."""
        self.errors[code] += 1
        super().fail(code, message, field)


@dataclasses.dataclass
class RobotView:
    """What the dashboard shows of a robot (kept after it disconnects)."""

    robot_id: str
    connected: bool = True
    x: float | None = None
    y: float | None = None
    heading: float = 0.0
    carrying: bool = False
    v: float = 0.0
    last_seen_tick: int = 0


class RobotRegistry:
    """The robots Mission Control knows: one live session per robot id, the dashboard's view of
    every robot seen (kept after it disconnects) and every robot's rate limiter.

    The limiter belongs to the robot id, not to the connection: a robot cannot reset its rate
    budget by reconnecting.
    """

    def __init__(self, config: MissionConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self.sessions: dict[str, RobotSession] = {}
        self.views: dict[str, RobotView] = {}
        self._limiters: dict[str, RateLimiter] = {}

    def limiter(self, robot_id: str) -> RateLimiter:
        """The robot's token bucket, created at its first connection and kept afterwards."""
        limiter = self._limiters.get(robot_id)
        if limiter is None:
            cfg = self.config
            limiter = RateLimiter(cfg.rate_hz, cfg.rate_burst, self._clock)
            self._limiters[robot_id] = limiter
        return limiter

    def attach(self, session: RobotSession) -> RobotSession | None:
        """Makes ``session`` the robot's live one; returns the session it replaces, if any
        (already shut: the caller closes its socket)."""
        old = self.sessions.get(session.robot_id)
        if old is not None:
            old.shut()
        self.sessions[session.robot_id] = session
        view = self.views.setdefault(session.robot_id, RobotView(session.robot_id))
        view.connected = True
        return old

    def detach(self, session: RobotSession) -> None:
        """Forgets ``session`` unless a newer one of the same robot replaced it."""
        if self.sessions.get(session.robot_id) is session:
            del self.sessions[session.robot_id]
            self.views[session.robot_id].connected = False

    def located(self) -> list[tuple[RobotSession, Telemetry]]:
        """Open sessions that have sent a pose, with that pose."""
        return [(s, s.pose) for s in self.sessions.values() if s.pose is not None and not s.closed]
