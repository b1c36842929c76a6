"""The ``mpe-simple-spread-v0`` env: :class:`SimpleSpreadEnv` wires the types, physics and
observation modules of this package into reset and step, and registers the id."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core.env import MultiAgentEnv, StepOut
from stigmax.core.registry import register
from stigmax.core.spaces import Box, Discrete
from stigmax.scenarios.mpe import physics
from stigmax.scenarios.mpe.observation import global_state, obs_dim, observe, others_index, reward
from stigmax.scenarios.mpe.types import (
    COMM_DIM,
    NUM_MOVES,
    MPEConfig,
    MPEParams,
    MPEState,
)

Array = jax.Array


class SimpleSpreadEnv(MultiAgentEnv[MPEState, MPEParams]):
    """MPE ``simple_spread`` (cooperative navigation): N agents must cover L landmarks without
    colliding. Same dynamics, observations and rewards as JaxMARL's ``MPE_simple_spread_v3``
    (checked step by step by ``benchmarks/peers/mpe_equivalence.py``; the full description is
    ``docs/scenarios/mpe.md``).

    Shapes: N = ``num_agents``, L = ``num_landmarks``.

    Observation ``(N, 4 + 2 L + 4 (N - 1))`` float32 per agent (18 at 3 × 3), unbounded::

        0-1   own velocity
        2-3   own position
        4-    each landmark's position minus the agent's (2 L)
        then  each other agent's position minus the agent's, in ascending agent order (2 (N - 1))
        then  each other agent's communication channel, always 0 (2 (N - 1), kept for the layout)

    Action: ``Discrete(5)`` per agent, 0 no-op, 1 −x, 2 +x, 3 −y, 4 +y (force ``accel``); with
    ``action_type="continuous"``, ``Box(0, 1, (5,))``, force ``(a2 − a1, a4 − a3) · accel``.

    Dynamics: the action force plus MPE's soft contact force between agents (landmarks do not
    collide); ``pos += vel · dt`` (old velocity), then ``vel = vel · (1 − damping) + force · dt /
    mass``.

    Reward ``(N,)`` float32 after the step: ``local_ratio · (−number of other agents touching)``
    ``+ (1 − local_ratio) · (−Σ_landmarks distance to the nearest agent)``.

    State :class:`MPEState`: agent positions and velocities ``(N, 2)``, landmarks ``(L, 2)``, the
    episode's collision count. :meth:`global_state` is ``(N, N · obs_dim)``.

    Episode: never ``terminated``; ``truncated`` after ``max_steps`` (26, JaxMARL's episode).
    ``info["metrics"]``: collisions (colliding pairs summed over the episode's steps),
    landmark_distance (Σ distance to the nearest agent, now), occupied_landmarks (share of
    landmarks with an agent within ``occupied_distance``, now).

    Example::

        import jax
        import stigmax

        env = stigmax.make("mpe-simple-spread-v0")
        key_reset, key_act, key_step = jax.random.split(jax.random.key(0), 3)
        obs, state = jax.jit(env.reset)(key_reset)  # obs: (3, 18)
        actions = env.action_space().sample(key_act, env.num_agents)  # (3,)
        obs, state, reward, terminated, truncated, info = jax.jit(env.step)(
            key_step, state, actions
        )
    """

    env_id = "mpe-simple-spread-v0"

    def __init__(self, **overrides: Any):
        self._configure(MPEConfig, MPEParams, overrides)
        c = self.config
        self.obs_dim = obs_dim(c.num_agents, c.num_landmarks)
        self.others = others_index(c.num_agents)

    @property
    def num_agents(self) -> int:
        """Agents, ``config.num_agents``."""
        return self.config.num_agents

    @property
    def discrete(self) -> bool:
        """Whether actions are the 5 discrete moves."""
        return self.config.action_type == "discrete"

    def observation_space(self, params: MPEParams | None = None) -> Box:
        """``4 + 2 L + 4 (N - 1)`` features, unbounded."""
        return Box(low=-np.inf, high=np.inf, shape=(self.obs_dim,))

    def action_space(self, params: MPEParams | None = None) -> Discrete | Box:
        """``Discrete(5)``, or ``Box(0, 1, (5,))`` with ``action_type="continuous"``."""
        if self.discrete:
            return Discrete(NUM_MOVES)
        return Box(low=0.0, high=1.0, shape=(NUM_MOVES,))

    def reset_env(self, key: Array, params: MPEParams) -> tuple[Array, MPEState]:
        """Agents and landmarks uniform in ``[-spawn_range, spawn_range]^2``, at rest (the same
        draws as JaxMARL's reset for the same key)."""
        c = self.config
        k_agents, k_landmarks = jax.random.split(key)
        r = params.spawn_range
        state = MPEState(
            time=jnp.zeros((), jnp.int32),
            alive=jnp.ones((c.num_agents,), bool),
            pos=jax.random.uniform(k_agents, (c.num_agents, 2), jnp.float32, -r, r),
            vel=jnp.zeros((c.num_agents, 2), jnp.float32),
            landmarks=jax.random.uniform(k_landmarks, (c.num_landmarks, 2), jnp.float32, -r, r),
            collisions=jnp.zeros((), jnp.int32),
        )
        return observe(state), state

    def step_env(self, key: Array, state: MPEState, actions: Array, params: MPEParams) -> StepOut:
        """Applies the forces, integrates, then observes and rewards the new state."""
        force = physics.action_force(actions, params, self.discrete)
        force = force + physics.contact_force(state.pos, params)
        pos, vel = physics.integrate(state.pos, state.vel, force, params)
        time = state.time + 1
        pairs = jnp.sum(physics.collisions(pos, params)) // 2
        new_state = state.replace(
            time=time, pos=pos, vel=vel, collisions=state.collisions + pairs.astype(jnp.int32)
        )
        n = self.num_agents
        terminated = jnp.zeros((n,), bool)
        truncated = jnp.full((n,), time >= params.max_steps)
        info = {"metrics": self._metrics(new_state, params)}
        return observe(new_state), new_state, reward(new_state, params), terminated, truncated, info

    def _metrics(self, state: MPEState, params: MPEParams) -> dict[str, Array]:
        """The scalars of ``info["metrics"]``."""
        nearest = physics.landmark_min_dist(state.pos, state.landmarks)
        return {
            "collisions": state.collisions.astype(jnp.float32),
            "landmark_distance": jnp.sum(nearest),
            "occupied_landmarks": jnp.mean(
                (nearest < params.occupied_distance).astype(jnp.float32)
            ),
        }

    def global_state(self, state: MPEState, params: MPEParams | None = None) -> Array:
        """Agent-specific critic input ``(N, N · obs_dim)``: all observations, the agent's first
        (:func:`.observation.global_state`)."""
        return global_state(observe(state))

    def render_scene(self, state: MPEState, params: MPEParams | None = None) -> Any:
        """Agents and landmarks (as items) in a square around the spawn area."""
        from stigmax.core.scene import Scene

        p = self._params(params)
        s = jax.device_get(state)
        half = 1.5 * max(float(p.spawn_range), 1.0)
        metrics = {k: float(v) for k, v in jax.device_get(self._metrics(state, p)).items()}
        vel = np.asarray(s.vel)
        return Scene(
            width=2 * half,
            height=2 * half,
            agent_pos=np.asarray(s.pos) + half,
            agent_heading=np.arctan2(vel[:, 1], vel[:, 0]),
            agent_radius=float(p.agent_size),
            agent_alive=np.asarray(s.alive),
            agent_load=np.zeros((self.num_agents,), bool),
            items=np.asarray(s.landmarks) + half,
            title=f"{self.env_id}  t={int(s.time)}",
            lines=[
                f"landmark distance {metrics['landmark_distance']:.2f}",
                f"occupied {metrics['occupied_landmarks']:.2f}  "
                f"collisions {metrics['collisions']:.0f}",
            ],
        )


def _make(**overrides: Any) -> SimpleSpreadEnv:
    return SimpleSpreadEnv(**overrides)


register(
    "mpe-simple-spread-v0",
    _make,
    "MPE simple_spread (cooperative navigation), JaxMARL's MPE_simple_spread_v3 dynamics.",
)

__all__ = ["COMM_DIM", "NUM_MOVES", "MPEConfig", "MPEParams", "MPEState", "SimpleSpreadEnv"]
