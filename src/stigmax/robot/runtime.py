"""The robot runtime: sensors → the simulator's 23 features → policy → wheel commands.

What runs on each robot's Raspberry Pi. A policy trained in ``foraging-v0`` only works on a robot if
the robot feeds it *exactly* the features it was trained on, in the same order, units and
normalisation; everything here exists to make that true and testable:

* :class:`ObservationBuilder` turns what a robot can measure (a carrying switch, an odometry pose
  from the wheel encoders, a food detector, five ToF rays, neighbours from Mission Control, a
  contact flag, the commanded speeds, and the pheromone patch Mission Control sends) into the
  simulator's observation. It is tested against ``ForagingEnv._observe`` agent by agent.
* :class:`Odometry` integrates encoder ticks along exact arcs (as the simulator's odometry does).
* :class:`OnnxPolicy` (an export of :mod:`stigmax.export`) and :class:`RulesPolicy` (the scripted
  ant rules of :mod:`stigmax.policies.foraging` in numpy) act on one observation and keep their own
  memory.
* :func:`action_to_wheels` maps the simulator's discrete moves to differential-drive wheel speeds.
* :class:`RobotRuntime` runs one control step against a serial link and an optional Mission Control
  client, without doing any networking itself.

Units. The simulator moves ``speed`` metres and turns ``turn_rate``/``sharp_turn`` radians per
*step*; a robot runs one policy step per control period ``dt`` seconds. :class:`SimParams` holds
the simulator's constants expressed in the robot's metres (:meth:`SimParams.scaled` shrinks the
20 m training arena to a 2 m table, say) plus ``dt``; speeds are m/s and rad/s everywhere else.

This module imports only numpy (and onnxruntime for :class:`OnnxPolicy`), so it runs where JAX
does not; :meth:`SimParams.from_env` imports the simulator lazily.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from stigmax.foraging_layout import OBS_FEATURES

__all__ = [
    "FEATURES",
    "RAY_ANGLES",
    "FoodReading",
    "MissionClient",
    "NeighbourReading",
    "ObservationBuilder",
    "Odometry",
    "OnnxPolicy",
    "PheromonePatch",
    "RobotPolicy",
    "RobotRuntime",
    "RulesPolicy",
    "RuntimeConfig",
    "SerialLinkLike",
    "SimParams",
    "StepResult",
    "action_to_wheels",
    "rules_actions",
    "sample_antennae",
]

FEATURES = OBS_FEATURES
"""The observation's features in order (:mod:`stigmax.foraging_layout`)."""
_F = {name: i for i, name in enumerate(FEATURES)}
RAY_ANGLES: tuple[float, ...] = tuple(math.radians(a) for a in (-60.0, -30.0, 0.0, 30.0, 60.0))
"""Proximity ray directions relative to the heading (positive = left), as in the simulator."""

FORWARD, VEER_LEFT, VEER_RIGHT, ROTATE_LEFT, ROTATE_RIGHT = range(5)


