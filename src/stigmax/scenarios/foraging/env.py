"""``foraging-v0``: stigmergic foraging, the flagship scenario (source: seeds/000, carpenter ants).

Ant-like differential-drive robots leave a nest, find clustered food, carry it home and coordinate only
through a shared pheromone field that they write (deposit) and read (antennae) locally. The field
evaporates and diffuses (see :mod:`stigmax.core.field`).

World
    A walled square arena of ``arena_size`` metres, the nest (a disc) at its centre, ``num_food_sources``
    clusters of ``items_per_source`` food items at least ``food_min_distance`` from the nest, and up to
    ``max_circle_obstacles`` + ``max_rect_obstacles`` obstacles (``num_*_obstacles`` of them active:
    the obstacle-density knob). Agents start in and around the nest, clear of each other.

Actions (per agent, ``MultiDiscrete((5, 2))``), chosen independently:
    movement: 0 forward, 1 veer left, 2 veer right (``speed`` m/step, ±``turn_rate`` rad/step),
    3 rotate left, 4 rotate right in place (±``sharp_turn`` rad/step);
    deposit:  0 nothing, 1 lay ``deposit_amount`` of pheromone at the agent's position.

Observation (per agent, 23 float32 features, local only; :data:`OBS_FEATURES`):

    ==  ==========================  ===============================================================
    0   carrying                    1 while holding an item
    1   pheromone left antenna      c/(c+s) at ``antenna_length`` ahead, ``antenna_angle`` left
    2   pheromone centre antenna    same, straight ahead
    3   pheromone right antenna     same, to the right
    4   pheromone under the agent   same, at the agent's position
    5   food bearing sin            nearest item on the ground within ``food_sense_radius``,
    6   food bearing cos            bearing relative to the heading (0, 0 if none)
    7   food proximity              1 − d / food_sense_radius (0 if none)
    8   food density                items on the ground in range / 10, at most 1
    9   nest bearing sin            from the odometry estimate of the agent's position,
    10  nest bearing cos            relative to the heading
    11  nest distance               odometry distance / arena diagonal
    12  at nest                     1 when odometry puts the agent inside the nest
    13  proximity ray −60°          1 − d / ray_range to the nearest wall or obstacle along the ray
    14  proximity ray −30°
    15  proximity ray 0°
    16  proximity ray +30°
    17  proximity ray +60°
    18  neighbours                  alive agents within ``neighbour_radius`` / 10, at most 1
    19  nearest neighbour           1 − d / neighbour_radius (0 if none)
    20  collided                    1 if the agent collided this step
    21  linear speed                v / speed
    22  angular speed               ω / sharp_turn
    ==  ==========================  ===============================================================

    ``s`` is ``pheromone_scale``. Sensor noise adds N(0, ``sensor_noise``²) to features 1–19. With the
    pheromone off, deposits do nothing and features 1–4 read zero (plus noise). Odometry integrates
    the agent's own commanded motion with multiplicative wheel error ``odometry_noise`` and is reset to
    the true position inside the nest, as an ant recalibrates at home. Like wheel encoders, it does not
    see pushes from collisions, so a shoved or blocked agent's estimate drifts even with zero noise
    until it is home again. The :class:`FrameStack` wrapper gives the source's 3-frame, 69-feature input.

Rewards (per agent; ``team_reward`` mixes in the team mean):
    pickup +6 to the agent that picks up; delivery +30 to the agent that drops an item in the nest;
    collision −1.5 per *new* contact (with an agent, obstacle or wall; staying in contact costs nothing
    more); undelivered −10 to an agent that holds an item when the episode ends or when it is lost
    ("undelivered" = picked up and never brought home). Shaping (``shaping`` on by default, scaled by
    ``shaping_scale``): a carrier earns ``nest_progress_reward`` per metre it gets closer to the nest and
    a searcher ``food_progress_reward`` per metre it gets closer to the nearest food it senses.

Episode
    Ends with ``terminated`` when every item is home, ``truncated`` after ``max_steps`` steps. Agent
    loss disables ``round(agent_loss · n)`` randomly chosen agents at random times; a lost agent drops
    its item where it stands. ``info["metrics"]``: food_delivered (team), pickups, deliveries_per_pickup,
    collisions (team, new contacts), coverage (share of ``coverage_cells``² arena cells visited by any
    agent), pheromone_mass (field total), alive_agents.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from stigmax.core import arena, field, kinematics
from stigmax.core.collisions import resolve_agent_collisions
from stigmax.core.env import EnvState, MultiAgentEnv, StepOut
from stigmax.core.params import param
from stigmax.core.registry import register
from stigmax.core.sensors import add_noise, raycast_obstacles, raycast_walls
from stigmax.core.spaces import Box, MultiDiscrete
from stigmax.core.spatial import neighbours_within
from stigmax.foraging_layout import OBS_FEATURES  # JAX-free: shared with the robot runtime

Array = jax.Array


OBS = {name: i for i, name in enumerate(OBS_FEATURES)}
NUM_OBS = len(OBS_FEATURES)
NUM_MOVES = 5
RAY_ANGLES = np.deg2rad(np.array([-60.0, -30.0, 0.0, 30.0, 60.0], np.float32))
_NOISY = slice(1, 20)  # features that come from sensors


def pairwise_sq_dist(a: Array, b: Array) -> Array:
    """Squared distances ``(A, B)`` between point sets, x and y kept apart.

    Broadcasting ``a[:, None] - b[None]`` builds an ``(A, B, 2)`` tensor; separate coordinates fuse
    into one pass (4-8x faster on CPU, PERFORMANCE.md).
    """
    return (a[:, 0, None] - b[None, :, 0]) ** 2 + (a[:, 1, None] - b[None, :, 1]) ** 2


_FAR2 = 1e12  # squared distance standing for 'no item on the ground' (kept finite)

# Item status codes.
ON_GROUND, CARRIED, DELIVERED, UNUSED = 0, 1, 2, 3


@dataclass(frozen=True)
class ForagingConfig:
    """Static settings: they fix array shapes or compiled structure."""

    num_agents: int = param(16, lo=1, hi=4096, doc="Agent slots.")
    arena_size: float = param(20.0, lo=4.0, hi=500.0, doc="Side of the square arena, m.")
    grid_size: int = param(64, lo=8, hi=512, doc="Pheromone cells per side.")
    coverage_cells: int = param(32, lo=4, hi=512, doc="Cells per side for exploration coverage.")
    num_food_sources: int = param(3, lo=1, hi=32, doc="Food cluster slots.")
    items_per_source: int = param(20, lo=1, hi=256, doc="Items per food cluster.")
    max_circle_obstacles: int = param(6, lo=0, hi=64, doc="Circular obstacle slots.")
    max_rect_obstacles: int = param(3, lo=0, hi=64, doc="Rectangular obstacle slots.")
    agent_radius: float = param(0.2, lo=0.01, hi=2.0, doc="Agent body radius, m.")
    neighbour_radius: float = param(2.0, lo=0.1, hi=50.0, doc="Range of the neighbour sensor, m.")
    neighbour_method: str = param(
        "auto", choices=("auto", "allpairs", "grid"), doc="Neighbour/collision queries."
    )
    grid_cap: int = param(
        16, lo=1, hi=256, doc="Agents kept per neighbour-grid cell (cell = neighbour_radius)."
    )
    collision_cap: int = param(
        6, lo=1, hi=256, doc="Agents kept per collision-grid cell (cell = 2 agent radii)."
    )


@struct.dataclass
class ForagingParams:
    """Traced constants: ``vmap`` over them for sweeps with one compile."""

    max_steps: int = param(500, lo=1, hi=1_000_000, doc="Steps before truncation.")
    num_active_agents: int = param(0, lo=0, hi=4096, doc="Active agents; 0 = all slots.")
    num_active_sources: int = param(3, lo=0, hi=32, doc="Food clusters in play.")
    source_radius: float = param(1.2, lo=0.0, hi=50.0, doc="Radius items spread over, m.")
    food_min_distance: float = param(7.0, lo=0.0, hi=500.0, doc="Cluster centre to nest, m.")
    nest_radius: float = param(1.5, lo=0.1, hi=50.0, doc="Nest radius, m.")
    num_circle_obstacles: int = param(3, lo=0, hi=64, doc="Active circular obstacles.")
    num_rect_obstacles: int = param(1, lo=0, hi=64, doc="Active rectangular obstacles.")
    circle_min_radius: float = param(0.5, lo=0.01, hi=50.0, doc="Smallest circle radius, m.")
    circle_max_radius: float = param(1.5, lo=0.01, hi=50.0, doc="Largest circle radius, m.")
    rect_min_length: float = param(1.0, lo=0.01, hi=100.0, doc="Shortest long side, m.")
    rect_max_length: float = param(3.0, lo=0.01, hi=100.0, doc="Longest long side, m.")
    rect_min_width: float = param(0.4, lo=0.01, hi=100.0, doc="Shortest short side, m.")
    rect_max_width: float = param(1.0, lo=0.01, hi=100.0, doc="Longest short side, m.")
    obstacle_gap: float = param(0.6, lo=0.0, hi=50.0, doc="Free space between obstacles, m.")
    nest_clearance: float = param(
        2.5, lo=0.0, hi=100.0, doc="Obstacle-free ring around the nest, m."
    )
    speed: float = param(0.25, lo=0.0, hi=10.0, doc="Forward speed, m/step.")
    turn_rate: float = param(0.35, lo=0.0, hi=3.15, doc="Veer turn, rad/step.")
    sharp_turn: float = param(1.0, lo=0.0, hi=3.15, doc="In-place turn, rad/step.")
    pickup_radius: float = param(0.5, lo=0.0, hi=10.0, doc="Reach for picking up, m.")
    food_sense_radius: float = param(2.5, lo=0.0, hi=100.0, doc="Food sensor range, m.")
    ray_range: float = param(3.0, lo=0.1, hi=100.0, doc="Proximity ray range, m.")
    pheromone_enabled: bool = param(True, doc="Off: deposits do nothing, readings are zero.")
    deposit_amount: float = param(1.0, lo=0.0, hi=100.0, doc="Pheromone per deposit action.")
    evaporation: float = param(0.01, lo=0.0, hi=1.0, doc="Fraction evaporating per step.")
    diffusion: float = param(0.05, lo=0.0, hi=0.25, doc="Diffusion rate per step (<= 0.25).")
    pheromone_scale: float = param(1.0, lo=1e-6, hi=1e6, doc="Reading c/(c+s) saturates at s.")
    antenna_length: float = param(0.6, lo=0.0, hi=10.0, doc="Antenna reach, m.")
    antenna_angle: float = param(0.6, lo=0.0, hi=1.6, doc="Side antenna angle, rad.")
    sensor_noise: float = param(0.0, lo=0.0, hi=10.0, doc="Std of additive sensor noise.")
    odometry_noise: float = param(0.0, lo=0.0, hi=1.0, doc="Relative odometry error per step.")
    agent_loss: float = param(0.0, lo=0.0, hi=1.0, doc="Share of agents lost mid-episode.")
    reward_pickup: float = param(6.0, doc="Reward for a pickup.")
    reward_delivery: float = param(30.0, doc="Reward for a delivery.")
    reward_collision: float = param(-1.5, doc="Reward per new collision.")
    reward_undelivered: float = param(-10.0, doc="Reward per item held at the end or at loss.")
    shaping: bool = param(True, doc="Intermediate shaping rewards on/off.")
    shaping_scale: float = param(1.0, lo=0.0, hi=100.0, doc="Multiplier of the shaping terms.")
    nest_progress_reward: float = param(0.5, lo=0.0, hi=100.0, doc="Per m a carrier nears home.")
    food_progress_reward: float = param(0.2, lo=0.0, hi=100.0, doc="Per m a searcher nears food.")
    team_reward: float = param(0.0, lo=0.0, hi=1.0, doc="Weight of the team mean in each reward.")


@struct.dataclass
class ForagingState(EnvState):
    """Full simulator state of one environment."""

    pos: Array  # (N, 2) positions, m
    heading: Array  # (N,) radians
    lin_vel: Array  # (N,) m/step actually commanded last step
    ang_vel: Array  # (N,) rad/step
    odo_pos: Array  # (N, 2) the agent's own dead-reckoning estimate of its position
    carried: Array  # (N,) int32 index of the carried item, -1 when empty
    in_contact: Array  # (N,) bool, touching something after the last step
    collided: Array  # (N,) bool, a new contact began on the last step
    fail_time: Array  # (N,) int32 step at which the agent is lost (large = never)
    active: Array  # (N,) bool, slot in use this episode (num_active_agents)
    items: Array  # (F, 2) item positions
    item_status: Array  # (F,) int32 ON_GROUND, CARRIED, DELIVERED or UNUSED
    pheromone: Array  # (1, G, G) field
    open_cells: Array  # (G, G) bool, pheromone cells outside obstacles
    obstacles: arena.Obstacles
    nest: Array  # (2,) nest centre
    visited: Array  # (Cv, Cv) bool, coverage cells visited this episode
    delivered: Array  # () int32 items delivered this episode
    pickups: Array  # () int32 pickups this episode
    collisions: Array  # () int32 new contacts this episode
    last_obs: Array  # (N, 23) observation of the last step without noise (for global_state)
    food_dist: Array  # (N,) distance to the nearest item on the ground (for shaping)


class ForagingEnv(MultiAgentEnv[ForagingState, ForagingParams]):
    """Stigmergic foraging; see the module docstring for the full specification."""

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
        return self.config.num_agents

    def check_params(self, params: ForagingParams) -> None:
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

    # ------------------------------------------------------------------ spaces
    def observation_space(self, params: ForagingParams | None = None) -> Box:
        return Box(low=-np.inf, high=np.inf, shape=(NUM_OBS,))

    def action_space(self, params: ForagingParams | None = None) -> MultiDiscrete:
        return MultiDiscrete((NUM_MOVES, 2))

    # ------------------------------------------------------------------ reset
    def reset_env(self, key: Array, params: ForagingParams) -> tuple[Array, ForagingState]:
        c = self.config
        n, f = c.num_agents, self.num_items
        size = c.arena_size
        k_src, k_items, k_circ, k_rect, k_agents, k_head, k_loss, k_fail = jax.random.split(key, 8)
        nest = jnp.array([size / 2, size / 2], jnp.float32)
        bounds = jnp.array([0.0, 0.0, size, size], jnp.float32)
        no_obstacles = arena.Obstacles.empty(c.max_circle_obstacles, c.max_rect_obstacles)

        # Food clusters: far enough from the nest, inside the walls.
        margin = params.source_radius + 0.3
        src_keep = jnp.array([[nest[0], nest[1], params.food_min_distance]], jnp.float32)
        src_region = jnp.array([margin, margin, size - margin, size - margin], jnp.float32)
        sources, _ = arena.spawn_discs(
            k_src,
            c.num_food_sources,
            0.0,
            src_region,
            no_obstacles,
            size,
            size,
            keep_out=src_keep,
            tries=32,
        )
        r = params.source_radius * jnp.sqrt(jax.random.uniform(k_items, (f,)))
        theta = jax.random.uniform(jax.random.fold_in(k_items, 1), (f,), maxval=2 * jnp.pi)
        owner = jnp.arange(f) // c.items_per_source
        items = sources[owner] + jnp.stack([r * jnp.cos(theta), r * jnp.sin(theta)], -1)
        items = jnp.clip(items, 0.3, size - 0.3)
        item_status = jnp.where(owner < params.num_active_sources, ON_GROUND, UNUSED).astype(
            jnp.int32
        )

        # Obstacles avoid the nest (with room to leave it) and the food clusters.
        keep = jnp.concatenate(
            [
                jnp.array(
                    [[nest[0], nest[1], params.nest_radius + params.nest_clearance]], jnp.float32
                ),
                jnp.concatenate([sources, jnp.full((c.num_food_sources, 1), margin)], axis=1),
            ]
        )
        obstacles = arena.random_obstacles(
            k_circ,
            jax.random.fold_in(k_circ, 1),
            k_rect,
            c.max_circle_obstacles,
            c.max_rect_obstacles,
            params,
            bounds,
            size,
            keep,
        )

        # Agents start around the nest; the region grows with the swarm so large swarms fit.
        half = params.nest_radius + 0.35 * jnp.sqrt(float(n)) * c.agent_radius / 0.2
        region = jnp.clip(
            jnp.array([nest[0] - half, nest[1] - half, nest[0] + half, nest[1] + half]),
            c.agent_radius,
            size - c.agent_radius,
        )
        pos, _ = arena.spawn_discs(
            k_agents, n, c.agent_radius, region, obstacles, size, size, gap=0.02
        )
        heading = jax.random.uniform(k_head, (n,), minval=-jnp.pi, maxval=jnp.pi)

        n_active = jnp.where(params.num_active_agents > 0, params.num_active_agents, n)
        active = jnp.arange(n) < n_active
        # Agent loss: exactly round(share · n_active) active agents, chosen at random, each lost at a
        # uniformly random step of the episode.
        score = jnp.where(active, jax.random.uniform(k_loss, (n,)), 2.0)
        rank = jnp.argsort(jnp.argsort(score))
        n_lost = jnp.round(params.agent_loss * n_active).astype(jnp.int32)
        when = jax.random.randint(k_fail, (n,), 1, jnp.maximum(params.max_steps, 2))
        fail_time = jnp.where(rank < n_lost, when, jnp.iinfo(jnp.int32).max).astype(jnp.int32)

        spatial = (c.grid_size, c.grid_size)
        open_cells = field.cell_mask_from_obstacles(
            spatial, self.cell_size, lambda p: arena.obstacle_distance(p, obstacles)
        )
        state = ForagingState(
            time=jnp.zeros((), jnp.int32),
            alive=active,
            pos=pos,
            heading=heading.astype(jnp.float32),
            lin_vel=jnp.zeros((n,), jnp.float32),
            ang_vel=jnp.zeros((n,), jnp.float32),
            odo_pos=pos,
            carried=jnp.full((n,), -1, jnp.int32),
            in_contact=jnp.zeros((n,), bool),
            collided=jnp.zeros((n,), bool),
            fail_time=fail_time,
            active=active,
            items=items.astype(jnp.float32),
            item_status=item_status,
            pheromone=jnp.zeros((1, *spatial), jnp.float32),
            open_cells=open_cells,
            obstacles=obstacles,
            nest=nest,
            visited=self._visit(jnp.zeros((c.coverage_cells,) * 2, bool), pos, active),
            delivered=jnp.zeros((), jnp.int32),
            pickups=jnp.zeros((), jnp.int32),
            collisions=jnp.zeros((), jnp.int32),
            last_obs=jnp.zeros((n, NUM_OBS), jnp.float32),
            food_dist=jnp.zeros((n,), jnp.float32),
        )
        obs_clean, food_dist = self._observe(state, params)
        state = state.replace(last_obs=obs_clean, food_dist=food_dist)
        obs = self._add_noise(jax.random.fold_in(key, 7), obs_clean, params)
        return obs, state

    # ------------------------------------------------------------------ step
    def step_env(
        self, key: Array, state: ForagingState, actions: Array, params: ForagingParams
    ) -> StepOut:
        c = self.config
        n = c.num_agents
        size = c.arena_size
        k_noise, k_odo = jax.random.split(key)
        alive = state.alive
        move = jnp.clip(actions[:, 0], 0, NUM_MOVES - 1)
        lay = (actions[:, 1] > 0) & alive

        # Movement table: forward, veer left, veer right, rotate left, rotate right.
        v_table = jnp.array([1.0, 1.0, 1.0, 0.0, 0.0]) * params.speed
        w_table = jnp.array(
            [0.0, params.turn_rate, -params.turn_rate, params.sharp_turn, -params.sharp_turn]
        )
        v = jnp.where(alive, v_table[move], 0.0)
        w = jnp.where(alive, w_table[move], 0.0)
        pos, heading = kinematics.unicycle_step(state.pos, state.heading, v, w, 1.0)
        pos, contacts = resolve_agent_collisions(
            pos,
            alive,
            c.agent_radius,
            world_size=(size, size),
            method=self._method,
            cap=c.collision_cap,
            cell_size=2.0 * c.agent_radius,
        )
        # The static world has the last word, so no agent ever ends inside an obstacle or a wall
        # (an agent-agent push may leave a small overlap, resolved on the next step).
        pos, hit_obstacle, hit_wall = arena.push_out(
            pos, c.agent_radius, state.obstacles, size, size
        )
        pos = jnp.where(alive[:, None], pos, state.pos)
        heading = jnp.where(alive, heading, state.heading)
        touching = ((contacts > 0) | hit_obstacle | hit_wall) & alive
        collided = touching & ~state.in_contact

        # Odometry: the agent integrates what it commanded, with a relative error; exact at the nest.
        odo_err = add_noise(k_odo, jnp.ones((n,), jnp.float32), params.odometry_noise)
        odo_pos, _ = kinematics.unicycle_step(state.odo_pos, state.heading, v * odo_err, w, 1.0)
        at_nest_true = jnp.sum((pos - state.nest) ** 2, -1) <= params.nest_radius**2
        odo_pos = jnp.where(at_nest_true[:, None], pos, odo_pos)

        # Agent loss: an agent that reaches its failure time stops for good and drops its item.
        time = state.time + 1
        now_alive = alive & (time < state.fail_time)
        lost = alive & ~now_alive
        carried = state.carried
        carrying = carried >= 0
        items, status = state.items, state.item_status
        drop_idx = jnp.where(lost & carrying, carried, self.num_items)  # out of range = no-op
        status = status.at[drop_idx].set(ON_GROUND, mode="drop")
        items = items.at[drop_idx].set(pos, mode="drop")
        undelivered_loss = lost & carrying
        carried = jnp.where(lost, -1, carried)
        carrying = carried >= 0

        # Pickup: each empty agent claims its nearest item within reach; ties go to the lowest index.
        d2 = pairwise_sq_dist(pos, items)  # (N, F)
        on_ground = status == ON_GROUND
        # Distance to the nearest item on the ground after moving, before anyone picks up: with
        # state.food_dist (the same before moving) it gives the searcher's progress for shaping.
        food_now = jnp.sqrt(
            jnp.minimum(jnp.min(jnp.where(on_ground[None], d2, jnp.inf), axis=1), _FAR2)
        )
        reach = (d2 <= params.pickup_radius**2) & on_ground[None] & (now_alive & ~carrying)[:, None]
        want = jnp.argmin(jnp.where(reach, d2, jnp.inf), axis=1)
        has_want = jnp.any(reach, axis=1)
        claim = has_want[:, None] & (want[:, None] == jnp.arange(self.num_items)[None])
        winner = jnp.argmax(claim, axis=0)  # lowest claiming agent per item
        picked = has_want & (winner[want] == jnp.arange(n))
        carried = jnp.where(picked, want, carried)
        status = status.at[jnp.where(picked, want, self.num_items)].set(CARRIED, mode="drop")
        carrying = carried >= 0

        # Carried items travel with their carrier.
        carry_idx = jnp.where(carrying, carried, self.num_items)
        items = items.at[carry_idx].set(pos, mode="drop")

        # Delivery: a carrier inside the nest drops its item there for good.
        delivering = carrying & now_alive & at_nest_true
        status = status.at[jnp.where(delivering, carried, self.num_items)].set(
            DELIVERED, mode="drop"
        )
        carried = jnp.where(delivering, -1, carried)

        # Pheromone: deposit, diffuse, evaporate; nothing at all when the pheromone is off.
        on = jnp.asarray(params.pheromone_enabled, jnp.float32)
        amount = lay.astype(jnp.float32) * params.deposit_amount * on
        ph = field.deposit(state.pheromone, pos, amount, self.cell_size, open_mask=state.open_cells)
        ph = field.diffuse(ph, params.diffusion, state.open_cells)
        ph = field.evaporate(ph, params.evaporation) * on

        truncated_now = time >= params.max_steps
        held_at_end = truncated_now & (carried >= 0) & now_alive
        visited = self._visit(state.visited, pos, now_alive)
        delivered_total = state.delivered + jnp.sum(delivering)
        pickups_total = state.pickups + jnp.sum(picked)
        collisions_total = state.collisions + jnp.sum(collided)

        new_state = state.replace(
            time=time,
            alive=now_alive,
            pos=pos,
            heading=heading,
            lin_vel=v,
            ang_vel=w,
            odo_pos=odo_pos,
            carried=carried,
            in_contact=touching,
            collided=collided,
            items=items,
            item_status=status,
            pheromone=ph,
            visited=visited,
            delivered=delivered_total,
            pickups=pickups_total,
            collisions=collisions_total,
        )
        obs_clean, food_dist = self._observe(new_state, params)
        new_state = new_state.replace(last_obs=obs_clean, food_dist=food_dist)
        obs = self._add_noise(k_noise, obs_clean, params)

        # Rewards.
        reward = (
            params.reward_pickup * picked
            + params.reward_delivery * delivering
            + params.reward_collision * collided
            + params.reward_undelivered * (held_at_end | undelivered_loss)
        ).astype(jnp.float32)
        nest_prev = jnp.sqrt(jnp.sum((state.pos - state.nest) ** 2, -1))
        nest_now = jnp.sqrt(jnp.sum((pos - state.nest) ** 2, -1))
        was_carrying = state.carried >= 0
        food_prev = state.food_dist
        sensed = (food_prev < params.food_sense_radius) & (food_now < params.food_sense_radius)
        shaping = params.nest_progress_reward * jnp.where(
            was_carrying & ~lost, nest_prev - nest_now, 0.0
        ) + params.food_progress_reward * jnp.where(
            ~was_carrying & ~picked & sensed, food_prev - food_now, 0.0
        )
        reward = reward + jnp.where(params.shaping, params.shaping_scale * shaping, 0.0)
        team = jnp.sum(jnp.where(alive, reward, 0.0)) / jnp.maximum(jnp.sum(alive), 1)
        reward = (1.0 - params.team_reward) * reward + params.team_reward * team

        all_home = jnp.all((status == DELIVERED) | (status == UNUSED)) & jnp.any(status != UNUSED)
        terminated = jnp.full((n,), all_home) | ~now_alive
        truncated = jnp.full((n,), truncated_now)
        info = {"metrics": self._metrics(new_state)}
        return obs, new_state, reward, terminated, truncated, info

    # ------------------------------------------------------------------ helpers
    def _visit(self, visited: Array, pos: Array, alive: Array) -> Array:
        cells = self.config.coverage_cells
        idx = field.point_to_cell(pos, self.coverage_cell, (cells, cells))
        flat = jnp.where(alive, idx[:, 0] * cells + idx[:, 1], cells * cells)  # dead: dropped
        return visited.reshape(-1).at[flat].set(True, mode="drop").reshape(cells, cells)

    def _add_noise(self, key: Array, obs: Array, params: ForagingParams) -> Array:
        noisy = add_noise(key, obs[:, _NOISY], params.sensor_noise)
        return obs.at[:, _NOISY].set(noisy)

    def _observe(self, state: ForagingState, params: ForagingParams) -> tuple[Array, Array]:
        """The 23 noiseless features of every agent (see the module docstring), and the distance
        from each agent to the nearest item on the ground anywhere (used for shaping)."""
        c = self.config
        size = c.arena_size
        pos, heading = state.pos, state.heading
        cos_h, sin_h = jnp.cos(heading), jnp.sin(heading)

        # Pheromone antennae: left, centre, right, and under the body.
        ang = heading[:, None] + jnp.array([1.0, 0.0, -1.0]) * params.antenna_angle
        tips = pos[:, None, :] + params.antenna_length * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
        points = jnp.concatenate([tips, pos[:, None, :]], axis=1).reshape(-1, 2)
        raw = field.sample_points(state.pheromone, points, self.cell_size)[:, 0].reshape(-1, 4)
        raw = jnp.maximum(raw, 0.0)
        pher = raw / (raw + params.pheromone_scale)
        pher = pher * jnp.asarray(params.pheromone_enabled, jnp.float32)

        def bearing(vec: Array) -> tuple[Array, Array]:
            # Rotate world vectors into the agent frame; returns (sin, cos) of the relative bearing.
            x = cos_h * vec[:, 0] + sin_h * vec[:, 1]
            y = -sin_h * vec[:, 0] + cos_h * vec[:, 1]
            norm = jnp.maximum(jnp.sqrt(x**2 + y**2), 1e-6)
            return y / norm, x / norm

        # Food sensor.
        d2 = pairwise_sq_dist(pos, state.items)
        ground = (state.item_status == ON_GROUND)[None]
        d2_ground = jnp.where(ground, d2, jnp.inf)
        nearest = jnp.argmin(d2_ground, axis=1)
        f_d2 = jnp.min(d2_ground, axis=1)
        visible = d2_ground <= params.food_sense_radius**2
        seen = f_d2 <= params.food_sense_radius**2
        fvec = state.items[nearest] - pos
        f_sin, f_cos = bearing(fvec)
        f_dist = jnp.sqrt(jnp.where(seen, f_d2, 0.0))
        f_prox = jnp.where(seen, 1.0 - f_dist / jnp.maximum(params.food_sense_radius, 1e-6), 0.0)
        f_density = jnp.minimum(jnp.sum(visible, axis=1) / 10.0, 1.0)

        # Nest from odometry.
        nvec = state.nest[None] - state.odo_pos
        n_sin, n_cos = bearing(nvec)
        n_dist = jnp.sqrt(jnp.sum(nvec**2, -1))
        at_nest = n_dist <= params.nest_radius

        # Proximity rays against walls and obstacles.
        angles = heading[:, None] + jnp.asarray(RAY_ANGLES)[None]
        d_wall = raycast_walls(pos, angles, params.ray_range, size, size)
        d_obs = raycast_obstacles(pos, angles, state.obstacles, params.ray_range)
        rays = 1.0 - jnp.minimum(d_wall, d_obs) / params.ray_range

        # Neighbours.
        nb = neighbours_within(
            pos,
            state.alive,
            c.neighbour_radius,
            1,
            world_size=(size, size),
            cell_size=c.neighbour_radius,
            cap=c.grid_cap,
            method=self._method,
        )
        nb_count = jnp.minimum(nb.count / 10.0, 1.0)
        nb_prox = jnp.where(nb.valid[:, 0], 1.0 - nb.dist[:, 0] / c.neighbour_radius, 0.0)

        carrying = (state.carried >= 0).astype(jnp.float32)
        cols = [
            carrying[:, None],
            pher,
            jnp.where(seen, f_sin, 0.0)[:, None],
            jnp.where(seen, f_cos, 0.0)[:, None],
            f_prox[:, None],
            f_density[:, None],
            n_sin[:, None],
            n_cos[:, None],
            jnp.minimum(n_dist / (size * np.sqrt(2.0)), 1.0)[:, None],
            at_nest.astype(jnp.float32)[:, None],
            rays,
            nb_count[:, None],
            nb_prox[:, None],
            state.collided.astype(jnp.float32)[:, None],
            (state.lin_vel / jnp.maximum(params.speed, 1e-6))[:, None],
            (state.ang_vel / jnp.maximum(params.sharp_turn, 1e-6))[:, None],
        ]
        obs = jnp.concatenate(cols, axis=1).astype(jnp.float32)
        return obs, jnp.sqrt(jnp.minimum(f_d2, _FAR2)).astype(jnp.float32)

    def _metrics(self, state: ForagingState) -> dict[str, Array]:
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

    # ------------------------------------------------------------------ critic input
    def global_state(self, state: ForagingState, params: ForagingParams | None = None) -> Array:
        """Agent-specific global state, ``(N, 23 + 14)``; pools over alive agents, so it has the same
        width for any swarm size.

        Per agent: its own noiseless observation (23); its true position / arena size (2); heading
        sin, cos (2); the vector to the nearest item on the ground anywhere / arena size (2). Shared:
        share of items delivered, on the ground, carried (3); share of slots alive (1); time / max_steps
        (1); mean position of alive agents / arena size (2); share of alive agents carrying (1).
        """
        params = self._params(params)
        size = self.config.arena_size
        alive = state.alive.astype(jnp.float32)
        n_alive = jnp.maximum(jnp.sum(alive), 1.0)
        used = jnp.maximum(jnp.sum(state.item_status != UNUSED), 1)
        d2 = pairwise_sq_dist(state.pos, state.items)
        d2 = jnp.where((state.item_status == ON_GROUND)[None], d2, jnp.inf)
        nearest = jnp.argmin(d2, axis=1)
        any_ground = jnp.any(state.item_status == ON_GROUND)
        to_food = jnp.where(any_ground, state.items[nearest] - state.pos, 0.0) / size
        shared = jnp.stack(
            [
                jnp.sum(state.item_status == DELIVERED) / used,
                jnp.sum(state.item_status == ON_GROUND) / used,
                jnp.sum(state.item_status == CARRIED) / used,
                n_alive / self.num_agents,
                state.time / jnp.maximum(params.max_steps, 1),
                jnp.sum(state.pos[:, 0] * alive) / n_alive / size,
                jnp.sum(state.pos[:, 1] * alive) / n_alive / size,
                jnp.sum((state.carried >= 0) * alive) / n_alive,
            ]
        ).astype(jnp.float32)
        own = jnp.concatenate(
            [
                state.last_obs,
                state.pos / size,
                jnp.sin(state.heading)[:, None],
                jnp.cos(state.heading)[:, None],
                to_food,
            ],
            axis=1,
        )
        gs = jnp.concatenate([own, jnp.broadcast_to(shared, (self.num_agents, shared.shape[0]))], 1)
        # Death masking (MAPPO): a lost agent's critic input is zero.
        return jnp.where(state.alive[:, None], gs, 0.0).astype(jnp.float32)

    # ------------------------------------------------------------------ rendering
    def render_scene(self, state: ForagingState, params: ForagingParams | None = None) -> Any:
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
    "NUM_OBS",
    "OBS",
    "OBS_FEATURES",
    "ForagingConfig",
    "ForagingEnv",
    "ForagingParams",
    "ForagingState",
]
