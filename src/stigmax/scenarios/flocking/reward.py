"""``flocking-v0``'s reward: the document's terms (:data:`REWARD_TERMS`), each per follower and
unscaled, from one step's contacts and perception. Pure functions on arrays."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.flocking.dynamics import Followers
from stigmax.scenarios.flocking.observation import Perception
from stigmax.scenarios.flocking.types import EPS, FlockingParams

Array = jax.Array


def zone_masks(d_min: Array, params: FlockingParams) -> tuple[Array, Array, Array, Array]:
    """``(too_close, bad, good, sensing)`` from the distance to the nearest drone (inf: none)."""
    too_close = d_min < params.r_too_close
    bad = (d_min >= params.r_too_close) & (d_min < params.r_in)
    good = (d_min >= params.r_in) & (d_min < params.r_out)
    sensing = (d_min >= params.r_out) & (d_min < params.r_sense)
    return too_close, bad, good, sensing


def proximity_gradient(dist: Array, params: FlockingParams) -> Array:
    """Σ over drones in the good zone of ``1 − |d − m| / h`` (m, h: middle and half-width): ``(N,)``."""
    mid = 0.5 * (params.r_in + params.r_out)
    half = jnp.maximum(0.5 * (params.r_out - params.r_in), EPS)
    good = (dist >= params.r_in) & (dist < params.r_out)
    g = 1.0 - jnp.abs(dist - mid) / half
    return jnp.sum(jnp.where(good, jnp.clip(g, 0.0, 1.0), 0.0), axis=1)


def obstacle_gradient(rays: Array, params: FlockingParams) -> Array:
    """Σ over rays with distance d < ratio of ``d / ratio − 1`` (each in [−1, 0]): ``(N,)``."""
    ratio = params.obstacle_gradient_ratio * params.r_out
    pen = rays / jnp.maximum(ratio, EPS) - 1.0
    return jnp.sum(jnp.where(rays < ratio, pen, 0.0), axis=1)


def reward_terms(
    moved: Followers,
    vel: Array,
    seen: Perception,
    prev_sensed: Array,
    swarm_sizes: Array,
    now_alive: Array,
    params: FlockingParams,
) -> dict[str, Array]:
    """Every term of :data:`REWARD_TERMS`, ``(N,)`` each, unscaled and zero for the dead.

    ``vel`` is the velocity after the step, ``swarm_sizes`` ``(N + 1,)`` the component sizes of the
    ``r_out`` graph, ``prev_sensed`` the sensed counts before the step.
    """
    n = vel.shape[0]
    dist = seen.dist
    too_close, bad, good, sensing = zone_masks(jnp.min(dist[:n], axis=1), params)
    swarm_count = swarm_sizes[:n]
    speed = jnp.sqrt(jnp.sum(vel**2, -1))
    lost_contact = jnp.maximum(prev_sensed - seen.sensed, 0).astype(jnp.float32)
    grad_rays = jnp.where(
        params.gradient_includes_walls,
        jnp.minimum(seen.obstacle_d, seen.wall_d),
        seen.obstacle_d,
    )
    f32 = jnp.float32
    terms = {
        "swarm": jnp.where(
            swarm_count >= 2,
            params.reward_swarm * (1.0 + params.rr_factor * (swarm_count - 1.0)),
            0.0,
        ),
        "proximity_gradient": params.reward_proximity_gradient
        * proximity_gradient(dist[:n], params),
        "good_region": params.reward_good_region * good.astype(f32),
        "sensing_zone": params.reward_sensing_zone * sensing.astype(f32),
        "survival": jnp.full((n,), params.reward_survival, f32),
        "obstacle_gradient": params.reward_obstacle_gradient * obstacle_gradient(grad_rays, params),
        "obstacle_collision": params.reward_obstacle_collision * moved.hit_obstacle.astype(f32),
        "boundary": params.reward_boundary * moved.hit_wall.astype(f32),
        "disintegration": params.reward_disintegration * lost_contact,
        "drone_collision": params.reward_drone_collision * moved.hit_drone.astype(f32),
        "too_close": params.reward_too_close * too_close.astype(f32),
        "bad_region": params.reward_bad_region * bad.astype(f32),
        "stagnation": params.reward_stagnation * (speed < params.stagnation_speed).astype(f32),
    }
    return {k: jnp.where(now_alive, v, 0.0).astype(f32) for k, v in terms.items()}
