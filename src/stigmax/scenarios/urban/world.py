"""``urban-v0``'s city block: the static geometry built once, where robots start and where the
traffic stands.

:func:`build_block` lays out buildings, lanes, sidewalk rings, the navigation grid (all-pairs
shortest paths) and the coverage cells; the functions below read a :class:`Block` and a state.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core import navigation
from stigmax.core.arena import Obstacles
from stigmax.scenarios.urban.types import UrbanConfig, UrbanParams, UrbanState

Array = jax.Array


@dataclass(frozen=True, eq=False)
class Block:
    """The static block (numpy; compile-time constants): ``size`` m square, ``rects (B, 4)``
    buildings ``(x0, y0, x1, y1)``, ``lanes (L,)`` street centre lines, ``rings (B, 4)`` the
    pedestrians' sidewalk loops of side ``ring_side``, the navigation grid ``nav`` and its
    ``free_cells``, the coverage grid ``cov_shape`` with its free cells ``cov_free``, and the
    four quarters' target cells ``region_cells (4,)`` and positions ``region_pos (4, 2)``."""

    size: float
    rects: np.ndarray
    lanes: np.ndarray
    rings: np.ndarray
    ring_side: float
    nav: navigation.NavGrid
    free_cells: np.ndarray
    cov_shape: tuple[int, int]
    cov_free: np.ndarray
    region_cells: np.ndarray
    region_pos: np.ndarray


def build_block(cfg: UrbanConfig) -> Block:
    """The block of a config; a ValueError when it has too few free cells for the robots."""
    b, s, w = cfg.blocks, cfg.building_size, cfg.street_width
    size = float(b * s + (b + 1) * w)
    lo = w + np.arange(b) * (s + w)
    rects = np.array([(x, y, x + s, y + s) for y in lo for x in lo], np.float32)
    lanes = (w / 2 + np.arange(b + 1) * (s + w)).astype(np.float32)  # centre lines
    half = cfg.sidewalk_width / 2
    rings = np.concatenate([rects[:, :2] - half, rects[:, 2:] + half], 1)  # (B, 4)
    # Navigation: robots keep their radius plus a margin from buildings and walls.
    cols = max(1, round(size / cfg.nav_cell))
    centre = (np.arange(cols) + 0.5) * (size / cols)
    near_lane = np.min(np.abs(centre[:, None] - lanes[None, :]), 1) < cfg.lane_halfwidth
    on_lane = near_lane[None, :] | near_lane[:, None]  # (rows: y, cols: x)
    nav = navigation.build_nav_grid(
        size, size, cfg.nav_cell, rects, clearance=0.5, cost=np.where(on_lane, cfg.lane_cost, 1.0)
    )
    free_cells = nav.free_cells
    if free_cells.size < cfg.num_agents * (cfg.waypoints_per_robot + 1) // 4 + 1:
        raise ValueError(
            f"urban-v0: only {free_cells.size} free navigation cells for "
            f"'num_agents' = {cfg.num_agents} robots with 'waypoints_per_robot' = "
            f"{cfg.waypoints_per_robot}; use a larger block or fewer robots"
        )
    if free_cells.size < cfg.num_agents:
        raise ValueError(
            f"urban-v0: 'num_agents' = {cfg.num_agents} exceeds the {free_cells.size} "
            "free start cells of the block"
        )
    gx = max(1, round(size / cfg.coverage_cell))
    cc = (np.arange(gx) + 0.5) * (size / gx)
    cxy = np.stack(np.meshgrid(cc, cc), -1).reshape(-1, 2)
    cov_free = (navigation.rect_clearance(cxy, rects) > 0).reshape(gx, gx)
    # The four quarters' targets: the free cell nearest to each quarter's centre.
    quarter = np.array([(1, 1), (3, 1), (1, 3), (3, 3)], np.float32) * size / 4
    centres = nav.centres[free_cells]
    pick = np.argmin(((centres[None] - quarter[:, None]) ** 2).sum(-1), 1)
    return Block(
        size=size,
        rects=rects,
        lanes=lanes,
        rings=rings,
        ring_side=float(s + 2 * half),
        nav=nav,
        free_cells=free_cells,
        cov_shape=(gx, gx),
        cov_free=cov_free,
        region_cells=free_cells[pick].astype(np.int32),
        region_pos=centres[pick].astype(np.float32),
    )


