"""``mpe-simple-spread-v0``'s observation, reward and critic state, each from one state."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.scenarios.mpe import physics
from stigmax.scenarios.mpe.types import COMM_DIM, MPEParams, MPEState

Array = jax.Array


def obs_dim(num_agents: int, num_landmarks: int) -> int:
    """Features per agent: velocity, position, landmarks, other agents, their comm channels."""
    return 4 + 2 * num_landmarks + (2 + COMM_DIM) * (num_agents - 1)


def others_index(num_agents: int) -> np.ndarray:
    """``(N, N - 1)``: the other agents of each agent, in ascending order (JaxMARL's order)."""
    m = np.arange(num_agents - 1)
    return np.stack([m + (m >= i) for i in range(num_agents)]).astype(np.int32)


def observe(state: MPEState) -> Array:
    """``(N, obs_dim)``: own velocity (2), own position (2), each landmark relative to the agent
    (2 L), each other agent relative to it (2 (N - 1)), their silent comm channels (zeros)."""
    n = state.pos.shape[0]
    rel_landmarks = state.landmarks[None, :, :] - state.pos[:, None, :]  # (N, L, 2)
    rel_agents = state.pos[None, :, :] - state.pos[:, None, :]  # (N, N, 2): j relative to i
    others = jnp.take_along_axis(rel_agents, jnp.asarray(others_index(n))[..., None], axis=1)
    comm = jnp.zeros((n, (n - 1) * COMM_DIM), jnp.float32)
    return jnp.concatenate(
        [
            state.vel,
            state.pos,
            rel_landmarks.reshape((n, -1)),
            others.reshape((n, -1)),
            comm,
        ],
        axis=-1,
    ).astype(jnp.float32)


def reward(state: MPEState, params: MPEParams) -> Array:
    """``(N,)``: ``local_ratio · (-collisions of the agent) + (1 - local_ratio) · global``, with
    ``global = -sum over landmarks of the distance to the nearest agent`` (shared)."""
    hits = jnp.sum(physics.collisions(state.pos, params), axis=1).astype(jnp.float32)
    shared = -jnp.sum(physics.landmark_min_dist(state.pos, state.landmarks))
    return params.local_ratio * -hits + (1.0 - params.local_ratio) * shared


def global_state(obs: Array) -> Array:
    """Agent-specific critic input ``(N, N · obs_dim)``: every agent's observation, starting with
    its own and going on cyclically (``roll(obs, -i)``), as MAPPO's agent-specific global state."""
    n = obs.shape[0]
    idx = (np.arange(n)[:, None] + np.arange(n)[None, :]) % n
    return obs[jnp.asarray(idx)].reshape((n, -1))
