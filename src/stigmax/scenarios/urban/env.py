"""``urban-v0``: a swarm of delivery robots in a city block with traffic and lossy radio (seeds/004).

The env class and its registration; the pieces live beside it (:mod:`.types`, :mod:`.world`,
:mod:`.routes`, :mod:`.actions`, :mod:`.dynamics`, :mod:`.radio`, :mod:`.observation`,
:mod:`.reward`, :mod:`.metrics`). The design, its sources and how it differs from the document:
``docs/scenarios/urban.md``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core import comms, kinematics
from stigmax.core.arena import Obstacles
from stigmax.core.collisions import resolve_agent_collisions
from stigmax.core.env import MultiAgentEnv, StepOut
from stigmax.core.registry import register
from stigmax.core.spaces import Box, Discrete
from stigmax.scenarios.urban import observation, routes, world
from stigmax.scenarios.urban.actions import (
    coarse_command,
    option_block,
    refined,
    scripted_option,
    to_command,
)
from stigmax.scenarios.urban.dynamics import drive, move_traffic, push_robots
from stigmax.scenarios.urban.metrics import contacts
from stigmax.scenarios.urban.metrics import metrics as episode_metrics
from stigmax.scenarios.urban.radio import exchange, message
from stigmax.scenarios.urban.reward import clearance, step_reward
from stigmax.scenarios.urban.types import (
    ACTION_MODES,
    CONTACT_TOL,
    LOCAL_FEATURES,
    MSG_FEATURES,
    NEAR,
    NUM_MSG,
    NUM_REGIONS,
    OPTION_OFFSET,
    UrbanConfig,
    UrbanParams,
    UrbanState,
    local_features,
    option_names,
)

Array = jax.Array


class UrbanEnv(MultiAgentEnv[UrbanState, UrbanParams]):
    """Delivery robots in a city block with vehicles, pedestrians and lossy radio (seeds/004).

    A square block of ``blocks × blocks`` buildings separated by streets (``env.size`` m a
    side); vehicles drive along the street centre lines, pedestrians walk on the sidewalks, and
    ``N = num_agents`` differential-drive robots each have ``M = waypoints_per_robot`` delivery
    waypoints. The mission is complete when every robot has reached all of its waypoints; the
    episode ends when every robot still in the mission has. Robots know the geodesic direction to
    their goals (all-pairs shortest paths around the buildings). World, energy model, radio and
    rewards: ``docs/scenarios/urban.md``.

    - observation: ``(N, obs_dim)`` float32: the local block (``local_dim`` features,
      :func:`local_features`): position / size, heading (sin, cos), speed, turn rate, share of
      waypoints left, time used, per coarse option (the k-th nearest remaining waypoint, the four
      quarters) the geodesic bearing (sin, cos), length within 5 m / 5 and length / size,
      ``num_rays`` lidar readings, 4 coverage hints, priority, and the suggested command (2);
      with ``graph_obs`` then the graph block (:attr:`graph_layout`): the robot's own message as
      received (:data:`MSG_FEATURES`, 6), and per robot ``(N,)`` each: message delivered, link
      quality, proximity ``1 − d / comm_range``.
    - action (``action_mode``, static): "command" ``(N, 2)`` float32 in [−1, 1], linear speed
      (fraction of ``v_max``, of ``−v_min`` backwards) and angular speed (fraction of
      ``omega_max``); "coarse" ``(N,)`` int, ``Discrete(M + 5)``: head for the k-th nearest
      remaining waypoint (k < M), one of the four quarters, or hold (:func:`coarse_command`);
      "refine" ``(N, 2)`` in [−1, 1]: a correction added to the scripted coarse command,
      ``clip(coarse + refine_scale · δ, −1, 1)`` (:func:`refined`).
    - reward: ``(N,)`` float32, ``w_coverage · Δcells / N_alive − w_safety · exp(−d² / 2σ²) −
      w_energy · Σ|τ| / t_max + w_goal · (progress + reach_reward · newly reached)``.
    - global state: ``(N, local_dim + 3 + 3N)`` float32: the local block, the swarm's coverage,
      time and share of waypoints done, every robot's position relative to this one / size
      ``(2N)`` and every robot's share of waypoints left ``(N)``.
    - episode: ``terminated`` when every robot still in the mission is done; ``truncated`` at
      ``max_steps``. A robot hit by a vehicle (``vehicle_hit_disables``) is out (not alive).
    - state: :class:`UrbanState`
        - pos ``(N, 2)``, heading, speed, turn ``(N,)`` float32
        - waypoints ``(N, M, 2)``, wp_cell ``(N, M)`` int32, reached ``(N, M)`` bool
        - ped_ring, ped_u, ped_dir ``(P,)``; veh_lane, veh_s, veh_dir ``(V,)``
        - covered ``(G, G)`` bool coverage cells
        - line: :class:`~stigmax.core.comms.DelayLine` of messages ``(L, N, 6)``; inbox
          ``(N, 6)``, received ``(N, N)`` bool (rows receive), link_q ``(N, N)``
        - contact ``(N, 3)``, pair_contact ``(N, N)``, collisions ``(4,)``, energy, path
          ``(N,)``, bytes_sent, bytes_recv, done_time ``()``; local ``(N, local_dim)``

    ```python
    import jax
    import stigmax

    env = stigmax.make("urban-v0", num_agents=4, num_pedestrians=4, num_vehicles=2)
    key = jax.random.key(0)
    obs, state = jax.jit(env.reset)(key)
    actions = env.action_space().sample(key, env.num_agents)
    obs, state, reward, terminated, truncated, info = jax.jit(env.step)(key, state, actions)
    assert obs.shape == (4, env.obs_dim) and reward.shape == (4,)
    print(info["metrics"]["waypoints_reached"])
    ```
    """

    default_metric = "mission_complete"

    env_id = "urban-v0"

    def __init__(self, **overrides: Any):
        self._configure(UrbanConfig, UrbanParams, overrides)
        cfg = self.config
        self.block = world.build_block(cfg)
        blk = self.block
        self.size, self.rects, self.lanes = blk.size, blk.rects, blk.lanes
        self.rings, self.ring_side, self.nav = blk.rings, blk.ring_side, blk.nav
        self._free_cells, self.cov_shape, self.cov_free = (
            blk.free_cells,
            blk.cov_shape,
            blk.cov_free,
        )
        self.region_cells, self.region_pos = blk.region_cells, blk.region_pos
        m = cfg.waypoints_per_robot
        self.num_options = m + NUM_REGIONS + 1
        self.local_dim = len(local_features(m, cfg.num_rays))
        self.graph_layout = (self.local_dim, NUM_MSG, cfg.num_agents) if cfg.graph_obs else None
        """``(local_dim, msg_dim, num_agents)`` of the graph block for
        :class:`stigmax.nets.GraphEncoder`, or ``None`` without it."""

    @property
    def num_agents(self) -> int:
        return self.config.num_agents

    @property
    def obs_dim(self) -> int:
        """Width of one robot's observation."""
        extra = NUM_MSG + 3 * self.config.num_agents if self.config.graph_obs else 0
        return self.local_dim + extra

    def check_params(self, params: UrbanParams) -> None:
        if float(params.packet_loss) > 1.0:
            raise ValueError(f"urban-v0: 'packet_loss' = {params.packet_loss}; allowed: [0, 1]")
        steps = float(params.latency_ms) / 1000.0 / float(params.dt)
        if steps > self.config.max_latency_steps:
            raise ValueError(
                f"urban-v0: 'latency_ms' = {params.latency_ms} is {steps:.2f} steps of dt = "
                f"{params.dt} s, beyond 'max_latency_steps' = {self.config.max_latency_steps}; "
                "raise max_latency_steps"
            )
        if float(params.v_min) > 0:
            raise ValueError(f"urban-v0: 'v_min' = {params.v_min} must be <= 0")

    def observation_space(self, params: UrbanParams | None = None) -> Box:
        return Box(low=-np.inf, high=np.inf, shape=(self.obs_dim,))

    def observation_prefixes(self) -> tuple[int, ...]:
        return tuple(sorted({self.local_dim, self.obs_dim}))

    def action_space(self, params: UrbanParams | None = None) -> Box | Discrete:
        if self.config.action_mode == "coarse":
            return Discrete(self.num_options)
        return Box(low=-1.0, high=1.0, shape=(2,))

    def _obstacles(self) -> Obstacles:
        """The buildings as core obstacles."""
        return world.obstacles(self.block)

    def pedestrian_pos(self, state: UrbanState) -> Array:
        """``(P, 2)`` pedestrians on their rings (the middle of a sidewalk)."""
        return world.pedestrian_pos(self.block, state)

    def vehicle_pos(self, state: UrbanState) -> Array:
        """``(V, 2)`` vehicles on their centre lines."""
        return world.vehicle_pos(self.block, state)

    def option_targets(self, state: UrbanState) -> tuple[Array, Array, Array]:
        """The coarse options' geodesic lengths, directions and validity (:mod:`.routes`)."""
        return routes.option_targets(self.block, state)

    def option_features(self, state: UrbanState) -> Array:
        """``(N, M + 4, 4)`` per coarse option: bearing (sin, cos), near and far length."""
        return observation.option_features(self.block, state)

    def _message(self, state: UrbanState) -> Array:
        """``(N, NUM_MSG)`` what each robot broadcasts now."""
        return message(self.block, state)

    def _observe(
        self, key: Array, state: UrbanState, params: UrbanParams
    ) -> tuple[Array, UrbanState]:
        """The observation, and the state holding its local block."""
        cfg = self.config
        return observation.observe(key, self.block, state, params, cfg.num_rays, cfg.graph_obs)

    def reset_env(self, key: Array, params: UrbanParams) -> tuple[Array, UrbanState]:
        cfg = self.config
        n, m = self.num_agents, cfg.waypoints_per_robot
        p, v = cfg.num_pedestrians, cfg.num_vehicles
        ks = jax.random.split(key, 10)
        pos, heading, waypoints, wp_cell = world.spawn_robots(ks[:4], self.block, params, n, m)
        nb = self.rects.shape[0]
        nl = len(self.lanes)
        line = comms.delay_init(n, (NUM_MSG,), cfg.max_latency_steps)
        state = UrbanState(
            time=jnp.zeros((), jnp.int32),
            alive=jnp.ones((n,), bool),
            pos=pos.astype(jnp.float32),
            heading=heading,
            speed=jnp.zeros((n,)),
            turn=jnp.zeros((n,)),
            waypoints=waypoints.astype(jnp.float32),
            wp_cell=wp_cell.astype(jnp.int32),
            reached=jnp.zeros((n, m), bool),
            ped_ring=jax.random.randint(ks[4], (p,), 0, nb),
            ped_u=jax.random.uniform(ks[5], (p,), maxval=4 * self.ring_side),
            ped_dir=jnp.where(jax.random.bernoulli(ks[6], 0.5, (p,)), 1.0, -1.0),
            veh_lane=jax.random.randint(ks[7], (v,), 0, 2 * nl),
            veh_s=jax.random.uniform(ks[8], (v,), minval=2.0, maxval=self.size - 2.0),
            veh_dir=jnp.where(jax.random.bernoulli(ks[9], 0.5, (v,)), 1.0, -1.0),
            covered=jnp.zeros(self.cov_shape, bool),
            line=line,
            inbox=jnp.zeros((n, NUM_MSG), jnp.float32),
            received=jnp.zeros((n, n), bool),
            link_q=jnp.zeros((n, n), jnp.float32),
            contact=jnp.zeros((n, 3), bool),
            pair_contact=jnp.zeros((n, n), bool),
            collisions=jnp.zeros((4,), jnp.float32),
            energy=jnp.zeros((n,)),
            path=jnp.zeros((n,)),
            bytes_sent=jnp.zeros(()),
            bytes_recv=jnp.zeros(()),
            done_time=jnp.full((), -1, jnp.int32),
            local=jnp.zeros((n, self.local_dim), jnp.float32),
        )
        state = state.replace(covered=world.cover(self.block, state.covered, pos, state.alive))
        return self._observe(ks[9], state, params)

    def command(self, state: UrbanState, actions: Array, params: UrbanParams) -> Array:
        """The ``(N, 2)`` command-mode action that ``actions`` give in this env's action mode."""
        mode = self.config.action_mode
        options = None if mode == "command" else self.option_features(state)
        return to_command(mode, actions, options, state.reached, params.refine_scale)

    def step_env(
        self, key: Array, state: UrbanState, actions: Array, params: UrbanParams
    ) -> StepOut:
        n, blk, dt = self.num_agents, self.block, params.dt
        k_loss, k_lat, k_ped, k_obs = jax.random.split(key, 4)
        alive = state.alive
        v, w, power, torque_term = drive(state, self.command(state, actions, params), params)
        old_pos = state.pos
        pos, heading = kinematics.unicycle_step(state.pos, state.heading, v, w, dt)
        pos = jnp.where(alive[:, None], pos, old_pos)
        pos, _ = resolve_agent_collisions(
            pos, alive, params.robot_radius, world_size=(self.size, self.size)
        )
        # Traffic moves (a vehicle brakes for a robot in its lane ahead); robots are pushed out of
        # vehicles and pedestrians, then buildings.
        moved = move_traffic(k_ped, blk, state, params)
        pos = push_robots(blk, moved, pos, old_pos, params)
        covered = world.cover(blk, state.covered, pos, alive)
        new_cells = jnp.sum(covered) - jnp.sum(state.covered)
        moved = moved.replace(pos=pos, heading=heading, speed=v, turn=w, covered=covered)
        # Waypoints: progress along the geodesic towards the one that was nearest before the step.
        reached, newly, progress = routes.waypoint_progress(blk, state, moved, params)
        # Radio: line of sight through the buildings, loss, then latency.
        moved, bytes_sent, bytes_recv = exchange(
            k_loss, k_lat, blk, moved.replace(reached=reached), params
        )
        # Safety and collisions.
        gap, kinds = clearance(blk, moved, params)
        pair, collisions = contacts(state, pos, kinds, params)
        n_alive = jnp.maximum(jnp.sum(alive), 1)
        reward = step_reward(new_cells, n_alive, gap, torque_term, progress, newly, params)
        time = state.time + 1
        # A robot hit by a vehicle is out: its waypoints stay unreached, so the mission fails;
        # the episode ends when every robot still in it is done.
        alive_next = alive & ~(kinds[:, 1] & alive & params.vehicle_hit_disables)
        complete = jnp.all(reached)
        finished = jnp.all(reached | ~alive_next[:, None])
        new_state = moved.replace(
            alive=alive_next,
            time=time,
            contact=kinds,
            pair_contact=pair,
            collisions=collisions,
            energy=state.energy + jnp.where(alive, power * dt, 0.0),
            path=state.path + jnp.sqrt(jnp.sum((pos - old_pos) ** 2, -1)),
            bytes_sent=state.bytes_sent + bytes_sent,
            bytes_recv=state.bytes_recv + bytes_recv,
            done_time=jnp.where((state.done_time < 0) & complete, time, state.done_time),
        )
        obs, new_state = self._observe(k_obs, new_state, params)
        terminated = jnp.broadcast_to(finished, (n,))
        truncated = jnp.broadcast_to(time >= params.max_steps, (n,)) & ~terminated
        info = {"metrics": self._metrics(new_state, params)}
        return obs, new_state, reward.astype(jnp.float32), terminated, truncated, info

    def _metrics(self, state: UrbanState, params: UrbanParams) -> dict[str, Array]:
        """The mission so far (:func:`.metrics.metrics`)."""
        return episode_metrics(self.block, state, params)

    def global_state(self, state: UrbanState, params: UrbanParams | None = None) -> Array:
        """Per robot: its local block, the swarm's progress, relative positions, waypoints left."""
        return observation.global_state(self.block, state, self._params(params))

    def render_scene(self, state: UrbanState, params: UrbanParams | None = None) -> Any:
        from stigmax.core.scene import Scene

        params = self._params(params)
        s = jax.device_get(state)
        n = self.num_agents
        movers = np.concatenate(
            [
                np.asarray(self.vehicle_pos(state)),
                np.asarray(self.pedestrian_pos(state)),
            ]
        )
        radii = np.concatenate(
            [
                np.full(self.config.num_vehicles, float(params.vehicle_radius)),
                np.full(self.config.num_pedestrians, float(params.pedestrian_radius)),
            ]
        )
        rec = np.asarray(s.received)
        ii, jj = np.nonzero(np.triu(rec | rec.T, 1))
        pos = np.asarray(s.pos)
        left = ~np.asarray(s.reached)
        items = np.asarray(s.waypoints)[left]
        m = self._metrics(state, params)
        return Scene(
            width=self.size,
            height=self.size,
            agent_pos=pos,
            agent_heading=np.asarray(s.heading),
            agent_radius=float(params.robot_radius),
            agent_alive=np.asarray(s.alive),
            agent_load=left.any(1),
            field=np.asarray(s.covered, np.float32)[None],
            circles=np.concatenate([movers, radii[:, None]], 1),
            rects=np.asarray(self.rects),
            links=np.concatenate([pos[ii], pos[jj]], 1) if len(ii) else np.zeros((0, 4)),
            items=items.reshape(-1, 2),
            title=f"urban-v0  t={int(s.time) * float(params.dt):.1f}s  N={n}",
            lines=[
                f"waypoints {float(m['waypoints_reached']):.0%}",
                f"coverage {float(m['coverage']):.0%}",
                f"collisions {int(m['collisions'])}",
            ],
        )


def _make(**overrides: Any) -> UrbanEnv:
    return UrbanEnv(**overrides)


register(
    "urban-v0",
    _make,
    "Hierarchical urban swarm: delivery robots, traffic, lossy radio with shadowing (seeds/004).",
)

__all__ = [
    "ACTION_MODES",
    "CONTACT_TOL",
    "LOCAL_FEATURES",
    "MSG_FEATURES",
    "NEAR",
    "NUM_MSG",
    "NUM_REGIONS",
    "OPTION_OFFSET",
    "UrbanConfig",
    "UrbanEnv",
    "UrbanParams",
    "UrbanState",
    "coarse_command",
    "local_features",
    "option_block",
    "option_names",
    "refined",
    "scripted_option",
]
