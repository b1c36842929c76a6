"""``urban-v0``'s reward: coverage, safety and energy (the document's section 3.3) plus a goal term."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.core.arena import rect_distance, wall_distance
from stigmax.scenarios.urban.types import CONTACT_TOL, UrbanParams, UrbanState
from stigmax.scenarios.urban.world import Block, obstacles, pedestrian_pos, vehicle_pos

Array = jax.Array


def robot_gaps(pos: Array, alive: Array, params: UrbanParams) -> Array:
    """``(N, N)`` body gaps between robots (large on the diagonal and for dead robots)."""
    n = pos.shape[0]
    d = jnp.sqrt(jnp.sum((pos[:, None] - pos[None]) ** 2, -1) + 1e-12) - 2 * params.robot_radius
    ok = alive[:, None] & alive[None, :] & ~jnp.eye(n, dtype=bool)
    return jnp.where(ok, d, 1e6)


def clearance(block: Block, state: UrbanState, params: UrbanParams) -> tuple[Array, Array]:
    """Gap from each robot's body to the nearest thing ``(N,)`` and the kinds in contact
    ``(N, 3)``: building or wall, vehicle, pedestrian (robot pairs are apart)."""
    r = params.robot_radius
    static = (
        jnp.minimum(
            rect_distance(state.pos, obstacles(block)),
            wall_distance(state.pos, block.size, block.size),
        )
        - r
    )
    kinds = [static]
    for centres, rad in (
        (vehicle_pos(block, state), params.vehicle_radius),
        (pedestrian_pos(block, state), params.pedestrian_radius),
    ):
        if centres.shape[0]:
            d = jnp.sqrt(jnp.sum((state.pos[:, None] - centres[None]) ** 2, -1))
            kinds.append(jnp.min(d, 1) - r - rad)
        else:
            kinds.append(jnp.full(state.pos.shape[:1], 1e6))
    gaps = jnp.stack(kinds, -1)  # (N, 3)
    rr = robot_gaps(state.pos, state.alive, params)
    gap = jnp.minimum(jnp.min(gaps, 1), jnp.min(rr, 1))
    return gap, gaps < CONTACT_TOL


def step_reward(
    new_cells: Array,
    n_alive: Array,
    gap: Array,
    torque_term: Array,
    progress: Array,
    newly: Array,
    params: UrbanParams,
) -> Array:
    """``(N,)``: ``w_coverage · Δcells / N_alive + w_safety · (−exp(−d² / 2σ²)) + w_energy ·
    (−Σ|τ| / t_max) + w_goal · (progress + reach_reward · newly reached)``."""
    safety = -jnp.exp(-(jnp.maximum(gap, 0.0) ** 2) / (2 * params.safety_sigma**2))
    return (
        params.w_coverage * new_cells / n_alive
        + params.w_safety * safety
        + params.w_energy * (-torque_term)
        + params.w_goal * (progress + params.reach_reward * newly)
    )
