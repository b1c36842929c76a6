"""What a frame shows, in numpy: the contract between scenarios and renderers.

A scenario's ``render_scene(state, params)`` fills a :class:`Scene` from one unbatched state; the frame
renderer, the video writer and the live viewer only ever read scenes, so every scenario renders the same
way and renderers never import scenario code.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as _field

import numpy as np


@dataclass
class Scene:
    """One moment of a 2-D scenario in world coordinates (metres, origin bottom-left, y up)."""

    width: float  # arena extent along x
    height: float  # arena extent along y
    agent_pos: np.ndarray  # (N, 2)
    agent_heading: np.ndarray  # (N,) radians, 0 = +x, counter-clockwise
    agent_radius: float
    agent_alive: np.ndarray  # (N,) bool; dead agents are drawn greyed out or not at all
    agent_load: np.ndarray  # (N,) bool, e.g. carrying food
    field: np.ndarray | None = None  # (C, H, W) field over the whole arena, row 0 at y = 0
    circles: np.ndarray = _field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) x, y, r
    rects: np.ndarray = _field(default_factory=lambda: np.zeros((0, 4)))  # (K, 4) x0, y0, x1, y1
    links: np.ndarray = _field(default_factory=lambda: np.zeros((0, 4)))  # (L, 4) x0, y0, x1, y1
    nest: tuple[float, float, float] | None = None  # x, y, radius
    items: np.ndarray = _field(
        default_factory=lambda: np.zeros((0, 2))
    )  # (F, 2) items on the ground
    title: str = ""
    lines: list[str] = _field(default_factory=list)  # short text lines (metrics) for the overlay
