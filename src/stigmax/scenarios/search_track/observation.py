"""``search-track-v0``'s observation channels and the centralized critic's global state."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.search_track.knowledge import one_hot_cells
from stigmax.scenarios.search_track.types import SearchTrackState

Array = jax.Array


def observe(state: SearchTrackState, base: Array, use_spf: bool) -> Array:
    """``(N, C, H, W)`` observation channels (unflattened, unmasked): maps 0–3, self_base, Φ."""
    n, g = state.pos.shape[0], state.maps.shape[-1]
    self_base = one_hot_cells(state.pos, g, g) | one_hot_cells(jnp.asarray(base)[None], g, g)
    chans = [state.maps[:n], self_base[:, None].astype(jnp.float32)]
    if use_spf:
        chans.append(state.spf[:, None])
    return jnp.concatenate(chans, axis=1).astype(jnp.float32)


def global_state(
    state: SearchTrackState, base: Array, use_spf: bool, max_steps: Array | int
) -> Array:
    """``(N, (C + 7) · H · W)``: own observation, the base's maps 0–3, the true drone and target
    cells and ``t / max_steps``; dead drones' rows are zero."""
    n, g = state.pos.shape[0], state.maps.shape[-1]
    own = observe(state, base, use_spf)  # (N, C, H, W)
    drones = jnp.any(one_hot_cells(state.pos, g, g) & state.alive[:, None, None], axis=0)
    targets = jnp.any(one_hot_cells(state.targets, g, g), axis=0)
    frac = state.time.astype(jnp.float32) / jnp.maximum(max_steps, 1)
    shared = jnp.concatenate(
        [
            state.maps[n],
            drones[None].astype(jnp.float32),
            targets[None].astype(jnp.float32),
            jnp.full((1, g, g), frac, jnp.float32),
        ]
    )
    gs = jnp.concatenate([own, jnp.broadcast_to(shared, (n, *shared.shape))], axis=1)
    gs = gs.reshape(n, -1)
    return jnp.where(state.alive[:, None], gs, 0.0).astype(jnp.float32)
