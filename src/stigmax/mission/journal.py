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
from stigmax.mission.store import MissionStore, TelemetryRow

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
    capped by a token bucket on ``clock``, so nobody can fill the disk with refusals."""

    def __init__(
        self,
        stats: Counter[str],
        tick: Callable[[], int],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.store: MissionStore | None = None
        """The open store; None before start and after stop (events are then not logged)."""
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
    ) -> None:
        if noisy and not self._noisy.allow():
            self._stats["events_suppressed"] += 1
            return
        store = self.store
        if store is None:
            return
        try:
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
            if self._done and not self._deposits and not self._telemetry:
                return

    async def write(self) -> None:
        """One group commit; then acks every deposit in it and queues the new ones for the tick.

        If the store fails, nothing of the batch is durable and nothing is acked: each robot
        with a deposit in it loses its connection (1011) and resends after reconnecting. The
        server and the other robots go on.
        """
        if not self._deposits and not self._telemetry:
            return
        store = self.store
        assert store is not None
        async with self.lock:
            deposits, self._deposits = self._deposits, []
            telemetry, self._telemetry = self._telemetry, []
            tick = self._tick() + 1
            rows = [(s.robot_id, m.seq, tick, m.x, m.y, m.amount) for s, m in deposits]
            try:
                fresh = await asyncio.to_thread(store.log_batch, telemetry, rows)
            except Exception as e:
                self._stats["exceptions"] += 1
                log.exception("the mission store failed; %d deposits not logged", len(rows))
                for session, _ in deposits:
                    session.awaiting = max(0, session.awaiting - 1)
                for session in {id(s): s for s, _ in deposits}.values():
                    self._spawn(session.ws.close(1011, "mission store failed"))
                await self._events(
                    "exception", detail={"where": "store.log_batch", "error": repr(e)[:300]}
                )
                return
            for (session, msg), new in zip(deposits, fresh, strict=True):
                if new:
                    self._pending.append((msg.x, msg.y, msg.amount))
                    self._stats["deposits_logged"] += 1
                else:
                    self._stats["deposits_duplicate"] += 1
                session.fulfil(encode(Ack(seq=msg.seq)))
            self._stats["acks"] += len(deposits)
            self._stats["log_commits"] += 1
