"""``boxes-v0``'s physical rules for boxes: gripping, carrying, dropping, delivery, placement.

Pure functions on arrays; N robots, B box slots. The rules are described in
``docs/scenarios/boxes.md`` (Mechanics).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.core import kinematics
from stigmax.scenarios.boxes.types import DELIVERED, FREE, HELD, UNUSED, BoxesParams, BoxesState

Array = jax.Array

_FAR = 1e6


def nest_of(params: BoxesParams) -> Array:
    """The nest centre ``(2,)`` float32."""
    return jnp.stack([params.nest_x, params.nest_y]).astype(jnp.float32)


def box_radius(big: Array, params: BoxesParams) -> Array:
    """``(B,)`` radius of each box slot."""
    return jnp.where(big, params.big_box_radius, params.small_box_radius)


def emitting(status: Array, big: Array, count: Array) -> Array:
    """``(B,)`` bool: the box emits light (free, or big and waiting for its second gripper)."""
    return (status == FREE) | ((status == HELD) & big & (count < 2))


def random_spots(key: Array, num: int, radius: Array, params: BoxesParams, size: float) -> Array:
    """``num`` points inside the walls by ``radius`` and at least ``box_min_nest_distance`` from
    the nest: the first of 16 uniform candidates that qualifies (else the farthest)."""
    lo = radius + 0.02
    cand = jax.random.uniform(key, (num, 16, 2), minval=lo, maxval=size - lo)
    d = jnp.sqrt(jnp.sum((cand - nest_of(params)) ** 2, -1))
    good = d >= params.box_min_nest_distance
    pick = jnp.where(jnp.any(good, 1), jnp.argmax(good, 1), jnp.argmax(d, 1))
    return cand[jnp.arange(num), pick]


def grippers(grip: Array, num_boxes: int) -> Array:
    """``(B,)`` number of robots gripping each box slot."""
    one_hot = grip[:, None] == jnp.arange(num_boxes)[None, :]
    return jnp.sum(one_hot, axis=0)


def gripper_sum(one_hot: Array, values: Array) -> Array:
    """``(B, 2)``: ``one_hot.T @ values`` for the ``(N, B)`` 0/1 gripper matrix and ``(N, 2)`` values,
    as a masked sum over the robots.

    A box has at most two grippers, so the sum has at most two nonzero terms and every order of
    summation gives the same float as the matrix product; the product was a batched dot, which
    XLA's CPU backend runs as a slow library call for these tiny shapes.
    """
    return jnp.sum(one_hot[:, :, None] * values[:, None, :], axis=0)


def carrier_mean(grip: Array, pos: Array, count: Array) -> Array:
    """``(B, 2)`` mean position of each box's grippers (0 where none)."""
    one_hot = (grip[:, None] == jnp.arange(count.shape[0])[None, :]).astype(jnp.float32)
    return gripper_sum(one_hot, pos) / jnp.maximum(count, 1)[:, None]


def carry_layout(
    grip: Array,
    pos: Array,
    heading: Array,
    state_box_pos: Array,
    box_big: Array,
    params: BoxesParams,
) -> tuple[Array, Array]:
    """Where each gripped box sits and how many grip it: a small box in front of its robot, a
    big one with two grippers at their midpoint; a waiting big box stays put."""
    b = box_big.shape[0]
    one_hot = (grip[:, None] == jnp.arange(b)[None, :]).astype(jnp.float32)  # (N, B)
    count = jnp.sum(one_hot, 0)
    mean_pos = carrier_mean(grip, pos, count)
    front = pos + (params.robot_radius + params.small_box_radius) * jnp.stack(
        [jnp.cos(heading), jnp.sin(heading)], -1
    )
    small_pos = gripper_sum(one_hot, front) / jnp.maximum(count, 1.0)[:, None]
    carried = jnp.where(box_big, count >= 2, count >= 1)
    new_pos = jnp.where(
        carried[:, None], jnp.where(box_big[:, None], mean_pos, small_pos), state_box_pos
    )
    return new_pos, count


