"""``boxes-v0``'s ``info["metrics"]``: the document's table 2 and eq. 10, from the state's tallies."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.boxes.types import BoxesParams, BoxesState

Array = jax.Array


def record_deliveries(
    state: BoxesState, deliver: Array, path: Array, t_now: Array
) -> dict[str, Array]:
    """The time (s) and mean path per robot (m) of each slot's first delivery, −1 before it."""
    first = deliver & (state.delivery_time < 0)
    return {
        "delivery_time": jnp.where(first, t_now, state.delivery_time),
        "delivery_path": jnp.where(first, jnp.mean(path), state.delivery_path),
    }


def metrics(state: BoxesState, params: BoxesParams) -> dict[str, Array]:
    """The episode so far; ``time_item_kk`` / ``path_item_kk`` are NaN until item k is home."""
    dt = params.dt
    elapsed = state.time.astype(jnp.float32) * dt
    finished = state.done_time >= 0
    delta_t = jnp.where(finished, state.done_time, elapsed)
    # Path up to completion: the episode ends there (without respawn), so the running total is it.
    p_n = jnp.mean(state.path)
    n_del = state.delivered.astype(jnp.float32)
    eff = jnp.where((delta_t > 0) & (p_n > 0), n_del / jnp.maximum(delta_t * p_n, 1e-9), 0.0)
    n = state.pos.shape[0]
    out = {
        "items_delivered": n_del,
        "all_delivered": finished.astype(jnp.float32),
        "completion_time": delta_t,
        "path_length": p_n,
        "efficiency": eff,
        "grips": state.grips.astype(jnp.float32),
        "drops": state.drops.astype(jnp.float32),
        "collisions": state.collisions.astype(jnp.float32),
        "found_rate": state.found_steps / jnp.maximum(state.time * n, 1).astype(jnp.float32),
    }
    order = jnp.argsort(jnp.where(state.delivery_time >= 0, state.delivery_time, jnp.inf))
    times = state.delivery_time[order]
    paths = state.delivery_path[order]
    for k in range(state.delivery_time.shape[0]):
        ok = times[k] >= 0
        out[f"time_item_{k + 1:02d}"] = jnp.where(ok, times[k], jnp.nan)
        out[f"path_item_{k + 1:02d}"] = jnp.where(ok, paths[k], jnp.nan)
    return out
