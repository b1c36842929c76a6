"""``search-track-v0``'s reward: eq. 1 at the base and on each drone's knowledge, SPF shaping."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.search_track.knowledge import stamp_time
from stigmax.scenarios.search_track.types import SearchTrackParams

Array = jax.Array


def eq1_reward(stamps: Array, time: Array, tau: Array | float) -> Array:
    """Eq. 1: mean over targets of ``exp(−(t − t_k) / τ)``, 0 for never-detected targets.

    Args:
        stamps: ``(..., T)`` packed stamps.
        time: current step.
        tau: time constant, steps.

    Returns:
        ``(...)`` float32.
    """
    t_k = stamp_time(stamps)
    age = (jnp.asarray(time, jnp.float32) - t_k.astype(jnp.float32)) / tau
    return jnp.mean(jnp.where(t_k >= 0, jnp.exp(-age), 0.0), axis=-1).astype(jnp.float32)


def spf_shaping(phi: Array, old_pos: Array, new_pos: Array, alive: Array) -> Array:
    """``(N,)`` drop of the observed potential ``phi (N, H, W)`` along each alive drone's move."""
    idx = jnp.arange(phi.shape[0])
    shaping = phi[idx, old_pos[:, 1], old_pos[:, 0]] - phi[idx, new_pos[:, 1], new_pos[:, 0]]
    return jnp.where(alive, shaping, 0.0)


def total_reward(
    r_base: Array,
    r_drone: Array,
    shaping: Array,
    alive: Array,
    params: SearchTrackParams,
    shaped: bool,
) -> tuple[Array, dict[str, Array]]:
    """The reward ``(N,)`` of the weighted terms and the unweighted ``reward_terms`` (``(N,)``
    each); ``shaped`` is whether the SPF term counts (``spf_mode = "obs_reward"``)."""
    spf_weight = params.spf_reward_weight if shaped else 0.0
    reward = (
        params.base_reward_weight * r_base
        + params.drone_reward_weight * r_drone
        + spf_weight * shaping
    )
    reward = jnp.where(alive, reward, 0.0).astype(jnp.float32)
    terms = {
        "base": jnp.where(alive, r_base, 0.0).astype(jnp.float32),
        "drone": jnp.where(alive, r_drone, 0.0).astype(jnp.float32),
        "spf": shaping.astype(jnp.float32),
    }
    return reward, terms
