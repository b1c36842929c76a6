"""``urban-v0``'s routes: geodesic lengths and directions to waypoints and to the coarse options."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.core import navigation
from stigmax.scenarios.urban.types import NUM_REGIONS, UrbanParams, UrbanState
from stigmax.scenarios.urban.world import Block

Array = jax.Array


def geodesic(block: Block, pos: Array, goals: Array, cells: Array) -> tuple[Array, Array]:
    """Lengths ``(N, K)`` and directions ``(N, K, 2)`` from each robot to ``K`` goals each."""
    n, k = goals.shape[:2]
    dist = jnp.asarray(block.nav.dist)
    length, direction = navigation.geodesic(
        block.nav,
        dist,
        jnp.repeat(pos, k, axis=0),
        goals.reshape(n * k, 2),
        cells.reshape(n * k),
    )
    return length.reshape(n, k), direction.reshape(n, k, 2)


def option_targets(block: Block, state: UrbanState) -> tuple[Array, Array, Array]:
    """The coarse options' geodesics: ``(length (N, K'), direction (N, K', 2), valid (N, K'))``
    for the ``K' = M + 4`` options with a target (the k-th nearest remaining waypoint, then
    the four quarters)."""
    n, m = state.reached.shape
    wp_len, wp_dir = geodesic(block, state.pos, state.waypoints, state.wp_cell)
    masked = jnp.where(state.reached, jnp.inf, wp_len)
    order = jnp.argsort(masked, axis=1)  # remaining first, nearest first
    left = jnp.sum(~state.reached, axis=1)  # (N,)
    rank = jnp.minimum(jnp.arange(m)[None, :], jnp.maximum(left - 1, 0)[:, None])
    idx = jnp.take_along_axis(order, rank, axis=1)  # (N, M)
    r_len = jnp.take_along_axis(wp_len, idx, axis=1)
    r_dir = jnp.take_along_axis(wp_dir, idx[..., None], axis=1)
    r_valid = jnp.broadcast_to((left > 0)[:, None], (n, m))
    reg_goal = jnp.broadcast_to(jnp.asarray(block.region_pos)[None], (n, NUM_REGIONS, 2))
    reg_cell = jnp.broadcast_to(jnp.asarray(block.region_cells)[None], (n, NUM_REGIONS))
    g_len, g_dir = geodesic(block, state.pos, reg_goal, reg_cell)
    length = jnp.concatenate([r_len, g_len], 1)
    direction = jnp.concatenate([r_dir, g_dir], 1)
    valid = jnp.concatenate([r_valid, jnp.ones((n, NUM_REGIONS), bool)], 1)
    return length, direction, valid


def nearest_remaining(block: Block, state: UrbanState) -> tuple[Array, Array]:
    """Geodesic length to the nearest remaining waypoint ``(N,)`` (0 when none) and its index."""
    wp_len, _ = geodesic(block, state.pos, state.waypoints, state.wp_cell)
    masked = jnp.where(state.reached, jnp.inf, wp_len)
    idx = jnp.argmin(masked, axis=1)
    length = jnp.where(jnp.any(~state.reached, 1), jnp.min(masked, 1), 0.0)
    return length, idx


def length_to(block: Block, state: UrbanState, idx: Array) -> Array:
    """Geodesic length from each robot to its waypoint ``idx (N,)``."""
    goal = jnp.take_along_axis(state.waypoints, idx[:, None, None], 1)  # (N, 1, 2)
    cell = jnp.take_along_axis(state.wp_cell, idx[:, None], 1)
    return geodesic(block, state.pos, goal, cell)[0][:, 0]


def waypoint_progress(
    block: Block, before: UrbanState, after: UrbanState, params: UrbanParams
) -> tuple[Array, Array, Array]:
    """Waypoints reached after a step ``(N, M)``, how many were new ``(N,)`` and the progress
    along the geodesic towards the one that was nearest before it, over ``v_max · dt``, in
    [−1.5, 1.5] ``(N,)``."""
    before_len, target = nearest_remaining(block, before)
    had_left = jnp.any(~before.reached, 1)
    after_len = length_to(block, after, target)
    dist_wp = jnp.sqrt(jnp.sum((after.pos[:, None] - before.waypoints) ** 2, -1))
    reached = before.reached | ((dist_wp <= params.reach_radius) & before.alive[:, None])
    newly = jnp.sum(reached & ~before.reached, 1).astype(jnp.float32)
    progress = jnp.where(had_left, (before_len - after_len) / (params.v_max * params.dt), 0.0)
    return reached, newly, jnp.clip(progress, -1.5, 1.5)
