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


# ------------------------------------------------------------------------------------------ reach
# A trivial continuous-control task for off-policy trainer tests: each agent steers to its own target.
#
# Each agent sits at a point of ``[-1, 1]^2`` with its own target there; it observes the offset to the
# target and the episode's elapsed fraction (``time / max_steps``, 1.0 in the observation that ends an
# episode, 0.0 after a reset: the way tests tell a final observation from the next episode's first), and
# its 2-D action in ``[-1, 1]^2`` moves it by ``step_size * action`` (clipped to the square). The reward is
# minus the distance to the target after the move. The optimal policy is greedy per axis,
# ``clip(offset / step_size, -1, 1)``; a random one keeps its distance.
#
# ``reach_radius > 0`` ends an agent's episode (terminated, and the agent leaves: alive becomes False)
# once it is that close to its target, so tests see terminations next to truncations; ``dead_agents``
# marks the first agents dead from the start.


@dataclass(frozen=True)
class ReachConfig:
    num_agents: int = param(2, lo=1, hi=64, doc="Agents.")


@struct.dataclass
class ReachParams:
    max_steps: int = param(20, lo=1, hi=1000, doc="Episode length (time limit).")
    step_size: float = param(0.2, lo=0.0, hi=2.0, doc="Distance moved by a unit action per axis.")
    reach_radius: float = param(
        0.0, lo=0.0, hi=4.0, doc="Terminate within this distance; 0 = never."
    )
    dead_agents: int = param(0, lo=0, hi=64, doc="Agents dead from the start.")


@struct.dataclass
class ReachState(EnvState):
    pos: jax.Array  # (N, 2)
    target: jax.Array  # (N, 2)
    distance: jax.Array  # () float32 mean distance of the live-at-start agents after the last step


class ReachEnv(MultiAgentEnv):
    env_id = "reachtest-v0"

    def __init__(self, **overrides: Any):
        self._configure(ReachConfig, ReachParams, overrides)

    @property
    def num_agents(self) -> int:
        return self.config.num_agents

    def _obs(self, state: ReachState, params: ReachParams) -> jax.Array:
        frac = jnp.broadcast_to(state.time / params.max_steps, (self.num_agents, 1))
        return jnp.concatenate([state.target - state.pos, frac.astype(jnp.float32)], axis=1)

    def _mean_distance(self, pos, target, params) -> jax.Array:
        counted = jnp.arange(self.num_agents) >= params.dead_agents
        dist = jnp.linalg.norm(target - pos, axis=1)
        return jnp.sum(jnp.where(counted, dist, 0.0)) / jnp.maximum(jnp.sum(counted), 1)

    def reset_env(self, key, params):
        n = self.num_agents
        k_pos, k_target = jax.random.split(key)
        pos = jax.random.uniform(k_pos, (n, 2), jnp.float32, -1.0, 1.0)
        target = jax.random.uniform(k_target, (n, 2), jnp.float32, -1.0, 1.0)
        state = ReachState(
            time=jnp.int32(0),
            alive=jnp.arange(n) >= params.dead_agents,
            pos=pos,
            target=target,
            distance=self._mean_distance(pos, target, params),
        )
        return self._obs(state, params), state

    def step_env(self, key, state, actions, params):
        n = self.num_agents
        move = params.step_size * jnp.clip(actions, -1.0, 1.0)
        pos = jnp.where(state.alive[:, None], jnp.clip(state.pos + move, -1.0, 1.0), state.pos)
        dist = jnp.linalg.norm(state.target - pos, axis=1)
        reached = (params.reach_radius > 0) & (dist < params.reach_radius) & state.alive
        time = state.time + 1
        new = state.replace(
            time=time,
            alive=state.alive & ~reached,
            pos=pos,
            distance=self._mean_distance(pos, state.target, params),
        )
        trunc = jnp.broadcast_to(time >= params.max_steps, (n,))
        info = {"metrics": {"final_distance": new.distance}}
        return self._obs(new, params), new, -dist, reached, trunc, info

    def global_state(self, state, params=None):
        params = self._params(params)
        obs = self._obs(state, params)
        alive = state.alive[:, None].astype(jnp.float32)
        mean_offset = jnp.sum(obs[:, :2] * alive, axis=0) / jnp.maximum(jnp.sum(alive), 1.0)
        return jnp.concatenate([obs, jnp.broadcast_to(mean_offset, (self.num_agents, 2))], axis=1)

    def observation_space(self, params=None):
        return Box(-2.0, 2.0, (3,))

    def action_space(self, params=None):
        return Box(-1.0, 1.0, (2,))