def partner(grip: Array, pos: Array) -> tuple[Array, Array]:
    """Each robot's partner on its big box: ``(index (N,), present (N,) bool)``."""
    n = grip.shape[0]
    same = (grip[:, None] == grip[None, :]) & (grip[:, None] >= 0) & ~jnp.eye(n, dtype=bool)
    present = jnp.any(same, 1)
    return jnp.argmax(same, 1), present


def place_carriers(
    grip: Array, box_pos: Array, heading: Array, box_big: Array, params: BoxesParams, size: float
) -> tuple[Array, Array]:
    """Robots around the boxes they grip: behind a small box, side by side behind a big one
    (body gap in the middle of eq. 5's range), facing the robot's heading."""
    g = jnp.maximum(grip, 0)
    fwd = jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)
    side = jnp.stack([-fwd[:, 1], fwd[:, 0]], -1)
    big = box_big[g]
    n = grip.shape[0]
    # The lower-indexed robot of a pair goes left, the other right.
    same = (grip[:, None] == grip[None, :]) & (grip[:, None] >= 0)
    first = jnp.argmax(same, 1) == jnp.arange(n)
    half = params.robot_radius + 0.5 * (params.pair_gap_lo + params.pair_gap_hi) / 2
    small_pos = box_pos[g] - (params.robot_radius + params.small_box_radius) * fwd
    big_pos = box_pos[g] + jnp.where(first, 1.0, -1.0)[:, None] * half * side
    pos = jnp.where(big[:, None], big_pos, small_pos)
    pos = jnp.clip(pos, params.robot_radius, size - params.robot_radius)
    return pos, heading


def pair_gaps(grip: Array, pos: Array, params: BoxesParams) -> tuple[Array, Array]:
    """Whether each robot has a partner ``(N,)`` and the gap between their bodies ``(N,)``."""
    mate, has_mate = partner(grip, pos)
    gap = jnp.maximum(jnp.sqrt(jnp.sum((pos[mate] - pos) ** 2, -1)) - 2 * params.robot_radius, 0.0)
    return has_mate, gap


def drop_pairs(
    grip: Array, status: Array, pos: Array, params: BoxesParams, keep: bool
) -> tuple[Array, Array, Array, Array, Array]:
    """A pair whose body gap exceeds ``carry_max_gap`` drops its big box (unless ``keep``: task
    transport's layout is fixed). Returns ``grip, status``, the dropped boxes ``(B,)``, whether
    each robot still has a partner ``(N,)`` and the pair gaps ``(N,)``."""
    has_mate, gap = pair_gaps(grip, pos, params)
    lost = has_mate & (gap > params.carry_max_gap)
    own = grip[:, None] == jnp.arange(status.shape[0])[None, :]
    dropped = jnp.any(lost[:, None] & own, 0)  # (B,)
    if not keep:
        grip = jnp.where(lost, -1, grip)
        status = jnp.where(dropped, FREE, status)
    return grip, status, dropped, has_mate & ~lost, gap


def all_home(old_status: Array, status: Array) -> Array:
    """``()`` bool: every box in play (``old_status`` not UNUSED) is delivered."""
    used = old_status != UNUSED
    return (jnp.sum(used) > 0) & jnp.all(~used | (status == DELIVERED))


def delivered_boxes(
    grip: Array, status: Array, box_big: Array, pos: Array, params: BoxesParams
) -> Array:
    """``(B,)`` bool: a carried box whose carriers' centre is within ``nest_radius`` of the nest."""
    count = grippers(grip, box_big.shape[0])
    carried = (status == HELD) & jnp.where(box_big, count >= 2, count >= 1)
    home = (
        jnp.sqrt(jnp.sum((carrier_mean(grip, pos, count) - nest_of(params)) ** 2, -1))
        <= params.nest_radius
    )
    return carried & home


