"""``line-v0``: agents on a line walk to a shared goal, the smallest complete stigmax scenario.

Every agent stands somewhere on the segment ``[-1, 1]``; the goal is a point on it. An agent sees
the signed offset to the goal and whether it has arrived, and each step moves left, stays or moves
right by ``step_size``. It is rewarded for the distance it closes, plus ``arrival_bonus`` when it
arrives; an agent that has arrived stays put. The episode ends when every agent has arrived
(``terminated``) or after ``max_steps`` steps (``truncated``).

Only :mod:`stigmax.core` is imported: a scenario sits one layer above the core and below
everything else (rendering, wrappers, networks, training), which reads it through
:class:`~stigmax.core.env.MultiAgentEnv`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from stigmax.core.env import EnvState, MultiAgentEnv
from stigmax.core.params import param
from stigmax.core.registry import register
from stigmax.core.scene import Scene
from stigmax.core.spaces import Box, Discrete

__all__ = ["LEFT", "RIGHT", "STAY", "LineConfig", "LineEnv", "LineParams", "LineState"]

LEFT, STAY, RIGHT = 0, 1, 2
"""The three actions of ``Discrete(3)``."""


@dataclass(frozen=True)
class LineConfig:
    """Static settings: they fix array shapes, so changing one recompiles."""

    num_agents: int = param(4, lo=1, hi=1024, doc="Agent slots.")


@struct.dataclass
class LineParams:
    """Traced settings: a new value (or a ``vmap`` over values) needs no recompile."""

    max_steps: int = param(40, lo=1, hi=100_000, doc="Episode length (the time limit), in steps.")
    step_size: float = param(0.1, lo=0.0, hi=2.0, doc="Distance one move covers.")
    goal_radius: float = param(
        0.05, lo=0.0, hi=2.0, doc="An agent this close to the goal has arrived."
    )
    arrival_bonus: float = param(1.0, lo=0.0, hi=100.0, doc="Reward for arriving.")


@struct.dataclass
class LineState(EnvState):
    """``time`` and ``alive`` come from :class:`~stigmax.core.env.EnvState`."""

    pos: jax.Array  # (N,) float32, position on [-1, 1]
    goal: jax.Array  # () float32, the goal on [-1, 1]
    arrived: jax.Array  # (N,) bool, the agent has reached the goal


class LineEnv(MultiAgentEnv):
    """Agents on a line walk to a goal: ``Discrete(3)`` actions, 2 features per agent."""

    env_id = "line-v0"
    default_metric = "arrived"  # what `stigmax run`, reports and experiments lead with

    def __init__(self, **overrides: Any):
        # Splits the overrides between config and params, validates both (unknown keys and
        # out-of-range values raise ValueError naming the field).
        self._configure(LineConfig, LineParams, overrides)

    @property
    def num_agents(self) -> int:
        return self.config.num_agents

    # ------------------------------------------------------------------ spaces and observations
    def observation_space(self, params: LineParams | None = None) -> Box:
        return Box(-2.0, 2.0, (2,))  # offset to the goal, arrived (0/1)

    def action_space(self, params: LineParams | None = None) -> Discrete:
        return Discrete(3)  # LEFT, STAY, RIGHT

    def _observe(self, state: LineState) -> jax.Array:
        offset = state.goal - state.pos
        return jnp.stack([offset, state.arrived.astype(jnp.float32)], axis=1)

    def global_state(self, state: LineState, params: LineParams | None = None) -> jax.Array:
        """Each agent's observation plus what the whole team looks like: ``(N, 4)``."""
        obs = self._observe(state)
        team = jnp.stack([jnp.mean(jnp.abs(obs[:, 0])), jnp.mean(obs[:, 1])])
        return jnp.concatenate([obs, jnp.broadcast_to(team, (self.num_agents, 2))], axis=1)

    # ------------------------------------------------------------------ dynamics
    def reset_env(self, key: jax.Array, params: LineParams) -> tuple[jax.Array, LineState]:
        k_pos, k_goal = jax.random.split(key)
        n = self.num_agents
        state = LineState(
            time=jnp.int32(0),
            alive=jnp.ones((n,), bool),
            pos=jax.random.uniform(k_pos, (n,), jnp.float32, -1.0, 1.0),
            goal=jax.random.uniform(k_goal, (), jnp.float32, -1.0, 1.0),
            arrived=jnp.zeros((n,), bool),
        )
        return self._observe(state), state

    def step_env(
        self, key: jax.Array, state: LineState, actions: jax.Array, params: LineParams
    ) -> tuple[jax.Array, LineState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        n = self.num_agents
        direction = jnp.where(actions == RIGHT, 1.0, jnp.where(actions == LEFT, -1.0, 0.0))
        moving = ~state.arrived
        pos = jnp.clip(state.pos + moving * direction * params.step_size, -1.0, 1.0)
        before = jnp.abs(state.goal - state.pos)
        after = jnp.abs(state.goal - pos)
        arrived = state.arrived | (after <= params.goal_radius)
        reward = (before - after) + params.arrival_bonus * (arrived & ~state.arrived)
        time = state.time + 1
        new = state.replace(time=time, pos=pos, arrived=arrived)
        terminated = jnp.broadcast_to(jnp.all(arrived), (n,))
        truncated = jnp.broadcast_to(time >= params.max_steps, (n,))
        # Episode metrics so far; the rollout keeps those of the step that ends an episode.
        metrics = {
            "arrived": jnp.mean(arrived.astype(jnp.float32)),
            "mean_distance": jnp.mean(after),
        }
        return self._observe(new), new, reward, terminated, truncated, {"metrics": metrics}

    # ------------------------------------------------------------------ rendering (optional)
    def render_scene(self, state: LineState, params: LineParams | None = None) -> Scene:
        """The line drawn across a 2 x 1 frame, one lane per agent, the goal as the nest."""
        n = self.num_agents
        pos = np.asarray(state.pos) + 1.0
        lanes = (np.arange(n) + 0.5) / n
        return Scene(
            width=2.0,
            height=1.0,
            agent_pos=np.stack([pos, lanes], axis=1),
            agent_heading=np.zeros(n),
            agent_radius=0.3 / max(n, 1),
            agent_alive=np.asarray(state.alive),
            agent_load=np.asarray(state.arrived),
            nest=(float(state.goal) + 1.0, 0.5, 0.05),
            title=f"{self.env_id}  t={int(state.time)}",
        )


register("line-v0", LineEnv, "Agents on a line walk to a goal (the docs' example scenario).")
