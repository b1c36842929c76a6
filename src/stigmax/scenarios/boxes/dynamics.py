"""How ``boxes-v0``'s bodies move: wandering boxes, wheel commands, contacts, the initial layout."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.core import kinematics
from stigmax.core.collisions import resolve_agent_collisions
from stigmax.scenarios.boxes.mechanics import (
    box_radius,
    nest_of,
    place_carriers,
    random_spots,
)
from stigmax.scenarios.boxes.types import FREE, HELD, UNUSED, BoxesParams

Array = jax.Array


def wander_boxes(
    key: Array,
    box_pos: Array,
    box_heading: Array,
    free: Array,
    radius: Array,
    params: BoxesParams,
    size: float,
) -> tuple[Array, Array]:
    """Free boxes drive on (``moving_boxes``) with a diffusing heading and reflect off the walls;
    returns ``box_pos (B, 2), box_heading (B,)``."""
    b, dt = box_pos.shape[0], params.dt
    turn = params.box_turn_std * jnp.sqrt(dt) * jax.random.normal(key, (b,))
    bh = kinematics.wrap_angle(box_heading + turn)
    step = jnp.where(free & params.moving_boxes, params.box_speed * dt, 0.0)
    bp = box_pos + step[:, None] * jnp.stack([jnp.cos(bh), jnp.sin(bh)], -1)
    lo, hi = radius[:, None], size - radius[:, None]
    out_lo, out_hi = bp < lo, bp > hi
    bp = jnp.where(out_lo, 2 * lo - bp, jnp.where(out_hi, 2 * hi - bp, bp))
    bp = jnp.clip(bp, lo, hi)
    flip_x = out_lo[:, 0] | out_hi[:, 0]
    flip_y = out_lo[:, 1] | out_hi[:, 1]
    bh = jnp.where(flip_x, jnp.pi - bh, bh)
    bh = kinematics.wrap_angle(jnp.where(flip_y, -bh, bh))
    return jnp.where(free[:, None], bp, box_pos), bh


def wheel_command(
    actions: Array, grip: Array, box_big: Array, count: Array, params: BoxesParams
) -> tuple[Array, Array, Array]:
    """Wheel fractions ``(N, 2)`` to ``(v, ω)`` within the limits; a lone gripper of a big box is
    anchored (``v = 0``). Returns ``v, ω, waiting``, ``(N,)`` each."""
    act = jnp.clip(actions.astype(jnp.float32), -1.0, 1.0)
    left, right = act[:, 0] * params.v_max, act[:, 1] * params.v_max
    v, w = kinematics.wheels_to_unicycle(left, right, params.wheel_base)
    v = jnp.clip(v, 0.0, params.v_max)
    w = jnp.clip(w, -params.omega_max, params.omega_max)
    gripped = jnp.maximum(grip, 0)
    waiting = (grip >= 0) & box_big[gripped] & (count[gripped] < 2)
    return jnp.where(waiting, 0.0, v), w, waiting


def push_apart(
    pos: Array,
    old_pos: Array,
    waiting: Array,
    grip: Array,
    box_pos: Array,
    box_status: Array,
    radius: Array,
    params: BoxesParams,
    size: float,
) -> tuple[Array, Array]:
    """Robots apart, out of solid boxes other than their own, inside the walls; an anchored robot
    stays at ``old_pos``. Returns the positions and ``(N,)`` bool robot–robot contact."""
    n, b = pos.shape[0], box_pos.shape[0]
    alive = jnp.ones((n,), bool)
    pos, contacts = resolve_agent_collisions(
        pos, alive, params.robot_radius, world_size=(size, size)
    )
    solid = (box_status == FREE) | (box_status == HELD)
    own = grip[:, None] == jnp.arange(b)[None, :]
    dx = pos[:, None, 0] - box_pos[None, :, 0]
    dy = pos[:, None, 1] - box_pos[None, :, 1]
    dist = jnp.sqrt(dx**2 + dy**2)
    safe = jnp.maximum(dist, 1e-6)
    depth = radius[None, :] + params.robot_radius - dist
    push = jnp.where(solid[None, :] & ~own & (depth > 0), depth, 0.0)
    pos = pos + jnp.stack([jnp.sum(push * dx / safe, 1), jnp.sum(push * dy / safe, 1)], -1)
    pos = jnp.where(waiting[:, None], old_pos, pos)  # the anchor holds
    pos = jnp.clip(pos, params.robot_radius, size - params.robot_radius)
    return pos, contacts > 0


def spawn_transport(
    k_box: Array, k_head: Array, params: BoxesParams, n: int, b: int, size: float
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """Task transport's start: every robot grips a box at a random place, the first
    ``2 · min(num_big_boxes, N // 2)`` in pairs on big ones. Returns ``grip, box_big, box_pos,
    pos, heading, status``."""
    slot = jnp.arange(b)
    pairs = jnp.minimum(params.num_big_boxes, n // 2)
    robot = jnp.arange(n)
    paired = robot < 2 * pairs
    grip = jnp.where(paired, robot // 2, pairs + robot - 2 * pairs).astype(jnp.int32)
    box_big = slot < pairs
    used = slot < pairs + n - 2 * pairs
    radius = box_radius(box_big, params)
    box_pos = random_spots(k_box, b, jnp.max(radius) + 0.12, params, size)
    heading = jax.random.uniform(k_head, (n,), minval=-jnp.pi, maxval=jnp.pi)
    box_head = heading[jnp.minimum(2 * slot, n - 1)]  # a pair shares its first robot's
    heading = jnp.where(paired, box_head[grip], heading)
    pos, heading = place_carriers(grip, box_pos, heading, box_big, params, size)
    status = jnp.where(used, HELD, UNUSED).astype(jnp.int32)
    return grip, box_big, box_pos, pos, heading, status


def spawn_free(
    k_box: Array,
    k_pos: Array,
    k_head: Array,
    params: BoxesParams,
    n: int,
    b: int,
    size: float,
    anywhere: bool,
) -> tuple[Array, Array, Array, Array, Array]:
    """Tasks forage and search: free boxes (a drawn count with ``min_boxes`` > 0, big ones first)
    and robots near the nest (``anywhere``: uniform in the arena). Returns ``box_big, box_pos,
    pos, heading, status``."""
    slot = jnp.arange(b)
    lo_n = jnp.where(params.min_boxes > 0, params.min_boxes, params.num_boxes)
    n_used = jax.random.randint(jax.random.fold_in(k_box, 2), (), lo_n, params.num_boxes + 1)
    box_big = slot < jnp.minimum(params.num_big_boxes, n_used)
    used = slot < n_used
    radius = box_radius(box_big, params)
    box_pos = random_spots(k_box, b, jnp.max(radius), params, size)
    if anywhere:
        lo = params.robot_radius + 0.02
        pos = jax.random.uniform(k_pos, (n, 2), minval=lo, maxval=size - lo)
    else:
        r = params.spawn_radius * jnp.sqrt(jax.random.uniform(k_pos, (n,)))
        a = jax.random.uniform(jax.random.fold_in(k_pos, 1), (n,), maxval=2 * jnp.pi)
        pos = nest_of(params) + jnp.stack([r * jnp.cos(a), r * jnp.sin(a)], -1)
        lo = params.robot_radius
        pos = jnp.clip(pos, lo, size - lo)
    pos, _ = resolve_agent_collisions(
        pos,
        jnp.ones((n,), bool),
        params.robot_radius,
        world_size=(size, size),
        iterations=4,
    )
    pos = jnp.clip(pos, params.robot_radius, size - params.robot_radius)
    heading = jax.random.uniform(k_head, (n,), minval=-jnp.pi, maxval=jnp.pi)
    status = jnp.where(used, FREE, UNUSED).astype(jnp.int32)
    return box_big, box_pos, pos, heading, status
