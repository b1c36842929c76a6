"""``foraging-v0``'s reward: event terms, progress shaping and the team mix, per agent."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.foraging.dynamics import ItemStep
from stigmax.scenarios.foraging.types import ForagingParams, ForagingState

Array = jax.Array


def step_reward(
    state: ForagingState,
    pos: Array,
    collided: Array,
    step: ItemStep,
    undelivered: Array,
    params: ForagingParams,
) -> Array:
    """The reward ``(N,)`` of the step from ``state`` to agents at ``pos``.

    ``collided`` marks new contacts, ``undelivered`` the agents whose item counts as lost (held at the
    time limit or dropped by a lost agent).
    """
    reward = (
        params.reward_pickup * step.picked
        + params.reward_delivery * step.delivering
        + params.reward_collision * collided
        + params.reward_undelivered * undelivered
    ).astype(jnp.float32)
    nest_prev = jnp.sqrt(jnp.sum((state.pos - state.nest) ** 2, -1))
    nest_now = jnp.sqrt(jnp.sum((pos - state.nest) ** 2, -1))
    was_carrying = state.carried >= 0
    food_prev, food_now = state.food_dist, step.food_now
    sensed = (food_prev < params.food_sense_radius) & (food_now < params.food_sense_radius)
    shaping = params.nest_progress_reward * jnp.where(
        was_carrying & ~step.lost, nest_prev - nest_now, 0.0
    ) + params.food_progress_reward * jnp.where(
        ~was_carrying & ~step.picked & sensed, food_prev - food_now, 0.0
    )
    reward = reward + jnp.where(params.shaping, params.shaping_scale * shaping, 0.0)
    alive = state.alive
    team = jnp.sum(jnp.where(alive, reward, 0.0)) / jnp.maximum(jnp.sum(alive), 1)
    return (1.0 - params.team_reward) * reward + params.team_reward * team
