"""The robot stack in simulated time: the control loop on an injected clock, a lockstep swarm.

Nothing here reads the wall clock to decide a result: the loop's clock is a fake that only its
``sleep`` advances, and the swarm's MCUs run physics only when the lockstep runner steps them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from robot_stubs import SerialStub
from stigmax.robot.runtime import ObservationBuilder, RobotRuntime, RulesPolicy, SimParams
from stigmax.robot.swarm import SwarmResult, run_simulated_swarm
from stigmax.robot.world import Layout

PARAMS = SimParams().scaled(0.1, dt=0.1)  # a 2 m table, a step every 0.1 s


class Clock:
    """Simulated seconds, advanced by ``sleep`` (and by a step that takes time)."""

    def __init__(self) -> None:
        self.now = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


class TimedLink(SerialStub):
    """Records the clock at each control step; a step can be made to take simulated time."""

    def __init__(self, clock: Clock, cost: dict[int, float]) -> None:
        super().__init__([])
        self.clock, self.cost = clock, cost
        self.stepped_at: list[float] = []

    def poll(self) -> list[dict[str, Any]]:
        self.stepped_at.append(self.clock.now)
        self.clock.now += self.cost.get(len(self.stepped_at), 0.0)
        return super().poll()


def test_runtime_run_steps_every_dt_of_its_clock_and_does_not_burst_after_an_overrun() -> None:
    clock = Clock()
    link = TimedLink(clock, cost={3: 0.25})  # the third step takes 2.5 periods
    runtime = RobotRuntime(RulesPolicy(), ObservationBuilder(PARAMS), link)
    runtime.run(6, clock=clock, sleep=clock.sleep)
    assert runtime.steps == 0 and link.commands == [(0.0, 0.0)] * 6  # no telemetry: wheels held
    # On schedule, then late once: the schedule restarts from the late step's end (0.45 s),
    # it does not run the missed steps back to back.
    assert link.stepped_at == pytest.approx([0.0, 0.1, 0.2, 0.45, 0.55, 0.65])
    assert all(s > 0 for s in clock.sleeps) and len(clock.sleeps) == 5


def _ring_layout(n_items: int = 48) -> Layout:
    """The 2 m arena, the nest in the middle, items on a ring the robots find quickly."""
    a = np.linspace(0.0, 2.0 * math.pi, n_items, endpoint=False)
    items = np.stack([1.0 + 0.35 * np.cos(a), 1.0 + 0.35 * np.sin(a)], axis=1)
    return Layout(
        arena_size=PARAMS.arena_size, nest=PARAMS.nest, nest_radius=PARAMS.nest_radius, items=items
    )


def _swarm(duration_s: float) -> SwarmResult:
    return run_simulated_swarm(
        None,
        {"a": "", "b": ""},
        lambda i: RulesPolicy(antenna_angle=PARAMS.antenna_angle, seed=i),
        PARAMS,
        _ring_layout(),
        duration_s=duration_s,
        seed=3,
        realtime=False,
    )


def test_lockstep_swarm_steps_exactly_and_is_reproducible() -> None:
    first, second = _swarm(6.0), _swarm(6.0)
    assert first.sim_seconds == pytest.approx(6.0) and not first.errors
    for r in first.robots:
        # 60 control steps, each on the telemetry of the 10 physics ticks (100 Hz) before it.
        assert r.steps == r.acted == 60 and r.stale_steps == 0, r
        assert r.mcu["ticks"] == 600 and r.mcu["watchdog_trips"] == 0
        assert r.serial["failed"] == 0 and r.serial["crc_errors"] == 0
    assert first.pickups > 0  # the ring is within the food sensor's reach of the nest
    # Simulated time decides everything, so a second run does exactly the same.
    assert (second.delivered, second.pickups) == (first.delivered, first.pickups)
    assert [(r.steps, r.grips, r.mcu["applied"]) for r in second.robots] == [
        (r.steps, r.grips, r.mcu["applied"]) for r in first.robots
    ]