# ------------------------------------------------------------------------------------------ params
@dataclasses.dataclass(frozen=True)
class SimParams:
    """The simulator's constants the robot must share, in the robot's metres and control period.

    Defaults are ``foraging-v0``'s (20 m arena, ``dt`` = 1 s per step). Lengths are metres, turns
    radians per step, ``speed`` metres per step.

    Attributes:
        arena_size: side of the square arena; also the Mission Control arena.
        grid_size: pheromone cells per side (Mission Control's grid must match).
        nest: nest centre ``(x, y)``.
        nest_radius: nest radius.
        food_sense_radius: range of the food sensor.
        pickup_radius: reach of the gripper: an item this close is picked up.
        ray_range: range the proximity rays are normalised by.
        neighbour_radius: range of the neighbour count.
        speed: forward move per step.
        turn_rate: veer turn per step.
        sharp_turn: in-place turn per step.
        antenna_length: how far ahead the pheromone antennae read.
        antenna_angle: side antenna angle.
        pheromone_scale: ``s`` of the reading ``c / (c + s)``.
        pheromone_enabled: False reads the pheromone features as 0.
        deposit_amount: pheromone laid per deposit action (sent to Mission Control).
        evaporation: share of the field lost per step (Mission Control's, per tick).
        diffusion: diffusion rate per step (Mission Control's, per tick).
        agent_radius: the simulated body's radius (the simulated robots' size).
        dt: control period, seconds per policy step.
    """

    arena_size: float = 20.0
    grid_size: int = 64
    nest: tuple[float, float] = (10.0, 10.0)
    nest_radius: float = 1.5
    food_sense_radius: float = 2.5
    pickup_radius: float = 0.5
    ray_range: float = 3.0
    neighbour_radius: float = 2.0
    speed: float = 0.25
    turn_rate: float = 0.35
    sharp_turn: float = 1.0
    antenna_length: float = 0.6
    antenna_angle: float = 0.6
    pheromone_scale: float = 1.0
    pheromone_enabled: bool = True
    deposit_amount: float = 1.0
    evaporation: float = 0.01
    diffusion: float = 0.05
    agent_radius: float = 0.2
    dt: float = 1.0

    @property
    def cell_size(self) -> float:
        """Side of one pheromone cell."""
        return self.arena_size / self.grid_size

    @property
    def patch_radius(self) -> int:
        """Smallest Mission Control ``patch_radius`` (cells) that holds every cell the antennae
        read when the patch is centred on the robot's cell: ``ceil(antenna_length / cell + 0.5)``.
        Ask for one or two more so a patch a tick old still covers a robot that has moved."""
        return math.ceil(self.antenna_length / self.cell_size + 0.5)

    @classmethod
    def from_env(cls, env: Any, params: Any = None, *, dt: float = 1.0) -> SimParams:
        """The constants of a ``foraging-v0`` env (its default params unless ``params``)."""
        unwrapped = getattr(env, "unwrapped", env)
        c = unwrapped.config
        p = unwrapped.default_params if params is None else params
        size = float(c.arena_size)
        return cls(
            arena_size=size,
            grid_size=int(c.grid_size),
            nest=(size / 2.0, size / 2.0),
            nest_radius=float(p.nest_radius),
            food_sense_radius=float(p.food_sense_radius),
            pickup_radius=float(p.pickup_radius),
            ray_range=float(p.ray_range),
            neighbour_radius=float(c.neighbour_radius),
            speed=float(p.speed),
            turn_rate=float(p.turn_rate),
            sharp_turn=float(p.sharp_turn),
            antenna_length=float(p.antenna_length),
            antenna_angle=float(p.antenna_angle),
            pheromone_scale=float(p.pheromone_scale),
            pheromone_enabled=bool(p.pheromone_enabled),
            deposit_amount=float(p.deposit_amount),
            evaporation=float(p.evaporation),
            diffusion=float(p.diffusion),
            agent_radius=float(c.agent_radius),
            dt=float(dt),
        )

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON-ready values (what an ONNX export stores as ``sim_params``)."""
        out = dataclasses.asdict(self)
        out["nest"] = list(self.nest)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SimParams:
        """The inverse of :meth:`to_dict`; unknown keys are refused, naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown SimParams field(s) {unknown}; allowed: {sorted(names)}")
        values = dict(data)
        if "nest" in values:
            values["nest"] = tuple(float(v) for v in values["nest"])
        return cls(**values)

    def mission_config(self) -> dict[str, Any]:
        """The :class:`~stigmax.mission.server.MissionConfig` fields that make Mission Control's
        field the simulator's: same arena and grid, one tick per policy step with the step's
        evaporation and diffusion, the neighbour range, and a patch one cell wider than the
        antennae need (so a patch one tick old still covers the robot)."""
        return {
            "arena_size": self.arena_size,
            "grid_size": self.grid_size,
            "patch_radius": self.patch_radius + 1,
            "tick_hz": 1.0 / self.dt,
            "evaporation": self.evaporation,
            "diffusion": self.diffusion,
            "max_deposit": max(self.deposit_amount, 1e-6),
            "neighbour_radius": self.neighbour_radius,
        }

    def scaled(self, length: float, dt: float | None = None) -> SimParams:
        """Every length (and ``speed``) multiplied by ``length``; angles, the grid size and the
        pheromone constants unchanged. Because every feature is a ratio of lengths, a robot in the
        scaled arena sees exactly what the simulated agent sees in the original one."""
        if not length > 0:
            raise ValueError(f"length scale must be > 0, got {length!r}")
        return dataclasses.replace(
            self,
            arena_size=self.arena_size * length,
            nest=(self.nest[0] * length, self.nest[1] * length),
            nest_radius=self.nest_radius * length,
            food_sense_radius=self.food_sense_radius * length,
            pickup_radius=self.pickup_radius * length,
            ray_range=self.ray_range * length,
            neighbour_radius=self.neighbour_radius * length,
            speed=self.speed * length,
            antenna_length=self.antenna_length * length,
            agent_radius=self.agent_radius * length,
            dt=self.dt if dt is None else float(dt),
        )


