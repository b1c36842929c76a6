"""The robot runtime's link to Mission Control: a non-blocking facade over the asyncio client.

:class:`MissionLink` runs a :class:`~stigmax.mission.client.RobotClient` on an event-loop thread
(:class:`LoopThread`, shareable by many robots) and answers the runtime's
:class:`~stigmax.robot.runtime.MissionClient` calls at once; :meth:`MissionLink.check_params`
refuses a server whose geometry differs from the policy's. See ``docs/robot.md``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import threading
from collections.abc import Coroutine
from typing import Any, TypeVar

from stigmax.mission.client import RobotClient
from stigmax.mission.messages import Patch, Welcome
from stigmax.robot.runtime import NeighbourReading, SimParams

__all__ = ["LoopThread", "MissionLink"]

log = logging.getLogger(__name__)
T = TypeVar("T")


class LoopThread:
    """An asyncio event loop on a daemon thread; :meth:`submit` runs coroutines on it.

    Use one per process: a simulated swarm's links all share it (one thread, not one per robot).
    """

    def __init__(self, name: str = "stigmax-mission-loop") -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._main, name=name, daemon=True)
        self._thread.start()

    def _main(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_forever()

    def submit(self, coro: Coroutine[Any, Any, T]) -> concurrent.futures.Future[T]:
        """Schedules ``coro`` on the loop; coroutines submitted in order start in order."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def call(self, coro: Coroutine[Any, Any, T], timeout: float) -> T:
        """Runs ``coro`` on the loop and waits for its result (at most ``timeout`` s)."""
        return self.submit(coro).result(timeout)

    def close(self) -> None:
        """Stops the loop and joins its thread."""
        if self.loop.is_closed():
            return
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5.0)
        if not self._thread.is_alive():
            self.loop.close()


class MissionLink:
    """A :class:`~stigmax.robot.runtime.MissionClient` for one robot (see the module docstring).

    Args:
        url: the robot endpoint, ``ws://host:port/robot``.
        robot_id, token: the robot's identity and secret.
        loop: a shared :class:`LoopThread`; None starts one of its own (closed by :meth:`close`).
        **client_kwargs: passed to :class:`~stigmax.mission.client.RobotClient`.
    """

    def __init__(
        self,
        url: str,
        robot_id: str,
        token: str,
        *,
        loop: LoopThread | None = None,
        **client_kwargs: Any,
    ) -> None:
        self._own_loop = loop is None
        self._loop = loop or LoopThread()
        self.client = RobotClient(url, robot_id, token, **client_kwargs)
        self.welcome: Welcome | None = None
        self.failed_sends = 0
        """Deposits or telemetry the client refused (a value outside the arena, say)."""

    @property
    def robot_id(self) -> str:
        """The robot's id."""
        return self.client.robot_id

    def connect(self, timeout: float = 10.0) -> Welcome:
        """Connects and authenticates (blocking); raises what the client raises."""

        async def _connect() -> Welcome:
            return await self.client.connect()

        self.welcome = self._loop.call(_connect(), timeout)
        return self.welcome

    def check_params(self, params: SimParams, rtol: float = 1e-6) -> None:
        """Refuses a policy whose geometry differs from the server's (see the module docstring).

        Raises:
            ValueError: naming each mismatching quantity and both values.
            RuntimeError: not connected yet.
        """
        w = self.welcome
        if w is None:
            raise RuntimeError("MissionLink.check_params needs the welcome: call connect() first")
        problems = []
        if not math.isclose(w.arena_size, params.arena_size, rel_tol=rtol):
            problems.append(f"arena_size: server {w.arena_size} m, policy {params.arena_size} m")
        if w.grid_size != params.grid_size:
            problems.append(f"grid_size: server {w.grid_size}, policy {params.grid_size}")
        if w.patch_radius < params.patch_radius:
            problems.append(
                f"patch_radius: server {w.patch_radius} cells, the antennae need at least "
                f"{params.patch_radius}"
            )
        if not math.isclose(w.tick_hz * params.dt, 1.0, rel_tol=1e-3):
            problems.append(
                f"tick_hz: server {w.tick_hz} Hz, the policy steps every {params.dt} s (the field "
                f"must tick once per step, {1.0 / params.dt:g} Hz, to evaporate and diffuse as in "
                "training)"
            )
        if w.neighbour_radius is not None and not math.isclose(
            w.neighbour_radius, params.neighbour_radius, rel_tol=rtol
        ):
            problems.append(
                f"neighbour_radius: server {w.neighbour_radius} m, policy "
                f"{params.neighbour_radius} m"
            )
        if problems:
            raise ValueError(
                "Mission Control does not match the policy's simulator settings ("
                + "; ".join(problems)
                + "): start mission-control with the values `stigmax robot` prints"
            )

    # ------------------------------------------------------------------ MissionClient
    def patch(self) -> Patch | None:
        """The newest patch (None before the first)."""
        return self.client.latest_patch

    def neighbours(self) -> NeighbourReading | None:
        """The neighbours the newest patch reports; None before the first patch."""
        p = self.client.latest_patch
        if p is None:
            return None
        return NeighbourReading(count=p.neighbours, nearest=p.nearest)

    def _fire(self, coro: Coroutine[Any, Any, Any], what: str) -> None:
        def done(fut: concurrent.futures.Future[Any]) -> None:
            exc = fut.exception()
            if exc is not None:
                self.failed_sends += 1
                log.warning("robot %s: %s not sent: %s", self.robot_id, what, exc)

        self._loop.submit(coro).add_done_callback(done)

    def deposit(self, x: float, y: float, amount: float) -> None:
        """Queues a deposit (kept and resent until acked)."""
        self._fire(self.client.deposit(x, y, amount), "deposit")

    def telemetry(
        self, x: float, y: float, heading: float, carrying: bool, v: float, omega: float
    ) -> None:
        """Queues a telemetry sample (dropped while the link is down: the next replaces it)."""
        self._fire(
            self.client.send_telemetry(x, y, heading, carrying=carrying, v=v, omega=omega),
            "telemetry",
        )

    # ------------------------------------------------------------------ shutdown
    @property
    def unacked(self) -> int:
        """Deposits not acknowledged yet."""
        return len(self.client.unacked)

    def close(self, drain_s: float = 5.0) -> int:
        """Waits up to ``drain_s`` for outstanding acks, says bye and closes.

        Returns:
            The deposits still un-acked (0 unless the server was unreachable).
        """

        async def _close() -> None:
            try:
                await self.client.wait_acked(drain_s)
            except TimeoutError:
                pass
            await self.client.close()

        try:
            self._loop.call(_close(), drain_s + 5.0)
        finally:
            if self._own_loop:
                self._loop.close()
        return self.unacked
