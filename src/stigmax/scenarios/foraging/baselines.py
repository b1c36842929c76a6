"""The rule-based ant swarm for ``foraging-v0``: classic stigmergic trail laying and following from
each agent's own 23 features (see ``docs/scenarios/foraging.md``)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from stigmax.core.env import MultiAgentEnv
from stigmax.core.policy import Policy, register_policy
from stigmax.scenarios.foraging.env import OBS, ForagingEnv

Array = jax.Array

FORWARD, VEER_LEFT, VEER_RIGHT, ROTATE_LEFT, ROTATE_RIGHT = range(5)


def steer(bearing: Array, fine: float = 0.15, coarse: float = 1.0) -> Array:
    """Movement action that turns toward a relative bearing (radians, positive = left)."""
    return jnp.where(
        jnp.abs(bearing) < fine,
        FORWARD,
        jnp.where(
            bearing > 0,
            jnp.where(bearing > coarse, ROTATE_LEFT, VEER_LEFT),
            jnp.where(bearing < -coarse, ROTATE_RIGHT, VEER_RIGHT),
        ),
    ).astype(jnp.int32)


class AntRulesPolicy(Policy):
    """Ant trail recruitment, the first rule that applies per agent:

    1. avoid: a front ray closer than ``avoid_distance`` of its range → rotate to the freer side;
    2. carry home: a carrier steers along its nest bearing and lays pheromone every step;
    3. take visible food: a searcher that senses food steers at it;
    4. follow trails outward: above ``trail_threshold``, steer to the antenna strongest when weighted
       by ``outward_weight`` toward away-from-nest (turning outward first if facing the nest);
    5. wander: forward, veering with probability ``wander_turn``.

    Requires the plain 23-feature observation (no :class:`~stigmax.wrappers.FrameStack`).
    """

    name = "rules"

    def __init__(
        self,
        env: MultiAgentEnv,
        *,
        avoid_distance: float = 0.7,
        trail_threshold: float = 0.02,
        outward_weight: float = 2.0,
        wander_turn: float = 0.3,
    ):
        super().__init__(env)
        unwrapped = getattr(env, "unwrapped", env)
        if not isinstance(unwrapped, ForagingEnv):
            raise ValueError(f"policy 'rules' supports foraging-v0, not {env.env_id}")
        if env.observation_space().shape[-1] != len(OBS):
            raise ValueError(
                "policy 'rules' needs the plain 23-feature observation (unwrap FrameStack first)"
            )
        self.antenna_angle = float(unwrapped.default_params.antenna_angle)
        self.avoid_distance = avoid_distance
        self.trail_threshold = trail_threshold
        self.outward_weight = outward_weight
        self.wander_turn = wander_turn

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        n = obs.shape[0]
        carrying = obs[:, OBS["carrying"]] > 0.5
        nest_bearing = jnp.arctan2(obs[:, OBS["nest_bearing_sin"]], obs[:, OBS["nest_bearing_cos"]])
        food_seen = obs[:, OBS["food_proximity"]] > 0.0
        food_bearing = jnp.arctan2(obs[:, OBS["food_bearing_sin"]], obs[:, OBS["food_bearing_cos"]])

        # Trail following, outward: weight each antenna by how much it points away from the nest.
        pher = jnp.stack(
            [
                obs[:, OBS["pheromone_left"]],
                obs[:, OBS["pheromone_centre"]],
                obs[:, OBS["pheromone_right"]],
            ],
            axis=1,
        )
        antenna_dirs = jnp.array([self.antenna_angle, 0.0, -self.antenna_angle])
        outward = nest_bearing + jnp.pi  # relative bearing pointing away from the nest
        facing_out = jnp.cos(outward) > 0.0
        weight = 1.0 + self.outward_weight * jnp.cos(antenna_dirs[None, :] - outward[:, None])
        best = jnp.argmax(pher * jnp.maximum(weight, 0.0), axis=1)
        on_trail = jnp.max(pher, axis=1) > self.trail_threshold
        trail_bearing = jnp.where(
            facing_out, antenna_dirs[best], jnp.arctan2(jnp.sin(outward), jnp.cos(outward))
        )

        # Correlated random walk.
        u = jax.random.uniform(key, (n,))
        wander = jnp.where(
            u < self.wander_turn / 2,
            VEER_LEFT,
            jnp.where(u < self.wander_turn, VEER_RIGHT, FORWARD),
        ).astype(jnp.int32)

        move = jnp.where(
            carrying,
            steer(nest_bearing),
            jnp.where(
                food_seen, steer(food_bearing), jnp.where(on_trail, steer(trail_bearing), wander)
            ),
        )

        # Obstacle avoidance overrides everything: rotate toward the side with more room.
        rays = jnp.stack(
            [obs[:, OBS[k]] for k in ("ray_m60", "ray_m30", "ray_0", "ray_p30", "ray_p60")], axis=1
        )
        blocked = jnp.max(rays[:, 1:4], axis=1) > 1.0 - self.avoid_distance
        right_load = rays[:, 0] + rays[:, 1]
        left_load = rays[:, 3] + rays[:, 4]
        avoid = jnp.where(left_load < right_load, ROTATE_LEFT, ROTATE_RIGHT).astype(jnp.int32)
        move = jnp.where(blocked, avoid, move)

        deposit = carrying.astype(jnp.int32)
        return jnp.stack([move, deposit], axis=1), carry


register_policy("rules", AntRulesPolicy)
