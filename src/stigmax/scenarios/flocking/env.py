"""The ``flocking-v0`` env: :class:`FlockingEnv` wires the types, spawning, dynamics, observation,
reward and metrics modules of this package into reset and step, and registers the id."""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core.env import MultiAgentEnv, StepOut
from stigmax.core.registry import register
from stigmax.core.spaces import Box
from stigmax.scenarios.flocking import dynamics, spawn
from stigmax.scenarios.flocking.dynamics import leader_avoidance
from stigmax.scenarios.flocking.geometry import component_sizes, drone_distances, swarm_sizes
from stigmax.scenarios.flocking.metrics import episode_metrics, step_stats
from stigmax.scenarios.flocking.observation import (
    Perception,
    add_sensor_noise,
    global_state,
    observe,
)
from stigmax.scenarios.flocking.reward import (
    obstacle_gradient,
    proximity_gradient,
    reward_terms,
    zone_masks,
)
from stigmax.scenarios.flocking.types import (
    DRONE_RAYS,
    NUM_OBS,
    NUM_RAYS,
    OBS,
    OBS_FEATURES,
    OBSTACLE_RAYS,
    RAY_ANGLES,
    REWARD_TERMS,
    SWARM_INFO,
    VEL,
    FlockingConfig,
    FlockingParams,
    FlockingState,
    extended_feature_names,
)

Array = jax.Array


