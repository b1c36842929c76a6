"""Which agent slots play an episode and when each one is lost: the roster every scenario with
``num_active_agents`` and ``agent_loss`` draws at reset."""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def draw_roster(
    key_loss: Array, key_time: Array, n_active: Array, agent_loss: Array, max_steps: Array, n: int
) -> tuple[Array, Array]:
    """``(active (N,), fail_time (N,))``: the first ``n_active`` of ``n`` slots play; exactly
    ``round(agent_loss · n_active)`` of them, chosen at random, are lost at uniformly random steps in
    ``[1, max_steps)`` (``fail_time``; int32 max = never)."""
    active = jnp.arange(n) < n_active
    score = jnp.where(active, jax.random.uniform(key_loss, (n,)), 2.0)
    rank = jnp.argsort(jnp.argsort(score))
    n_lost = jnp.round(agent_loss * n_active).astype(jnp.int32)
    when = jax.random.randint(key_time, (n,), 1, jnp.maximum(max_steps, 2))
    fail_time = jnp.where(rank < n_lost, when, jnp.iinfo(jnp.int32).max).astype(jnp.int32)
    return active, fail_time
