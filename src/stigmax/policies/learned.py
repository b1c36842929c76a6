"""A trained actor network behind the :class:`~stigmax.policies.base.Policy` interface.

So that evaluation, rendering and export treat learned and scripted swarms alike, the trained actor
acts with the scripted baselines' signature: ``act(key, obs (N, F), carry) -> (actions, carry)``, the
carry being the agents' GRU state ``(N, H)`` (empty for feed-forward actors), zeroed by
:meth:`reset_carry` when an episode ends.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from stigmax.core.env import MultiAgentEnv
from stigmax.core.spaces import Discrete
from stigmax.policies.base import Policy

Array = jax.Array


class LearnedPolicy(Policy):
    """A shared actor, applied to every agent's local observation.

    Args:
        env: the environment the policy acts in (observation width must match the actor's input).
        actor: the flax actor module (the :class:`stigmax.nets.Actor` call convention).
        params: its trained parameters.
        deterministic: act greedily (the mode of each sub-action) instead of sampling.
    """

    name = "learned"

    def __init__(
        self,
        env: MultiAgentEnv,
        actor: nn.Module,
        params: Any,
        deterministic: bool = True,
    ):
        super().__init__(env)
        self.actor = actor
        self.params = params
        self.deterministic = deterministic
        self._discrete = isinstance(env.action_space(), Discrete)

    def init_carry(self, num_agents: int) -> Array:
        return self.actor.initialize_carry(num_agents)

    def act(self, key: Array, obs: Array, carry: Array) -> tuple[Array, Array]:
        # Episode starts are handled by reset_carry (the rollout's convention), so no reset here.
        no_reset = jnp.zeros((obs.shape[0],), bool)
        carry, dist = self.actor.apply(self.params, carry, obs, no_reset, method="step")
        actions = dist.mode() if self.deterministic else dist.sample(key)
        if self._discrete:
            actions = actions[..., 0]
        return actions, carry
