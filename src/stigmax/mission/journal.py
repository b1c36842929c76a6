"""What Mission Control writes to its store while serving: the group-commit writer of deposits
and telemetry (a deposit is acked once its commit is durable) and the event log.

See "Durability" in docs/mission.md.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import Counter
from collections.abc import Callable, Coroutine, Mapping
from typing import TYPE_CHECKING, Any

from stigmax.mission.connection import RobotSession
from stigmax.mission.messages import Ack, Deposit, RateLimiter, encode
from stigmax.mission.store import EventRow, MissionStore, TelemetryRow

if TYPE_CHECKING:
    from stigmax.mission.field import DepositXYA

__all__ = ["EventLog", "Journal"]

log = logging.getLogger(__name__)

TELEMETRY_WAKE_ROWS = 256
"""Queued telemetry rows that wake the writer before its next poll."""
WRITER_POLL_S = 0.25
"""The writer looks for queued telemetry at least this often (deposits wake it at once)."""


class EventLog:
    """Logs events to the store (never raises). Events strangers can cause (``noisy``) are
    capped by a token bucket on ``clock``, so nobody can fill the disk with refusals.

    While the :attr:`journal`'s writer runs, events join its group commit (a reconnect storm's
    hundreds of connects cost a few fsyncs, and the acks of other robots do not queue behind
    one fsync per connect); otherwise each is committed alone.
    """

    def __init__(
        self,
        stats: Counter[str],
        tick: Callable[[], int],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.store: MissionStore | None = None
        """The open store; None before start and after stop (events are then not logged)."""
        self.journal: Journal | None = None
        """The group-commit writer events go through while it runs (set by the server)."""
        self._stats = stats
        self._tick = tick
        self._noisy = RateLimiter(5.0, 20, clock)

    async def __call__(
        self,
        kind: str,
        robot_id: str | None = None,
        *,
        detail: Mapping[str, Any] | None = None,
        noisy: bool = False,
        direct: bool = False,
    ) -> None:
        """Logs one event; ``direct`` commits it alone even while the journal runs (the
        journal's own failures, which must not wait for the journal)."""
        if noisy and not self._noisy.allow():
            self._stats["events_suppressed"] += 1
            return
        store = self.store
        if store is None:
            return
        try:
            journal = self.journal
            if journal is not None and journal.running and not direct:
                await journal.event(self._tick(), kind, robot_id, detail)
            else:
                await asyncio.to_thread(store.log_event, self._tick(), kind, robot_id, detail or {})
        except Exception:
            log.exception("could not log event %r", kind)


class Journal:
    """Group commits: whatever arrived while the previous write ran goes in the next one.

    Deposits are acked once their commit returns (``synchronous=FULL``) and then wait in
    :meth:`take_pending` for the next field tick. :attr:`lock` is held while a batch is written
    and while the server reads ``last_deposit_id`` for a snapshot, so a deposit is either in a
    snapshot or replayed after it.
    """

    def __init__(
        self,
        stats: Counter[str],
        events: EventLog,
        tick: Callable[[], int],
        spawn: Callable[[Coroutine[Any, Any, None]], None],
    ) -> None:
        self.store: MissionStore | None = None
        self.lock = asyncio.Lock()
        self._stats = stats
        self._events = events
        self._tick = tick
        self._spawn = spawn
        self._deposits: list[tuple[RobotSession, Deposit]] = []
        self._telemetry: list[TelemetryRow] = []
        self._queued_events: list[tuple[EventRow, asyncio.Future[None]]] = []
        self._pending: list[DepositXYA] = []
        self._wake = asyncio.Event()
        self._done = False
        self._task: asyncio.Task[None] | None = None

    def deposit(self, session: RobotSession, msg: Deposit) -> None:
        """Queues a deposit for the next commit; its ack is promised to the session now."""
        session.promise()
        self._deposits.append((session, msg))
        self._wake.set()

    def telemetry(self, row: TelemetryRow) -> None:
        """Queues a telemetry row (committed with the next batch, see the store's rule)."""
        self._telemetry.append(row)
        if len(self._telemetry) >= TELEMETRY_WAKE_ROWS:
            self._wake.set()

    @property
    def running(self) -> bool:
        """Whether the writer task is up (between :meth:`start` and the end of :meth:`drain`)."""
        return self._task is not None and not self._done

    async def event(
        self, tick: int, kind: str, robot_id: str | None, detail: Mapping[str, Any] | None
    ) -> None:
        """Queues an event for the next group commit and returns once it is durable."""
        row = (tick, kind, robot_id, MissionStore.event_json(detail))  # not JSON: raises here
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._queued_events.append((row, fut))
        self._wake.set()
        await fut

    def take_pending(self) -> list[DepositXYA]:
        """The logged (and acked) deposits not yet applied; call it holding :attr:`lock`."""
        batch, self._pending = self._pending, []
        return batch

    def start(self) -> None:
        self._done = False
        self._task = asyncio.create_task(self._run(), name="mission-log-writer")

    async def drain(self) -> None:
        """Writes what is queued, then ends the writer (every connection is gone by now)."""
        self._done = True
        self._wake.set()
        if self._task is not None:
            await self._task
            self._task = None

    async def _run(self) -> None:
        while True:
            try:
                await asyncio.wait_for(self._wake.wait(), WRITER_POLL_S)
            except asyncio.TimeoutError:  # not the builtin before Python 3.11
                pass
            self._wake.clear()
            await self.write()
            idle = not (self._deposits or self._telemetry or self._queued_events)
            if self._done and idle:
                return

    async def write(self) -> None:
        """One group commit; then acks every deposit in it and queues the new ones for the tick.

        If the store fails, nothing of the batch is durable and nothing is acked: each robot
        with a deposit in it loses its connection (1011) and resends after reconnecting. The
        server and the other robots go on.
        """
        if not self._deposits and not self._telemetry and not self._queued_events:
            return
        store = self.store
        assert store is not None
        async with self.lock:
            deposits, self._deposits = self._deposits, []
            telemetry, self._telemetry = self._telemetry, []
            events, self._queued_events = self._queued_events, []
            tick = self._tick() + 1
            rows = [(s.robot_id, m.seq, tick, m.x, m.y, m.amount) for s, m in deposits]
            try:
                fresh = await asyncio.to_thread(
                    store.log_batch, telemetry, rows, [row for row, _ in events]
                )
            except Exception as e:
                for _, fut in events:
                    if not fut.done():
                        fut.set_exception(e)
                self._stats["exceptions"] += 1
                log.exception("the mission store failed; %d deposits not logged", len(rows))
                for session, _ in deposits:
                    session.awaiting = max(0, session.awaiting - 1)
                for session in {id(s): s for s, _ in deposits}.values():
                    self._spawn(session.ws.close(1011, "mission store failed"))
                await self._events(
                    "exception",
                    detail={"where": "store.log_batch", "error": repr(e)[:300]},
                    direct=True,
                )
                return
            for _, fut in events:
                if not fut.done():
                    fut.set_result(None)
            for (session, msg), new in zip(deposits, fresh, strict=True):
                if new:
                    self._pending.append((msg.x, msg.y, msg.amount))
                    self._stats["deposits_logged"] += 1
                else:
                    self._stats["deposits_duplicate"] += 1
                session.fulfil(encode(Ack(seq=msg.seq)))
            self._stats["acks"] += len(deposits)
            self._stats["log_commits"] += 1
