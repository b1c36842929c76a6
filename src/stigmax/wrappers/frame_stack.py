"""Frame stacking: each agent observes its last ``k`` observations, concatenated (oldest first).

The source document feeds its policy 3 stacked 23-feature frames (69 features). A fresh episode fills
the stack with copies of its first observation, so the first input is well defined. Auto-reset comes
from the base class, which calls this wrapper's ``reset_env`` and so refills the stack.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from stigmax.core.env import MultiAgentEnv, StepOut, Wrapper
from stigmax.core.spaces import Box

Array = jax.Array


@struct.dataclass
class FrameStackState:
    """The wrapped state and the frame buffer."""

    inner: Any
    frames: Array  # (k, N, obs_dim), frames[-1] is the newest


class FrameStack(Wrapper):
    """Stacks the last ``num_frames`` observations along the feature axis."""

    def __init__(self, env: MultiAgentEnv, num_frames: int = 3):
        if num_frames < 1:
            raise ValueError(f"FrameStack: 'num_frames' = {num_frames} must be >= 1")
        if len(env.observation_space().shape) != 1:
            raise ValueError("FrameStack needs flat (vector) observations")
        super().__init__(env)
        self.num_frames = num_frames
        self.obs_shape_chw = None  # k stacked vectors are no longer one grid or graph block
        self.graph_layout = None

    def _stacked(self, frames: Array) -> Array:
        return jnp.concatenate(list(frames), axis=-1)

    def reset_env(self, key: Array, params: Any) -> tuple[Array, FrameStackState]:
        obs, inner = self.env.reset_env(key, params)
        frames = jnp.broadcast_to(obs, (self.num_frames, *obs.shape))
        return self._stacked(frames), FrameStackState(inner=inner, frames=frames)

    def step_env(self, key: Array, state: FrameStackState, actions: Array, params: Any) -> StepOut:
        obs, inner, reward, terminated, truncated, info = self.env.step_env(
            key, state.inner, actions, params
        )
        frames = jnp.concatenate([state.frames[1:], obs[None]], axis=0)
        return (
            self._stacked(frames),
            FrameStackState(inner, frames),
            reward,
            terminated,
            truncated,
            info,
        )

    def alive_of(self, state: FrameStackState) -> Array:
        return self.env.alive_of(state.inner)

    def global_state(self, state: FrameStackState, params: Any = None) -> Array:
        return self.env.global_state(state.inner, params)

    def render_scene(self, state: FrameStackState, params: Any = None) -> Any:
        return self.env.render_scene(state.inner, params)

    def observation_space(self, params: Any = None) -> Box:
        inner = self.env.observation_space(params)
        assert isinstance(inner, Box)
        return Box(low=inner.low, high=inner.high, shape=(inner.shape[0] * self.num_frames,))
