"""``search-track-v0``'s episode tallies and the ``info["metrics"]`` computed from them."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.search_track.knowledge import stamp_time
from stigmax.scenarios.search_track.types import SearchTrackState

Array = jax.Array


def accumulate(
    state: SearchTrackState,
    reward: Array,
    r_base: Array,
    r_drone: Array,
    shaping: Array,
    alive: Array,
    stats: dict[str, Array],
) -> dict[str, Array]:
    """The episode counters of ``state`` after one step (``alive``: who was alive during it)."""
    alive_f = alive.astype(jnp.float32)
    drone_mean = jnp.sum(r_drone * alive_f) / jnp.maximum(jnp.sum(alive_f), 1.0)
    return {
        "reward_sum": state.reward_sum + reward,
        "spf_sum": state.spf_sum + shaping,
        "base_reward_sum": state.base_reward_sum + r_base,
        "drone_reward_sum": state.drone_reward_sum + drone_mean,
        **{k: getattr(state, k) + stats[k] for k in stats},
    }


def metrics(state: SearchTrackState) -> dict[str, Array]:
    """The episode so far, scalars (the metric list of ``docs/scenarios/search_track.md``)."""
    steps = jnp.maximum(state.time, 1).astype(jnp.float32)
    active = state.active.astype(jnp.float32)
    n_active = jnp.maximum(jnp.sum(active), 1.0)
    f32 = jnp.float32
    base_known = jnp.mean((stamp_time(state.stamps[-1]) >= 0).astype(f32))
    return {
        "base_reward": state.base_reward_sum / steps,
        "drone_reward": state.drone_reward_sum / steps,
        "spf_reward": jnp.sum(state.spf_sum * active) / n_active,
        "cumulative_reward": jnp.sum(state.reward_sum * active) / n_active,
        "detections": state.detections.astype(f32),
        "base_updates": state.base_updates.astype(f32),
        "relay_chains": state.relay_chains.astype(f32),
        "relay_fraction": state.relay_chains / jnp.maximum(state.base_updates, 1).astype(f32),
        "base_known_targets": base_known,
        "coverage": jnp.mean(state.visited.astype(f32)),
        "messages": state.messages.astype(f32),
        "bytes": state.bytes.astype(f32),
        "alive_agents": jnp.sum(state.alive).astype(f32),
        "episode_length": state.time.astype(f32),
    }