def train_in_chunks(env: MultiAgentEnv, trainer: Any, chunks: int, chunk: int) -> Any:
    """Runs an off-policy trainer (SAC, DDPG) for ``chunks`` jitted chunks of ``chunk`` updates,
    keeping every state: ``SimpleNamespace(env, trainer, run, states, metrics)``, the shared
    fixture of their learning tests."""
    from types import SimpleNamespace

    run = jax.jit(trainer.run, static_argnums=1)
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    states, metrics = [ts], []
    for _ in range(chunks):
        ts, m = run(ts, chunk)
        states.append(ts)
        metrics.append(jax.device_get(m))
    return SimpleNamespace(env=env, trainer=trainer, run=run, states=states, metrics=metrics)


# ------------------------------------------------------------------------------------------ relay
# A tiny communication-graph task for the graph encoder (``encoder='gcn'``), following the
# ``graph_layout`` observation contract of :class:`stigmax.nets.GraphEncoder`.
#
# Every step each agent draws a fresh bit and broadcasts it (its ``msg`` block, ±1); agent ``i`` is
# rewarded +1 for acting with the bit of agent ``(i + 1) % N``, which reaches ``i`` over the directed
# ring link ``(i + 1) -> i`` with probability ``link_prob`` (``received[i, i + 1]``; no other links).
# Nothing in agent ``i``'s own row tells that bit (its local block holds its *own* bit and the time),
# so a policy on the row earns 1/2 per agent-step, one that reads the delivered message earns
# ``link_prob + (1 - link_prob) / 2``. Link quality is 1 on delivered links, 0 elsewhere;
# proximity is random noise in [0, 1].


@dataclass(frozen=True)
class RelayConfig:
    num_agents: int = param(3, lo=2, hi=64, doc="Agents.")


@struct.dataclass
class RelayParams:
    max_steps: int = param(4, lo=1, hi=1000, doc="Episode length.")
    link_prob: float = param(1.0, lo=0.0, hi=1.0, doc="Delivery probability of each ring link.")


@struct.dataclass
class RelayState(EnvState):
    bits: jax.Array  # (N,) int32 what each agent broadcasts this step
    received: jax.Array  # (N, N) float32 received[i, j]: i got j's message
    proximity: jax.Array  # (N, N) float32
    hits: jax.Array  # () float32 rewarded actions this episode


class RelayEnv(MultiAgentEnv):
    env_id = "relaytest-v0"

    def __init__(self, **overrides: Any):
        self._configure(RelayConfig, RelayParams, overrides)

    @property
    def num_agents(self) -> int:
        return self.config.num_agents

    @property
    def graph_layout(self) -> tuple[int, int, int]:
        return (2, 1, self.num_agents)

    def _draw(self, key, params):
        n = self.num_agents
        k_bits, k_link, k_prox = jax.random.split(key, 3)
        bits = jax.random.bernoulli(k_bits, 0.5, (n,)).astype(jnp.int32)
        ring = jnp.roll(jnp.eye(n), 1, axis=1)  # ring[i, (i + 1) % n] = 1
        up = jax.random.bernoulli(k_link, params.link_prob, (n,))
        received = ring * up[:, None].astype(jnp.float32)
        proximity = jax.random.uniform(k_prox, (n, n), jnp.float32)
        return bits, received, proximity

    def _obs(self, state: RelayState, params: RelayParams) -> jax.Array:
        n = self.num_agents
        sign = (2.0 * state.bits - 1.0).astype(jnp.float32)
        frac = jnp.broadcast_to(state.time / params.max_steps, (n,)).astype(jnp.float32)
        local = jnp.stack([sign, frac], axis=1)  # (N, 2): own bit, time
        return jnp.concatenate(
            [local, sign[:, None], state.received, state.received, state.proximity], axis=1
        )

    def reset_env(self, key, params):
        bits, received, proximity = self._draw(key, params)
        n = self.num_agents
        state = RelayState(
            time=jnp.int32(0),
            alive=jnp.ones((n,), bool),
            bits=bits,
            received=received,
            proximity=proximity,
            hits=jnp.float32(0.0),
        )
        return self._obs(state, params), state

    def step_env(self, key, state, actions, params):
        target = jnp.roll(state.bits, -1)  # agent i's target: bit of agent (i + 1) % n
        hit = (actions == target).astype(jnp.float32)
        bits, received, proximity = self._draw(key, params)
        time = state.time + 1
        new = state.replace(
            time=time,
            bits=bits,
            received=received,
            proximity=proximity,
            hits=state.hits + jnp.sum(hit),
        )
        n = self.num_agents
        trunc = jnp.broadcast_to(time >= params.max_steps, (n,))
        info = {"metrics": {"hits": new.hits}}
        return self._obs(new, params), new, hit, jnp.zeros(n, bool), trunc, info

    def global_state(self, state, params=None):
        params = self._params(params)
        target = (2.0 * jnp.roll(state.bits, -1) - 1.0).astype(jnp.float32)
        return jnp.concatenate([self._obs(state, params), target[:, None]], axis=1)

    def observation_space(self, params=None):
        return Box(-1.0, 1.0, (3 + 3 * self.num_agents,))

    def action_space(self, params=None):
        return Discrete(2)


