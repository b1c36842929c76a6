"""The policy's 23-feature observation built from what a robot measures.

:class:`ObservationBuilder` is ``ForagingEnv._observe`` (noise-free) fed by robot sensors: a food
reading, ToF rays, neighbours, the odometry pose and a :class:`PheromonePatch` of Mission Control's
field, read by :func:`sample_antennae` exactly as the simulator's bilinear field reads.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from stigmax.foraging_layout import OBS_FEATURES
from stigmax.robot.sim_params import SimParams

__all__ = [
    "FEATURES",
    "RAY_ANGLES",
    "FoodReading",
    "NeighbourReading",
    "ObservationBuilder",
    "PheromonePatch",
    "sample_antennae",
]

FEATURES = OBS_FEATURES
"""The observation's features in order (:mod:`stigmax.foraging_layout`)."""
_F = {name: i for i, name in enumerate(FEATURES)}
RAY_ANGLES: tuple[float, ...] = tuple(math.radians(a) for a in (-60.0, -30.0, 0.0, 30.0, 60.0))
"""Proximity ray directions relative to the heading (positive = left), as in the simulator."""


@dataclasses.dataclass(frozen=True)
class FoodReading:
    """What a food detector (camera blob detector, colour sensor array) reports.

    Attributes:
        bearing: direction of the nearest item relative to the heading, radians, positive = left.
        distance: distance to the nearest item, metres.
        count: items the sensor sees within ``food_sense_radius`` (the density feature).
    """

    bearing: float
    distance: float
    count: int = 1


@dataclasses.dataclass(frozen=True)
class NeighbourReading:
    """Other robots nearby, from Mission Control's tracking (or an on-board range-and-bearing).

    Attributes:
        count: alive robots within ``neighbour_radius``.
        nearest: distance to the nearest one in metres, None when there is none.
    """

    count: int
    nearest: float | None = None


