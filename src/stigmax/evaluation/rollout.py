"""Rollouts shared by evaluation, the CLI, videos and benchmarks.

* :func:`evaluate` runs ``num_episodes`` complete episodes of any policy in parallel (one environment
  per episode, one compile) and returns each finished episode's metrics and return.
* :func:`rollout_states` steps one environment and keeps every state, for rendering.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core.env import MultiAgentEnv
from stigmax.core.policy import Policy

Array = jax.Array


def _max_steps(env: MultiAgentEnv, params: Any) -> int:
    steps = getattr(params, "max_steps", None)
    if steps is None:
        raise ValueError(f"{env.env_id} params have no 'max_steps'; pass num_steps explicitly")
    return int(steps)


def make_evaluate(
    env: MultiAgentEnv, policy: Policy, num_episodes: int, horizon: int | None = None
) -> Callable[..., dict[str, Array]]:
    """Builds ``run(key, params=None) -> metrics`` that plays ``num_episodes`` episodes to their end.

    Every environment runs until its first episode ends, for at most ``horizon`` steps (default: the
    env's ``max_steps``), and the metrics of that episode are kept (of the episode so far, where the
    horizon cut it short). ``params`` is a traced argument,
    so conditions that differ only in parameter values (pheromone on/off, noise levels) share one
    compile. Returns arrays of shape ``(num_episodes,)``: every entry of ``info["metrics"]``, plus
    ``return`` (sum of rewards over agents and steps) and ``length``.
    """
    horizon = _max_steps(env, env.default_params) if horizon is None else int(horizon)

    def run(key: Array, params: Any) -> dict[str, Array]:
        k_reset, k_run = jax.random.split(key)
        obs, states = env.reset_batch(jax.random.split(k_reset, num_episodes), params)
        carry = jax.vmap(lambda _: policy.init_carry(env.num_agents))(jnp.arange(num_episodes))

        def body(loop: tuple, key_t: Array) -> tuple[tuple, None]:
            obs, states, carry, finished, record, latest, ret, length = loop
            k_act, k_env = jax.random.split(key_t)
            actions, carry = jax.vmap(policy.act)(jax.random.split(k_act, num_episodes), obs, carry)
            obs, states, reward, _, _, info = env.step_batch(
                jax.random.split(k_env, num_episodes), states, actions, params
            )
            done = info["episode_done"]
            first = done & ~finished
            record = jax.tree_util.tree_map(
                lambda r, m: jnp.where(first, m, r), record, info["metrics"]
            )
            latest = jax.tree_util.tree_map(
                lambda r, m: jnp.where(finished, r, m), latest, info["metrics"]
            )
            ret = ret + jnp.where(finished, 0.0, jnp.sum(reward, axis=1))
            length = length + (~finished).astype(jnp.int32)
            carry = jax.vmap(policy.reset_carry)(carry, done)
            return (obs, states, carry, finished | done, record, latest, ret, length), None

        metric_shapes = jax.eval_shape(
            lambda: env.step_batch(
                jax.random.split(k_run, num_episodes),
                states,
                jax.vmap(policy.act)(jax.random.split(k_run, num_episodes), obs, carry)[0],
                params,
            )[5]["metrics"]
        )
        record = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), metric_shapes)
        init = (
            obs,
            states,
            carry,
            jnp.zeros(num_episodes, bool),
            record,
            record,
            jnp.zeros(num_episodes, jnp.float32),
            jnp.zeros(num_episodes, jnp.int32),
        )
        (_, _, _, finished, record, latest, ret, length), _ = jax.lax.scan(
            body, init, jax.random.split(k_run, horizon)
        )
        # Episodes the horizon cut short report their metrics so far.
        record = jax.tree_util.tree_map(lambda r, m: jnp.where(finished, r, m), record, latest)
        return {**record, "return": ret, "length": length.astype(jnp.float32)}

    jitted = jax.jit(run)

    def evaluate_fn(key: Array, params: Any = None) -> dict[str, Array]:
        return jitted(key, env.default_params if params is None else params)

    return evaluate_fn


def evaluate(
    env: MultiAgentEnv, policy: Policy, key: Array, num_episodes: int, params: Any = None
) -> dict[str, np.ndarray]:
    """Plays ``num_episodes`` episodes and returns per-episode metrics as numpy arrays.

    Episodes last at most ``params.max_steps`` steps (the scan length is static, so a different
    ``max_steps`` compiles anew).
    """
    params = env.default_params if params is None else params
    out = make_evaluate(env, policy, num_episodes, _max_steps(env, params))(key, params)
    return {k: np.asarray(v) for k, v in jax.device_get(out).items()}


def rollout_states(
    env: MultiAgentEnv, policy: Policy, key: Array, num_steps: int, params: Any = None
) -> list[Any]:
    """Steps one environment ``num_steps`` times (auto-resetting) and returns every state, reset first.

    States come back as a list of unbatched pytrees on the host, ready for ``env.render_scene``.
    """
    params = env.default_params if params is None else params
    k_reset, k_run = jax.random.split(key)

    @jax.jit
    def run(k_reset: Array, k_run: Array) -> tuple[Any, Any]:
        obs, state = env.reset(k_reset, params)
        carry = policy.init_carry(env.num_agents)

        def body(loop: tuple, key_t: Array) -> tuple[tuple, Any]:
            obs, state, carry = loop
            k_act, k_env = jax.random.split(key_t)
            actions, carry = policy.act(k_act, obs, carry)
            obs, state, _, _, _, info = env.step(k_env, state, actions, params)
            carry = policy.reset_carry(carry, info["episode_done"])
            return (obs, state, carry), state

        _, states = jax.lax.scan(body, (obs, state, carry), jax.random.split(k_run, num_steps))
        return state, states

    first, stacked = jax.device_get(run(k_reset, k_run))
    out = [first]
    for t in range(num_steps):
        out.append(jax.tree_util.tree_map(lambda x, t=t: x[t], stacked))
    return out
