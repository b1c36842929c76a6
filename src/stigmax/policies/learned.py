"""A trained actor network behind the :class:`~stigmax.core.policy.Policy` interface.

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
import numpy as np

from stigmax.core.env import MultiAgentEnv
from stigmax.core.policy import Policy
from stigmax.core.spaces import Box, Discrete, Space

Array = jax.Array


def env_actions(space: Space, actions: Array) -> Array:
    """An action head's output ``(..., K)`` or ``(..., D)`` as the env takes it, for any leading axes.

    * Discrete: the single sub-action ``(..., 1)`` becomes the scalar ``(...)``.
    * MultiDiscrete: unchanged.
    * Box: clipped to the bounds and reshaped to ``(..., *space.shape)``. A Gaussian policy's samples
      and mean are unbounded; clipping here, at the env boundary only, is what PPO trainers store the
      unclipped sample's log-probability for (see :mod:`stigmax.algos.mappo`). Actions already inside
      the bounds (e.g. a tanh-squashed policy's) pass unchanged.
    """
    if isinstance(space, Discrete):
        return actions[..., 0]
    if isinstance(space, Box):
        shape = tuple(space.shape)
        low = np.broadcast_to(np.asarray(space.low, np.float32), shape).reshape(-1)
        high = np.broadcast_to(np.asarray(space.high, np.float32), shape).reshape(-1)
        clipped = jnp.clip(actions.astype(jnp.float32), jnp.asarray(low), jnp.asarray(high))
        return clipped.reshape((*actions.shape[:-1], *shape))
    return actions


def observation_width_for(
    env: MultiAgentEnv, trained_width: int, owner: str, actor: nn.Module | None = None
) -> int | None:
    """How a policy trained on ``trained_width`` features reads ``env``'s observations.

    Returns None when the widths are equal (the whole observation), ``trained_width`` when it is one
    of ``env.observation_prefixes()`` (the policy reads that prefix). A graph-encoder actor
    (``encoder='gcn'``) reads the whole observation of an env with another swarm size too, when the
    env's ``graph_layout`` has the same local and message widths: the encoder reads N from the
    width (:class:`stigmax.nets.GraphEncoder`).

    Raises:
        ValueError: naming ``owner`` (the policy), both widths and the prefixes the env allows.
    """
    have = int(env.observation_space().shape[-1])
    if have == trained_width:
        return None
    layout = env.graph_layout
    trained_layout = tuple(getattr(actor, "graph_layout", ()) or ())
    if (
        getattr(actor, "encoder", None) == "gcn"
        and layout
        and trained_layout[:2] == tuple(layout)[:2]
    ):
        return None
    prefixes = env.observation_prefixes()
    if trained_width in prefixes:
        return trained_width
    raise ValueError(
        f"{owner} expects observations of {trained_width} features, but {env.env_id} gives {have} "
        f"(widths it can serve: {', '.join(map(str, prefixes))})"
    )


class LearnedPolicy(Policy):
    """A shared actor, applied to every agent's local observation.

    Args:
        env: the environment the policy acts in (observation width must match the actor's input,
            or be served as a prefix: see ``obs_width``).
        actor: the flax actor module (the :class:`stigmax.nets.Actor` call convention).
        params: its trained parameters.
        deterministic: act greedily (the mode of each sub-action; a Gaussian's mean) instead of
            sampling. Box actions are clipped to the space's bounds either way.
        obs_width: read only ``obs[..., :obs_width]`` (from :func:`observation_width_for`); None
            reads the whole observation.
    """

    name = "learned"

    def __init__(
        self,
        env: MultiAgentEnv,
        actor: nn.Module,
        params: Any,
        deterministic: bool = True,
        obs_width: int | None = None,
    ):
        super().__init__(env)
        self.actor = actor
        self.params = params
        self.deterministic = deterministic
        self.obs_width = obs_width
        self._space = env.action_space()

    def init_carry(self, num_agents: int) -> Array:
        return self.actor.initialize_carry(num_agents)

    def act_raw(self, key: Array, obs: Array, carry: Array) -> tuple[Array, Array]:
        """The head's actions before the env's conversion: ``(N, K)`` sub-actions of a
        categorical head, ``(N, D)`` unclipped values of a Gaussian one.

        A composite policy whose module was trained in another action mode of the env (the
        hierarchical urban policy's coarse options, acting in the command-mode env) reads these."""
        # Episode starts are handled by reset_carry (the rollout's convention), so no reset here.
        no_reset = jnp.zeros((obs.shape[0],), bool)
        if self.obs_width is not None:
            obs = obs[..., : self.obs_width]
        carry, dist = self.actor.apply(self.params, carry, obs, no_reset, method="step")
        return (dist.mode() if self.deterministic else dist.sample(key)), carry

    def act(self, key: Array, obs: Array, carry: Array) -> tuple[Array, Array]:
        actions, carry = self.act_raw(key, obs, carry)
        return env_actions(self._space, actions), carry
