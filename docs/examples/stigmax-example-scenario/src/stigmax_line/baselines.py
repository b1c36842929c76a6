"""The scripted baseline of ``line-v0``: every agent walks straight to the goal.

A baseline is a :class:`~stigmax.core.policy.Policy` registered by name; ``stigmax run line-v0
--policy line_greedy``, experiments and :func:`stigmax.core.policy.make_policy` then find it. It acts
on each agent's own observation only, so it is as decentralized as a learned policy.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from stigmax.core.env import MultiAgentEnv
from stigmax.core.policy import Policy, register_policy
from stigmax_line.env import LEFT, RIGHT, STAY

__all__ = ["GreedyLinePolicy"]


class GreedyLinePolicy(Policy):
    """Moves towards the goal until arrived; memoryless (the carry is ``()``)."""

    name = "line_greedy"

    def __init__(self, env: MultiAgentEnv):
        if env.unwrapped.env_id != "line-v0":
            raise ValueError(f"policy {self.name!r} plays line-v0, not {env.env_id}")
        super().__init__(env)

    def act(self, key: jax.Array, obs: jax.Array, carry: Any) -> tuple[jax.Array, Any]:
        offset, arrived = obs[:, 0], obs[:, 1] > 0.5
        actions = jnp.where(offset > 0.0, RIGHT, LEFT)
        return jnp.where(arrived, STAY, actions).astype(jnp.int32), carry


register_policy(GreedyLinePolicy.name, GreedyLinePolicy)