# ------------------------------------------------------------------------------------------ inputs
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


# ------------------------------------------------------------------------------------------ motion
def action_to_wheels(
    action: Sequence[int] | np.ndarray,
    speed: float,
    turn_rate: float,
    sharp_turn: float,
    wheel_base: float,
    dt: float,
    max_wheel_speed: float | None = None,
) -> tuple[tuple[float, float], bool]:
    """Wheel rim speeds for a foraging action: ``((left, right) m/s, deposit)``.

    The moves are the simulator's: forward ``v = speed / dt``; veer left/right, the same ``v`` with
    ``ω = ±turn_rate / dt``; rotate left/right in place, ``ω = ±sharp_turn / dt``. Held for ``dt``
    seconds, the robot then travels exactly the simulator's arc. Differential drive:
    ``left = v − ω·wheel_base/2``, ``right = v + ω·wheel_base/2``.

    Args:
        action: ``(move, deposit)`` (a bare move is accepted too, deposit 0).
        speed: metres per step; turn_rate, sharp_turn: radians per step.
        wheel_base: distance between the wheels, m.
        dt: control period, s.
        max_wheel_speed: if given, both wheels are scaled down together so neither exceeds it: the
            arc keeps its curvature (the robot steers as the policy meant, only slower), where the
            MCU's per-wheel clamp would change the turn.

    Returns:
        ``((left, right), deposit)``.
    """
    act = np.asarray(action).reshape(-1)
    move = int(act[0])
    if not 0 <= move < 5:
        raise ValueError(f"move must be 0..4 (forward, veer l/r, rotate l/r), got {move}")
    deposit = bool(act[1]) if act.size > 1 else False
    v = (speed if move <= VEER_RIGHT else 0.0) / dt
    w = (0.0, turn_rate, -turn_rate, sharp_turn, -sharp_turn)[move] / dt
    left, right = v - w * wheel_base / 2.0, v + w * wheel_base / 2.0
    if max_wheel_speed is not None:
        peak = max(abs(left), abs(right))
        if peak > max_wheel_speed > 0:
            left, right = left * max_wheel_speed / peak, right * max_wheel_speed / peak
        elif max_wheel_speed <= 0:
            left = right = 0.0
    return (float(left), float(right)), deposit