class FlockingEnv(MultiAgentEnv[FlockingState, FlockingParams]):
    """Learned flocking: follower drones (the agents) form and keep a swarm around a non-learning
    leader that flies through random waypoints among obstacles, from local raycasts only (after
    seeds/003, sections 5.1–5.9; the full description is ``docs/scenarios/flocking.md``).

    Shapes: N = ``num_agents`` follower slots (the leader is not an agent), D = 54, or 54 + 3 + 5k
    with ``extended_obs`` (k = ``extended_neighbours``). Units are the document's; a step is ``dt``
    seconds.

    Observation ``(N, D)`` float32 per follower (:data:`OBS_FEATURES`), every feature in [−1, 1]
    ([−2, 2] with the extended block)::

        0–1     vel_x, vel_y            velocity / max_speed (the world frame: drones never yaw)
        2–25    obstacle_ray_00..23     distance to the nearest wall or obstacle / r_sense
        26–49   drone_ray_00..23        distance to the nearest other drone's disc / r_sense
        50      prev_sensed             drones within r_sense on the previous step / N
        51      current_sensed          drones within r_sense now / N
        52      total_sensed            distinct drones sensed this episode / N
        53      swarm_size              alive followers / N
        54–     extended block          leader dx, dy, seen; per neighbour dx, dy, dvx, dvy, valid

    Ray k points at ``k · 15°`` counter-clockwise from +x; a miss reads 1. :data:`VEL`,
    :data:`OBSTACLE_RAYS`, :data:`DRONE_RAYS` and :data:`SWARM_INFO` slice the 54.

    Action ``(N, 2)`` float32, ``Box([−1, 1]²)``: acceleration along x and y, times ``max_force``.

    Reward ``(N,)`` float32: ``reward_scale`` (0.01) × the sum of the document's terms
    (:data:`REWARD_TERMS`: swarm, zones, proximity and obstacle gradients, survival, collisions,
    disintegration, stagnation), each returned unscaled, ``(N,)``, in ``info["reward_terms"]``.

    State :class:`FlockingState`: followers ``pos``/``vel`` ``(N, 2)``, the leader and its waypoint
    ``(2,)``, obstacles and their drift directions, sensed counts ``(N,)`` and the ever-sensed table
    ``(N, N + 1)``, episode sums. :meth:`global_state` is ``(N, D + 10 + 5N)``.

    Episode: ``terminated`` on any follower contact (``end_on_collision``) or a follower with no
    drone within ``r_sense`` (``end_on_disintegration``), ``truncated`` after ``max_steps`` (2000).
    ``info["metrics"]``: cumulative_reward, episode_length, collisions, order, cohesion,
    min_separation, leader_error, fragmentation, active_agents, alive_agents, waypoints_reached and
    ``reward_<term>``.

    Example::

        import jax
        import stigmax

        env = stigmax.make("flocking-v0", num_agents=6, extended_obs=True)
        key_reset, key_act, key_step = jax.random.split(jax.random.key(0), 3)
        obs, state = jax.jit(env.reset)(key_reset)  # obs: (6, 87) = 54 + 3 + 5 · 6
        actions = env.action_space().sample(key_act, env.num_agents)  # (6, 2)
        obs, state, reward, terminated, truncated, info = jax.jit(env.step)(
            key_step, state, actions
        )
        print(reward.shape, info["reward_terms"]["swarm"].shape)  # (6,) (6,)
    """

    default_metric = "cumulative_reward"

    env_id = "flocking-v0"

    def __init__(self, **overrides: Any):
        self._configure(FlockingConfig, FlockingParams, overrides)
        c = self.config
        self.num_extended = (
            len(extended_feature_names(c.extended_neighbours)) if c.extended_obs else 0
        )
        self.obs_dim = NUM_OBS + self.num_extended
        self.obs_features = OBS_FEATURES + (
            extended_feature_names(c.extended_neighbours) if c.extended_obs else ()
        )

    @property
    def num_agents(self) -> int:
        """Follower slots, ``config.num_agents``."""
        return self.config.num_agents

    def check_params(self, params: FlockingParams) -> None:
        """Refuses counts above their slots, inverted ranges and zones, and unstable drag."""
        c = self.config

        def known(*values: Any) -> bool:
            return all(isinstance(v, (int, float)) for v in values)

        def fail(msg: str) -> None:
            raise ValueError(f"{self.env_id}: {msg}")

        for name, limit, limit_name in (
            ("num_active_agents", c.num_agents, "num_agents"),
            ("min_active_agents", c.num_agents, "num_agents"),
            ("max_active_agents", c.num_agents, "num_agents"),
            ("num_circle_obstacles", c.max_circle_obstacles, "max_circle_obstacles"),
            ("num_rect_obstacles", c.max_rect_obstacles, "max_rect_obstacles"),
        ):
            value = getattr(params, name)
            if known(value) and value > limit:
                fail(
                    f"'{name}' = {value} is out of range; allowed: 0 <= {name} <= "
                    f"{limit_name} ({limit})"
                )
        lo_a, hi_a = params.min_active_agents, params.max_active_agents
        if known(lo_a, hi_a) and hi_a > 0 and lo_a > hi_a:
            fail(f"'min_active_agents' = {lo_a} must not exceed 'max_active_agents' = {hi_a}")
        for lo_name, hi_name in (
            ("circle_min_radius", "circle_max_radius"),
            ("rect_min_length", "rect_max_length"),
            ("rect_min_width", "rect_max_width"),
            ("r_too_close", "r_in"),
            ("r_in", "r_out"),
            ("r_out", "r_sense"),
        ):
            lo_v, hi_v = getattr(params, lo_name), getattr(params, hi_name)
            if known(lo_v, hi_v) and lo_v > hi_v:
                fail(f"'{lo_name}' = {lo_v} must not exceed '{hi_name}' = {hi_v}")
        if known(params.waypoint_margin) and 2 * params.waypoint_margin >= c.arena_size:
            fail(
                f"'waypoint_margin' = {params.waypoint_margin} leaves no room in an arena of "
                f"{c.arena_size}"
            )
        if known(params.drag, params.dt) and params.drag * params.dt >= 1.0:
            fail(f"'drag' · 'dt' = {params.drag * params.dt} must stay below 1")

    def observation_space(self, params: FlockingParams | None = None) -> Box:
        """Every feature of the 54 lies in [−1, 1]; with the extended block, [−2, 2] (velocities)."""
        bound = 2.0 if self.config.extended_obs else 1.0
        return Box(low=-bound, high=bound, shape=(self.obs_dim,))

    def observation_prefixes(self) -> tuple[int, ...]:
        """The document's 54 features come first, so a policy trained on them (no extended block)
        acts in an env with the block on as well."""
        return tuple(sorted({NUM_OBS, self.obs_dim}))

    def action_space(self, params: FlockingParams | None = None) -> Box:
        """Acceleration command along x and y."""
        return Box(low=-1.0, high=1.0, shape=(2,))

    def reset_env(self, key: Array, params: FlockingParams) -> tuple[Array, FlockingState]:
        """Places the leader, obstacles and followers; draws the roster and the first waypoint."""
        c = self.config
        n, size = c.num_agents, c.arena_size
        ks = jax.random.split(key, 12)
        leader_pos, half = spawn.spawn_leader(ks[0], params, n, size)
        obstacles, circle_dir, rect_dir = spawn.spawn_obstacles(
            (ks[1], ks[2], ks[3], ks[4], ks[5]), leader_pos, half, params, c
        )
        pos = spawn.spawn_followers(ks[6], leader_pos, half, obstacles, params, n, size)
        active, fail_time = spawn.draw_roster(ks[7], ks[8], ks[9], params, n)
        dist, _ = drone_distances(pos, active, leader_pos)
        sensed_now = dist[:n] < params.r_sense  # (N, N + 1)
        sensed = jnp.sum(sensed_now, axis=1).astype(jnp.int32)
        state = FlockingState(
            time=jnp.zeros((), jnp.int32),
            alive=active,
            pos=pos,
            vel=jnp.zeros((n, 2), jnp.float32),
            active=active,
            fail_time=fail_time,
            contact=jnp.zeros((n,), bool),
            leader_pos=leader_pos,
            leader_vel=jnp.zeros((2,), jnp.float32),
            waypoint=dynamics.draw_waypoint(ks[10], obstacles, params, size),
            waypoint_time=jnp.zeros((), jnp.int32),
            waypoints_reached=jnp.zeros((), jnp.int32),
            obstacles=obstacles,
            circle_dir=circle_dir,
            rect_dir=rect_dir,
            sensed=sensed,
            ever_sensed=sensed_now & active[:, None],
            last_obs=jnp.zeros((n, self.obs_dim), jnp.float32),
            reward_sum=jnp.zeros((n,), jnp.float32),
            term_sums=jnp.zeros((n, len(REWARD_TERMS)), jnp.float32),
            collisions=jnp.zeros((), jnp.int32),
            order_sum=jnp.zeros((), jnp.float32),
            cohesion_sum=jnp.zeros((), jnp.float32),
            leader_error_sum=jnp.zeros((), jnp.float32),
            fragmentation_sum=jnp.zeros((), jnp.float32),
            min_separation=jnp.asarray(size * math.sqrt(2.0), jnp.float32),
        )
        obs_clean = self._observe(state, sensed, params)[0]
        state = state.replace(last_obs=obs_clean)
        return self._add_noise(ks[11], obs_clean, params), state

    def step_env(
        self, key: Array, state: FlockingState, actions: Array, params: FlockingParams
    ) -> StepOut:
        """Moves the obstacles, the leader and the followers, observes, rewards, accumulates."""
        c = self.config
        n, size = c.num_agents, c.arena_size
        k_noise, k_wp = jax.random.split(key)
        # The world moves first: obstacles, then the leader (from the obstacles' new places).
        obstacles, circle_dir, rect_dir = dynamics.move_obstacles(
            state.obstacles,
            state.circle_dir,
            state.rect_dir,
            params.obstacle_speed * params.dt,
            size,
        )
        leader = dynamics.move_leader(k_wp, state, obstacles, params, size)
        moved = dynamics.move_followers(state, actions, leader.pos, obstacles, params, size)
        # Agent loss: a follower reaching its failure time drops out for good.
        time = state.time + 1
        now_alive = state.alive & (time < state.fail_time)
        vel = jnp.where(now_alive[:, None], moved.vel, 0.0)
        new_state = state.replace(
            time=time,
            alive=now_alive,
            pos=moved.pos,
            vel=vel,
            contact=moved.touching,
            leader_pos=leader.pos,
            leader_vel=leader.vel,
            waypoint=leader.waypoint,
            waypoint_time=leader.waypoint_time,
            waypoints_reached=state.waypoints_reached + leader.reached.astype(jnp.int32),
            obstacles=obstacles,
            circle_dir=circle_dir,
            rect_dir=rect_dir,
        )
        obs_clean, seen = self._observe(new_state, state.sensed, params)
        obs = self._add_noise(k_noise, obs_clean, params)

        sizes = swarm_sizes(seen.dist, seen.node_alive, params.r_out)
        terms = reward_terms(moved, vel, seen, state.sensed, sizes, now_alive, params)
        reward = (params.reward_scale * sum(terms.values())).astype(jnp.float32)
        crashed = jnp.any(moved.touching)
        isolated = jnp.any(now_alive & (seen.sensed == 0))
        ended = (params.end_on_collision & crashed) | (params.end_on_disintegration & isolated)
        terminated = jnp.full((n,), ended) | ~now_alive
        truncated = jnp.full((n,), time >= params.max_steps)

        stats = step_stats(moved.pos, vel, leader.pos, now_alive, seen.node_alive, sizes)
        new_state = new_state.replace(
            sensed=seen.sensed,
            ever_sensed=seen.ever_sensed,
            last_obs=obs_clean,
            reward_sum=state.reward_sum + reward,
            term_sums=state.term_sums + jnp.stack([terms[k] for k in REWARD_TERMS], axis=1),
            collisions=state.collisions + jnp.sum(moved.touching).astype(jnp.int32),
            order_sum=state.order_sum + stats.order,
            cohesion_sum=state.cohesion_sum + stats.cohesion,
            leader_error_sum=state.leader_error_sum + stats.leader_error,
            fragmentation_sum=state.fragmentation_sum + stats.fragments,
            min_separation=jnp.minimum(state.min_separation, jnp.min(seen.dist)),
        )
        info = {"metrics": self._metrics(new_state), "reward_terms": terms}
        return obs, new_state, reward, terminated, truncated, info

    def _observe(
        self, state: FlockingState, prev_sensed: Array, params: FlockingParams
    ) -> tuple[Array, Perception]:
        """The noiseless observation ``(N, D)`` and its :class:`Perception` (see :func:`observe`)."""
        return observe(state, prev_sensed, params, self.config)

    def _add_noise(self, key: Array, obs: Array, params: FlockingParams) -> Array:
        """Sensor noise on the rays and the extended block (see :func:`add_sensor_noise`)."""
        k = self.config.extended_neighbours if self.config.extended_obs else None
        return add_sensor_noise(key, obs, params, k)

    def _metrics(self, state: FlockingState) -> dict[str, Array]:
        """The episode-so-far scalars of ``info["metrics"]``."""
        return episode_metrics(state)

    def global_state(self, state: FlockingState, params: FlockingParams | None = None) -> Array:
        """Agent-specific global state, ``(N, D + 10 + 5N)``.

        Per agent: its own noiseless observation (D); its position relative to the leader / arena size
        (2); its velocity / max_speed (2). Shared: the leader's position / arena size (2), its velocity
        / max_speed (2), the vector from the leader to its waypoint / arena size (2); then every slot's
        position relative to the leader / arena size (2N), velocity / max_speed (2N) and alive flag
        (N), zero for dead slots. Dead agents' rows are zero (MAPPO death masking).
        """
        return global_state(state, self._params(params), self.config.arena_size)

    def render_scene(self, state: FlockingState, params: FlockingParams | None = None) -> Any:
        """Followers blue, the leader orange (drawn as the last, 'loaded' agent), its waypoint as an
        item; headings show the direction of motion."""
        from stigmax.core.scene import Scene

        s = jax.device_get(state)
        size = self.config.arena_size
        metrics = {k: float(v) for k, v in jax.device_get(self._metrics(state)).items()}
        pos = np.concatenate([np.asarray(s.pos), np.asarray(s.leader_pos)[None]])
        vel = np.concatenate([np.asarray(s.vel), np.asarray(s.leader_vel)[None]])
        heading = np.arctan2(vel[:, 1], vel[:, 0])
        n = self.config.num_agents
        return Scene(
            width=size,
            height=size,
            agent_pos=pos,
            agent_heading=heading,
            agent_radius=float(self._params(params).drone_radius),
            agent_alive=np.concatenate([np.asarray(s.alive), [True]]),
            agent_load=np.arange(n + 1) == n,
            circles=np.asarray(s.obstacles.circles)[np.asarray(s.obstacles.circle_active)],
            rects=np.asarray(s.obstacles.rects)[np.asarray(s.obstacles.rect_active)],
            items=np.asarray(s.waypoint)[None],
            title=f"{self.env_id}  t={int(s.time)}",
            lines=[
                f"alive {metrics['alive_agents']:.0f}  order {metrics['order']:.2f}  "
                f"fragments {metrics['fragmentation']:.1f}",
                f"leader error {metrics['leader_error']:.1f}  collisions {metrics['collisions']:.0f}",
            ],
        )


def _make(**overrides: Any) -> FlockingEnv:
    return FlockingEnv(**overrides)


register("flocking-v0", _make, "Learned flocking around a waypoint-following leader (seeds/003).")

__all__ = [
    "DRONE_RAYS",
    "NUM_OBS",
    "NUM_RAYS",
    "OBS",
    "OBSTACLE_RAYS",
    "OBS_FEATURES",
    "RAY_ANGLES",
    "REWARD_TERMS",
    "SWARM_INFO",
    "VEL",
    "FlockingConfig",
    "FlockingEnv",
    "FlockingParams",
    "FlockingState",
    "component_sizes",
    "drone_distances",
    "extended_feature_names",
    "leader_avoidance",
    "obstacle_gradient",
    "proximity_gradient",
    "zone_masks",
]