def obstacles(block: Block) -> Obstacles:
    """The buildings as core obstacles (rectangles only)."""
    r = jnp.asarray(block.rects)
    return Obstacles(
        circles=jnp.zeros((0, 3), jnp.float32),
        circle_active=jnp.zeros((0,), bool),
        rects=r,
        rect_active=jnp.ones((r.shape[0],), bool),
    )


def pedestrian_pos(block: Block, state: UrbanState) -> Array:
    """``(P, 2)`` pedestrians on their rings (the middle of a sidewalk)."""
    ring = jnp.asarray(block.rings)[state.ped_ring]  # (P, 4)
    side = block.ring_side
    u = jnp.mod(state.ped_u, 4 * side)
    k = jnp.floor(u / side).astype(jnp.int32)
    t = u - k * side
    x0, y0, x1, y1 = ring[:, 0], ring[:, 1], ring[:, 2], ring[:, 3]
    x = jnp.select([k == 0, k == 1, k == 2], [x0 + t, x1, x1 - t], x0)
    y = jnp.select([k == 0, k == 1, k == 2], [y0, y0 + t, y1], y1 - t)
    return jnp.stack([x, y], -1)


def vehicle_pos(block: Block, state: UrbanState) -> Array:
    """``(V, 2)`` vehicles on their centre lines (horizontal lanes first)."""
    nl = len(block.lanes)
    line = jnp.asarray(block.lanes)[state.veh_lane % nl]
    horizontal = state.veh_lane < nl
    return jnp.where(
        horizontal[:, None],
        jnp.stack([state.veh_s, line], -1),
        jnp.stack([line, state.veh_s], -1),
    )


def cover(block: Block, covered: Array, pos: Array, alive: Array) -> Array:
    """The coverage map ``(Gy, Gx)`` with the free cells under the alive robots marked."""
    gx = block.cov_shape[0]
    cell = block.size / gx
    ix = jnp.clip(jnp.floor(pos[:, 0] / cell).astype(jnp.int32), 0, gx - 1)
    iy = jnp.clip(jnp.floor(pos[:, 1] / cell).astype(jnp.int32), 0, gx - 1)
    # Which cells hold an alive robot, by comparing every robot's cell with every cell: the same
    # map as a scatter-max, which XLA's CPU backend runs element by element under vmap.
    cells = jnp.arange(gx * gx, dtype=jnp.int32).reshape(block.cov_shape)
    flat = iy * gx + ix
    hit = jnp.any((flat[:, None, None] == cells[None]) & alive[:, None, None], axis=0)
    return covered | (hit & jnp.asarray(block.cov_free))


def spawn_robots(
    keys: Array, block: Block, params: UrbanParams, n: int, m: int
) -> tuple[Array, Array, Array, Array]:
    """Robot starts on distinct free cells (jittered), headings, and ``m`` waypoints each: the
    first of 8 random free cells farther than 2 reach radii from the start (else the farthest of
    them), so no waypoint is reached before the robot moves. Returns ``pos (N, 2), heading (N,),
    waypoints (N, M, 2), wp_cell (N, M)``; ``keys`` are four PRNG keys."""
    free = jnp.asarray(block.free_cells)
    centres = jnp.asarray(block.nav.centres)
    start = jax.random.choice(keys[0], free, (n,), replace=False)
    jitter = (jax.random.uniform(keys[1], (n, 2)) - 0.5) * 0.3 * block.nav.cell
    pos = centres[start] + jitter
    heading = jax.random.uniform(keys[2], (n,), minval=-jnp.pi, maxval=jnp.pi)
    cand = jax.random.choice(keys[3], free, (n, m, 8))
    gap = jnp.sqrt(jnp.sum((centres[cand] - pos[:, None, None, :]) ** 2, -1))
    far = gap > 2.0 * params.reach_radius
    pick = jnp.where(jnp.any(far, -1), jnp.argmax(far, -1), jnp.argmax(gap, -1))
    wp_cell = jnp.take_along_axis(cand, pick[..., None], -1)[..., 0]
    return pos, heading, centres[wp_cell], wp_cell