class Odometry:
    """Dead reckoning from cumulative wheel encoder counts (the ``state`` frame's ``enc_l/r``).

    Each update integrates the exact arc of the distance each wheel rolled since the last one, as
    the simulated agents' odometry does. Counter wrap-around of the signed 32-bit counts is handled.
    The first update only sets the reference counts. Like the simulator's, it drifts; call
    :meth:`reset` with a known pose (inside the nest, say) to recalibrate.
    """

    def __init__(
        self,
        wheel_base: float,
        wheel_radius: float,
        ticks_per_rev: int,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        if not (wheel_base > 0 and wheel_radius > 0 and ticks_per_rev > 0):
            raise ValueError(
                f"wheel_base, wheel_radius and ticks_per_rev must be > 0, got {wheel_base}, "
                f"{wheel_radius}, {ticks_per_rev}"
            )
        self.wheel_base = float(wheel_base)
        self.metres_per_tick = 2.0 * math.pi * wheel_radius / ticks_per_rev
        self.pose = (float(pose[0]), float(pose[1]), _wrap(float(pose[2])))
        self._last: tuple[int, int] | None = None

    def reset(self, pose: tuple[float, float, float]) -> None:
        """Sets the pose estimate (the encoder reference is kept)."""
        self.pose = (float(pose[0]), float(pose[1]), _wrap(float(pose[2])))

    def update(self, enc_l: int, enc_r: int) -> tuple[float, float, float]:
        """Integrates the wheels' travel since the last counts; returns the new pose."""
        if self._last is None:
            self._last = (enc_l, enc_r)
            return self.pose
        d_l = _tick_delta(enc_l, self._last[0]) * self.metres_per_tick
        d_r = _tick_delta(enc_r, self._last[1]) * self.metres_per_tick
        self._last = (enc_l, enc_r)
        x, y, h = self.pose
        dtheta = (d_r - d_l) / self.wheel_base
        half = 0.5 * dtheta
        chord = 0.5 * (d_l + d_r) * (1.0 if abs(half) < 1e-9 else math.sin(half) / half)
        self.pose = (
            x + chord * math.cos(h + half),
            y + chord * math.sin(h + half),
            _wrap(h + dtheta),
        )
        return self.pose


def _tick_delta(now: int, before: int) -> int:
    return (now - before + 2**31) % 2**32 - 2**31


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# ------------------------------------------------------------------------------------------ policies
class RobotPolicy(Protocol):
    """A policy for one robot: one observation in, one action out, memory kept inside."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action ``(move, deposit)`` int64 for observation ``(23,)``."""
        ...

    def reset(self) -> None:
        """Forgets the episode (a new episode starts with the next :meth:`act`)."""
        ...


class OnnxPolicy:
    """A policy exported by :func:`stigmax.export.export_onnx`, run with onnxruntime.

    Keeps the GRU state between calls (``h_out`` fed back as ``h_in``); :meth:`reset` zeroes it,
    as the simulator does at an episode start. Greedy: the model's ``actions`` output (int64
    sub-actions; float32 Box actions, already clipped, for a continuous-action export, which has
    no logits).

    Args:
        path: the ``.onnx`` file.
        threads: onnxruntime intra-op threads (1: the control loop's own core).
    """

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        self.obs_dim = int(meta.get("obs_dim", self.session.get_inputs()[0].shape[1]))
        self.hidden = int(meta.get("hidden", self.session.get_inputs()[1].shape[1]))
        self.continuous = "action_head" in meta
        """Whether the model outputs a Box action (a DDPG, SAC or Gaussian MAPPO export)."""
        self.nvec = (
            ()
            if self.continuous
            else tuple(int(n) for n in meta.get("action_nvec", "5,2").split(","))
        )
        self.h = np.zeros((1, self.hidden), np.float32)
        self.logits: np.ndarray | None = None
        raw = meta.get("sim_params")
        self.sim_params: SimParams | None = (
            SimParams.from_dict(json.loads(raw)) if raw is not None else None
        )
        """The training env's constants (unscaled, dt 1), if the export recorded them."""

    def reset(self) -> None:
        """Zeroes the hidden state."""
        self.h = np.zeros((1, self.hidden), np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Greedy action for one observation; advances the hidden state. Keeps :attr:`logits`."""
        x = np.asarray(obs, np.float32).reshape(1, self.obs_dim)
        if self.continuous:
            h, actions = self.session.run(["h_out", "actions"], {"obs": x, "h_in": self.h})
            self.h = h
            return actions[0]
        logits, h, actions = self.session.run(
            ["logits", "h_out", "actions"], {"obs": x, "h_in": self.h}
        )
        self.h, self.logits = h, logits[0]
        return actions[0].astype(np.int64)


def _steer(bearing: np.ndarray, fine: float = 0.15, coarse: float = 1.0) -> np.ndarray:
    return np.where(
        np.abs(bearing) < fine,
        FORWARD,
        np.where(
            bearing > 0,
            np.where(bearing > coarse, ROTATE_LEFT, VEER_LEFT),
            np.where(bearing < -coarse, ROTATE_RIGHT, VEER_RIGHT),
        ),
    ).astype(np.int64)


def rules_actions(
    obs: np.ndarray,
    u: np.ndarray,
    *,
    antenna_angle: float = 0.6,
    avoid_distance: float = 0.7,
    trail_threshold: float = 0.02,
    outward_weight: float = 2.0,
    wander_turn: float = 0.3,
) -> np.ndarray:
    """The ant rules of ``stigmax.policies.foraging.AntRulesPolicy`` in numpy, ``(N, 2)`` int64.

    A line-by-line port (float32 like the JAX original), so that a robot needs no JAX.
    ``u (N,)`` are the uniform draws of the random walk, passed in so tests can feed the JAX
    policy's own draws; see that module for the rules themselves.
    """
    obs = np.asarray(obs, np.float32)
    u = np.asarray(u, np.float32)
    f32 = np.float32
    carrying = obs[:, _F["carrying"]] > 0.5
    nest_bearing = np.arctan2(obs[:, _F["nest_bearing_sin"]], obs[:, _F["nest_bearing_cos"]])
    food_seen = obs[:, _F["food_proximity"]] > 0.0
    food_bearing = np.arctan2(obs[:, _F["food_bearing_sin"]], obs[:, _F["food_bearing_cos"]])

    pher = obs[:, 1:4]
    antenna_dirs = np.array([antenna_angle, 0.0, -antenna_angle], np.float32)
    outward = nest_bearing + f32(np.pi)
    facing_out = np.cos(outward) > 0.0
    weight = f32(1.0) + f32(outward_weight) * np.cos(antenna_dirs[None, :] - outward[:, None])
    best = np.argmax(pher * np.maximum(weight, f32(0.0)), axis=1)
    on_trail = np.max(pher, axis=1) > trail_threshold
    trail_bearing = np.where(
        facing_out, antenna_dirs[best], np.arctan2(np.sin(outward), np.cos(outward))
    )

    wander = np.where(
        u < wander_turn / 2, VEER_LEFT, np.where(u < wander_turn, VEER_RIGHT, FORWARD)
    ).astype(np.int64)
    move = np.where(
        carrying,
        _steer(nest_bearing),
        np.where(
            food_seen, _steer(food_bearing), np.where(on_trail, _steer(trail_bearing), wander)
        ),
    )
    rays = obs[:, 13:18]
    blocked = np.max(rays[:, 1:4], axis=1) > f32(1.0) - f32(avoid_distance)
    right_load = rays[:, 0] + rays[:, 1]
    left_load = rays[:, 3] + rays[:, 4]
    avoid = np.where(left_load < right_load, ROTATE_LEFT, ROTATE_RIGHT)
    move = np.where(blocked, avoid, move)
    return np.stack([move, carrying.astype(np.int64)], axis=1).astype(np.int64)


class RulesPolicy:
    """The scripted ant rules on one robot (numpy, no JAX): :func:`rules_actions` with its own
    random-walk generator.

    Args:
        antenna_angle: the side antennae's angle (``SimParams.antenna_angle``).
        seed: seeds the random walk.
        **rules: ``avoid_distance``, ``trail_threshold``, ``outward_weight``, ``wander_turn``.
    """

    def __init__(self, antenna_angle: float = 0.6, seed: int = 0, **rules: float) -> None:
        self.antenna_angle = float(antenna_angle)
        self.rules = dict(rules)
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        """Nothing to forget: the rules are memoryless (the random walk keeps its generator)."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action ``(move, deposit)`` for one observation."""
        u = self.rng.random(1, np.float32)
        x = np.asarray(obs, np.float32).reshape(1, -1)
        return rules_actions(x, u, antenna_angle=self.antenna_angle, **self.rules)[0]


# ------------------------------------------------------------------------------------------ runtime
class SerialLinkLike(Protocol):
    """What the runtime needs from :class:`stigmax.robot.serial_link.SerialLink`."""

    def poll(self) -> list[dict[str, Any]]:
        """``state``/``hello`` frames received since the last call."""
        ...

    def send_command(self, left: float, right: float) -> bool:
        """Sets the wheel speeds (m/s); True once acknowledged."""
        ...


class MissionClient(Protocol):
    """What the runtime asks of a Mission Control client (which owns the networking).

    Each method must return at once (a client keeps its socket on its own thread or event loop and
    hands the runtime its latest data); None means "nothing known".
    """

    def patch(self) -> Any:
        """The latest pheromone patch: a ``mission.messages.Patch``, a :class:`PheromonePatch` or
        None."""
        ...

    def neighbours(self) -> NeighbourReading | None:
        """Other robots near this one, or None."""
        ...

    def deposit(self, x: float, y: float, amount: float) -> None:
        """Queues a pheromone deposit at ``(x, y)`` (the client resends it until acked)."""
        ...

    def telemetry(
        self, x: float, y: float, heading: float, carrying: bool, v: float, omega: float
    ) -> None:
        """Queues the robot's pose and motion."""
        ...


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    """Robot constants the observation does not contain.

    Attributes:
        wheel_base, wheel_radius, ticks_per_rev: the drive; None takes the MCU's ``hello`` values.
        max_wheel_speed: wheel speed limit for :func:`action_to_wheels`; None takes ``hello``'s
            ``vmax`` (no limit without one).
        tof_max_range: the ToF sensor's "no echo" reading, m; readings at or above it count as
            nothing seen (important when it is shorter than ``ray_range``).
        contact_distance: a ToF reading at or below this (m, from the robot's centre) counts as
            touching a wall or obstacle; a *new* touch is the ``collided`` feature.
        start_pose: the odometry's initial pose (the robot is placed in the nest, as in training).
        auto_grip: drive the gripper by the simulator's rules when the MCU has one (its ``hello``
            says ``grip``, or its ``state`` reports ``hold``): close when not holding and the food
            detector sees an item within ``pickup_radius``; open when holding inside the nest
            (by odometry). The policy only chooses moves and deposits, as in training.
    """

    wheel_base: float | None = None
    wheel_radius: float | None = None
    ticks_per_rev: int | None = None
    max_wheel_speed: float | None = None
    tof_max_range: float = math.inf
    contact_distance: float = 0.0
    start_pose: tuple[float, float, float] | None = None
    auto_grip: bool = True


@dataclasses.dataclass(frozen=True)
class StepResult:
    """What one control step saw and did.

    Attributes:
        acted: False when no telemetry has arrived yet (the wheels were stopped instead).
        obs: the observation given to the policy (None when not acted).
        action: the policy's ``(move, deposit)`` (None when not acted).
        wheels: the ``(left, right)`` command sent, m/s.
        acked: whether the MCU acknowledged it.
        deposited: whether a deposit was sent to Mission Control.
        pose: the odometry pose after the update.
        grip: the gripper command sent this step: True close, False open, None none.
    """

    acted: bool
    obs: np.ndarray | None
    action: np.ndarray | None
    wheels: tuple[float, float]
    acked: bool
    deposited: bool
    pose: tuple[float, float, float]
    grip: bool | None = None


class RobotRuntime:
    """One robot's control loop: telemetry → odometry → observation → policy → wheels.

    Call :meth:`step` once per control period ``builder.params.dt`` (or :meth:`run`). Each step
    polls the link, updates the odometry from the newest encoder counts, builds the observation from
    the newest ToF scan and the optional sensors and Mission Control data, asks the policy, sends the
    wheel command and, when the action says so and a client is attached, a deposit at the odometry
    position. The previous step's *commanded* speeds feed the speed features, as in the simulator.

    Differences from the simulator a deployment must handle: odometry is not recalibrated by itself
    (the simulator resets it inside the nest; call ``runtime.odometry.reset(pose)`` or
    :meth:`reset_episode` when a fix is available, e.g. from Mission Control's tracking); the
    ``collided`` feature comes from the ToF rays (``contact_distance``, set it to the robot's radius
    plus a margin) and an optional bumper, so a touch outside the rays' directions goes unseen; the
    antennae read the virtual field at the odometry position, where the deposits are laid too.

    Args:
        policy: a :class:`RobotPolicy`.
        builder: the :class:`ObservationBuilder` (its params fix the moves and normalisations).
        link: a :class:`SerialLinkLike` (a :class:`~stigmax.robot.serial_link.SerialLink`).
        mission_client: a :class:`MissionClient`, or None to run without pheromone or neighbours.
        config: a :class:`RuntimeConfig`.
        food_sensor: returns the food detector's :class:`FoodReading` (or None) when called.
        carrying_sensor: returns whether the gripper holds an item.
        bump_sensor: returns True while a bumper is pressed (or-ed with the ToF contact test).
        position_fix: returns an absolute ``(x, y)`` when one is available (a nest beacon, an
            overhead tracker), else None; the odometry position is reset to it (the heading is
            kept). The simulator resets odometry to the true position inside the nest: a beacon
            there gives the robot the same information.
    """

    def __init__(
        self,
        policy: RobotPolicy,
        builder: ObservationBuilder,
        link: SerialLinkLike,
        mission_client: MissionClient | None = None,
        *,
        config: RuntimeConfig | None = None,
        food_sensor: Callable[[], FoodReading | None] | None = None,
        carrying_sensor: Callable[[], bool] | None = None,
        bump_sensor: Callable[[], bool] | None = None,
        position_fix: Callable[[], tuple[float, float] | None] | None = None,
    ) -> None:
        self.policy = policy
        self.builder = builder
        self.link = link
        self.client = mission_client
        self.config = config or RuntimeConfig()
        self.food_sensor = food_sensor
        self.carrying_sensor = carrying_sensor
        self.bump_sensor = bump_sensor
        self.position_fix = position_fix
        self.hello: dict[str, Any] | None = None
        self.state: dict[str, Any] | None = None
        self.odometry: Odometry | None = None
        self._ray_index: list[int] | None = None
        self._touching = False
        self._v = 0.0
        self._w = 0.0
        self.steps = 0

    # -------------------------------------------------------------------- telemetry
    def _drive(self, key: str, hello_key: str) -> float:
        value = getattr(self.config, key)
        if value is None and self.hello is not None:
            value = self.hello.get(hello_key)
        if value is None:
            raise RuntimeError(
                f"{key} unknown: set RuntimeConfig.{key} or let the MCU send a hello with "
                f"'{hello_key}' (a ping makes it send one)"
            )
        return float(value)

    def _ensure_odometry(self) -> Odometry:
        if self.odometry is None:
            p = self.builder.params
            start = self.config.start_pose or (p.nest[0], p.nest[1], 0.0)
            self.odometry = Odometry(
                self._drive("wheel_base", "wb"),
                self._drive("wheel_radius", "wr"),
                int(self._drive("ticks_per_rev", "tpr")),
                start,
            )
        return self.odometry

    def _rays(self, tof: Sequence[float]) -> list[float | None]:
        if self._ray_index is None:
            angles = self.hello.get("ang") if self.hello else (self.state or {}).get("ang")
            if angles is None:
                if len(tof) != len(RAY_ANGLES):
                    raise RuntimeError(
                        f"ToF scan has {len(tof)} rays and no 'ang' list to place them; need the "
                        f"MCU's hello or exactly {len(RAY_ANGLES)} rays at -60..60 deg"
                    )
                self._ray_index = list(range(len(RAY_ANGLES)))
            else:
                index = []
                for want in RAY_ANGLES:
                    best = int(np.argmin([abs(_wrap(a - want)) for a in angles]))
                    if abs(_wrap(angles[best] - want)) > math.radians(1.0):
                        raise RuntimeError(
                            f"the ToF scan has no ray within 1 deg of {math.degrees(want):.0f} deg "
                            f"(scan angles {[round(math.degrees(a), 1) for a in angles]})"
                        )
                    index.append(best)
                self._ray_index = index
        out: list[float | None] = []
        for i in self._ray_index:
            d = float(tof[i]) if i < len(tof) else math.nan
            out.append(None if not d < self.config.tof_max_range else d)
        return out

    # -------------------------------------------------------------------- step
    def reset_episode(self, pose: tuple[float, float, float] | None = None) -> None:
        """Starts a new episode: the policy forgets, speeds and contact reset, odometry optionally
        recalibrated to ``pose``."""
        self.policy.reset()
        self._v = self._w = 0.0
        self._touching = False
        if pose is not None:
            self._ensure_odometry().reset(pose)

    def step(self) -> StepResult:
        """One control step (see the class docstring)."""
        if self.hello is None and getattr(self.link, "hello", None):
            self.hello = self.link.hello  # a SerialLink keeps the newest hello it has read
        for frame in self.link.poll():
            if frame.get("t") == "hello":
                self.hello = frame
                self._ray_index = None
            elif frame.get("t") == "state":
                self.state = frame
        if self.state is None:
            acked = self.link.send_command(0.0, 0.0)
            pose = self.odometry.pose if self.odometry else (math.nan,) * 3
            return StepResult(False, None, None, (0.0, 0.0), acked, False, pose)
        odo = self._ensure_odometry()
        x, y, heading = odo.update(int(self.state["enc_l"]), int(self.state["enc_r"]))
        fix = self.position_fix() if self.position_fix is not None else None
        if fix is not None:
            x, y = float(fix[0]), float(fix[1])
            odo.reset((x, y, heading))
        rays = self._rays(self.state["tof"])
        seen = [d for d in rays if d is not None]
        touching = bool(seen) and min(seen) <= self.config.contact_distance
        if self.bump_sensor is not None:
            touching = touching or bool(self.bump_sensor())
        collided = touching and not self._touching
        self._touching = touching
        hold = self.state.get("hold")
        if hold is not None:  # the gripper's own sensor wins over an external one
            carrying = bool(hold)
        else:
            carrying = bool(self.carrying_sensor()) if self.carrying_sensor else False
        food = self.food_sensor() if self.food_sensor else None
        neighbours = patch = None
        if self.client is not None:
            neighbours = self.client.neighbours()
            patch = self.client.patch()
            if patch is not None and not isinstance(patch, PheromonePatch):
                patch = PheromonePatch.from_message(patch)
        obs = self.builder.build(
            pose=(x, y, heading),
            carrying=carrying,
            food=food,
            rays=rays,
            neighbours=neighbours,
            collided=collided,
            v=self._v,
            omega=self._w,
            patch=patch,
        )
        action = np.asarray(self.policy.act(obs), np.int64).reshape(-1)
        p = self.builder.params
        vmax = self.config.max_wheel_speed
        if vmax is None and self.hello is not None and "vmax" in self.hello:
            vmax = float(self.hello["vmax"])
        wheel_base = odo.wheel_base
        (left, right), deposit = action_to_wheels(
            action, p.speed, p.turn_rate, p.sharp_turn, wheel_base, p.dt, vmax
        )
        acked = self.link.send_command(left, right)
        # The speed features are the commanded (v, ω) of the move, as the simulator records them.
        self._v, self._w = (left + right) / 2.0, (right - left) / wheel_base
        grip = self._grip(carrying, food, x, y)
        deposited = False
        if self.client is not None:
            cx = min(max(x, 0.0), p.arena_size)
            cy = min(max(y, 0.0), p.arena_size)
            if deposit and p.deposit_amount > 0:
                self.client.deposit(cx, cy, p.deposit_amount)
                deposited = True
            self.client.telemetry(cx, cy, heading, carrying, self._v, self._w)
        self.steps += 1
        return StepResult(True, obs, action, (left, right), acked, deposited, (x, y, heading), grip)

    def _grip(self, carrying: bool, food: FoodReading | None, x: float, y: float) -> bool | None:
        """The simulator's pick-up and delivery rules, sent to the gripper (see ``auto_grip``)."""
        has_gripper = bool((self.hello or {}).get("grip")) or "hold" in (self.state or {})
        grip_fn = getattr(self.link, "grip", None)
        if not (self.config.auto_grip and has_gripper and grip_fn is not None):
            return None
        p = self.builder.params
        if carrying:
            if math.hypot(x - p.nest[0], y - p.nest[1]) > p.nest_radius:
                return None
            close = False
        elif food is not None and food.count > 0 and food.distance <= p.pickup_radius:
            close = True
        else:
            return None
        grip_fn(close)
        return close

    def run(self, steps: int | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        """Steps every ``dt`` seconds (``steps`` times, or until interrupted)."""
        period = self.builder.params.dt
        next_t = clock()
        done = 0
        while steps is None or done < steps:
            self.step()
            done += 1
            next_t += period
            delay = next_t - clock()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = clock()  # overran: do not try to catch up with a burst of steps
