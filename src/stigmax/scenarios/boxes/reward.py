"""``boxes-v0``'s rewards: the document's eq. 1–2 (search) and eq. 3–7 (transport), per task."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.boxes.types import BoxesParams, BoxesState

Array = jax.Array


def nest_terms(pos: Array, heading: Array, nest: Array) -> tuple[Array, Array]:
    """Each robot's distance to the nest ``d`` and ``cos α`` of the nest's bearing, ``(N,)``."""
    d_cur = jnp.sqrt(jnp.sum((pos - nest) ** 2, -1))
    nvec = nest[None] - pos
    return d_cur, jnp.cos(jnp.arctan2(nvec[:, 1], nvec[:, 0]) - heading)


def search_reward(light_now: Array, light_prev: Array, params: BoxesParams) -> tuple[Array, Array]:
    """Eq. 1–2 on the noise-free front pair ``(N, 2)``: the reward ``(N,)`` and whether a front
    reading passes ``find_threshold`` ``(N,)``."""
    found = jnp.any(light_now > params.find_threshold, 1)
    return jnp.mean(light_now - light_prev, 1) + params.find_reward * found, found


def transport_reward(
    d_prev: Array,
    d_cur: Array,
    cos_a: Array,
    partner_now: Array,
    pair_gap: Array,
    params: BoxesParams,
) -> Array:
    """Eq. 3–7: progress to the nest, the in-nest bonus, ``cos_scale · cos α`` and, with a partner,
    eq. 5's ``dis_reward`` on the body gap; ``(N,)``."""
    in_nest = d_cur < params.nest_radius
    r_nest = jnp.where(
        in_nest, jnp.where(partner_now, params.nest_reward_pair, params.nest_reward), 0.0
    )
    dis = jnp.where(
        (pair_gap >= params.pair_gap_lo) & (pair_gap <= params.pair_gap_hi),
        params.pair_reward,
        jnp.where(
            pair_gap < params.pair_gap_lo,
            -params.pair_close_penalty,
            -pair_gap * params.pair_far_scale,
        ),
    )
    return (d_prev - d_cur) + r_nest + params.cos_scale * cos_a + jnp.where(partner_now, dis, 0.0)


def task_reward(
    task: str,
    r_search: Array,
    r_transport: Array,
    was_attached: Array,
    waiting: Array,
    delivering: Array,
    params: BoxesParams,
) -> Array:
    """The reward ``(N,)`` of the robot's phase before the step: search while free-handed,
    transport while carrying, 0 while waiting, plus ``delivery_reward`` (task forage)."""
    if task == "search":
        return r_search
    if task == "transport":
        return jnp.where(was_attached & ~waiting, r_transport, 0.0)
    return (
        jnp.where(was_attached, jnp.where(waiting, 0.0, r_transport), r_search)
        + params.delivery_reward * delivering
    )


def step_reward(
    task: str,
    state: BoxesState,
    light_now: Array,
    nest: tuple[Array, Array],
    pair: tuple[Array, Array],
    waiting: Array,
    delivering: Array,
    params: BoxesParams,
) -> tuple[Array, Array]:
    """The step's reward ``(N,)`` from the robot's phase in ``state`` (before the step) and the
    found flags ``(N,)``; ``nest`` is ``(d, cos α)`` and ``pair`` ``(has partner, body gap)``
    where the robots got to."""
    r_search, found = search_reward(light_now, state.prev_light, params)
    r_transport = transport_reward(state.prev_nest, *nest, *pair, params)
    reward = task_reward(task, r_search, r_transport, state.grip >= 0, waiting, delivering, params)
    return reward, found
