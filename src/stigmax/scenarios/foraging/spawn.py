"""``foraging-v0``'s episode layout: food clusters, obstacles, agents around the nest, and which
agents are lost when. Pure functions of keys and params, called by the env's reset."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.core import arena, roster
from stigmax.scenarios.foraging.types import ON_GROUND, UNUSED, ForagingConfig, ForagingParams

Array = jax.Array


def _source_margin(params: ForagingParams) -> Array:
    """Room kept around a cluster centre: its radius and 0.3 m."""
    return params.source_radius + 0.3


def spawn_food(
    key_sources: Array, key_items: Array, nest: Array, params: ForagingParams, c: ForagingConfig
) -> tuple[Array, Array, Array]:
    """``(sources (S, 2), items (F, 2), status (F,))``: cluster centres at least
    ``food_min_distance`` from the nest and inside the walls, items spread uniformly over a disc of
    ``source_radius`` around them; the clusters beyond ``num_active_sources`` are ``UNUSED``."""
    size, f = c.arena_size, c.num_food_sources * c.items_per_source
    margin = _source_margin(params)
    src_keep = jnp.array([[nest[0], nest[1], params.food_min_distance]], jnp.float32)
    src_region = jnp.array([margin, margin, size - margin, size - margin], jnp.float32)
    no_obstacles = arena.Obstacles.empty(c.max_circle_obstacles, c.max_rect_obstacles)
    sources, _ = arena.spawn_discs(
        key_sources,
        c.num_food_sources,
        0.0,
        src_region,
        no_obstacles,
        size,
        size,
        keep_out=src_keep,
        tries=32,
    )
    r = params.source_radius * jnp.sqrt(jax.random.uniform(key_items, (f,)))
    theta = jax.random.uniform(jax.random.fold_in(key_items, 1), (f,), maxval=2 * jnp.pi)
    owner = jnp.arange(f) // c.items_per_source
    items = sources[owner] + jnp.stack([r * jnp.cos(theta), r * jnp.sin(theta)], -1)
    items = jnp.clip(items, 0.3, size - 0.3)
    status = jnp.where(owner < params.num_active_sources, ON_GROUND, UNUSED).astype(jnp.int32)
    return sources, items.astype(jnp.float32), status


def spawn_obstacles(
    key_circles: Array,
    key_rects: Array,
    nest: Array,
    sources: Array,
    params: ForagingParams,
    c: ForagingConfig,
) -> arena.Obstacles:
    """Random obstacles clear of the nest (with ``nest_clearance`` to leave it) and the clusters."""
    size = c.arena_size
    keep = jnp.concatenate(
        [
            jnp.array(
                [[nest[0], nest[1], params.nest_radius + params.nest_clearance]], jnp.float32
            ),
            jnp.concatenate(
                [sources, jnp.full((c.num_food_sources, 1), _source_margin(params))], axis=1
            ),
        ]
    )
    return arena.random_obstacles(
        key_circles,
        jax.random.fold_in(key_circles, 1),
        key_rects,
        c.max_circle_obstacles,
        c.max_rect_obstacles,
        params,
        jnp.array([0.0, 0.0, size, size], jnp.float32),
        size,
        keep,
    )


def spawn_agents(
    key_pos: Array,
    key_heading: Array,
    nest: Array,
    obstacles: arena.Obstacles,
    params: ForagingParams,
    c: ForagingConfig,
) -> tuple[Array, Array]:
    """``(pos (N, 2), heading (N,))``: clear of each other around the nest, in a square that grows
    with √N so large swarms fit; headings uniform."""
    n, size = c.num_agents, c.arena_size
    half = params.nest_radius + 0.35 * jnp.sqrt(float(n)) * c.agent_radius / 0.2
    region = jnp.clip(
        jnp.array([nest[0] - half, nest[1] - half, nest[0] + half, nest[1] + half]),
        c.agent_radius,
        size - c.agent_radius,
    )
    pos, _ = arena.spawn_discs(key_pos, n, c.agent_radius, region, obstacles, size, size, gap=0.02)
    heading = jax.random.uniform(key_heading, (n,), minval=-jnp.pi, maxval=jnp.pi)
    return pos, heading.astype(jnp.float32)


def draw_roster(
    key_loss: Array, key_time: Array, params: ForagingParams, n: int
) -> tuple[Array, Array]:
    """``(active (N,), fail_time (N,))``: the first ``num_active_agents`` slots play (0 = all);
    exactly ``round(agent_loss · n_active)`` of them, chosen at random, are lost at uniformly random
    steps (``fail_time``; int32 max = never)."""
    n_active = jnp.where(params.num_active_agents > 0, params.num_active_agents, n)
    return roster.draw_roster(key_loss, key_time, n_active, params.agent_loss, params.max_steps, n)
