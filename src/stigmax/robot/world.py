"""The physical world behind simulated robots: food items, the nest and obstacles, shared by all.

:class:`FoodWorld` is every simulated MCU's gripper and every simulated camera of a swarm, so each
item is taken once and each delivery counted once (thread-safe); :class:`Layout` is an arena in the
robots' metres, :meth:`Layout.from_env` a ``foraging-v0`` reset's layout scaled (needs JAX),
:meth:`Layout.load` one from a JSON/YAML file (no JAX: the robot install). See ``docs/robot.md``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stigmax.robot.runtime import FoodReading

__all__ = ["FoodWorld", "Layout"]


@dataclasses.dataclass(frozen=True)
class Layout:
    """A foraging arena in the robots' metres.

    Attributes:
        arena_size: side of the square arena.
        nest: nest centre.
        nest_radius: nest radius.
        items: ``(F, 2)`` item positions on the ground at the start.
        circles: ``(cx, cy, radius)`` circular obstacles.
        rects: ``(x_min, y_min, x_max, y_max)`` rectangular obstacles.
    """

    arena_size: float
    nest: tuple[float, float]
    nest_radius: float
    items: np.ndarray
    circles: tuple[tuple[float, float, float], ...] = ()
    rects: tuple[tuple[float, float, float, float], ...] = ()

    @classmethod
    def from_env(cls, env: Any, seed: int = 0, scale: float = 1.0, params: Any = None) -> Layout:
        """The layout of ``env.reset(PRNGKey(seed))`` (a ``foraging-v0`` env), lengths × ``scale``.

        Imports JAX (the simulator); a robot that runs a real arena never calls it.
        """
        import jax

        from stigmax.scenarios.foraging import ON_GROUND

        unwrapped = getattr(env, "unwrapped", env)
        p = unwrapped.default_params if params is None else params
        _, state = unwrapped.reset_env(jax.random.PRNGKey(seed), p)
        status = np.asarray(state.item_status)
        items = np.asarray(state.items, np.float64)[status == ON_GROUND] * scale
        obstacles = state.obstacles
        circles_np = np.asarray(obstacles.circles, np.float64)[np.asarray(obstacles.circle_active)]
        rects_np = np.asarray(obstacles.rects, np.float64)[np.asarray(obstacles.rect_active)]
        circles = tuple((c[0] * scale, c[1] * scale, c[2] * scale) for c in circles_np.tolist())
        rects = tuple(
            (r[0] * scale, r[1] * scale, r[2] * scale, r[3] * scale) for r in rects_np.tolist()
        )
        size = float(unwrapped.config.arena_size) * scale
        return cls(
            arena_size=size,
            nest=(size / 2.0, size / 2.0),
            nest_radius=float(p.nest_radius) * scale,
            items=items,
            circles=circles,
            rects=rects,
        )

    def to_dict(self) -> dict[str, Any]:
        """The layout as plain JSON values (what :meth:`load` reads back)."""
        return {
            "arena_size": self.arena_size,
            "nest": list(self.nest),
            "nest_radius": self.nest_radius,
            "items": np.asarray(self.items, np.float64).reshape(-1, 2).tolist(),
            "circles": [list(c) for c in self.circles],
            "rects": [list(r) for r in self.rects],
        }

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "layout") -> Layout:
        """A layout from :meth:`to_dict`'s keys (``circles``, ``rects`` optional), validated:
        errors name the key, the value and what is allowed."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where}: expected a mapping, got {type(data).__name__}")
        keys = {"arena_size", "nest", "nest_radius", "items", "circles", "rects"}
        unknown = sorted(str(k) for k in data if k not in keys)
        if unknown:
            raise ValueError(f"{where}: unknown key {unknown[0]!r}; allowed: {sorted(keys)}")
        for key in ("arena_size", "nest", "nest_radius", "items"):
            if key not in data:
                raise ValueError(f"{where}: {key} is missing")
        size = data["arena_size"]
        if not (_finite(size) and size > 0):
            raise ValueError(f"{where}: arena_size = {size!r}; allowed: a number > 0 (m)")

        def rows(key: str, width: int, what: str) -> list[tuple[float, ...]]:
            value = data.get(key, [])
            try:
                arr = np.asarray(value, np.float64).reshape(-1, width)
            except (TypeError, ValueError):
                raise ValueError(f"{where}: {key} must be a list of {what}") from None
            ok = isinstance(value, list) and all(
                isinstance(r, list) and len(r) == width and all(_finite(v) for v in r)
                for r in value
            )
            if not ok:
                raise ValueError(f"{where}: {key} must be a list of {what} (finite numbers, m)")
            return [tuple(r) for r in arr.tolist()]

        nest = data["nest"]
        if not (isinstance(nest, list) and len(nest) == 2 and all(_finite(v) for v in nest)):
            raise ValueError(f"{where}: nest = {nest!r}; allowed: [x, y] in m")
        radius = data["nest_radius"]
        if not (_finite(radius) and radius >= 0):
            raise ValueError(f"{where}: nest_radius = {radius!r}; allowed: a number >= 0 (m)")
        items = np.array(rows("items", 2, "[x, y] positions"), np.float64).reshape(-1, 2)
        outside = (items < 0) | (items > size)
        if outside.any():
            i = int(np.argmax(outside.any(axis=1)))
            raise ValueError(
                f"{where}: items[{i}] = {items[i].tolist()} is outside the arena [0, {size}] m"
            )
        return cls(
            arena_size=float(size),
            nest=(float(nest[0]), float(nest[1])),
            nest_radius=float(radius),
            items=items,
            circles=tuple(rows("circles", 3, "[cx, cy, radius] circles")),  # type: ignore[arg-type]
            rects=tuple(rows("rects", 4, "[x_min, y_min, x_max, y_max] rectangles")),  # type: ignore[arg-type]
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Layout:
        """Reads a layout file: JSON (``.json``) or YAML, with :meth:`to_dict`'s keys."""
        from stigmax.mission.config import read_yaml_or_json

        p = Path(path)
        data = read_yaml_or_json(p, "layout file", quote_error=True)
        return cls.from_mapping(data, f"layout file {p}")


def _finite(value: object) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)


