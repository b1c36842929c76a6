"""``urban-v0``'s action modes: the coarse options, their features and the commands they give.

The hierarchical policy and the env's ``coarse`` and ``refine`` modes share these functions, so
they agree exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.urban.types import NEAR, NUM_REGIONS, OPTION_OFFSET

Array = jax.Array


def option_block(local: Array, num_waypoints: int) -> Array:
    """The coarse options' features ``(..., M + 4, 4)`` (sin, cos, near, far) in a local block."""
    k = num_waypoints + NUM_REGIONS
    block = local[..., OPTION_OFFSET : OPTION_OFFSET + 4 * k]
    return block.reshape((*block.shape[:-1], k, 4))


def coarse_command(options: Array, option: Array) -> Array:
    """The command-mode action ``(..., 2)`` a coarse option gives, from its observed features.

    Turn at full rate while the geodesic bearing is 45° or more off, slow down within 2 m of the
    target and do not drive while it is behind; ``hold`` (the last option) and an option with no
    target (all waypoints reached) stop. The env's ``coarse`` and ``refine`` modes and the
    hierarchical policy call this same function, so they agree exactly.

    Args:
        options: ``(..., K', 4)`` option features (:func:`option_block`), ``K' = M + 4``.
        option: ``(...)`` int options in ``[0, K' + 1)``; ``K'`` is hold.
    """
    num = options.shape[-2]
    k = jnp.clip(option, 0, num - 1)
    feats = jnp.take_along_axis(options, k[..., None, None], axis=-2)[..., 0, :]
    s, c, near = feats[..., 0], feats[..., 1], feats[..., 2]
    valid = (jnp.abs(s) + jnp.abs(c) > 0) & (option < num)
    bearing = jnp.arctan2(s, c)
    w = jnp.clip(bearing / (jnp.pi / 4), -1.0, 1.0)
    v = jnp.maximum(c, 0.0) * jnp.clip(near * NEAR / 2.0, 0.0, 1.0)
    return jnp.where(valid[..., None], jnp.stack([v, w], -1), 0.0)


def refined(coarse: Array, delta: Array, scale: Array | float) -> Array:
    """The final command: ``clip(coarse + scale · δ, -1, 1)`` (the document's a = a_MAPPO + δa)."""
    return jnp.clip(coarse + scale * jnp.clip(delta, -1.0, 1.0), -1.0, 1.0)


def scripted_option(local: Array, num_waypoints: int) -> Array:
    """The suggested coarse option: the nearest remaining waypoint (option 0) while any is left,
    else hold."""
    return jnp.where(local[..., 6] > 0, 0, num_waypoints + NUM_REGIONS)


def to_command(
    mode: str, actions: Array, options: Array | None, reached: Array, refine_scale: Array | float
) -> Array:
    """The ``(N, 2)`` command-mode action (fractions of ``v_max``, ``omega_max``) that
    ``actions`` give in action ``mode``; ``options (N, M + 4, 4)`` are the option features and
    ``reached (N, M)`` the waypoints done (the refine mode's coarse option is scripted)."""
    if mode == "command":
        return jnp.clip(jnp.asarray(actions, jnp.float32).reshape(-1, 2), -1.0, 1.0)
    if mode == "coarse":
        return coarse_command(options, jnp.asarray(actions, jnp.int32).reshape(-1))
    left = jnp.any(~reached, 1)
    option = jnp.where(left, 0, reached.shape[1] + NUM_REGIONS)
    delta = jnp.clip(jnp.asarray(actions, jnp.float32).reshape(-1, 2), -1.0, 1.0)
    return refined(coarse_command(options, option), delta, refine_scale)
