"""``flocking-v0``'s observation: the 54 raycast and swarm features of every follower, the optional
extended leader/neighbour block, sensor noise, and the critic's global state. Pure functions on
arrays."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core.sensors import add_noise, raycast_discs, raycast_obstacles, raycast_walls
from stigmax.scenarios.flocking.geometry import drone_distances
from stigmax.scenarios.flocking.types import (
    DRONE_RAYS,
    NUM_OBS,
    NUM_RAYS,
    OBSTACLE_RAYS,
    RAY_ANGLES,
    FlockingConfig,
    FlockingParams,
    FlockingState,
)

Array = jax.Array


class Perception(NamedTuple):
    """What an observation measured, reused by the reward."""

    dist: Array  # (N + 1, N + 1) drone distances (followers, then the leader), inf for pairs with the dead
    node_alive: Array  # (N + 1,)
    sensed: Array  # (N,) int32 drones within r_sense
    ever_sensed: Array  # (N, N + 1) bool, updated with this step
    wall_d: Array  # (N, 24) ray distances to the walls
    obstacle_d: Array  # (N, 24) ray distances to the obstacles


def _rays(
    state: FlockingState, node_alive: Array, params: FlockingParams, size: float
) -> tuple[Array, Array, Array]:
    """``(wall_d, obstacle_d, drone_d)``, each ``(N, 24)``: distances along the absolute rays."""
    pos, n = state.pos, state.pos.shape[0]
    angles = jnp.broadcast_to(jnp.asarray(RAY_ANGLES)[None], (n, NUM_RAYS))
    # Cast as far as the obstacle gradient reaches, which may exceed the sensing range.
    reach = jnp.maximum(params.r_sense, params.obstacle_gradient_ratio * params.r_out)
    wall_d = raycast_walls(pos, angles, reach, size, size)
    obstacle_d = raycast_obstacles(pos, angles, state.obstacles, reach)
    nodes = jnp.concatenate([pos, state.leader_pos[None]], axis=0)
    not_self = jnp.arange(n + 1, dtype=jnp.int32)[None] != jnp.arange(n, dtype=jnp.int32)[:, None]
    # Every drone is a candidate of every ray, so a per-origin visibility mask replaces the
    # candidate lists of ``raycast_agents``: the same arithmetic without its (N, N + 1) gathers,
    # which made the drone rays 5x slower (benchmarks/profile_flocking.py).
    drone_d = raycast_discs(
        pos, angles, nodes, params.drone_radius, node_alive[None] & not_self, params.r_sense
    )
    return wall_d, obstacle_d, drone_d


def observe(
    state: FlockingState, prev_sensed: Array, params: FlockingParams, config: FlockingConfig
) -> tuple[Array, Perception]:
    """The noiseless observation ``(N, D)`` of ``state`` and its :class:`Perception`.

    ``prev_sensed`` is the sensed count of the step before (at reset: the current one).
    """
    n = config.num_agents
    pos, alive, r_sense = state.pos, state.alive, params.r_sense
    dist, node_alive = drone_distances(pos, alive, state.leader_pos)
    sensed_now = dist[:n] < r_sense  # (N, N + 1)
    sensed = jnp.sum(sensed_now, axis=1).astype(jnp.int32)
    ever = state.ever_sensed | (sensed_now & alive[:, None])
    wall_d, obstacle_d, drone_d = _rays(state, node_alive, params, config.arena_size)
    scale = 1.0 / n
    cols = [
        jnp.clip(state.vel / params.max_speed, -1.0, 1.0),
        jnp.minimum(jnp.minimum(wall_d, obstacle_d), r_sense) / r_sense,
        drone_d / r_sense,
        (prev_sensed * scale)[:, None],
        (sensed * scale)[:, None],
        (jnp.sum(ever, axis=1) * scale)[:, None],
        jnp.broadcast_to(jnp.sum(alive) * scale, (n, 1)),
    ]
    if config.extended_obs:
        cols.append(extended(state, dist, params, config.extended_neighbours))
    obs = jnp.concatenate(cols, axis=1).astype(jnp.float32)
    return obs, Perception(dist, node_alive, sensed, ever, wall_d, obstacle_d)


def extended(state: FlockingState, dist: Array, params: FlockingParams, k: int) -> Array:
    """The extended block ``(N, 3 + 5k)``: leader, then the k nearest sensed followers."""
    n = state.pos.shape[0]
    r_sense = params.r_sense
    rel_leader = state.leader_pos[None] - state.pos
    seen = dist[:n, n] < r_sense
    leader = jnp.concatenate(
        [
            jnp.where(seen[:, None], rel_leader / r_sense, 0.0),
            seen[:, None].astype(jnp.float32),
        ],
        axis=1,
    )
    d = jnp.where(dist[:n, :n] < r_sense, dist[:n, :n], jnp.inf)  # (N, N) followers only
    if k > n:  # pad so top_k always has k columns
        d = jnp.concatenate([d, jnp.full((n, k - n), jnp.inf)], axis=1)
    neg, idx = jax.lax.top_k(-d, k)
    valid = jnp.isfinite(neg)
    idx = jnp.where(valid, idx, 0)
    rel_p = (state.pos[idx] - state.pos[:, None]) / r_sense
    rel_v = (state.vel[idx] - state.vel[:, None]) / params.max_speed
    nb = jnp.concatenate([rel_p, rel_v, valid[..., None].astype(jnp.float32)], axis=-1)
    nb = jnp.where(valid[..., None], nb, 0.0)
    return jnp.concatenate([leader, nb.reshape(n, 5 * k)], axis=1)


def add_sensor_noise(
    key: Array, obs: Array, params: FlockingParams, extended_neighbours: int | None
) -> Array:
    """Gaussian noise on the ray distances and, with the extended block of ``extended_neighbours``
    (None: no block), on its seen relative positions; in units, clipped to the sensor range."""
    std = params.sensor_noise / params.r_sense
    rays = slice(OBSTACLE_RAYS.start, DRONE_RAYS.stop)
    k_rays, k_ext = jax.random.split(key)
    obs = obs.at[:, rays].set(jnp.clip(add_noise(k_rays, obs[:, rays], std), 0.0, 1.0))
    if extended_neighbours is not None:
        k = extended_neighbours
        cols = np.array(
            [NUM_OBS, NUM_OBS + 1] + [NUM_OBS + 3 + 5 * i + j for i in range(k) for j in (0, 1)]
        )
        flags = np.array(
            [NUM_OBS + 2] * 2 + [NUM_OBS + 3 + 5 * i + 4 for i in range(k) for _ in (0, 1)]
        )
        ext = obs[:, cols]
        noisy = jnp.clip(add_noise(k_ext, ext, std), -1.0, 1.0)
        obs = obs.at[:, cols].set(jnp.where(obs[:, flags] > 0.5, noisy, ext))
    return obs


def global_state(state: FlockingState, params: FlockingParams, size: float) -> Array:
    """Agent-specific critic input ``(N, D + 10 + 5N)``, zero rows for the dead (layout in the env)."""
    n = state.pos.shape[0]
    alive = state.alive[:, None]
    rel = jnp.where(alive, (state.pos - state.leader_pos[None]) / size, 0.0)
    vel = jnp.where(alive, state.vel / params.max_speed, 0.0)
    shared = jnp.concatenate(
        [
            state.leader_pos / size,
            state.leader_vel / params.max_speed,
            (state.waypoint - state.leader_pos) / size,
            rel.reshape(-1),
            vel.reshape(-1),
            state.alive.astype(jnp.float32),
        ]
    )
    own = jnp.concatenate([state.last_obs, rel, vel], axis=1)
    gs = jnp.concatenate([own, jnp.broadcast_to(shared, (n, shared.shape[0]))], axis=1)
    return jnp.where(alive, gs, 0.0).astype(jnp.float32)