# ------------------------------------------------------------------------------------------ runner configs
# Tiny train configs on the toy envs for tests that go through the runner (``stigmax.training.train``):
# the session-scoped runs of ``conftest.py`` and the tests that train beside them use the same ones.
RUN_SETTINGS = {"log_every": 3, "eval_every": 3, "eval_episodes": 2, "checkpoint_every": 3}


def mappo_cue_config() -> dict[str, Any]:
    """MAPPO on the cue task, two curriculum phases: phase A 8 one-agent arenas for 4 updates (its
    budget), phase B 4 two-agent arenas for 2 more (6 updates, 400 env steps). Logs, evaluates and
    checkpoints every 2 updates."""
    return {
        "env": "cuetest-v0",
        "env_config": {"num_agents": 2, "max_steps": 4},
        "algo": {
            "num_envs": 4,
            "rollout_len": 10,
            "chunk_len": 5,
            "epochs": 2,
            "hidden": 16,
            "layer_norm": False,
            "total_env_steps": 4 * 8 * 10 + 2 * 4 * 10,
        },
        "curriculum": {
            "window": 2,
            "stages": [
                {"name": "A", "env_config": {"num_agents": 1}, "num_envs": 8, "budget": 4 * 8 * 10},
                {"name": "B", "params": {"max_steps": 5}},
            ],
        },
        "run": {
            **RUN_SETTINGS,
            "log_every": 2,
            "eval_every": 2,
            "checkpoint_every": 2,
            "progress": False,
        },
    }


def offpolicy_config(algorithm: str, **algo: Any) -> dict[str, Any]:
    """SAC or DDPG on the reach task: 2 arenas of 2 agents, 6 updates, learning from update 3 on
    (4 env steps done and 8 rows stored); logs, evaluates and checkpoints every 3 updates."""
    return {
        "env": "reachtest-v0",
        "algorithm": algorithm,
        "env_config": {"num_agents": 2, "max_steps": 4},
        "algo": {
            "num_envs": 2,
            "total_env_steps": 2 * 6,
            "buffer_size": 64,
            "batch_size": 8,
            "learning_starts": 4,
            "updates_per_step": 2,
            "hidden": "16,16",
            **algo,
        },
        "run": {**RUN_SETTINGS, "progress": False},
    }


RELAY_MAPPO = dict(
    num_envs=8,
    rollout_len=8,
    chunk_len=4,
    epochs=4,
    num_minibatches=2,
    hidden=16,
    mlp_layers=1,
    recurrent=False,
    layer_norm=False,
    actor_lr=1e-2,
    critic_lr=1e-2,
    ent_coef=0.0,
    total_env_steps=8 * 8 * 20,
    critic="local",
)
"""Feed-forward MAPPO on the relay task (20 updates, local critic): an MLP stays at chance, a
graph encoder learns to copy its ring neighbour's bit. Add ``encoder`` (and ``mlp_layers`` for
more message rounds)."""
