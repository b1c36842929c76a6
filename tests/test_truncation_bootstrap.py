"""Issue 20 part 4: the PPO truncation bootstrap does not bias the value at a time limit.

A constant-reward task whose observation never changes (the critic cannot see the time left): with the
time limit treated as truncation, bootstrapping from ``V(final observation)``, every state's value is the
infinite-horizon ``r / (1 - gamma)``, also on the step at the limit. A deliberately broken trainer that
treats the limit as a termination (no bootstrap) learns the finite-horizon average instead and fails.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from fast_jit import fast_jit
from stigmax.algos.mappo import MAPPO, make_config
from stigmax.core.env import EnvState, MultiAgentEnv
from stigmax.core.params import param
from stigmax.core.spaces import Box, Discrete

GAMMA = 0.9
LIMIT = 5
INFINITE = 1.0 / (1.0 - GAMMA)  # 10: the value of a reward of 1 forever
# The no-bootstrap value averaged over the steps of an episode, (1 - gamma^(L - t)) / (1 - gamma):
FINITE_MEAN = float(np.mean([(1 - GAMMA ** (LIMIT - t)) / (1 - GAMMA) for t in range(LIMIT)]))


@dataclass(frozen=True)
class ConstConfig:
    num_agents: int = param(2, lo=1, hi=8, doc="Agents.")


@struct.dataclass
class ConstParams:
    max_steps: int = param(LIMIT, lo=1, hi=1000, doc="The time limit.")


class ConstEnv(MultiAgentEnv):
    """Reward 1 on every step, whatever the action; one constant observation; truncated at the limit."""

    env_id = "consttest-v0"

    def __init__(self, **overrides: Any):
        self._configure(ConstConfig, ConstParams, overrides)

    @property
    def num_agents(self) -> int:
        return self.config.num_agents

    def _obs(self) -> jax.Array:
        return jnp.ones((self.num_agents, 1), jnp.float32)

    def reset_env(self, key, params):
        n = self.num_agents
        return self._obs(), EnvState(time=jnp.int32(0), alive=jnp.ones((n,), bool))

    def step_env(self, key, state, actions, params):
        n = self.num_agents
        new = state.replace(time=state.time + 1)
        trunc = jnp.broadcast_to(new.time >= params.max_steps, (n,))
        info = {"metrics": {"time": new.time.astype(jnp.float32)}}
        return self._obs(), new, jnp.ones((n,), jnp.float32), jnp.zeros((n,), bool), trunc, info

    def global_state(self, state, params=None):
        return self._obs()

    def observation_space(self, params=None):
        return Box(-1.0, 1.0, (1,))

    def action_space(self, params=None):
        return Discrete(2)


class NoBootstrapMAPPO(MAPPO):
    """The bug this test guards against: a time limit handled as a termination (zero future)."""

    def _advantages(self, traj, last_value, stats):
        return super()._advantages(
            traj.replace(terminated=traj.terminated | traj.truncated), last_value, stats
        )


CONFIG = dict(
    num_envs=4,
    rollout_len=10,  # two 5-step episodes per rollout: each ends at the limit inside it
    chunk_len=5,
    epochs=4,
    hidden=8,
    recurrent=False,
    layer_norm=False,
    critic="local",
    gamma=GAMMA,
    gae_lambda=0.95,
    value_norm=False,  # raw-scale values, no clip on the way: the fixed point is what is tested
    value_clip=1e6,
    huber_delta=1e6,
    critic_lr=0.03,
    actor_lr=0.0,
    total_env_steps=4 * 10 * 150,
    shard=False,
)


def _fixed_point(trainer: MAPPO, iterations: int = 200) -> float:
    """The trainer's own value targets iterated to their fixed point with a tabular critic.

    The observation is constant, so a critic is one number ``v``; ``v <- mean(returns)`` through
    :meth:`MAPPO._advantages` on a real rollout (its truncation flags, final values and bootstrap).
    """
    ts = fast_jit(trainer.init)(jax.random.PRNGKey(0))
    params = trainer.stage_params(ts.curriculum.stage)
    _, traj, _, _ = fast_jit(trainer._rollout)(ts, ts.key, params)
    assert bool(jnp.any(traj.truncated)), "the rollout must cross the time limit"

    @fast_jit
    def target(v):
        t = traj.replace(
            value=jnp.full_like(traj.value, v), final_value=jnp.full_like(traj.final_value, v)
        )
        _, returns = trainer._advantages(t, jnp.full_like(traj.value[0], v), ts.value_stats)
        return jnp.mean(returns)

    v = 0.0
    for _ in range(iterations):
        v = float(target(v))
    return v


@pytest.mark.parametrize("cls", [MAPPO, NoBootstrapMAPPO])
def test_value_targets_have_the_infinite_horizon_fixed_point(cls):
    trainer = cls(ConstEnv(), make_config(CONFIG))
    v = _fixed_point(trainer)
    if cls is MAPPO:
        assert v == pytest.approx(INFINITE, rel=1e-3)
    else:  # the broken bootstrap's fixed point is far below it
        assert v < 0.6 * INFINITE


def _train_values(cls) -> np.ndarray:
    """Trains the critic end to end; returns its values on the steps at the time limit."""
    trainer = cls(ConstEnv(), make_config(CONFIG))
    ts = fast_jit(trainer.init)(jax.random.PRNGKey(0))
    ts, _ = fast_jit(trainer.run, static_argnums=1)(ts, trainer.num_updates)
    params = trainer.stage_params(ts.curriculum.stage)
    _, traj, _, _ = fast_jit(trainer._rollout)(ts, ts.key, params)
    at_limit = np.asarray(traj.truncated)
    return np.asarray(traj.value)[at_limit]


def test_trained_value_at_the_time_limit_is_the_infinite_horizon_value():
    """The trained critic's value on the step the time limit ends is r / (1 - gamma), not biased
    towards 1 (the last step's reward alone); the broken bootstrap ends near the finite-horizon mean."""
    values = _train_values(MAPPO)
    np.testing.assert_allclose(values, INFINITE, rtol=0.03)
    broken = _train_values(NoBootstrapMAPPO)
    np.testing.assert_allclose(broken, FINITE_MEAN, rtol=0.1)
    assert np.all(np.abs(broken - INFINITE) > 0.4 * INFINITE)
