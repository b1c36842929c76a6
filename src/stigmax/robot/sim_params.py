"""The simulator's constants a robot must share with the policy, in the robot's metres.

:class:`SimParams` is ``foraging-v0``'s geometry, motion and pheromone constants plus the control
period ``dt``; :meth:`SimParams.scaled` shrinks the arena (every feature is a ratio of lengths) and
:meth:`SimParams.mission_config` gives the matching Mission Control settings. numpy-free; only
:meth:`SimParams.from_env` touches a (JAX) env, which it is handed.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

__all__ = ["SimParams"]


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
