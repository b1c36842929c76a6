"""``mpe-simple-spread-v0``'s world step: actions to forces, the soft contact between agents and
JaxMARL's integration order (position with the old velocity, then damping and force)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.mpe.types import MPEParams

Array = jax.Array

# (dim, sign) of each discrete move: 0 no-op, 1 -x, 2 +x, 3 -y, 4 +y.
_MOVE_DIM = jnp.array([0, 0, 0, 1, 1], jnp.int32)
_MOVE_SIGN = jnp.array([0.0, -1.0, 1.0, -1.0, 1.0], jnp.float32)


def action_force(actions: Array, params: MPEParams, discrete: bool) -> Array:
    """The ``(N, 2)`` control force: a discrete move (``(N,)`` int) or the continuous
    ``(N, 5)`` values as ``(a2 - a1, a4 - a3)``, times ``accel``."""
    if discrete:
        a = actions.astype(jnp.int32)
        u = jax.nn.one_hot(_MOVE_DIM[a], 2, dtype=jnp.float32) * _MOVE_SIGN[a][:, None]
    else:
        a = actions.astype(jnp.float32)
        u = jnp.stack([a[:, 2] - a[:, 1], a[:, 4] - a[:, 3]], axis=-1)
    return u * params.accel


def pair_offsets(pos: Array) -> tuple[Array, Array]:
    """``delta[i, j] = pos[i] - pos[j]`` ``(N, N, 2)`` and its length ``(N, N)``."""
    delta = pos[:, None, :] - pos[None, :, :]
    return delta, jnp.sqrt(jnp.sum(jnp.square(delta), axis=-1))


def contact_force(pos: Array, params: MPEParams) -> Array:
    """The ``(N, 2)`` sum of the soft contact forces on each agent from the others.

    Per pair: ``contact_force · delta / dist · k · softplus(-(dist - 2 · agent_size) / k)`` with
    ``k = contact_margin`` (MPE's "softmax penetration"), pushing the two apart. Coincident agents
    (``dist = 0``) get no force instead of MPE's NaN.
    """
    delta, dist = pair_offsets(pos)
    n = pos.shape[0]
    k = params.contact_margin
    penetration = jnp.logaddexp(0.0, -(dist - 2.0 * params.agent_size) / k) * k
    other = ~jnp.eye(n, dtype=bool) & (dist > 0.0)
    scale = jnp.where(other, params.contact_force * penetration / jnp.where(other, dist, 1.0), 0.0)
    return jnp.sum(delta * scale[..., None], axis=1)


def integrate(pos: Array, vel: Array, force: Array, params: MPEParams) -> tuple[Array, Array]:
    """One step: ``pos += vel · dt`` with the old velocity, then ``vel = vel · (1 - damping) +
    force / mass · dt`` (JaxMARL's order; PettingZoo moves with the new velocity)."""
    new_pos = pos + vel * params.dt
    new_vel = vel * (1.0 - params.damping) + (force / params.mass) * params.dt
    return new_pos, new_vel


def collisions(pos: Array, params: MPEParams) -> Array:
    """``(N, N)`` bool: agents ``i != j`` closer than the sum of their radii."""
    _, dist = pair_offsets(pos)
    n = pos.shape[0]
    return (dist < 2.0 * params.agent_size) & ~jnp.eye(n, dtype=bool)


def landmark_min_dist(pos: Array, landmarks: Array) -> Array:
    """``(L,)`` distance from each landmark to its nearest agent."""
    d = jnp.sqrt(jnp.sum(jnp.square(pos[None, :, :] - landmarks[:, None, :]), axis=-1))
    return jnp.min(d, axis=1)
