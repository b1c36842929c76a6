"""The ``foraging-v0`` env: :class:`ForagingEnv` wires the types, spawning, dynamics, observation and
reward modules of this package into reset and step, and registers the id."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core import arena, field
from stigmax.core.env import MultiAgentEnv, StepOut
from stigmax.core.registry import register
from stigmax.core.spaces import Box, MultiDiscrete
from stigmax.scenarios.foraging import dynamics, spawn
from stigmax.scenarios.foraging.observation import (
    add_sensor_noise,
    global_state,
    observe,
    pairwise_sq_dist,
)
from stigmax.scenarios.foraging.reward import step_reward
from stigmax.scenarios.foraging.types import (
    CARRIED,
    DELIVERED,
    NUM_MOVES,
    NUM_OBS,
    OBS,
    OBS_FEATURES,
    ON_GROUND,
    RAY_ANGLES,
    UNUSED,
    ForagingConfig,
    ForagingParams,
    ForagingState,
)

Array = jax.Array


class ForagingEnv(MultiAgentEnv[ForagingState, ForagingParams]):
    """Stigmergic foraging: ant-like differential-drive robots fetch clustered food to a central nest,
    coordinating only through a pheromone field they lay and smell (after seeds/000; the full
    description is ``docs/scenarios/foraging.md``).

    Shapes: N = ``num_agents`` slots, F = ``num_food_sources · items_per_source`` items, G =
    ``grid_size`` pheromone cells per side, Cv = ``coverage_cells``.

    Observation ``(N, 23)`` float32 per agent, local only (:data:`OBS_FEATURES`, unbounded)::

        0   carrying            1 while holding an item
        1   pheromone_left      c/(c+s) at the left antenna tip (s = pheromone_scale)
        2   pheromone_centre    same, straight ahead
        3   pheromone_right     same, to the right
        4   pheromone_here      same, under the agent
        5   food_bearing_sin    bearing of the nearest item on the ground within
        6   food_bearing_cos    food_sense_radius, relative to the heading (0, 0 if none)
        7   food_proximity      1 − d / food_sense_radius (0 if none)
        8   food_density        items on the ground in range / 10, at most 1
        9   nest_bearing_sin    bearing of the nest from odometry, relative to the heading
        10  nest_bearing_cos
        11  nest_distance       odometry distance / arena diagonal
        12  at_nest             1 when odometry puts the agent inside the nest
        13  ray_m60             1 − d / ray_range to the nearest wall or obstacle at −60°
        14  ray_m30             same at −30°
        15  ray_0               same straight ahead
        16  ray_p30             same at +30°
        17  ray_p60             same at +60°
        18  neighbours          alive agents within neighbour_radius / 10, at most 1
        19  nearest_neighbour   1 − d / neighbour_radius (0 if none)
        20  collided            1 if a new contact began this step
        21  linear_speed        v / speed
        22  angular_speed       ω / sharp_turn

    ``sensor_noise`` adds N(0, σ²) to features 1–19; with ``pheromone_enabled`` off, 1–4 read 0.

    Action ``(N, 2)`` int32, ``MultiDiscrete((5, 2))``: movement 0 forward, 1 veer left, 2 veer
    right (``speed`` m/step, ±``turn_rate`` rad/step), 3 rotate left, 4 rotate right in place
    (±``sharp_turn``); deposit 0 nothing, 1 lay ``deposit_amount`` of pheromone.

    Reward ``(N,)`` float32: ``reward_pickup`` (+6), ``reward_delivery`` (+30),
    ``reward_collision`` (−1.5) per new contact, ``reward_undelivered`` (−10) for an item held at the
    time limit or when lost; progress shaping toward the nest (carriers) and sensed food (searchers);
    mixed with the team mean by ``team_reward``.

    State :class:`ForagingState`: agent poses ``(N, 2)`` / ``(N,)`` and odometry ``(N, 2)``,
    carried item ``(N,)``, items ``(F, 2)`` and their status ``(F,)`` (:data:`ON_GROUND`,
    :data:`CARRIED`, :data:`DELIVERED`, :data:`UNUSED`), pheromone ``(1, G, G)``, obstacles,
    coverage ``(Cv, Cv)``, episode counters. :meth:`global_state` is ``(N, 37)``.

    Episode: ``terminated`` when every item is home (and for a lost agent), ``truncated`` after
    ``max_steps``. ``info["metrics"]``: food_delivered, pickups, deliveries_per_pickup, collisions,
    coverage, pheromone_mass, alive_agents.

    Example::

        import jax
        import stigmax

        env = stigmax.make("foraging-v0", num_agents=8, pheromone_enabled=True)
        key_reset, key_act, key_step = jax.random.split(jax.random.key(0), 3)
        obs, state = jax.jit(env.reset)(key_reset)  # obs: (8, 23)
        actions = env.action_space().sample(key_act, env.num_agents)  # (8, 2)
        obs, state, reward, terminated, truncated, info = jax.jit(env.step)(
            key_step, state, actions
        )
        print(reward.shape, info["metrics"]["food_delivered"])  # (8,) 0.0
    """

    default_metric = "food_delivered"

    env_id = "foraging-v0"

    def __init__(self, **overrides: Any):
        self._configure(ForagingConfig, ForagingParams, overrides)
        c = self.config
        self.num_items = c.num_food_sources * c.items_per_source
        self.cell_size = c.arena_size / c.grid_size
        self.coverage_cell = c.arena_size / c.coverage_cells
        method = c.neighbour_method
        if method == "auto":
            method = "allpairs" if c.num_agents <= 128 else "grid"
        self._method = method

    @property
    def num_agents(self) -> int:
        """Agent slots, ``config.num_agents``."""
        return self.config.num_agents

    def check_params(self, params: ForagingParams) -> None:
        """Refuses counts above their slots and inverted size ranges."""
        c = self.config
        checks = [
            ("num_active_agents", params.num_active_agents, c.num_agents, "num_agents"),
            (
                "num_active_sources",
                params.num_active_sources,
                c.num_food_sources,
                "num_food_sources",
            ),
            (
                "num_circle_obstacles",
                params.num_circle_obstacles,
                c.max_circle_obstacles,
                "max_circle_obstacles",
            ),
            (
                "num_rect_obstacles",
                params.num_rect_obstacles,
                c.max_rect_obstacles,
                "max_rect_obstacles",
            ),
        ]
        for lo_name, hi_name in (
            ("circle_min_radius", "circle_max_radius"),
            ("rect_min_length", "rect_max_length"),
            ("rect_min_width", "rect_max_width"),
        ):
            lo_v, hi_v = getattr(params, lo_name), getattr(params, hi_name)
            if isinstance(lo_v, float) and isinstance(hi_v, float) and lo_v > hi_v:
                raise ValueError(
                    f"{self.env_id}: '{lo_name}' = {lo_v} must not exceed '{hi_name}' = {hi_v}"
                )
        for name, value, limit, limit_name in checks:
            if isinstance(value, int) and value > limit:
                raise ValueError(
                    f"{self.env_id}: '{name}' = {value} is out of range; allowed: "
                    f"0 <= {name} <= {limit_name} ({limit})"
                )

    def observation_space(self, params: ForagingParams | None = None) -> Box:
        """The 23 features, unbounded."""
        return Box(low=-np.inf, high=np.inf, shape=(NUM_OBS,))

    def action_space(self, params: ForagingParams | None = None) -> MultiDiscrete:
        """Movement (5) and deposit (2) per agent."""
        return MultiDiscrete((NUM_MOVES, 2))

    def reset_env(self, key: Array, params: ForagingParams) -> tuple[Array, ForagingState]:
        """Lays out food, obstacles and agents; every agent starts empty and at rest."""
        c = self.config
        n, size = c.num_agents, c.arena_size
        k_src, k_items, k_circ, k_rect, k_agents, k_head, k_loss, k_fail = jax.random.split(key, 8)
        nest = jnp.array([size / 2, size / 2], jnp.float32)
        sources, items, item_status = spawn.spawn_food(k_src, k_items, nest, params, c)
        obstacles = spawn.spawn_obstacles(k_circ, k_rect, nest, sources, params, c)
        pos, heading = spawn.spawn_agents(k_agents, k_head, nest, obstacles, params, c)
        active, fail_time = spawn.draw_roster(k_loss, k_fail, params, n)
        spatial = (c.grid_size, c.grid_size)
        open_cells = field.cell_mask_from_obstacles(
            spatial, self.cell_size, lambda p: arena.obstacle_distance(p, obstacles)
        )
        state = ForagingState(
            time=jnp.zeros((), jnp.int32),
            alive=active,
            pos=pos,
            heading=heading,
            lin_vel=jnp.zeros((n,), jnp.float32),
            ang_vel=jnp.zeros((n,), jnp.float32),
            odo_pos=pos,
            carried=jnp.full((n,), -1, jnp.int32),
            in_contact=jnp.zeros((n,), bool),
            collided=jnp.zeros((n,), bool),
            fail_time=fail_time,
            active=active,
            items=items,
            item_status=item_status,
            pheromone=jnp.zeros((1, *spatial), jnp.float32),
            open_cells=open_cells,
            obstacles=obstacles,
            nest=nest,
            visited=dynamics.visit(jnp.zeros((c.coverage_cells,) * 2, bool), pos, active, size),
            delivered=jnp.zeros((), jnp.int32),
            pickups=jnp.zeros((), jnp.int32),
            collisions=jnp.zeros((), jnp.int32),
            last_obs=jnp.zeros((n, NUM_OBS), jnp.float32),
            food_dist=jnp.zeros((n,), jnp.float32),
        )
        obs_clean, food_dist = observe(state, params, c, self._method)
        state = state.replace(last_obs=obs_clean, food_dist=food_dist)
        obs = add_sensor_noise(jax.random.fold_in(key, 7), obs_clean, params)
        return obs, state

    def step_env(
        self, key: Array, state: ForagingState, actions: Array, params: ForagingParams
    ) -> StepOut:
        """Moves, loses agents, moves items, updates the pheromone, observes and rewards."""
        c = self.config
        k_noise, k_odo = jax.random.split(key)
        motion = dynamics.move(state, actions, params, c, self._method)
        odo_pos, at_nest = dynamics.odometry(k_odo, state, motion, params)
        time = state.time + 1
        now_alive = state.alive & (time < state.fail_time)
        step = dynamics.move_items(state, motion.pos, now_alive, at_nest, params)
        ph = dynamics.update_pheromone(state, motion.pos, motion.lay, params, self.cell_size)
        truncated_now = time >= params.max_steps
        held_at_end = truncated_now & (step.carried >= 0) & now_alive
        new_state = state.replace(
            time=time,
            alive=now_alive,
            pos=motion.pos,
            heading=motion.heading,
            lin_vel=motion.lin_vel,
            ang_vel=motion.ang_vel,
            odo_pos=odo_pos,
            carried=step.carried,
            in_contact=motion.touching,
            collided=motion.collided,
            items=step.items,
            item_status=step.status,
            pheromone=ph,
            visited=dynamics.visit(state.visited, motion.pos, now_alive, c.arena_size),
            delivered=state.delivered + jnp.sum(step.delivering),
            pickups=state.pickups + jnp.sum(step.picked),
            collisions=state.collisions + jnp.sum(motion.collided),
        )
        obs_clean, food_dist = observe(new_state, params, c, self._method)
        new_state = new_state.replace(last_obs=obs_clean, food_dist=food_dist)
        obs = add_sensor_noise(k_noise, obs_clean, params)
        undelivered = held_at_end | step.dropped
        reward = step_reward(state, motion.pos, motion.collided, step, undelivered, params)
        status = step.status
        all_home = jnp.all((status == DELIVERED) | (status == UNUSED)) & jnp.any(status != UNUSED)
        terminated = jnp.full((c.num_agents,), all_home) | ~now_alive
        truncated = jnp.full((c.num_agents,), truncated_now)
        info = {"metrics": self._metrics(new_state)}
        return obs, new_state, reward, terminated, truncated, info

    def _metrics(self, state: ForagingState) -> dict[str, Array]:
        """The episode-so-far scalars of ``info["metrics"]``."""
        return {
            "food_delivered": state.delivered.astype(jnp.float32),
            "pickups": state.pickups.astype(jnp.float32),
            "deliveries_per_pickup": state.delivered
            / jnp.maximum(state.pickups, 1).astype(jnp.float32),
            "collisions": state.collisions.astype(jnp.float32),
            "coverage": jnp.mean(state.visited.astype(jnp.float32)),
            "pheromone_mass": jnp.sum(state.pheromone),
            "alive_agents": jnp.sum(state.alive).astype(jnp.float32),
        }

    def global_state(self, state: ForagingState, params: ForagingParams | None = None) -> Array:
        """Agent-specific critic input ``(N, 23 + 14)``, the same width for any swarm size.

        Per agent: its own noiseless observation (23); its true position / arena size (2); heading
        sin, cos (2); the vector to the nearest item on the ground anywhere / arena size (2). Shared:
        share of items delivered, on the ground, carried (3); share of slots alive (1); time / max_steps
        (1); mean position of alive agents / arena size (2); share of alive agents carrying (1).
        Lost agents' rows are zero (MAPPO death masking).
        """
        params = self._params(params)
        return global_state(state, params, self.num_agents, self.config.arena_size)

    def render_scene(self, state: ForagingState, params: ForagingParams | None = None) -> Any:
        """Agents (loaded when carrying), pheromone, obstacles, nest and items on the ground."""
        from stigmax.core.scene import Scene

        s = jax.device_get(state)
        size = self.config.arena_size
        metrics = {k: float(v) for k, v in jax.device_get(self._metrics(state)).items()}
        return Scene(
            width=size,
            height=size,
            agent_pos=np.asarray(s.pos),
            agent_heading=np.asarray(s.heading),
            agent_radius=self.config.agent_radius,
            agent_alive=np.asarray(s.alive),
            agent_load=np.asarray(s.carried) >= 0,
            field=np.asarray(s.pheromone),
            circles=np.asarray(s.obstacles.circles)[np.asarray(s.obstacles.circle_active)],
            rects=np.asarray(s.obstacles.rects)[np.asarray(s.obstacles.rect_active)],
            nest=(float(s.nest[0]), float(s.nest[1]), float(self._params(params).nest_radius)),
            items=np.asarray(s.items)[np.asarray(s.item_status) == ON_GROUND],
            title=f"{self.env_id}  t={int(s.time)}",
            lines=[
                f"delivered {metrics['food_delivered']:.0f}  pickups {metrics['pickups']:.0f}",
                f"coverage {metrics['coverage']:.2f}  alive {metrics['alive_agents']:.0f}",
            ],
        )


def _make(**overrides: Any) -> ForagingEnv:
    return ForagingEnv(**overrides)


register("foraging-v0", _make, "Stigmergic foraging with a pheromone field (seeds/000).")

__all__ = [
    "CARRIED",
    "DELIVERED",
    "NUM_MOVES",
    "NUM_OBS",
    "OBS",
    "OBS_FEATURES",
    "ON_GROUND",
    "RAY_ANGLES",
    "UNUSED",
    "ForagingConfig",
    "ForagingEnv",
    "ForagingParams",
    "ForagingState",
    "pairwise_sq_dist",
]
