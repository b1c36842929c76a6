"""Range sensors (raycasts) and sensor noise.

Every raycast takes origins ``(N, 2)`` and *absolute* ray angles ``(N, R)`` in radians (0 = +x,
counter-clockwise), so a scenario builds its own ray fan (``heading[:, None] + offsets[None, :]``)
and every sensor shares it. Each returns the distance along each ray to the first surface,
``max_range`` on a miss, shape ``(N, R)`` float32. A ray starting inside a shape reads 0: an agent
pressed into an obstacle must not see through it.

Everything is closed form (ray–box slabs, ray–disc quadratic), no ray marching, so the cost is one
elementwise ``(N, R, M)`` pass per shape type and the result is exact up to float32 rounding.
Misses are carried as a large finite number rather than ``inf`` so that no ``0 · inf`` NaN can
appear.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.core.arena import Obstacles

Array = jax.Array

_FAR = 1e9
# Direction components smaller than this are treated as exactly parallel to an axis.
_PARALLEL = 1e-12


def _directions(angles: Array) -> tuple[Array, Array]:
    return jnp.cos(angles).astype(jnp.float32), jnp.sin(angles).astype(jnp.float32)


def _slab(o: Array, d: Array, lo: Array, hi: Array) -> tuple[Array, Array]:
    """Entry and exit ray parameters of the slab ``lo <= o + t·d <= hi`` (broadcasting).

    A ray parallel to the slab is inside it for all ``t`` or for none.
    """
    parallel = jnp.abs(d) < _PARALLEL
    inv = 1.0 / jnp.where(parallel, 1.0, d)
    t1 = (lo - o) * inv
    t2 = (hi - o) * inv
    inside = (o >= lo) & (o <= hi)
    t_in = jnp.where(parallel, jnp.where(inside, -_FAR, _FAR), jnp.minimum(t1, t2))
    t_out = jnp.where(parallel, jnp.where(inside, _FAR, -_FAR), jnp.maximum(t1, t2))
    return t_in, t_out


def raycast_walls(
    origins: Array,
    angles: Array,
    max_range: Array | float,
    width: Array | float,
    height: Array | float,
) -> Array:
    """Distance along each ray to the arena box ``[0, width] × [0, height]``: ``(N, R)``.

    Assumes origins inside the box (an origin outside reads 0 on rays pointing further out).
    """
    dx, dy = _directions(angles)  # (N, R)
    ox, oy = origins[:, 0:1], origins[:, 1:2]  # (N, 1)
    # Leaving the box through the wall the ray points at; the other axis never limits it.
    _, tx = _slab(ox, dx, 0.0, width)
    _, ty = _slab(oy, dy, 0.0, height)
    t = jnp.maximum(jnp.minimum(tx, ty), 0.0)
    return jnp.minimum(t, max_range).astype(jnp.float32)


def _ray_discs(
    fx: Array, fy: Array, r: Array, ok: Array, dx: Array, dy: Array, max_range: Array | float
) -> Array:
    """First hit of ``(N, R)`` rays on ``(N, M)`` discs; ``f`` is origin minus centre.

    Uses the perpendicular offset ``f × d`` rather than the textbook ``b² - c`` discriminant,
    which cancels catastrophically in float32 for discs far from the origin.
    """
    fx, fy, r, ok = fx[:, None, :], fy[:, None, :], r[:, None, :], ok[:, None, :]
    dx, dy = dx[:, :, None], dy[:, :, None]  # (N, R, 1)
    along = fx * dx + fy * dy  # (N, R, M): f · d, negative when the disc is ahead
    perp = fx * dy - fy * dx
    disc = r * r - perp * perp
    t = -along - jnp.sqrt(jnp.maximum(disc, 0.0))
    inside = fx * fx + fy * fy <= r * r  # (N, 1, M)
    hit = (disc >= 0.0) & (t >= 0.0)
    dist = jnp.where(inside, 0.0, jnp.where(hit, t, _FAR))
    dist = jnp.where(ok, dist, _FAR)
    return jnp.minimum(jnp.min(dist, axis=-1), max_range).astype(jnp.float32)


def raycast_circles(
    origins: Array, angles: Array, obstacles: Obstacles, max_range: Array | float
) -> Array:
    """Distance along each ray to the nearest active circular obstacle: ``(N, R)``."""
    n, num_rays = angles.shape
    if obstacles.circles.shape[0] == 0:
        return jnp.full((n, num_rays), max_range, jnp.float32)
    c = obstacles.circles  # (M, 3)
    fx = origins[:, 0:1] - c[None, :, 0]  # (N, M)
    fy = origins[:, 1:2] - c[None, :, 1]
    r = jnp.broadcast_to(c[None, :, 2], fx.shape)
    ok = jnp.broadcast_to(obstacles.circle_active[None, :], fx.shape)
    dx, dy = _directions(angles)
    return _ray_discs(fx, fy, r, ok, dx, dy, max_range)


def raycast_rects(
    origins: Array, angles: Array, obstacles: Obstacles, max_range: Array | float
) -> Array:
    """Distance along each ray to the nearest active rectangle (slab method): ``(N, R)``."""
    n, num_rays = angles.shape
    if obstacles.rects.shape[0] == 0:
        return jnp.full((n, num_rays), max_range, jnp.float32)
    rc = obstacles.rects  # (M, 4)
    dx, dy = _directions(angles)
    ox, oy = origins[:, 0, None, None], origins[:, 1, None, None]  # (N, 1, 1)
    tx_in, tx_out = _slab(ox, dx[:, :, None], rc[:, 0], rc[:, 2])  # (N, R, M)
    ty_in, ty_out = _slab(oy, dy[:, :, None], rc[:, 1], rc[:, 3])
    t_in = jnp.maximum(tx_in, ty_in)
    t_out = jnp.minimum(tx_out, ty_out)
    hit = obstacles.rect_active & (t_in <= t_out) & (t_out >= 0.0)
    dist = jnp.where(hit, jnp.maximum(t_in, 0.0), _FAR)  # t_in < 0 <= t_out: origin inside
    return jnp.minimum(jnp.min(dist, axis=-1), max_range).astype(jnp.float32)


def raycast_obstacles(
    origins: Array, angles: Array, obstacles: Obstacles, max_range: Array | float
) -> Array:
    """Distance along each ray to the nearest active obstacle of either shape: ``(N, R)``."""
    return jnp.minimum(
        raycast_circles(origins, angles, obstacles, max_range),
        raycast_rects(origins, angles, obstacles, max_range),
    )


def raycast_discs(
    origins: Array,
    angles: Array,
    centres: Array,
    radii: Array | float,
    visible: Array,
    max_range: Array | float,
) -> Array:
    """Distance along each ray to the nearest disc that origin ``i`` can see: ``(N, R)``.

    Unlike :func:`raycast_circles`, whose obstacles are the same for every origin, ``visible``
    ``(N, M)`` is per origin: a robot does not see the box in its own gripper, while every other
    robot does.

    Args:
        origins: ``(N, 2)`` ray origins.
        angles: ``(N, R)`` absolute ray angles.
        centres: ``(M, 2)`` disc centres.
        radii: scalar or ``(M,)`` radii; may be traced.
        visible: ``(N, M)`` bool, disc ``m`` exists for origin ``n``.
        max_range: sensor range.
    """
    n, num_rays = angles.shape
    m = centres.shape[0]
    if m == 0:
        return jnp.full((n, num_rays), max_range, jnp.float32)
    fx = origins[:, 0:1] - centres[None, :, 0]
    fy = origins[:, 1:2] - centres[None, :, 1]
    r = jnp.broadcast_to(jnp.asarray(radii, jnp.float32), (m,))[None, :] * jnp.ones((n, 1))
    dx, dy = _directions(angles)
    return _ray_discs(fx, fy, r, visible, dx, dy, max_range)


def raycast_agents(
    origins: Array,
    angles: Array,
    agent_pos: Array,
    agent_radius: Array | float,
    alive: Array,
    max_range: Array | float,
    *,
    exclude_self: bool = True,
    candidates: tuple[Array, Array] | None = None,
) -> Array:
    """Distance along each ray to the nearest other alive agent's disc: ``(N, R)``.

    Dead origins are not masked (their rays are cast like any other); the environment's alive mask
    zeroes their observations.

    Args:
        origins: ``(N, 2)`` ray origins; with ``exclude_self`` origin ``i`` is agent ``i``.
        angles: ``(N, R)`` absolute ray angles.
        agent_pos: ``(A, 2)`` disc centres.
        agent_radius: disc radius, scalar or ``(A,)``; may be traced.
        alive: ``(A,)`` bool; dead agents are transparent.
        max_range: sensor range.
        exclude_self: ignore agent ``i``'s own disc on origin ``i``'s rays (static; needs
            ``N == A``).
        candidates: ``(idx (N, C), valid (N, C))``, e.g. from
            :func:`stigmax.core.spatial.grid_candidates` with ``cell_size >= max_range +
            agent_radius``: only those discs are tested, ``O(N·R·C)`` instead of ``O(N·R·A)``.
            Discs outside the candidate lists are invisible. ``None``: all-pairs.

    Returns:
        ``(N, R)`` float32 distances.
    """
    n = origins.shape[0]
    a = agent_pos.shape[0]
    if exclude_self and n != a:
        raise ValueError(f"exclude_self needs one origin per agent, got {n} origins and {a} agents")
    radius = jnp.broadcast_to(jnp.asarray(agent_radius, jnp.float32), (a,))
    if candidates is None:
        cand = jnp.broadcast_to(jnp.arange(a, dtype=jnp.int32)[None, :], (n, a))
        ok = jnp.broadcast_to(alive[None, :], (n, a))
    else:
        cand, valid = candidates
        ok = valid & alive[cand]
    if exclude_self:
        ok = ok & (cand != jnp.arange(n, dtype=jnp.int32)[:, None])
    if candidates is None:
        fx = origins[:, 0:1] - agent_pos[None, :, 0]  # (N, A)
        fy = origins[:, 1:2] - agent_pos[None, :, 1]
        r = jnp.broadcast_to(radius[None, :], (n, a))
    else:
        fx = origins[:, 0:1] - agent_pos[:, 0][cand]  # (N, C)
        fy = origins[:, 1:2] - agent_pos[:, 1][cand]
        r = radius[cand]
    dx, dy = _directions(angles)
    return _ray_discs(fx, fy, r, ok, dx, dy, max_range)


def add_noise(key: Array, x: Array, std: Array | float) -> Array:
    """``x`` plus independent Gaussian noise of standard deviation ``std`` (broadcastable, traced).

    ``std == 0`` returns ``x`` exactly, so a noise-free sweep point needs no separate code path. For a
    scalar ``std`` the draw is skipped by a ``lax.cond`` when it is 0: drawing normals is ~10% of a
    foraging step on CPU. (Under a ``vmap`` over params the condition is batched and both sides run.)
    """
    x = jnp.asarray(x, jnp.float32)
    std = jnp.asarray(std, jnp.float32)

    def noisy() -> Array:
        return x + std * jax.random.normal(key, x.shape, jnp.float32)

    if std.ndim == 0:
        return jax.lax.cond(std > 0, noisy, lambda: x)
    return noisy()