class FoodWorld:
    """Items on the ground, carried or delivered; the shared truth of a simulated swarm.

    Implements the :class:`~stigmax.robot.esp32_sim.Gripper` protocol (:meth:`grab`,
    :meth:`release`) for the simulated MCUs.

    Args:
        items: ``(F, 2)`` item positions, m.
        nest: nest centre, m.
        nest_radius: m; releasing within it delivers.
        pickup_radius: reach of the gripper, m.
        sense_radius: range of the camera, m.
    """

    def __init__(
        self,
        items: Sequence[Sequence[float]] | np.ndarray,
        nest: tuple[float, float],
        nest_radius: float,
        pickup_radius: float,
        sense_radius: float,
    ) -> None:
        pts = np.asarray(items, np.float64)
        if pts.size == 0:
            pts = pts.reshape(0, 2)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(
                "FoodWorld items must be an (F, 2) array of (x, y) positions in m, got shape "
                f"{pts.shape}"
            )
        if not np.all(np.isfinite(pts)):
            raise ValueError("FoodWorld items must be finite (x, y) positions in m")
        if len(nest) != 2 or not all(_finite(v) for v in nest):
            raise ValueError(f"FoodWorld nest must be a finite (x, y) in m, got {nest!r}")
        for name, value in (
            ("nest_radius", nest_radius),
            ("pickup_radius", pickup_radius),
            ("sense_radius", sense_radius),
        ):
            if not (_finite(value) and value >= 0):
                raise ValueError(f"FoodWorld {name} must be a finite number >= 0 m, got {value!r}")
        self._items = pts.copy()
        self._total = len(pts)
        self._on_ground = np.ones(len(pts), bool)
        self.nest = (float(nest[0]), float(nest[1]))
        self.nest_radius = float(nest_radius)
        self.pickup_radius = float(pickup_radius)
        self.sense_radius = float(sense_radius)
        self._lock = threading.Lock()
        self.delivered = 0
        """Items released inside the nest so far."""
        self.pickups = 0
        """Successful grabs so far."""
        self.events: list[tuple[str, float, float]] = []
        """``(kind, x, y)`` of every pickup, drop and delivery, in order."""

    @classmethod
    def from_layout(cls, layout: Layout, pickup_radius: float, sense_radius: float) -> FoodWorld:
        """A world with the items of ``layout``."""
        return cls(layout.items, layout.nest, layout.nest_radius, pickup_radius, sense_radius)

    @property
    def total(self) -> int:
        """Items in the world (on the ground, carried or delivered); a drop is not a new item."""
        return self._total

    @property
    def on_ground(self) -> int:
        """Items on the ground now."""
        with self._lock:
            return int(self._on_ground.sum())

    def items_on_ground(self) -> np.ndarray:
        """``(K, 2)`` positions of the items on the ground (a copy)."""
        with self._lock:
            return self._items[self._on_ground].copy()

    # ----------------------------------------------------------------------- the gripper
    def grab(self, x: float, y: float) -> bool:
        """Takes the nearest item on the ground within ``pickup_radius`` of ``(x, y)``."""
        with self._lock:
            if not self._on_ground.any():
                return False
            d2 = np.where(self._on_ground, np.sum((self._items - (x, y)) ** 2, axis=1), np.inf)
            i = int(np.argmin(d2))
            if d2[i] > self.pickup_radius**2:
                return False
            self._on_ground[i] = False
            self.pickups += 1
            self.events.append(("pickup", float(x), float(y)))
            return True

    def release(self, x: float, y: float) -> None:
        """Lets go of a carried item: delivered inside the nest, dropped at ``(x, y)`` elsewhere."""
        with self._lock:
            if math.hypot(x - self.nest[0], y - self.nest[1]) <= self.nest_radius:
                self.delivered += 1
                self.events.append(("delivery", float(x), float(y)))
                return
            self._items = np.concatenate([self._items, [[float(x), float(y)]]])
            self._on_ground = np.concatenate([self._on_ground, [True]])
            self.events.append(("drop", float(x), float(y)))

    # ----------------------------------------------------------------------- the camera
    def reading(self, x: float, y: float, heading: float) -> FoodReading | None:
        """What a food camera at pose ``(x, y, heading)`` reports: the nearest item on the ground
        within ``sense_radius`` (bearing relative to the heading, positive = left) and how many
        it sees; None when it sees none."""
        with self._lock:
            pts = self._items[self._on_ground]
        if not len(pts):
            return None
        d = np.hypot(pts[:, 0] - x, pts[:, 1] - y)
        seen = d <= self.sense_radius
        count = int(seen.sum())
        if not count:
            return None
        i = int(np.argmin(d))
        bearing = math.atan2(pts[i, 1] - y, pts[i, 0] - x) - heading
        bearing = (bearing + math.pi) % (2.0 * math.pi) - math.pi
        return FoodReading(bearing=bearing, distance=float(d[i]), count=count)

    def camera(
        self, pose: Callable[[], tuple[float, float, float]]
    ) -> Callable[[], FoodReading | None]:
        """A food sensor for :class:`~stigmax.robot.runtime.RobotRuntime` reading this world from
        the robot's *true* pose (``pose()``, e.g. a simulated MCU's), as a camera would."""
        return lambda: self.reading(*pose())
