"""A tiny memory task for trainer tests: recall a cue shown only on an episode's first step.

Each agent sees a random bit on the first step of an episode and zeros afterwards; every step it is
rewarded +1 for acting with that bit. A feed-forward policy can earn at most 1 + (L - 1) / 2 per episode;
a recurrent one that keeps the cue in its hidden state earns L. The first agents can be marked dead from
the start (``dead_agents``) and rewards can be made NaN (``nan_reward``) to test masking and the NaN guard.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from stigmax.core.env import EnvState, MultiAgentEnv
from stigmax.core.params import param
from stigmax.core.spaces import Box, Discrete


@dataclass(frozen=True)
class CueConfig:
    num_agents: int = param(2, lo=1, hi=64, doc="Agents.")


@struct.dataclass
class CueParams:
    max_steps: int = param(5, lo=1, hi=1000, doc="Episode length.")
    dead_agents: int = param(0, lo=0, hi=64, doc="Agents dead from the start.")
    nan_reward: bool = param(False, doc="Make every reward NaN.")


@struct.dataclass
class CueState(EnvState):
    cue: jax.Array  # (N,) int32
    hits: jax.Array  # () float32 rewarded actions this episode


class CueEnv(MultiAgentEnv):
    env_id = "cuetest-v0"

    def __init__(self, **overrides: Any):
        self._configure(CueConfig, CueParams, overrides)

    @property
    def num_agents(self) -> int:
        return self.config.num_agents

    def _obs(self, state: CueState, params: CueParams) -> jax.Array:
        first = (state.time == 0).astype(jnp.float32)
        n = self.num_agents
        return jnp.stack(
            [
                jnp.broadcast_to(first, (n,)),
                first * (2.0 * state.cue - 1.0),
                jnp.broadcast_to(state.time / params.max_steps, (n,)).astype(jnp.float32),
            ],
            axis=1,
        )

    def reset_env(self, key, params):
        n = self.num_agents
        cue = jax.random.bernoulli(key, 0.5, (n,)).astype(jnp.int32)
        alive = jnp.arange(n) >= params.dead_agents
        state = CueState(time=jnp.int32(0), alive=alive, cue=cue, hits=jnp.float32(0.0))
        return self._obs(state, params), state

    def step_env(self, key, state, actions, params):
        hit = (actions == state.cue).astype(jnp.float32)
        reward = jnp.where(params.nan_reward, jnp.nan, hit)
        time = state.time + 1
        new = state.replace(time=time, hits=state.hits + jnp.sum(hit * state.alive))
        n = self.num_agents
        trunc = jnp.broadcast_to(time >= params.max_steps, (n,))
        info = {"metrics": {"hits": new.hits}}
        return self._obs(new, params), new, reward, jnp.zeros(n, bool), trunc, info

    def global_state(self, state, params=None):
        params = self._params(params)
        return jnp.concatenate(
            [self._obs(state, params), (2.0 * state.cue - 1.0)[:, None].astype(jnp.float32)], 1
        )

    def observation_space(self, params=None):
        return Box(-1.0, 1.0, (3,))

    def action_space(self, params=None):
        return Discrete(2)
