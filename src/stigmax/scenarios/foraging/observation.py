"""``foraging-v0``'s observation: the 23 local features of every agent, their sensor noise, and the
critic's global state. Pure functions on arrays (see ``docs/scenarios/foraging.md``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core import field
from stigmax.core.sensors import add_noise, raycast_obstacles, raycast_walls
from stigmax.core.spatial import neighbours_within
from stigmax.scenarios.foraging.types import (
    CARRIED,
    DELIVERED,
    FAR2,
    NOISY,
    ON_GROUND,
    RAY_ANGLES,
    UNUSED,
    ForagingConfig,
    ForagingParams,
    ForagingState,
)

Array = jax.Array


def pairwise_sq_dist(a: Array, b: Array) -> Array:
    """Squared distances ``(A, B)`` between point sets ``(A, 2)`` and ``(B, 2)``."""
    return (a[:, 0, None] - b[None, :, 0]) ** 2 + (a[:, 1, None] - b[None, :, 1]) ** 2


def first_argmin(x: Array, minimum: Array | None = None) -> Array:
    """``jnp.argmin(x, axis=1)`` (the first column holding the row minimum) as two plain reductions.

    XLA on CPU runs ``argmin`` as a scalar (value, index) pair reduction; a min, then the min of
    the matching column numbers vectorises. ``minimum``: ``jnp.min(x, axis=1)`` if already known.
    Rows must hold no NaN.
    """
    cols = x.shape[1]
    m = jnp.min(x, axis=1) if minimum is None else minimum
    ids = jnp.arange(cols, dtype=jnp.int32)[None, :]
    return jnp.min(jnp.where(x == m[:, None], ids, cols - 1), axis=1)


def _bearing(cos_h: Array, sin_h: Array, vec: Array) -> tuple[Array, Array]:
    """``(sin, cos)`` of the bearing of world vectors ``(N, 2)`` relative to the headings."""
    x = cos_h * vec[:, 0] + sin_h * vec[:, 1]
    y = -sin_h * vec[:, 0] + cos_h * vec[:, 1]
    norm = jnp.maximum(jnp.sqrt(x**2 + y**2), 1e-6)
    return y / norm, x / norm


def _antennae(state: ForagingState, params: ForagingParams, cell_size: float) -> Array:
    """Pheromone readings ``c/(c+s)`` ``(N, 4)``: left, centre, right antenna and under the body."""
    pos, heading = state.pos, state.heading
    ang = heading[:, None] + jnp.array([1.0, 0.0, -1.0]) * params.antenna_angle
    tips = pos[:, None, :] + params.antenna_length * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
    points = jnp.concatenate([tips, pos[:, None, :]], axis=1).reshape(-1, 2)
    raw = field.sample_points(state.pheromone, points, cell_size)[:, 0].reshape(-1, 4)
    raw = jnp.maximum(raw, 0.0)
    pher = raw / (raw + params.pheromone_scale)
    return pher * jnp.asarray(params.pheromone_enabled, jnp.float32)


def _food_sensor(state: ForagingState, params: ForagingParams) -> tuple[Array, Array]:
    """Food features ``(N, 4)`` (bearing sin, cos, proximity, density) and the squared distance
    ``(N,)`` to the nearest item on the ground anywhere (inf when there is none)."""
    pos = state.pos
    cos_h, sin_h = jnp.cos(state.heading), jnp.sin(state.heading)
    d2 = pairwise_sq_dist(pos, state.items)
    ground = (state.item_status == ON_GROUND)[None]
    d2_ground = jnp.where(ground, d2, jnp.inf)
    f_d2 = jnp.min(d2_ground, axis=1)
    nearest = first_argmin(d2_ground, f_d2)
    visible = d2_ground <= params.food_sense_radius**2
    seen = f_d2 <= params.food_sense_radius**2
    f_sin, f_cos = _bearing(cos_h, sin_h, state.items[nearest] - pos)
    f_dist = jnp.sqrt(jnp.where(seen, f_d2, 0.0))
    f_prox = jnp.where(seen, 1.0 - f_dist / jnp.maximum(params.food_sense_radius, 1e-6), 0.0)
    f_density = jnp.minimum(jnp.sum(visible, axis=1) / 10.0, 1.0)
    cols = [
        jnp.where(seen, f_sin, 0.0)[:, None],
        jnp.where(seen, f_cos, 0.0)[:, None],
        f_prox[:, None],
        f_density[:, None],
    ]
    return jnp.concatenate(cols, axis=1), f_d2


def _nest_sensor(state: ForagingState, params: ForagingParams, size: float) -> Array:
    """Nest features ``(N, 4)`` from odometry: bearing sin, cos, distance / diagonal, at nest."""
    cos_h, sin_h = jnp.cos(state.heading), jnp.sin(state.heading)
    nvec = state.nest[None] - state.odo_pos
    n_sin, n_cos = _bearing(cos_h, sin_h, nvec)
    n_dist = jnp.sqrt(jnp.sum(nvec**2, -1))
    at_nest = n_dist <= params.nest_radius
    cols = [
        n_sin[:, None],
        n_cos[:, None],
        jnp.minimum(n_dist / (size * np.sqrt(2.0)), 1.0)[:, None],
        at_nest.astype(jnp.float32)[:, None],
    ]
    return jnp.concatenate(cols, axis=1)


def _neighbours(state: ForagingState, config: ForagingConfig, method: str) -> Array:
    """Neighbour features ``(N, 2)``: count / 10 (at most 1) and nearest-neighbour proximity."""
    r = config.neighbour_radius
    nb = neighbours_within(
        state.pos,
        state.alive,
        r,
        1,
        world_size=(config.arena_size, config.arena_size),
        cell_size=r,
        cap=config.grid_cap,
        method=method,
    )
    nb_count = jnp.minimum(nb.count / 10.0, 1.0)
    nb_prox = jnp.where(nb.valid[:, 0], 1.0 - nb.dist[:, 0] / r, 0.0)
    return jnp.stack([nb_count, nb_prox], axis=1)


def observe(
    state: ForagingState, params: ForagingParams, config: ForagingConfig, method: str
) -> tuple[Array, Array]:
    """The noiseless observation ``(N, 23)`` and the distance ``(N,)`` from each agent to the nearest
    item on the ground anywhere (for shaping); ``method`` is the neighbour query."""
    size = config.arena_size
    pos, heading = state.pos, state.heading
    food, f_d2 = _food_sensor(state, params)
    angles = heading[:, None] + jnp.asarray(RAY_ANGLES)[None]
    d_wall = raycast_walls(pos, angles, params.ray_range, size, size)
    d_obs = raycast_obstacles(pos, angles, state.obstacles, params.ray_range)
    rays = 1.0 - jnp.minimum(d_wall, d_obs) / params.ray_range
    cols = [
        (state.carried >= 0).astype(jnp.float32)[:, None],
        _antennae(state, params, size / config.grid_size),
        food,
        _nest_sensor(state, params, size),
        rays,
        _neighbours(state, config, method),
        state.collided.astype(jnp.float32)[:, None],
        (state.lin_vel / jnp.maximum(params.speed, 1e-6))[:, None],
        (state.ang_vel / jnp.maximum(params.sharp_turn, 1e-6))[:, None],
    ]
    obs = jnp.concatenate(cols, axis=1).astype(jnp.float32)
    return obs, jnp.sqrt(jnp.minimum(f_d2, FAR2)).astype(jnp.float32)


def add_sensor_noise(key: Array, obs: Array, params: ForagingParams) -> Array:
    """Adds N(0, ``sensor_noise``²) to the sensed features 1–19."""
    noisy = add_noise(key, obs[:, NOISY], params.sensor_noise)
    return obs.at[:, NOISY].set(noisy)


def global_state(
    state: ForagingState, params: ForagingParams, num_agents: int, size: float
) -> Array:
    """Agent-specific critic input ``(N, 23 + 14)``, zero for lost agents (layout in the env)."""
    alive = state.alive.astype(jnp.float32)
    n_alive = jnp.maximum(jnp.sum(alive), 1.0)
    used = jnp.maximum(jnp.sum(state.item_status != UNUSED), 1)
    d2 = pairwise_sq_dist(state.pos, state.items)
    d2 = jnp.where((state.item_status == ON_GROUND)[None], d2, jnp.inf)
    nearest = first_argmin(d2)
    any_ground = jnp.any(state.item_status == ON_GROUND)
    to_food = jnp.where(any_ground, state.items[nearest] - state.pos, 0.0) / size
    shared = jnp.stack(
        [
            jnp.sum(state.item_status == DELIVERED) / used,
            jnp.sum(state.item_status == ON_GROUND) / used,
            jnp.sum(state.item_status == CARRIED) / used,
            n_alive / num_agents,
            state.time / jnp.maximum(params.max_steps, 1),
            jnp.sum(state.pos[:, 0] * alive) / n_alive / size,
            jnp.sum(state.pos[:, 1] * alive) / n_alive / size,
            jnp.sum((state.carried >= 0) * alive) / n_alive,
        ]
    ).astype(jnp.float32)
    own = jnp.concatenate(
        [
            state.last_obs,
            state.pos / size,
            jnp.sin(state.heading)[:, None],
            jnp.cos(state.heading)[:, None],
            to_food,
        ],
        axis=1,
    )
    gs = jnp.concatenate([own, jnp.broadcast_to(shared, (num_agents, shared.shape[0]))], 1)
    # Death masking (MAPPO): a lost agent's critic input is zero.
    return jnp.where(state.alive[:, None], gs, 0.0).astype(jnp.float32)
