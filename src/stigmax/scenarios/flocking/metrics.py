"""``flocking-v0``'s episode statistics: the per-step flocking measures the state accumulates, and the
episode-so-far scalars of ``info["metrics"]``. Pure functions on arrays."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from stigmax.scenarios.flocking.geometry import unit
from stigmax.scenarios.flocking.types import REWARD_TERMS, FlockingState

Array = jax.Array


class StepStats(NamedTuple):
    """Scalars of one step, summed over the episode in the state."""

    order: Array  # |mean unit velocity| of the alive followers
    cohesion: Array  # mean distance to their centroid
    leader_error: Array  # centroid to leader distance
    fragments: Array  # connected components of the r_out graph (alive followers and the leader)


def step_stats(
    pos: Array, vel: Array, leader_pos: Array, alive: Array, node_alive: Array, sizes: Array
) -> StepStats:
    """The flocking measures of the followers at ``pos`` / ``vel`` (``sizes``: swarm sizes)."""
    alive_f = alive.astype(jnp.float32)
    n_alive = jnp.sum(alive_f)
    denom = jnp.maximum(n_alive, 1.0)
    # Relative to the leader: sums of arena-scale coordinates would round differently in batched
    # and single programs by an ulp of the coordinates, a large relative error on a small distance.
    rel = (pos - leader_pos[None]) * alive_f[:, None]
    centroid = jnp.sum(rel, 0) / denom  # relative to the leader
    order = jnp.sqrt(jnp.sum(jnp.sum(unit(vel) * alive_f[:, None], 0) ** 2)) / denom
    cohesion = jnp.sum(jnp.sqrt(jnp.sum((rel - centroid) ** 2, -1)) * alive_f) / denom
    leader_error = jnp.where(n_alive > 0, jnp.sqrt(jnp.sum(centroid**2)), 0.0)
    fragments = jnp.sum(jnp.where(node_alive, 1.0 / jnp.maximum(sizes, 1.0), 0.0))
    return StepStats(order, cohesion, leader_error, fragments)


def episode_metrics(state: FlockingState) -> dict[str, Array]:
    """``info["metrics"]``: episode-so-far scalars, and ``reward_<term>`` per-follower means."""
    steps = jnp.maximum(state.time, 1).astype(jnp.float32)
    active = state.active.astype(jnp.float32)
    n_active = jnp.maximum(jnp.sum(active), 1.0)
    per_term = jnp.sum(state.term_sums * active[:, None], axis=0) / n_active
    out = {
        "cumulative_reward": jnp.sum(state.reward_sum * active) / n_active,
        "episode_length": state.time.astype(jnp.float32),
        "collisions": state.collisions.astype(jnp.float32),
        "order": state.order_sum / steps,
        "cohesion": state.cohesion_sum / steps,
        "min_separation": state.min_separation,
        "leader_error": state.leader_error_sum / steps,
        "fragmentation": state.fragmentation_sum / steps,
        "active_agents": jnp.sum(active),
        "alive_agents": jnp.sum(state.alive).astype(jnp.float32),
        "waypoints_reached": state.waypoints_reached.astype(jnp.float32),
    }
    for i, name in enumerate(REWARD_TERMS):
        out[f"reward_{name}"] = per_term[i]
    return out
