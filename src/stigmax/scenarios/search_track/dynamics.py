"""How ``search-track-v0``'s world moves: drone moves, the targets' lazy random walk, spawning."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.search_track.knowledge import cell_grid
from stigmax.scenarios.search_track.types import MOVES, TARGET_MOVES, SearchTrackParams

Array = jax.Array


def move_drones(
    pos: Array, heading: Array, actions: Array, alive: Array, num_moves: int, g: int
) -> tuple[Array, Array]:
    """Alive drones move one cell (clipped at the edges): new cells ``(N, 2)`` and headings."""
    n = pos.shape[0]
    act = jnp.clip(jnp.asarray(actions, jnp.int32).reshape(n), 0, num_moves - 1)
    step = jnp.asarray(MOVES)[act] * alive[:, None]
    new_pos = jnp.clip(pos + step, 0, g - 1)
    moved = jnp.any(step != 0, axis=1)
    new_heading = jnp.where(moved, jnp.arctan2(step[:, 1], step[:, 0]).astype(jnp.float32), heading)
    return new_pos, new_heading


def move_targets(
    k_move: Array, k_dir: Array, targets: Array, move_prob: Array | float, g: int
) -> Array:
    """Each target moves with probability ``move_prob`` to a uniform 4-neighbour, clipped."""
    t = targets.shape[0]
    go = jax.random.uniform(k_move, (t,)) < move_prob
    dirs = jnp.asarray(TARGET_MOVES)[jax.random.randint(k_dir, (t,), 0, 4)]
    return jnp.clip(targets + dirs * go[:, None], 0, g - 1)


def sample_cells(key: Array, mask: Array, num: int) -> Array:
    """``num`` cells ``(num, 2)`` int32 ``(x, y)`` drawn uniformly (with replacement) where ``mask``."""
    w = mask.shape[1]
    logits = jnp.where(mask.reshape(-1), 0.0, -jnp.inf)
    flat = jax.random.categorical(key, logits, shape=(num,))
    return jnp.stack([flat % w, flat // w], axis=-1).astype(jnp.int32)


def spawn(
    k_pos: Array, k_tgt: Array, params: SearchTrackParams, base: Array, n: int, t: int, g: int
) -> tuple[Array, Array]:
    """Drone cells ``(N, 2)`` within ``spawn_radius`` (Chebyshev) of the base and target cells
    ``(T, 2)`` at least ``target_min_distance`` from it."""
    ys, xs = cell_grid(g, g)
    bx, by = float(base[0]), float(base[1])
    cheb = jnp.maximum(jnp.abs(xs - bx), jnp.abs(ys - by))
    pos = sample_cells(k_pos, cheb <= params.spawn_radius, n)
    far = (xs - bx) ** 2 + (ys - by) ** 2 >= jnp.asarray(params.target_min_distance) ** 2
    return pos, sample_cells(k_tgt, far, t)


def losses(k_loss: Array, k_fail: Array, params: SearchTrackParams, n: int) -> tuple[Array, Array]:
    """The active slots ``(N,)`` and each drone's loss step ``(N,)`` int32 (int32 max: never)."""
    n_active = jnp.where(params.num_active_agents > 0, params.num_active_agents, n)
    active = jnp.arange(n) < n_active
    score = jnp.where(active, jax.random.uniform(k_loss, (n,)), 2.0)
    rank = jnp.argsort(jnp.argsort(score))
    n_lost = jnp.round(params.agent_loss * n_active).astype(jnp.int32)
    when = jax.random.randint(k_fail, (n,), 1, jnp.maximum(params.max_steps, 2))
    fail_time = jnp.where(rank < n_lost, when, jnp.iinfo(jnp.int32).max).astype(jnp.int32)
    return active, fail_time
