"""``urban-v0``'s contact tallies and ``info["metrics"]``."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.urban.reward import robot_gaps
from stigmax.scenarios.urban.types import CONTACT_TOL, UrbanParams, UrbanState
from stigmax.scenarios.urban.world import Block

Array = jax.Array


def contacts(
    state: UrbanState, pos: Array, kinds: Array, params: UrbanParams
) -> tuple[Array, Array]:
    """Robot pairs in contact now ``(N, N)`` and the collision tallies ``(4,)`` after adding the
    contacts begun this step (robot pairs, static, vehicle, pedestrian; ``kinds (N, 3)``)."""
    alive = state.alive
    pair = (robot_gaps(pos, alive, params) < CONTACT_TOL) & alive[:, None]
    begun_pairs = jnp.sum(jnp.triu(pair & ~state.pair_contact, 1))
    begun = jnp.sum(kinds & ~state.contact & alive[:, None], 0)
    collisions = state.collisions + jnp.concatenate([begun_pairs[None], begun]).astype(jnp.float32)
    return pair, collisions


def metrics(block: Block, state: UrbanState, params: UrbanParams) -> dict[str, Array]:
    """The mission so far (the metric list of ``docs/scenarios/urban.md``)."""
    n = float(state.pos.shape[0])  # every slot is a robot; a lost one's tallies stay in
    complete = state.done_time >= 0
    seconds = jnp.maximum(state.time, 1).astype(jnp.float32) * params.dt
    free = float(block.cov_free.sum())
    c = state.collisions
    return {
        "mission_complete": complete.astype(jnp.float32),
        "completion_time": jnp.where(complete, state.done_time, state.time) * params.dt,
        "waypoints_reached": jnp.mean(state.reached),
        "robots_lost": jnp.sum(~state.alive).astype(jnp.float32),
        "collisions": jnp.sum(c),
        "collisions_robot": c[0],
        "collisions_static": c[1],
        "collisions_vehicle": c[2],
        "collisions_pedestrian": c[3],
        "coverage": jnp.sum(state.covered) / free,
        "energy_per_robot": jnp.sum(state.energy) / n,
        "comm_bytes_per_robot_s": state.bytes_sent / n / seconds,
        "comm_recv_bytes_per_robot_s": state.bytes_recv / n / seconds,
        "path_per_robot": jnp.sum(state.path) / n,
    }
