"""``flocking-v0``'s episode layout: the leader, obstacles and their drift directions, the followers
around the leader, and which followers play and are lost when. Pure functions of keys and params,
called by the env's reset."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from stigmax.core import arena, roster
from stigmax.scenarios.flocking.types import FlockingConfig, FlockingParams

Array = jax.Array


def spawn_leader(key: Array, params: FlockingParams, n: int, size: float) -> tuple[Array, Array]:
    """``(leader_pos (2,), half)``: the leader uniform in the central square of side
    ``leader_spawn_frac · size``; ``half`` the half-side of the followers' start square around it,
    widened with √N so that random placement succeeds (about 30 % of it covered)."""
    centre_half = 0.5 * params.leader_spawn_frac * size
    leader_pos = size / 2 + jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0) * centre_half
    pitch = 2.0 * params.drone_radius + params.spawn_gap
    half = jnp.maximum(params.spawn_half_width, 0.5 * pitch * math.sqrt(n * math.pi / 1.2))
    return leader_pos.astype(jnp.float32), half


def spawn_obstacles(
    keys: tuple[Array, Array, Array, Array, Array],
    leader_pos: Array,
    half: Array,
    params: FlockingParams,
    c: FlockingConfig,
) -> tuple[arena.Obstacles, Array, Array]:
    """``(obstacles, circle_dir (Mc, 2), rect_dir (Mr, 2))``: random obstacles clear of the start
    square by ``start_clearance``, each with a uniform unit drift direction."""
    k_circ, k_circ_r, k_rect, k_dir_c, k_dir_r = keys
    size = c.arena_size
    keep = jnp.concatenate([leader_pos, (half * math.sqrt(2.0) + params.start_clearance)[None]])[
        None
    ]
    obstacles = arena.random_obstacles(
        k_circ,
        k_circ_r,
        k_rect,
        c.max_circle_obstacles,
        c.max_rect_obstacles,
        params,
        jnp.array([0.0, 0.0, size, size], jnp.float32),
        size,
        keep,
    )
    angle_c = jax.random.uniform(k_dir_c, (c.max_circle_obstacles,), maxval=2 * jnp.pi)
    angle_r = jax.random.uniform(k_dir_r, (c.max_rect_obstacles,), maxval=2 * jnp.pi)
    circle_dir = jnp.stack([jnp.cos(angle_c), jnp.sin(angle_c)], -1).astype(jnp.float32)
    rect_dir = jnp.stack([jnp.cos(angle_r), jnp.sin(angle_r)], -1).astype(jnp.float32)
    return obstacles, circle_dir, rect_dir


def spawn_followers(
    key: Array,
    leader_pos: Array,
    half: Array,
    obstacles: arena.Obstacles,
    params: FlockingParams,
    n: int,
    size: float,
) -> Array:
    """``(N, 2)`` follower positions in the start square, clear of each other by ``spawn_gap``,
    of the obstacles and of the leader."""
    r = params.drone_radius
    region = jnp.clip(jnp.concatenate([leader_pos - half, leader_pos + half]), r, size - r).astype(
        jnp.float32
    )
    pos, _ = arena.spawn_discs(
        key,
        n,
        r,
        region,
        obstacles,
        size,
        size,
        gap=params.spawn_gap,
        keep_out=jnp.concatenate([leader_pos, jnp.reshape(r, (1,))])[None],
    )
    return pos


def draw_roster(
    key_count: Array, key_loss: Array, key_time: Array, params: FlockingParams, n: int
) -> tuple[Array, Array]:
    """``(active (N,), fail_time (N,))``: ``num_active_agents`` (0 = all, or drawn uniformly in
    [``min_active_agents``, ``max_active_agents``] when the minimum is set) slots play; exactly
    ``round(agent_loss · n_active)`` of them are lost at uniformly random steps (int32 max = never)."""
    hi = jnp.where(params.max_active_agents > 0, params.max_active_agents, n)
    lo = jnp.clip(params.min_active_agents, 1, hi)
    drawn = jnp.where(
        params.min_active_agents > 0, jax.random.randint(key_count, (), lo, hi + 1), n
    )
    n_active = jnp.where(params.num_active_agents > 0, params.num_active_agents, drawn)
    return roster.draw_roster(key_loss, key_time, n_active, params.agent_loss, params.max_steps, n)
