"""Mission Control's field and tick schedule without a server: compiled batches apply every
deposit exactly once, and the schedule on a simulated clock ticks on time, without bursts."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.core import field as fieldops
from stigmax.mission.config import MissionConfig
from stigmax.mission.field import MissionField, TickSchedule, patch_values

GRID = 8
ARENA = 4.0


class FakeClock:
    def __init__(self) -> None:
        self.now = 50.0

    def __call__(self) -> float:
        return self.now


def ticks_due(schedule: TickSchedule) -> int:
    """Runs every tick that is due now (as the server's loop does, without waiting)."""
    n = 0
    while schedule.due():
        schedule.ticked()
        n += 1
    return n


def test_tick_schedule_keeps_the_period_on_a_simulated_clock() -> None:
    clock = FakeClock()
    schedule = TickSchedule(0.1, clock)
    assert ticks_due(schedule) == 1  # the first tick at once, then one per period
    assert schedule.wait_s() == pytest.approx(0.1)
    clock.now += 0.04
    assert ticks_due(schedule) == 0 and schedule.wait_s() == pytest.approx(0.06)
    for _ in range(5):
        clock.now += 0.1
        assert ticks_due(schedule) == 1
    clock.now += 0.25  # a period and a half late: the missed tick runs at once, phase kept
    assert ticks_due(schedule) == 2
    assert schedule.next_t == pytest.approx(50.0 + 0.8)


def test_tick_schedule_after_a_stall_does_not_burst() -> None:
    clock = FakeClock()
    schedule = TickSchedule(0.1, clock)
    ticks_due(schedule)
    clock.now += 10.0  # a hundred periods late: not a hundred ticks
    assert ticks_due(schedule) == 2  # the late tick, then one restarting the schedule from now
    assert schedule.next_t == pytest.approx(clock.now + 0.1)
    clock.now += 0.1
    assert ticks_due(schedule) == 1


def test_tick_schedule_waits_at_most_a_period() -> None:
    """A clock that stands still or steps back never makes the loop sleep past one period, so
    an advanced simulated clock is noticed within a period."""
    clock = FakeClock()
    schedule = TickSchedule(0.25, clock)
    ticks_due(schedule)
    clock.now -= 30.0
    assert not schedule.due() and schedule.wait_s() == 0.25
    with pytest.raises(ValueError, match="period"):
        TickSchedule(0.0, clock)


def _field(**overrides: object) -> MissionField:
    values: dict[str, object] = {"arena_size": ARENA, "grid_size": GRID, "deposit_batch": 4}
    values.update(overrides)
    field = MissionField(MissionConfig(**values))  # type: ignore[arg-type]
    field.load(np.zeros((1, GRID, GRID), np.float32), 7, [])
    return field


def test_more_deposits_than_one_batch_are_each_applied_once() -> None:
    field = _field(evaporation=0.0, diffusion=0.0)
    rng = np.random.default_rng(0)
    items = [(float(x), float(y), float(a)) for x, y, a in rng.uniform(0.01, ARENA, (11, 3))]
    field.apply(items, advance=False)  # 11 deposits: batches of 4, 4 and 3
    arr = np.asarray(items, np.float32)
    want = fieldops.deposit(
        jnp.zeros((1, GRID, GRID), jnp.float32),
        jnp.asarray(arr[:, :2]),
        jnp.asarray(arr[:, 2]),
        ARENA / GRID,
    )
    np.testing.assert_allclose(field.host, np.asarray(want)[0], rtol=1e-5, atol=1e-6)
    assert field.total_mass() == pytest.approx(float(arr[:, 2].sum()), rel=1e-6)
    assert field.tick == 7  # not advanced: no tick counted


def test_a_tick_advances_evaporates_and_reset_zeroes() -> None:
    field = _field(evaporation=0.5, diffusion=0.0)
    field.apply([(2.0, 2.0, 1.0)], advance=True)
    assert field.tick == 8 and field.total_mass() == pytest.approx(0.5, rel=1e-6)
    field.apply([], advance=False)  # stopped: the field stands still
    assert field.tick == 8 and field.total_mass() == pytest.approx(0.5, rel=1e-6)
    patch = field.patch(2.0, 2.0, 3, 0.5)
    row = col = int(2.0 // (ARENA / GRID))
    r = field.config.patch_radius
    assert (patch.tick, patch.x0, patch.y0, patch.neighbours, patch.nearest) == (
        8,
        col - r,
        row - r,
        3,
        0.5,
    )
    np.testing.assert_array_equal(
        np.asarray(patch.values).reshape(patch.size, patch.size),
        patch_values(field.host, row, col, r),
    )
    field.reset()
    assert field.total_mass() == 0.0 and field.tick == 8
