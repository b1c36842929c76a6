"""The arena: rectangular bounds with walls, circular and rectangular obstacles, collision-free spawning.

Obstacles live in fixed slots with an ``active`` mask, so an obstacle-density sweep changes how many
slots are active, not array shapes, and one compile serves every density.

Coordinates are world units (metres), origin at the bottom-left corner, the arena spanning
``[0, width] × [0, height]``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array

_FAR = 1e9


@struct.dataclass
class Obstacles:
    """Fixed obstacle slots; inactive slots are ignored everywhere."""

    circles: Array  # (Mc, 3) float32: centre x, centre y, radius
    circle_active: Array  # (Mc,) bool
    rects: Array  # (Mr, 4) float32: x_min, y_min, x_max, y_max
    rect_active: Array  # (Mr,) bool

    @staticmethod
    def empty(max_circles: int = 0, max_rects: int = 0) -> Obstacles:
        """No active obstacles, with the given number of slots."""
        return Obstacles(
            circles=jnp.zeros((max_circles, 3), jnp.float32),
            circle_active=jnp.zeros((max_circles,), bool),
            rects=jnp.zeros((max_rects, 4), jnp.float32),
            rect_active=jnp.zeros((max_rects,), bool),
        )


def circle_distance(points: Array, obstacles: Obstacles) -> Array:
    """Signed distance from each point to the nearest active circle surface: ``(P,)``.

    Negative inside a circle; ``1e9`` when no circle is active.
    """
    if obstacles.circles.shape[0] == 0:
        return jnp.full(points.shape[:1], _FAR, jnp.float32)
    c = obstacles.circles
    d = (
        jnp.sqrt(
            (points[:, None, 0] - c[None, :, 0]) ** 2 + (points[:, None, 1] - c[None, :, 1]) ** 2
        )
        - c[None, :, 2]
    )
    d = jnp.where(obstacles.circle_active[None, :], d, _FAR)
    return jnp.min(d, axis=1)


def rect_distance(points: Array, obstacles: Obstacles) -> Array:
    """Signed distance from each point to the nearest active rectangle: ``(P,)``, negative inside."""
    if obstacles.rects.shape[0] == 0:
        return jnp.full(points.shape[:1], _FAR, jnp.float32)
    r = obstacles.rects
    cx = (r[:, 0] + r[:, 2]) / 2
    cy = (r[:, 1] + r[:, 3]) / 2
    hx = (r[:, 2] - r[:, 0]) / 2
    hy = (r[:, 3] - r[:, 1]) / 2
    qx = jnp.abs(points[:, None, 0] - cx[None]) - hx[None]
    qy = jnp.abs(points[:, None, 1] - cy[None]) - hy[None]
    outside = jnp.sqrt(jnp.maximum(qx, 0.0) ** 2 + jnp.maximum(qy, 0.0) ** 2)
    inside = jnp.minimum(jnp.maximum(qx, qy), 0.0)
    d = jnp.where(obstacles.rect_active[None, :], outside + inside, _FAR)
    return jnp.min(d, axis=1)


def obstacle_distance(points: Array, obstacles: Obstacles) -> Array:
    """Signed distance to the nearest active obstacle of either shape: ``(P,)``."""
    return jnp.minimum(circle_distance(points, obstacles), rect_distance(points, obstacles))


def wall_distance(points: Array, width: Array | float, height: Array | float) -> Array:
    """Distance from each point to the nearest of the four walls: ``(P,)``, negative outside."""
    x, y = points[:, 0], points[:, 1]
    return jnp.minimum(jnp.minimum(x, width - x), jnp.minimum(y, height - y))


def push_out(
    pos: Array,
    radius: Array | float,
    obstacles: Obstacles,
    width: Array | float,
    height: Array | float,
) -> tuple[Array, Array, Array]:
    """Moves discs of ``radius`` out of obstacles and inside the walls.

    Each overlapping disc is moved along the contact normal to touch the surface, circles first,
    then rectangles, then the walls (so no disc ever ends outside the arena).

    Args:
        pos: ``(N, 2)`` disc centres.
        radius: disc radius.
        obstacles: the obstacle slots.
        width: arena width.
        height: arena height.

    Returns:
        ``(new_pos (N, 2), hit_obstacle (N,) bool, hit_wall (N,) bool)``.
    """
    hit_obstacle = jnp.zeros(pos.shape[:1], bool)
    if obstacles.circles.shape[0]:
        c = obstacles.circles
        dx = pos[:, None, 0] - c[None, :, 0]
        dy = pos[:, None, 1] - c[None, :, 1]
        dist = jnp.sqrt(dx**2 + dy**2)
        safe = jnp.maximum(dist, 1e-6)
        depth = c[None, :, 2] + radius - dist  # > 0 when overlapping
        overlap = (depth > 0) & obstacles.circle_active[None, :]
        # A centre exactly on the circle centre is pushed along +x.
        nx = jnp.where(dist > 1e-6, dx / safe, 1.0)
        ny = jnp.where(dist > 1e-6, dy / safe, 0.0)
        push = jnp.where(overlap, depth, 0.0)
        pos = pos + jnp.stack([jnp.sum(push * nx, 1), jnp.sum(push * ny, 1)], axis=-1)
        hit_obstacle = hit_obstacle | jnp.any(overlap, axis=1)
    if obstacles.rects.shape[0]:
        r = obstacles.rects
        px, py = pos[:, None, 0], pos[:, None, 1]
        qx = jnp.clip(px, r[None, :, 0], r[None, :, 2])
        qy = jnp.clip(py, r[None, :, 1], r[None, :, 3])
        dx, dy = px - qx, py - qy
        dist = jnp.sqrt(dx**2 + dy**2)
        inside = dist < 1e-9
        # Outside: push along the vector from the closest point. Inside: leave by the nearest side.
        safe = jnp.maximum(dist, 1e-9)
        out_x = jnp.where(dist < radius, dx / safe * (radius - dist), 0.0)
        out_y = jnp.where(dist < radius, dy / safe * (radius - dist), 0.0)
        to_left = px - r[None, :, 0] + radius
        to_right = r[None, :, 2] - px + radius
        to_bottom = py - r[None, :, 1] + radius
        to_top = r[None, :, 3] - py + radius
        m = jnp.minimum(jnp.minimum(to_left, to_right), jnp.minimum(to_bottom, to_top))
        in_x = jnp.where(m == to_left, -to_left, jnp.where(m == to_right, to_right, 0.0))
        in_y = jnp.where(
            (m == to_bottom) & (m != to_left) & (m != to_right),
            -to_bottom,
            jnp.where((m == to_top) & (m != to_left) & (m != to_right), to_top, 0.0),
        )
        mx = jnp.where(inside, in_x, out_x)
        my = jnp.where(inside, in_y, out_y)
        overlap = (inside | (dist < radius)) & obstacles.rect_active[None, :]
        mx = jnp.where(overlap, mx, 0.0)
        my = jnp.where(overlap, my, 0.0)
        pos = pos + jnp.stack([jnp.sum(mx, 1), jnp.sum(my, 1)], axis=-1)
        hit_obstacle = hit_obstacle | jnp.any(overlap, axis=1)
    clipped = jnp.stack(
        [jnp.clip(pos[:, 0], radius, width - radius), jnp.clip(pos[:, 1], radius, height - radius)],
        axis=-1,
    )
    hit_wall = jnp.any(jnp.abs(clipped - pos) > 1e-7, axis=1)
    return clipped, hit_obstacle, hit_wall


def spawn_discs(
    key: Array,
    num: int,
    radius: Array | float,
    region: Array,
    obstacles: Obstacles,
    width: Array | float,
    height: Array | float,
    *,
    gap: Array | float = 0.0,
    keep_out: Array | None = None,
    tries: int = 16,
) -> tuple[Array, Array]:
    """Places ``num`` discs one after another so that none overlaps another, an obstacle or a wall.

    Each disc draws ``tries`` uniform candidates in ``region`` and takes the first one that is clear
    by ``gap`` of every obstacle, wall, earlier disc and keep-out disc. When none is clear (a crowded
    region), it takes the candidate with the most clearance and reports ``ok = False`` for it, so the
    caller can see it instead of looping forever.

    Args:
        key: PRNG key.
        num: number of discs (static).
        radius: disc radius.
        region: ``(4,)`` box ``x_min, y_min, x_max, y_max`` to draw centres from.
        obstacles: obstacles to avoid.
        width: arena width.
        height: arena height.
        gap: extra clearance.
        keep_out: optional ``(K, 3)`` discs ``x, y, r`` to avoid (e.g. the nest); ``r <= 0`` disables.
        tries: candidates per disc (static).

    Returns:
        ``(centres (num, 2), ok (num,) bool)``.
    """
    lo = region[:2]
    hi = region[2:]
    cand = jax.random.uniform(key, (num, tries, 2), minval=lo, maxval=hi)

    static_clear = (
        jnp.minimum(
            obstacle_distance(cand.reshape(-1, 2), obstacles),
            wall_distance(cand.reshape(-1, 2), width, height),
        ).reshape(num, tries)
        - radius
    )
    if keep_out is not None and keep_out.shape[0]:
        dk = (
            jnp.sqrt(
                (cand[..., None, 0] - keep_out[:, 0]) ** 2
                + (cand[..., None, 1] - keep_out[:, 1]) ** 2
            )
            - keep_out[:, 2]
            - radius
        )
        dk = jnp.where(keep_out[:, 2] > 0, dk, _FAR)
        static_clear = jnp.minimum(static_clear, jnp.min(dk, axis=-1))

    def place(placed: Array, i: Array) -> tuple[Array, tuple[Array, Array]]:
        c = cand[i]  # (tries, 2)
        d = jnp.sqrt(
            (c[:, None, 0] - placed[None, :, 0]) ** 2 + (c[:, None, 1] - placed[None, :, 1]) ** 2
        )
        clear = jnp.minimum(static_clear[i], jnp.min(d, axis=1) - 2 * radius)
        good = clear >= gap
        pick = jnp.where(jnp.any(good), jnp.argmax(good), jnp.argmax(clear))
        chosen = c[pick]
        return placed.at[i].set(chosen), (chosen, good[pick])

    far = jnp.full((num, 2), _FAR, jnp.float32)
    _, (centres, ok) = jax.lax.scan(place, far, jnp.arange(num))
    return centres.astype(jnp.float32), ok


def random_obstacles(
    k_radii: Array,
    k_centres: Array,
    k_rects: Array,
    max_circles: int,
    max_rects: int,
    params: Any,
    bounds: Array,
    size: Array | float,
    keep_out: Array | None = None,
) -> Obstacles:
    """A random obstacle layout: ``max_circles`` discs, then ``max_rects`` axis-aligned rectangles.

    The scenarios with obstacles (``foraging-v0``, ``flocking-v0``) share this, so "obstacle
    density" means the same thing in each. ``params`` supplies ``num_circle_obstacles`` /
    ``num_rect_obstacles`` (the active share of the slots: inactive ones are laid out too, so
    raising the count in a curriculum adds obstacles without moving the others),
    ``circle_min_radius`` / ``circle_max_radius``, ``rect_min_length`` / ``rect_max_length`` (long
    side), ``rect_min_width`` / ``rect_max_width`` (short side; which side lies along x is a coin
    flip) and ``obstacle_gap``. Centres are placed by :func:`spawn_discs` inside ``bounds`` with the
    largest possible footprint as clearance, so every obstacle is clear of the walls, of the
    ``keep_out`` discs and of those placed before it by ``obstacle_gap``; rectangles avoid the discs.
    """

    def place(key: Array, count: int, clearance: Array, placed: Obstacles) -> Array:
        centres, _ = spawn_discs(
            key,
            count,
            clearance,
            bounds,
            placed,
            size,
            size,
            gap=params.obstacle_gap,
            keep_out=keep_out,
        )
        return centres

    obstacles = Obstacles.empty(max_circles, max_rects)
    if max_circles:
        radii = jax.random.uniform(
            k_radii,
            (max_circles,),
            minval=params.circle_min_radius,
            maxval=params.circle_max_radius,
        )
        # Nothing placed yet: zero slots, not empty ones (XLA would constant-fold them slowly).
        centres = place(k_centres, max_circles, params.circle_max_radius, Obstacles.empty())
        obstacles = obstacles.replace(
            circles=jnp.concatenate([centres, radii[:, None]], axis=1).astype(jnp.float32),
            circle_active=jnp.arange(max_circles) < params.num_circle_obstacles,
        )
    if max_rects:
        k_long, k_short, k_flip, k_place = jax.random.split(k_rects, 4)
        long_side = jax.random.uniform(
            k_long, (max_rects,), minval=params.rect_min_length, maxval=params.rect_max_length
        )
        short_side = jax.random.uniform(
            k_short, (max_rects,), minval=params.rect_min_width, maxval=params.rect_max_width
        )
        flip = jax.random.bernoulli(k_flip, 0.5, (max_rects,))
        ext = jnp.stack(
            [jnp.where(flip, long_side, short_side), jnp.where(flip, short_side, long_side)], 1
        )
        half_diagonal = jnp.sqrt(params.rect_max_length**2 + params.rect_max_width**2) / 2
        circles_only = obstacles.replace(rects=jnp.zeros((0, 4)), rect_active=jnp.zeros(0, bool))
        centres = place(k_place, max_rects, half_diagonal, circles_only)
        obstacles = obstacles.replace(
            rects=jnp.concatenate([centres - ext / 2, centres + ext / 2], 1).astype(jnp.float32),
            rect_active=jnp.arange(max_rects) < params.num_rect_obstacles,
        )
    return obstacles
