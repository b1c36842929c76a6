"""The policy interface every controller shares: scripted baselines and learned networks alike.

A policy is built for one environment and acts on all agents at once::

    carry = policy.init_carry(env.num_agents)           # () for memoryless policies
    actions, carry = policy.act(key, obs, carry)         # obs (N, obs_dim) -> actions (N, ...)
    carry = policy.reset_carry(carry, done)              # after an episode ended (done: scalar bool)

``act`` is pure and jittable, so rollouts, evaluation, rendering and export treat every policy alike.
Scripted policies read only the agent's own observation, so each could run on a robot.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from stigmax.core.env import MultiAgentEnv
from stigmax.core.registry import load_scenarios

Array = jax.Array


class Policy(abc.ABC):
    """A vectorized controller for every agent of one environment."""

    name: str = "policy"

    def __init__(self, env: MultiAgentEnv):
        if not isinstance(env, MultiAgentEnv):
            raise TypeError(
                f"{type(self).__name__} is built for a stigmax env (stigmax.make(...)), got "
                f"{type(env).__name__} {env!r}"
            )
        self.env = env

    def init_carry(self, num_agents: int) -> Any:
        """Per-agent memory at the start of an episode (recurrent state); ``()`` when none."""
        return ()

    def reset_carry(self, carry: Any, done: Array) -> Any:
        """Restores the initial carry where ``done`` (a scalar: the episode ended) is true."""
        fresh = self.init_carry(self.env.num_agents)
        return jax.tree_util.tree_map(lambda f, c: jnp.where(done, f, c), fresh, carry)

    @abc.abstractmethod
    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        """Actions for every agent, ``(N, *action_shape)``, and the next carry."""

    def act_raw(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        """The actions before the env's conversion, for a composite whose module was trained in
        another action mode (a learned head's sub-actions); a scripted policy's are :meth:`act`'s."""
        return self.act(key, obs, carry)


class RandomPolicy(Policy):
    """Uniform random actions from the env's action space: the floor every controller must beat."""

    name = "random"

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        return self.env.action_space().sample(key, obs.shape[0]), carry


_POLICIES: dict[str, Callable[..., Policy]] = {}


def register_policy(name: str, factory: Callable[..., Policy]) -> None:
    """Makes ``make_policy(name, env)`` build ``factory(env, **kwargs)``.

    Raises:
        ValueError: if ``name`` is already registered to another factory.
    """
    old = _POLICIES.get(name)
    if old is not None and old is not factory:
        raise ValueError(f"policy name {name!r} is already registered to {old!r}")
    _POLICIES[name] = factory


def make_policy(name: str, env: MultiAgentEnv, **kwargs: Any) -> Policy:
    """Builds the registered policy ``name`` (``random``, ``rules``, ``boxes_fsm`` …) for ``env``.

    A trained run directory is turned into a policy one layer up, by
    :func:`stigmax.training.make_policy`, which accepts registered names too.

    Raises:
        ValueError: for an unknown name or a policy that does not support this scenario.
    """
    load_scenarios()
    if name not in _POLICIES:
        raise ValueError(f"unknown policy {name!r}; available: {', '.join(sorted(_POLICIES))}")
    return _POLICIES[name](env, **kwargs)


def policy_factory(name: str) -> Callable[..., Policy]:
    """The factory registered as ``name`` (what :func:`make_policy` calls), e.g. to find its code.

    Raises:
        ValueError: for an unknown name.
    """
    load_scenarios()
    if name not in _POLICIES:
        raise ValueError(f"unknown policy {name!r}; available: {', '.join(sorted(_POLICIES))}")
    return _POLICIES[name]


def list_policies() -> list[str]:
    """Names accepted by :func:`make_policy`: every scenario's baselines, once they are loaded."""
    load_scenarios()
    return sorted(_POLICIES)


register_policy("random", RandomPolicy)
