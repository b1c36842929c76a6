"""A scripted baseline for ``mpe-simple-spread-v0``: agent ``i`` drives to landmark ``i mod L``
from its own observation (see ``docs/scenarios/mpe.md``)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from stigmax.core.env import MultiAgentEnv
from stigmax.core.policy import Policy, register_policy
from stigmax.scenarios.mpe.env import SimpleSpreadEnv

Array = jax.Array


class AssignedLandmarkPolicy(Policy):
    """Agent ``i`` heads for landmark ``i mod L``: per step it takes the discrete move along the
    axis where ``offset - lead · velocity`` is largest (a damped approach), the no-op within
    ``stop_radius``. A fixed assignment, so no coordination; what learning must beat.
    """

    name = "mpe_assigned"

    def __init__(self, env: MultiAgentEnv, *, lead: float = 0.5, stop_radius: float = 0.02):
        super().__init__(env)
        unwrapped = getattr(env, "unwrapped", env)
        if not isinstance(unwrapped, SimpleSpreadEnv):
            raise ValueError(
                f"policy 'mpe_assigned' supports mpe-simple-spread-v0, not {env.env_id}"
            )
        if not unwrapped.discrete:
            raise ValueError("policy 'mpe_assigned' needs action_type='discrete'")
        if env.observation_space().shape[-1] != unwrapped.obs_dim:
            raise ValueError("policy 'mpe_assigned' needs the plain observation (no FrameStack)")
        self.num_landmarks = unwrapped.config.num_landmarks
        self.lead = lead
        self.stop_radius = stop_radius

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        n = obs.shape[0]
        target = jnp.arange(n) % self.num_landmarks
        offset = obs[jnp.arange(n), 4 + 2 * target], obs[jnp.arange(n), 5 + 2 * target]
        err = jnp.stack(offset, axis=1) - self.lead * obs[:, 0:2]  # (N, 2)
        axis = jnp.argmax(jnp.abs(err), axis=1)
        value = jnp.take_along_axis(err, axis[:, None], axis=1)[:, 0]
        move = 1 + 2 * axis + (value > 0).astype(jnp.int32)  # 1 -x, 2 +x, 3 -y, 4 +y
        near = jnp.max(jnp.abs(err), axis=1) < self.stop_radius
        return jnp.where(near, 0, move).astype(jnp.int32), carry


register_policy("mpe_assigned", AssignedLandmarkPolicy)
