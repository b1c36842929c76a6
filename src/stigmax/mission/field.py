"""Mission Control's pheromone field: the compiled field tick (the only JAX of Mission Control),
the patches cut from it for robots, and the tick schedule on an injectable clock.

The grid and the order of a tick (deposit, diffuse, evaporate) are the simulator's; see
"The field" in docs/mission.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core import field as fieldops
from stigmax.mission.config import MissionConfig
from stigmax.mission.messages import Patch

__all__ = [
    "MissionField",
    "TickSchedule",
    "cell_of",
    "neighbour_summaries",
    "neighbour_summary",
    "patch_values",
]

DepositXYA = tuple[float, float, float]
"""``(x, y, amount)`` of a deposit to apply."""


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


def patch_values(host: np.ndarray, row: int, col: int, radius: int) -> np.ndarray:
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


def cell_of(value: float, cell: np.float32, n: int) -> int:
    """Cell index of a coordinate, computed in float32 like :func:`field.point_to_cell`."""
    return min(max(int(np.floor(np.float32(value) / cell)), 0), n - 1)


def neighbour_summary(dist: np.ndarray, radius: float) -> tuple[int, float | None]:
    """``(count, nearest)`` of the distances within ``radius`` (nearest None when none are)."""
    near = dist[dist <= radius]
    return int(near.size), (float(near.min()) if near.size else None)


def neighbour_summaries(dist: np.ndarray, radius: float) -> tuple[np.ndarray, list[float | None]]:
    """:func:`neighbour_summary` of every row of ``dist`` at once: counts and nearest ones."""
    near = dist <= radius
    counts = near.sum(axis=1)
    nearest = np.where(near, dist, np.inf).min(axis=1, initial=np.inf).tolist()
    return counts, [d if c else None for d, c in zip(nearest, counts.tolist(), strict=True)]


class MissionField:
    """The ``(1, grid_size, grid_size)`` float32 grid, its host copy and its tick counter.

    Deposits are applied in compiled batches of ``deposit_batch`` (padded with zero amounts, so
    the compiled shapes never change); a tick with more deposits runs extra deposit-only calls
    before the tick proper, so every deposit given to :meth:`apply` lands exactly once.
    """

    def __init__(self, config: MissionConfig) -> None:
        self.config = config
        self.cell = np.float32(config.cell_size)
        g = config.grid_size
        self.grid: jax.Array | None = None  # set by load (or reset)
        self.host = np.zeros((g, g), np.float32)
        """The field after the latest tick, on the host: what patches and frames are cut from."""
        self.tick = 0
        """Field ticks so far (it stands still while the mission is stopped)."""
        k = config.deposit_batch
        self._zero_points = np.zeros((k, 2), np.float32)
        self._zero_amounts = np.zeros((k,), np.float32)

    def _batch_arrays(self, items: Sequence[DepositXYA]) -> tuple[np.ndarray, np.ndarray]:
        pts = self._zero_points.copy()
        amts = self._zero_amounts.copy()
        if items:
            arr = np.asarray(items, np.float32)
            pts[: len(items)] = arr[:, :2]
            amts[: len(items)] = arr[:, 2]
        return pts, amts

    def load(self, field: np.ndarray, tick: int, replay: Sequence[DepositXYA]) -> None:
        """Recovery: ``field`` (a snapshot) plus ``replay`` (the deposits logged after it), at
        ``tick``; also compiles both calls now rather than at the first tick."""
        grid = jnp.asarray(field, jnp.float32)
        k = self.config.deposit_batch
        for i in range(0, len(replay), k):
            pts, amts = self._batch_arrays(replay[i : i + k])
            grid = _field_deposit(grid, pts, amts, self.cell)
        zero = np.float32(0)  # a no-op tick: zero deposits, zero rates
        grid = _field_tick(grid, self._zero_points, self._zero_amounts, self.cell, zero, zero)
        _field_deposit(grid, self._zero_points, self._zero_amounts, self.cell).block_until_ready()
        self.grid = grid
        self.host = np.asarray(grid)[0]
        self.tick = int(tick)

    def apply(self, deposits: Sequence[DepositXYA], *, advance: bool) -> None:
        """Applies ``deposits``; with ``advance`` also diffuses, evaporates and counts a tick."""
        grid = self.grid
        if grid is None:
            raise RuntimeError("MissionField.apply before load")
        k = self.config.deposit_batch
        chunks = [deposits[i : i + k] for i in range(0, len(deposits), k)] or [[]]
        for chunk in chunks[:-1]:
            pts, amts = self._batch_arrays(chunk)
            grid = _field_deposit(grid, pts, amts, self.cell)
        pts, amts = self._batch_arrays(chunks[-1])
        evap = np.float32(self.config.evaporation if advance else 0.0)
        diff = np.float32(self.config.diffusion if advance else 0.0)
        self.grid = _field_tick(grid, pts, amts, self.cell, evap, diff)
        self.host = np.asarray(self.grid)[0]
        if advance:
            self.tick += 1

    def reset(self) -> None:
        """The zero field (the tick counter goes on)."""
        g = self.config.grid_size
        self.grid = jnp.zeros((1, g, g), jnp.float32)
        self.host = np.zeros((g, g), np.float32)

    def total_mass(self) -> float:
        """Sum of the field, accumulated in float64."""
        return float(np.sum(self.host, dtype=np.float64))

    def patch(self, x: float, y: float, neighbours: int, nearest: float | None) -> Patch:
        """The patch around position ``(x, y)`` at the current tick."""
        g, r = self.config.grid_size, self.config.patch_radius
        col = cell_of(x, self.cell, g)
        row = cell_of(y, self.cell, g)
        values = patch_values(self.host, row, col, r)
        return Patch(
            tick=self.tick,
            x0=col - r,
            y0=row - r,
            size=2 * r + 1,
            values=values.ravel().tolist(),
            neighbours=neighbours,
            nearest=nearest,
        )

    def patches(
        self, xy: np.ndarray, neighbours: np.ndarray, nearest: Sequence[float | None]
    ) -> list[Patch]:
        """:meth:`patch` for many robots at once (``xy``: ``(n, 2)`` positions): the same
        patches, cut from the host grid in one vectorised gather instead of one call each."""
        n = len(xy)
        if n == 0:
            return []
        g, r = self.config.grid_size, self.config.patch_radius
        size = 2 * r + 1
        pos = np.asarray(xy, np.float64).astype(np.float32)  # as cell_of: float32 division
        cells = np.clip(np.floor(pos / self.cell).astype(np.int64), 0, g - 1)
        cols, rows = cells[:, 0], cells[:, 1]
        padded = np.zeros((g + 2 * r, g + 2 * r), np.float32)  # zeros outside, as patch_values
        padded[r : r + g, r : r + g] = self.host
        windows = np.lib.stride_tricks.sliding_window_view(padded, (size, size))
        values = windows[rows, cols].reshape(n, size * size).tolist()
        x0 = (cols - r).tolist()
        y0 = (rows - r).tolist()
        counts = np.asarray(neighbours).tolist()
        tick = self.tick
        return [
            Patch(
                tick=tick,
                x0=x0[i],
                y0=y0[i],
                size=size,
                values=values[i],
                neighbours=counts[i],
                nearest=nearest[i],
            )
            for i in range(n)
        ]


class TickSchedule:
    """When the next field tick is due, on ``clock`` (seconds; ``time.monotonic`` by default).

    Ticks are due every ``period``; after a stall longer than a period (a long snapshot, a
    loaded host) the next one is due at once and the schedule restarts from there: no burst of
    catch-up ticks. With a simulated clock, time passes only when the clock is advanced.
    """

    def __init__(self, period: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not period > 0:
            raise ValueError(f"period must be > 0, got {period!r}")
        self.period = float(period)
        self._clock = clock
        self.next_t = clock()
        """Clock reading at which the next tick is due."""

    def due(self) -> bool:
        """Whether the next tick is due now."""
        return self._clock() >= self.next_t

    def ticked(self) -> None:
        """Records that a tick ran: the next one is due one period after the previous."""
        self.next_t += self.period
        now = self._clock()
        if self.next_t < now - self.period:  # far behind: no burst
            self.next_t = now

    def wait_s(self) -> float:
        """How long to wait before looking again: until the tick is due, at most one period
        (so a simulated clock that is advanced is noticed within a period)."""
        return min(self.period, max(0.0, self.next_t - self._clock()))