@dataclasses.dataclass(frozen=True)
class PheromonePatch:
    """A square window of Mission Control's pheromone grid.

    Cell ``(row, col)`` covers ``y ∈ [row·c, (row+1)·c)``, ``x ∈ [col·c, (col+1)·c)`` (the
    simulator's and Mission Control's convention); ``values[r, k]`` is cell ``(y0 + r, x0 + k)``.

    Attributes:
        x0: column of the first cell (may be negative near a wall).
        y0: row of the first cell.
        values: ``(size, size)`` float array.
        tick: the field tick the values belong to (-1 when unknown).
    """

    x0: int
    y0: int
    values: np.ndarray
    tick: int = -1

    @classmethod
    def from_message(cls, msg: Any) -> PheromonePatch:
        """From a :class:`stigmax.mission.messages.Patch` (row-major ``values``)."""
        size = int(msg.size)
        vals = np.asarray(msg.values, np.float64).reshape(size, size)
        return cls(int(msg.x0), int(msg.y0), vals, int(msg.tick))

    @classmethod
    def from_grid(
        cls, grid: np.ndarray, x: float, y: float, cell_size: float, radius: int
    ) -> PheromonePatch:
        """The ``(2·radius + 1)²`` patch centred on the cell holding ``(x, y)``, cells outside
        the grid reading 0, as Mission Control builds it (used by tests and replays)."""
        grid = np.asarray(grid, np.float64)
        rows, cols = grid.shape
        col = min(max(math.floor(x / cell_size), 0), cols - 1)
        row = min(max(math.floor(y / cell_size), 0), rows - 1)
        size = 2 * radius + 1
        out = np.zeros((size, size))
        r_idx = np.arange(row - radius, row + radius + 1)
        c_idx = np.arange(col - radius, col + radius + 1)
        r_ok, c_ok = (r_idx >= 0) & (r_idx < rows), (c_idx >= 0) & (c_idx < cols)
        out[np.ix_(r_ok, c_ok)] = grid[np.ix_(r_idx[r_ok], c_idx[c_ok])]
        return cls(col - radius, row - radius, out)

    def lookup(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values of grid cells ``(rows, cols)`` and whether the patch holds each (0 where not)."""
        size_r, size_c = self.values.shape
        r, c = np.asarray(rows) - self.y0, np.asarray(cols) - self.x0
        inside = (r >= 0) & (r < size_r) & (c >= 0) & (c < size_c)
        vals = self.values[np.clip(r, 0, size_r - 1), np.clip(c, 0, size_c - 1)]
        return np.where(inside, vals, 0.0), inside


def sample_antennae(
    patch: PheromonePatch, points: np.ndarray, cell_size: float, grid_size: int
) -> tuple[np.ndarray, int]:
    """Bilinear field reads at ``points (P, 2)``, exactly as ``stigmax.core.field.sample_points``.

    The four cells whose centres surround a point are weighted by the fractional offsets; corner
    indices are clamped onto the grid, so beyond the outermost centres a read is the edge cell's
    value. Returns the raw reads ``(P,)`` and how many needed cells the patch did not hold (read
    as 0: the patch was too small or too old).
    """
    pts = np.asarray(points, np.float64)
    ux = pts[:, 0] / cell_size - 0.5  # x indexes columns
    uy = pts[:, 1] / cell_size - 0.5  # y indexes rows
    ix, iy = np.floor(ux), np.floor(uy)
    fx, fy = ux - ix, uy - iy
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    total = np.zeros(len(pts))
    missing = 0
    for dy, wy in ((0, 1.0 - fy), (1, fy)):
        for dx, wx in ((0, 1.0 - fx), (1, fx)):
            rows = np.clip(iy + dy, 0, grid_size - 1)
            cols = np.clip(ix + dx, 0, grid_size - 1)
            vals, held = patch.lookup(rows, cols)
            missing += int(np.sum(~held & (wx * wy > 0)))
            total += vals * wx * wy
    return total, missing


# ------------------------------------------------------------------------------------------ builder
class ObservationBuilder:
    """Builds the simulator's 23-feature observation from robot measurements.

    Feature by feature it is ``ForagingEnv._observe`` (noise-free), so a trained policy sees on the
    robot what it saw in training. The nest features come from the *odometry* pose, as in the
    simulator (where odometry is reset to the true position inside the nest); the pheromone
    features from the last patch of Mission Control's field.

    Attributes:
        params: the shared :class:`SimParams`.
        missing_cells: cumulative count of antenna cells the patches did not hold (each read as 0).
            A growing count means the patch radius is too small or patches arrive too late.
    """

    def __init__(self, params: SimParams | None = None) -> None:
        self.params = params or SimParams()
        self.missing_cells = 0

    def build(
        self,
        *,
        pose: tuple[float, float, float],
        carrying: bool = False,
        food: FoodReading | None = None,
        rays: Sequence[float | None] = (None,) * 5,
        neighbours: NeighbourReading | None = None,
        collided: bool = False,
        v: float = 0.0,
        omega: float = 0.0,
        patch: PheromonePatch | None = None,
        field_position: tuple[float, float] | None = None,
    ) -> np.ndarray:
        """The observation, float32 ``(23,)``.

        Args:
            pose: odometry estimate ``(x, y, heading)``: metres in the arena frame, radians
                counter-clockwise from +x.
            carrying: whether the robot holds an item.
            food: the food detector's reading, None when it sees nothing.
            rays: distances along :data:`RAY_ANGLES` to the nearest wall or obstacle, metres;
                None, NaN or anything at or beyond ``ray_range`` means nothing in range.
            neighbours: other robots nearby, None when unknown (reads as none).
            collided: a *new* contact began during the last step (not: still touching).
            v: commanded forward speed of the last step, m/s (the simulator's features are the
                commanded speeds, not measured ones).
            omega: commanded turn rate of the last step, rad/s.
            patch: the latest pheromone patch, None when none has arrived (reads as no pheromone).
            field_position: where the antennae read the (virtual) pheromone field, metres. In the
                simulator that is the true position while the nest features use odometry; on a
                robot, the position Mission Control places its deposits and patches by (its
                tracking, or the robot's own odometry when it reports that). Default: the pose's.
        """
        p = self.params
        x, y, heading = (float(a) for a in pose)
        cos_h, sin_h = math.cos(heading), math.sin(heading)
        obs = np.zeros(len(FEATURES), np.float64)
        obs[_F["carrying"]] = float(bool(carrying))

        if p.pheromone_enabled and patch is not None:
            px, py = (x, y) if field_position is None else (float(a) for a in field_position)
            angles = heading + np.array([1.0, 0.0, -1.0]) * p.antenna_angle
            tips = np.stack(
                [px + p.antenna_length * np.cos(angles), py + p.antenna_length * np.sin(angles)], 1
            )
            points = np.concatenate([tips, [[px, py]]])
            raw, missing = sample_antennae(patch, points, p.cell_size, p.grid_size)
            self.missing_cells += missing
            raw = np.maximum(raw, 0.0)
            obs[1:5] = raw / (raw + p.pheromone_scale)

        if food is not None and food.count > 0 and food.distance <= p.food_sense_radius:
            obs[_F["food_bearing_sin"]] = math.sin(food.bearing)
            obs[_F["food_bearing_cos"]] = math.cos(food.bearing)
            obs[_F["food_proximity"]] = 1.0 - max(food.distance, 0.0) / max(
                p.food_sense_radius, 1e-6
            )
        if food is not None:
            obs[_F["food_density"]] = min(max(food.count, 0) / 10.0, 1.0)

        vx, vy = p.nest[0] - x, p.nest[1] - y
        fx, fy = cos_h * vx + sin_h * vy, -sin_h * vx + cos_h * vy  # the robot's frame
        norm = max(math.hypot(fx, fy), 1e-6)
        dist = math.hypot(vx, vy)
        obs[_F["nest_bearing_sin"]] = fy / norm
        obs[_F["nest_bearing_cos"]] = fx / norm
        obs[_F["nest_distance"]] = min(dist / (p.arena_size * math.sqrt(2.0)), 1.0)
        obs[_F["at_nest"]] = float(dist <= p.nest_radius)

        if len(rays) != len(RAY_ANGLES):
            raise ValueError(
                f"need {len(RAY_ANGLES)} ray distances (at -60..60 deg), got {len(rays)}"
            )
        for i, d in enumerate(rays):
            if d is None or not d < p.ray_range:  # None, NaN, inf, out of range: nothing seen
                continue
            obs[_F["ray_m60"] + i] = 1.0 - max(float(d), 0.0) / p.ray_range

        if neighbours is not None:
            obs[_F["neighbours"]] = min(max(neighbours.count, 0) / 10.0, 1.0)
            near = neighbours.nearest
            if near is not None and near <= p.neighbour_radius:
                obs[_F["nearest_neighbour"]] = 1.0 - max(near, 0.0) / p.neighbour_radius

        obs[_F["collided"]] = float(bool(collided))
        obs[_F["linear_speed"]] = v * p.dt / max(p.speed, 1e-6)
        obs[_F["angular_speed"]] = omega * p.dt / max(p.sharp_turn, 1e-6)
        return obs.astype(np.float32)
