"""``boxes-v0``'s sensors and observation: light, IR proximity, the 31 features, the critic's state."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.core.sensors import _FAR, _slab, add_noise
from stigmax.scenarios.boxes.mechanics import (
    box_radius,
    emitting,
    grippers,
    nest_of,
    partner,
)
from stigmax.scenarios.boxes.types import (
    DELIVERED,
    FREE,
    HELD,
    LIGHT_ANGLES,
    UNUSED,
    BoxesParams,
    BoxesState,
)

Array = jax.Array


def light_readings(
    pos: Array,
    heading: Array,
    box_pos: Array,
    emit: Array,
    intensity: Array,
    radius: Array,
    params: BoxesParams,
) -> Array:
    """Noise-free normalized light readings ``(N, 8)`` (the light model of the docs page).

    ``cos(sensor − bearing)`` is expanded as ``cos s · cos b + sin s · sin b`` with the bearing's
    cosine and sine read off the unit vector to the box, and the sum over boxes is a chain of
    ``(N, 8)`` adds: on XLA's CPU backend the ``(N, 8, B)`` cosines, the ``atan2`` and a reduction
    over the small last axis were most of the step. The readings match the direct formula
    (:func:`light_readings_reference`) to float32 round-off (a few 1e-7).
    """
    dx = box_pos[None, :, 0] - pos[:, None, 0]  # (N, B)
    dy = box_pos[None, :, 1] - pos[:, None, 1]
    dist = jnp.sqrt(dx**2 + dy**2)
    gap = jnp.maximum(dist - params.robot_radius - radius[None, :], 0.0)
    fall = 1.0 / (1.0 + (gap / params.light_falloff) ** 2)
    # atan2(0, 0) = 0: a box centred on the robot lies straight ahead.
    safe = jnp.where(dist > 0, dist, 1.0)
    cos_b = jnp.where(dist > 0, dx / safe, 1.0)
    sin_b = jnp.where(dist > 0, dy / safe, 0.0)
    sensor = heading[:, None] + jnp.asarray(LIGHT_ANGLES)[None, :]  # (N, 8)
    cos_s, sin_s = jnp.cos(sensor), jnp.sin(sensor)
    gain = (emit * intensity)[None, :] * fall  # (N, B)
    total = jnp.zeros(sensor.shape, jnp.float32)
    for b in range(box_pos.shape[0]):
        lit = jnp.maximum(cos_s * cos_b[:, b : b + 1] + sin_s * sin_b[:, b : b + 1], 0.0)
        total = total + lit * gain[:, b : b + 1]
    return jnp.minimum(total, 1.0).astype(jnp.float32)


def light_readings_reference(
    pos: Array,
    heading: Array,
    box_pos: Array,
    emit: Array,
    intensity: Array,
    radius: Array,
    params: BoxesParams,
) -> Array:
    """:func:`light_readings` by the direct formula (the ``(N, 8, B)`` cosines); for tests."""
    dx = box_pos[None, :, 0] - pos[:, None, 0]  # (N, B)
    dy = box_pos[None, :, 1] - pos[:, None, 1]
    dist = jnp.sqrt(dx**2 + dy**2)
    gap = jnp.maximum(dist - params.robot_radius - radius[None, :], 0.0)
    fall = 1.0 / (1.0 + (gap / params.light_falloff) ** 2)
    to_box = jnp.arctan2(dy, dx)  # (N, B)
    sensor = heading[:, None] + jnp.asarray(LIGHT_ANGLES)[None, :]  # (N, 8)
    cos = jnp.maximum(jnp.cos(sensor[:, :, None] - to_box[:, None, :]), 0.0)  # (N, 8, B)
    gain = (emit * intensity)[None, None, :] * fall[:, None, :]
    return jnp.minimum(jnp.sum(cos * gain, -1), 1.0).astype(jnp.float32)


def _ray_discs(
    fx: Array, fy: Array, r: Array, ok: Array, dx: Array, dy: Array, max_range: Array | float
) -> Array:
    """:func:`stigmax.core.sensors._ray_discs` with the minimum over the ``M`` discs taken as a
    chain of ``(N, R)`` minima (bit-identical: a minimum does not depend on its order; XLA's CPU
    backend is slow at reductions over a small last axis)."""
    out = jnp.full(dx.shape, _FAR, jnp.float32)
    for m in range(fx.shape[1]):
        fxm, fym, rm = fx[:, m : m + 1], fy[:, m : m + 1], r[:, m : m + 1]
        along = fxm * dx + fym * dy
        perp = fxm * dy - fym * dx
        disc = rm * rm - perp * perp
        t = -along - jnp.sqrt(jnp.maximum(disc, 0.0))
        inside = fxm * fxm + fym * fym <= rm * rm
        hit = (disc >= 0.0) & (t >= 0.0)
        dist = jnp.where(inside, 0.0, jnp.where(hit, t, _FAR))
        out = jnp.minimum(out, jnp.where(ok[:, m : m + 1], dist, _FAR))
    return jnp.minimum(out, max_range).astype(jnp.float32)


def proximity(state: BoxesState, radius: Array, params: BoxesParams, size: float) -> Array:
    """IR readings ``(N, 8)``: ``1 − d / prox_range`` to the nearest wall, robot or solid box
    (the robot's own gripped box excluded), noise-free.

    The arithmetic of :func:`~stigmax.core.sensors.raycast_walls`, ``raycast_agents`` and
    ``raycast_discs``, with the ray directions' cosines and sines computed once for all three
    (XLA recomputed them in each raycast's fusion, and a cosine costs 40-60 times a multiply on
    this CPU): the readings are bit-identical to the three calls.
    """
    pos, heading = state.pos, state.heading
    n, b = pos.shape[0], state.box_pos.shape[0]
    rng = params.prox_range
    angles = heading[:, None] + jnp.asarray(LIGHT_ANGLES)[None, :]
    # The barrier keeps the (N, 8) directions one buffer instead of re-fused into each consumer.
    dx, dy = jax.lax.optimization_barrier(
        (jnp.cos(angles).astype(jnp.float32), jnp.sin(angles).astype(jnp.float32))
    )
    ox, oy = pos[:, 0:1], pos[:, 1:2]
    _, tx = _slab(ox, dx, 0.0, size)
    _, ty = _slab(oy, dy, 0.0, size)
    d_wall = jnp.minimum(jnp.maximum(jnp.minimum(tx, ty), 0.0), rng).astype(jnp.float32)
    bot_r = jnp.broadcast_to(jnp.asarray(params.robot_radius, jnp.float32), (n,))
    others = jnp.arange(n, dtype=jnp.int32)
    bot_ok = jnp.ones((n, n), bool) & (others[None, :] != others[:, None])
    d_bot = _ray_discs(
        ox - pos[None, :, 0],
        oy - pos[None, :, 1],
        jnp.broadcast_to(bot_r[None, :], (n, n)),
        bot_ok,
        dx,
        dy,
        rng,
    )
    solid = (state.box_status == FREE) | (state.box_status == HELD)
    own = state.grip[:, None] == jnp.arange(b)[None, :]
    box_r = jnp.broadcast_to(jnp.asarray(radius, jnp.float32), (b,))[None, :] * jnp.ones((n, 1))
    d_box = _ray_discs(
        ox - state.box_pos[None, :, 0],
        oy - state.box_pos[None, :, 1],
        box_r,
        solid[None, :] & ~own,
        dx,
        dy,
        rng,
    )
    return 1.0 - jnp.minimum(jnp.minimum(d_wall, d_bot), d_box) / params.prox_range


def observe(state: BoxesState, params: BoxesParams, size: float) -> Array:
    """Noise-free observation ``(N, 31)`` of a state (:data:`~.types.OBS_FEATURES`)."""
    pos, heading = state.pos, state.heading
    radius = box_radius(state.box_big, params)
    count = grippers(state.grip, state.box_pos.shape[0])
    emit = emitting(state.box_status, state.box_big, count)
    intensity = jnp.where(state.box_big, params.big_intensity, params.small_intensity)
    light = light_readings(
        pos, heading, state.box_pos, emit.astype(jnp.float32), intensity, radius, params
    )
    prox = proximity(state, radius, params, size)

    cos_h, sin_h = jnp.cos(heading), jnp.sin(heading)

    def bearing(vec: Array) -> tuple[Array, Array]:
        x = cos_h * vec[:, 0] + sin_h * vec[:, 1]
        y = -sin_h * vec[:, 0] + cos_h * vec[:, 1]
        norm = jnp.maximum(jnp.sqrt(x**2 + y**2), 1e-6)
        return y / norm, x / norm

    nvec = nest_of(params)[None] - pos
    n_sin, n_cos = bearing(nvec)
    n_dist = jnp.sqrt(jnp.sum(nvec**2, -1))
    attached = state.grip >= 0
    gripped = jnp.maximum(state.grip, 0)
    big = attached & state.box_big[gripped]
    mate, has_mate = partner(state.grip, pos)
    has_mate = has_mate & big
    pvec = pos[mate] - pos
    p_sin, p_cos = bearing(pvec)
    p_gap = jnp.maximum(jnp.sqrt(jnp.sum(pvec**2, -1)) - 2 * params.robot_radius, 0.0)
    f = jnp.float32
    cols = [
        light,
        prox,
        (n_dist / size)[:, None],
        n_sin[:, None],
        n_cos[:, None],
        pos / size,
        sin_h[:, None],
        cos_h[:, None],
        attached.astype(f)[:, None],
        big.astype(f)[:, None],
        has_mate.astype(f)[:, None],
        jnp.where(has_mate, p_gap / jnp.maximum(params.carry_max_gap, 1e-6), 0.0)[:, None],
        jnp.where(has_mate, p_sin, 0.0)[:, None],
        jnp.where(has_mate, p_cos, 0.0)[:, None],
        (state.lin_vel / jnp.maximum(params.v_max, 1e-6))[:, None],
        (state.ang_vel / jnp.maximum(params.omega_max, 1e-6))[:, None],
    ]
    return jnp.concatenate(cols, axis=1).astype(jnp.float32)


def noisy(key: Array, obs: Array, params: BoxesParams) -> Array:
    """The observation with ``light_noise`` (then clipped to [0, 1]) and ``prox_noise`` added."""
    k1, k2 = jax.random.split(key)
    light = jnp.clip(add_noise(k1, obs[:, 0:8], params.light_noise), 0.0, 1.0)
    prox = add_noise(k2, obs[:, 8:16], params.prox_noise)
    return jnp.concatenate([light, prox, obs[:, 16:]], axis=1)


def global_state(state: BoxesState, params: BoxesParams, size: float) -> Array:
    """``(N, 31 + 8)``: the robot's own noise-free observation, the shares of boxes home, free
    and held, time / max_steps, the mean robot position / size (2) and the robot's vector to the
    nearest emitting box / size (2)."""
    used = state.box_status != UNUSED
    n_used = jnp.maximum(jnp.sum(used), 1)
    count = grippers(state.grip, state.box_pos.shape[0])
    emit = emitting(state.box_status, state.box_big, count)
    d2 = jnp.sum((state.pos[:, None, :] - state.box_pos[None]) ** 2, -1)
    d2 = jnp.where(emit[None], d2, jnp.inf)
    nearest = jnp.argmin(d2, 1)
    to_box = jnp.where(jnp.any(emit), state.box_pos[nearest] - state.pos, 0.0) / size
    shared = jnp.stack(
        [
            jnp.sum(state.box_status == DELIVERED) / n_used,
            jnp.sum(state.box_status == FREE) / n_used,
            jnp.sum(state.box_status == HELD) / n_used,
            state.time / jnp.maximum(params.max_steps, 1),
            jnp.mean(state.pos[:, 0]) / size,
            jnp.mean(state.pos[:, 1]) / size,
        ]
    ).astype(jnp.float32)
    n = state.pos.shape[0]
    gs = jnp.concatenate(
        [state.last_obs, jnp.broadcast_to(shared, (n, shared.shape[0])), to_box], axis=1
    )
    return gs.astype(jnp.float32)