def replace_transported(
    key: Array, state: BoxesState, again: Array, spot: Array, params: BoxesParams, size: float
) -> BoxesState:
    """Task transport: a delivered or dropped box ``again (B,)`` reappears at ``spot`` gripped by
    the same robots, placed around it with a new heading (a new sub-episode of the module's task)."""
    grip, big = state.grip, state.box_big
    b = big.shape[0]
    box_pos = jnp.where(again[:, None], spot, state.box_pos)
    new_head = jax.random.uniform(key, (b,), minval=-jnp.pi, maxval=jnp.pi)
    h_new = new_head[jnp.maximum(grip, 0)]
    placed, _ = place_carriers(grip, box_pos, h_new, big, params, size)
    carrier_of = grip[:, None] == jnp.arange(b)[None, :]
    moved = jnp.any(carrier_of & again[None, :], 1)
    pos = jnp.where(moved[:, None], placed, state.pos)
    heading = jnp.where(moved, h_new, state.heading)
    box_pos, _ = carry_layout(grip, pos, heading, box_pos, big, params)
    return state.replace(pos=pos, heading=heading, box_pos=box_pos)


def release(
    state: BoxesState, deliver: Array, delivering: Array, spot: Array, params: BoxesParams
) -> BoxesState:
    """Tasks forage and search: delivered boxes go home (or, with ``respawn``, reappear free at
    ``spot``) and their carriers let go."""
    respawn = deliver & params.respawn
    status = jnp.where(respawn, FREE, jnp.where(deliver, DELIVERED, state.box_status))
    box_pos = jnp.where(respawn[:, None], spot, state.box_pos)
    grip = jnp.where(delivering, -1, state.grip)
    return state.replace(grip=grip, box_status=status, box_pos=box_pos)


def grip_boxes(state: BoxesState, params: BoxesParams) -> tuple[BoxesState, Array]:
    """Task forage: each free-handed robot grips the nearest emitting box within ``grip_distance``
    and ``grip_angle`` (lowest index first while the box has room); the boxes take their carry
    layout. Returns the state and the number of new grips."""
    grip, status, box_pos, box_big = state.grip, state.box_status, state.box_pos, state.box_big
    pos, heading = state.pos, state.heading
    n, b = grip.shape[0], box_big.shape[0]
    slot = jnp.arange(b)
    radius = box_radius(box_big, params)
    count = grippers(grip, b)
    emit = emitting(status, box_big, count)
    dx = box_pos[None, :, 0] - pos[:, None, 0]
    dy = box_pos[None, :, 1] - pos[:, None, 1]
    gap = jnp.sqrt(dx**2 + dy**2) - params.robot_radius - radius[None, :]
    bearing = kinematics.wrap_angle(jnp.arctan2(dy, dx) - heading[:, None])
    reach = (
        emit[None, :]
        & (grip < 0)[:, None]
        & (gap <= params.grip_distance)
        & (jnp.abs(bearing) <= params.grip_angle)
    )
    choice = jnp.where(jnp.any(reach, 1), jnp.argmin(jnp.where(reach, gap, _FAR), 1), -1)
    capacity = jnp.where(box_big, 2, 1) - count  # (B,)
    same = (choice[:, None] == choice[None, :]) & (choice[:, None] >= 0)
    rank = jnp.sum(same & (jnp.arange(n)[None, :] < jnp.arange(n)[:, None]), 1)
    accept = (choice >= 0) & (rank < capacity[jnp.maximum(choice, 0)])
    grip = jnp.where(accept, choice, grip).astype(jnp.int32)
    status = jnp.where(jnp.any(accept[:, None] & (choice[:, None] == slot), 0), HELD, status)
    box_pos, _ = carry_layout(grip, pos, heading, box_pos, box_big, params)
    new = state.replace(grip=grip, box_status=status, box_pos=box_pos)
    return new, jnp.sum(accept).astype(jnp.int32)
