"""``urban-v0``: a swarm of delivery robots in a city block with traffic and lossy radio (seeds/004).

A square block of ``blocks × blocks`` buildings separated by streets; vehicles drive along the
street centre lines, pedestrians walk on the sidewalks around the buildings, and differential-drive
robots (20 by default, up to 256) each have ``waypoints_per_robot`` delivery waypoints to reach.
The mission is complete when every robot has reached all of its waypoints before the time limit;
the episode ends when every robot still in the mission has.

World (defaults: a 42 m block, 3 × 3 buildings of 6 m, streets 6 m wide)
    The document's block is 200 m × 200 m with 600 s episodes; ours is scaled down so that a
    training run fits a laptop CPU (the robots, radio and reward are as described). Buildings are
    static: the all-pairs shortest paths between the free cells of a ``nav_cell`` grid are computed
    once when the env is built (:mod:`stigmax.core.navigation`), so every robot knows the geodesic
    direction to its goals (its map, as a delivery robot has). Cells within ``lane_halfwidth`` of a
    vehicle lane cost ``lane_cost`` times their length, so routes keep to the sidewalks and cross
    streets rather than follow them; path lengths ("geodesic") are in these weighted metres. Vehicles (``num_vehicles``, discs of
    ``vehicle_radius``) drive at ``vehicle_speed`` along a street centre line and turn back at the
    block's edge; a vehicle holds while a robot is in its lane within ``vehicle_brake_distance`` ahead,
    but a robot that drives into its side is hit, and with ``vehicle_hit_disables`` (default) it is
    out of the mission (alive no more; its waypoints stay unreached). Pedestrians (``num_pedestrians``) walk round a
    building on the middle of its ``sidewalk_width`` sidewalk at ``pedestrian_speed`` and turn back
    at random (``pedestrian_turn_rate`` per second).

Robots and energy
    Unicycle kinematics (:func:`stigmax.core.kinematics.unicycle_step`) with acceleration limits.
    The wheel torques come from inverse dynamics: ``F = m·a + c_v·v`` and ``M_z = I·α + c_ω·ω``
    give ``τ_R,L = r_w/2 · (F ± 2·M_z / b)`` (mass ``mass``, yaw inertia ``inertia``, wheel radius
    ``wheel_radius``, wheel base ``wheel_base``). The energy drawn is the mechanical power
    ``Σ |τ·ω_wheel|`` plus copper losses ``k_cu · Σ τ²``, integrated over the step (J).

Communication (:mod:`stigmax.core.comms`)
    Every step each robot broadcasts a ``message_bytes`` message (its position, heading, speed and
    the share of waypoints left: :data:`MSG_FEATURES`). A link needs range ``comm_range`` and line
    of sight: buildings shadow radio. Each directed message is lost with probability
    ``packet_loss`` and arrives ``latency_ms`` late (a fractional number of steps: each packet is
    ``floor`` or ``ceil`` steps late, the mean being the latency). ``comm_rounds`` is how many
    message rounds a controller uses per step: 0 (silent), 1 (the broadcast) or more (a graph
    encoder exchanges its ``layers - 1`` hidden embeddings too, each ``extra_round_bytes``).
    Bytes sent and received are counted.

Actions (``action_mode``, static)
    * ``command``: ``Box(2)`` in [-1, 1]: linear speed as a fraction of ``v_max`` (reverse down to
      ``v_min``) and angular speed as a fraction of ``omega_max``. Every baseline acts here.
    * ``coarse``: ``Discrete(K)`` with ``K = waypoints_per_robot + 5``: the coarse decisions of
      the hierarchical policy. Option ``k < M`` heads for the k-th nearest remaining waypoint (the
      last remaining one when fewer are left), options ``M .. M+3`` for the centre of one of the
      four quarters of the block, option ``M + 4`` holds. :func:`coarse_command` turns the chosen
      option's observed geodesic direction into the command, so a policy can do the same from its
      observation alone.
    * ``refine``: ``Box(2)``, a correction added to a coarse command: ``(v, ω) = coarse +
      refine_scale · δ`` (in units of ``v_max``, ``omega_max``). The coarse option here is scripted
      (the nearest remaining waypoint, else hold): the command the observation suggests in its last
      two local features, in every mode. The refinement module (DDPG) sees that command and learns
      to correct whatever coarse command it is given; the hierarchical policy puts its MAPPO
      module's coarse command in those two features instead (:mod:`stigmax.scenarios.urban.baselines`).

Observation (per robot; :data:`LOCAL_FEATURES` then the graph block)
    The local block (``local_dim`` features): position / size, heading (sin, cos), speeds, share of
    waypoints left, time used, per coarse option the geodesic bearing relative to the heading (sin,
    cos), its length within 5 m / 5 and its length / size; ``num_rays`` lidar rays (``1 − d /
    lidar_range``) against buildings, walls, vehicles, pedestrians and robots; whether the coverage
    cells ``coverage_cell`` ahead east, north, west and south are covered; the robot's rank /
    (N − 1), its priority for the rule-based planner; and the suggested command (the coarse
    command of the nearest remaining waypoint). With ``graph_obs`` (default) the graph block follows, the layout
    :attr:`UrbanEnv.graph_layout` documents for :class:`stigmax.nets.GraphEncoder`: the robot's
    own message as its receivers got it (:data:`MSG_FEATURES`), then over all N robots whether
    their message reached it this step, the link quality (an exponential average of recent
    deliveries on the link, what a radio measures) and the proximity ``1 − d / comm_range`` from
    the position in the delivered message. ``observation_prefixes`` declares the local block, so
    a policy trained with ``graph_obs=false`` acts in an env that has the block.

Reward (per robot; weights configurable)
    ``w_coverage · Δcells / N + w_safety · (−exp(−d² / 2σ²)) + w_energy · (−Σ|τ| / t_max) +
    w_goal · goal``: the document's three terms (section 3.3: new coverage cells per step over the
    swarm size, the Gaussian fall-off with σ = ``safety_sigma`` 0.5 m on the gap ``d`` to the
    nearest building, wall, vehicle, pedestrian or robot, and the torque over the maximum) with
    its weights (0.5, 0.3, 0.2), plus a goal term the document does not have: the progress along
    the geodesic towards the nearest remaining waypoint over ``v_max · dt``, plus ``reach_reward``
    per waypoint reached. Without it (``w_goal = 0``) nothing rewards reaching waypoints, which the
    document's headline metric counts.

Metrics (``info["metrics"]``): ``mission_complete`` (every robot reached every waypoint),
``completion_time`` (s; the time limit when not complete), ``waypoints_reached`` (share),
``collisions`` (new contacts per mission: robot–robot pairs, robot–building/wall, robot–vehicle,
robot–pedestrian; also apart), ``robots_lost`` (hit by a vehicle with ``vehicle_hit_disables``:
the robot is out and the mission fails), ``coverage`` (share of the block's free coverage cells visited),
``energy_per_robot`` (J), ``comm_bytes_per_robot_s`` (sent) and ``comm_recv_bytes_per_robot_s``,
``path_per_robot`` (m).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from stigmax.core import comms, kinematics, navigation
from stigmax.core.arena import Obstacles, push_out, rect_distance, wall_distance
from stigmax.core.collisions import resolve_agent_collisions
from stigmax.core.env import EnvState, MultiAgentEnv, StepOut
from stigmax.core.params import param
from stigmax.core.registry import register
from stigmax.core.sensors import add_noise, raycast_discs, raycast_rects, raycast_walls
from stigmax.core.spaces import Box, Discrete

Array = jax.Array

MSG_FEATURES: tuple[str, ...] = ("x", "y", "heading_cos", "heading_sin", "speed", "left")
NUM_MSG = len(MSG_FEATURES)
NUM_REGIONS = 4
ACTION_MODES = ("command", "coarse", "refine")
NEAR = 5.0  # m: the near-field length feature saturates here
CONTACT_TOL = 1e-3  # m: a body gap below this is contact (push-outs leave it at 0 ± round-off)


def option_names(m: int) -> tuple[str, ...]:
    """Names of the coarse options for ``m`` waypoints per robot."""
    return (
        *(f"waypoint_{k}" for k in range(m)),
        *(f"region_{q}" for q in range(NUM_REGIONS)),
        "hold",
    )


def local_features(m: int, num_rays: int) -> tuple[str, ...]:
    """Names of the local block for ``m`` waypoints and ``num_rays`` lidar rays."""
    opts = option_names(m)[:-1]
    return (
        "x",
        "y",
        "heading_sin",
        "heading_cos",
        "speed",
        "turn_rate",
        "left",
        "time",
        *(f"{o}_{f}" for o in opts for f in ("sin", "cos", "near", "far")),
        *(f"lidar_{r}" for r in range(num_rays)),
        *(f"covered_{d}" for d in ("east", "north", "west", "south")),
        "priority",
        "suggested_speed",
        "suggested_turn",
    )


LOCAL_FEATURES = local_features(3, 8)
"""The local block of the default configuration (3 waypoints, 8 rays)."""
OPTION_OFFSET = 8
"""Index of the first option feature in the local block."""


def option_block(local: Array, num_waypoints: int) -> Array:
    """The coarse options' features ``(..., M + 4, 4)`` (sin, cos, near, far) in a local block."""
    k = num_waypoints + NUM_REGIONS
    block = local[..., OPTION_OFFSET : OPTION_OFFSET + 4 * k]
    return block.reshape((*block.shape[:-1], k, 4))


def coarse_command(options: Array, option: Array) -> Array:
    """The command-mode action ``(..., 2)`` a coarse option gives, from its observed features.

    Turn at full rate while the geodesic bearing is 45° or more off, slow down within 2 m of the
    target and do not drive while it is behind; ``hold`` (the last option) and an option with no
    target (all waypoints reached) stop. The env's ``coarse`` and ``refine`` modes and the
    hierarchical policy call this same function, so they agree exactly.

    Args:
        options: ``(..., K', 4)`` option features (:func:`option_block`), ``K' = M + 4``.
        option: ``(...)`` int options in ``[0, K' + 1)``; ``K'`` is hold.
    """
    num = options.shape[-2]
    k = jnp.clip(option, 0, num - 1)
    feats = jnp.take_along_axis(options, k[..., None, None], axis=-2)[..., 0, :]
    s, c, near = feats[..., 0], feats[..., 1], feats[..., 2]
    valid = (jnp.abs(s) + jnp.abs(c) > 0) & (option < num)
    bearing = jnp.arctan2(s, c)
    w = jnp.clip(bearing / (jnp.pi / 4), -1.0, 1.0)
    v = jnp.maximum(c, 0.0) * jnp.clip(near * NEAR / 2.0, 0.0, 1.0)
    return jnp.where(valid[..., None], jnp.stack([v, w], -1), 0.0)


def refined(coarse: Array, delta: Array, scale: Array | float) -> Array:
    """The final command: ``clip(coarse + scale · δ, -1, 1)`` (the document's a = a_MAPPO + δa)."""
    return jnp.clip(coarse + scale * jnp.clip(delta, -1.0, 1.0), -1.0, 1.0)


def scripted_option(local: Array, num_waypoints: int) -> Array:
    """The suggested coarse option: the nearest remaining waypoint (option 0) while any is left,
    else hold."""
    return jnp.where(local[..., 6] > 0, 0, num_waypoints + NUM_REGIONS)


@dataclass(frozen=True)
class UrbanConfig:
    """Static settings: they fix array shapes or compiled structure."""

    num_agents: int = param(20, lo=1, hi=256, doc="Robots (the document's swarm: 20).")
    waypoints_per_robot: int = param(3, lo=1, hi=8, doc="Delivery waypoints per robot (M).")
    num_pedestrians: int = param(16, lo=0, hi=512, doc="Pedestrians on the sidewalks.")
    num_vehicles: int = param(4, lo=0, hi=128, doc="Vehicles on the street centre lines.")
    blocks: int = param(3, lo=1, hi=8, doc="Buildings per side of the block.")
    building_size: float = param(6.0, lo=1.0, hi=100.0, doc="Side of a building, m.")
    street_width: float = param(6.0, lo=2.0, hi=50.0, doc="Width of a street, m.")
    sidewalk_width: float = param(1.5, lo=0.1, hi=10.0, doc="Sidewalk round a building, m.")
    nav_cell: float = param(1.5, lo=0.25, hi=10.0, doc="Cell of the navigation grid, m.")
    coverage_cell: float = param(2.0, lo=0.25, hi=20.0, doc="Cell of the coverage map, m.")
    num_rays: int = param(8, lo=1, hi=64, doc="Lidar rays.")
    max_latency_steps: int = param(2, lo=0, hi=32, doc="Delay line length (latency cap, steps).")
    action_mode: str = param("command", choices=ACTION_MODES, doc="Action space (see module).")
    lane_cost: float = param(
        4.0,
        lo=1.0,
        hi=100.0,
        doc="Route cost factor of a vehicle lane (cross it, don't follow it).",
    )
    lane_halfwidth: float = param(1.6, lo=0.0, hi=25.0, doc="Half-width of a vehicle lane, m.")
    graph_obs: bool = param(True, doc="Append the graph block (messages and links) to the obs.")


@struct.dataclass
class UrbanParams:
    """Traced constants: ``vmap`` over them for sweeps with one compile."""

    max_steps: int = param(400, lo=1, hi=1_000_000, doc="Steps before truncation (100 s).")
    dt: float = param(0.25, lo=0.01, hi=2.0, doc="Control step, s.")
    v_max: float = param(1.5, lo=0.01, hi=20.0, doc="Top forward speed, m/s.")
    v_min: float = param(-0.3, lo=-20.0, hi=0.0, doc="Top reverse speed (negative), m/s.")
    omega_max: float = param(1.5, lo=0.01, hi=20.0, doc="Top angular speed, rad/s.")
    accel_max: float = param(2.0, lo=0.01, hi=100.0, doc="Linear acceleration limit, m/s².")
    alpha_max: float = param(4.0, lo=0.01, hi=100.0, doc="Angular acceleration limit, rad/s².")
    robot_radius: float = param(0.35, lo=0.05, hi=2.0, doc="Body radius, m.")
    wheel_base: float = param(0.4, lo=0.05, hi=3.0, doc="Distance between the wheels, m.")
    wheel_radius: float = param(0.05, lo=0.01, hi=1.0, doc="Wheel radius, m.")
    mass: float = param(10.0, lo=0.1, hi=1000.0, doc="Robot mass, kg.")
    inertia: float = param(0.5, lo=0.001, hi=100.0, doc="Yaw inertia, kg·m².")
    lin_damping: float = param(2.0, lo=0.0, hi=100.0, doc="c_v: rolling and drag, N per m/s.")
    ang_damping: float = param(0.5, lo=0.0, hi=100.0, doc="c_ω: turning resistance, N·m per rad/s.")
    t_max: float = param(1.0, lo=0.01, hi=100.0, doc="Maximum wheel torque, N·m.")
    copper_loss: float = param(2.0, lo=0.0, hi=100.0, doc="k_cu: W per (N·m)² per wheel.")
    pedestrian_speed: float = param(1.2, lo=0.0, hi=10.0, doc="Walking speed, m/s.")
    pedestrian_radius: float = param(0.3, lo=0.05, hi=2.0, doc="Pedestrian disc, m.")
    pedestrian_turn_rate: float = param(0.1, lo=0.0, hi=10.0, doc="Turn-backs per second.")
    vehicle_speed: float = param(3.0, lo=0.0, hi=30.0, doc="Vehicle speed, m/s.")
    vehicle_radius: float = param(1.2, lo=0.1, hi=5.0, doc="Vehicle disc, m.")
    vehicle_brake_distance: float = param(
        3.0, lo=0.0, hi=50.0, doc="A vehicle holds for a robot this close ahead in its lane, m."
    )
    vehicle_hit_disables: bool = param(True, doc="A robot hit by a vehicle is out of the mission.")
    comm_range: float = param(20.0, lo=0.1, hi=1000.0, doc="Radio range, m.")
    packet_loss: float = param(0.0, lo=0.0, hi=1.0, doc="Loss probability per message.")
    latency_ms: float = param(0.0, lo=0.0, hi=10_000.0, doc="Mean message latency, ms.")
    comm_rounds: int = param(1, lo=0, hi=16, doc="Message rounds per step (0 = silent).")
    message_bytes: float = param(32.0, lo=0.0, hi=1e6, doc="Bytes of the broadcast message.")
    extra_round_bytes: float = param(256.0, lo=0.0, hi=1e6, doc="Bytes of each further round.")
    link_quality_rate: float = param(0.2, lo=0.0, hi=1.0, doc="EMA rate of link quality.")
    lidar_range: float = param(5.0, lo=0.1, hi=100.0, doc="Lidar range, m.")
    lidar_noise: float = param(0.0, lo=0.0, hi=1.0, doc="Std of lidar reading noise.")
    reach_radius: float = param(1.5, lo=0.05, hi=20.0, doc="A waypoint is reached this close, m.")
    refine_scale: float = param(0.5, lo=0.0, hi=2.0, doc="refine mode: correction range.")
    w_coverage: float = param(0.5, doc="Weight of the coverage reward.")
    w_safety: float = param(0.3, doc="Weight of the safety reward.")
    w_energy: float = param(0.2, doc="Weight of the energy reward.")
    w_goal: float = param(1.0, doc="Weight of the goal reward (not in the document).")
    reach_reward: float = param(5.0, doc="Goal term per waypoint reached.")
    safety_sigma: float = param(0.5, lo=0.01, hi=10.0, doc="σ of the safety fall-off, m.")


@struct.dataclass
class UrbanState(EnvState):
    """One block: robots, traffic, coverage, the radio's delay line and the episode's tallies."""

    pos: Array  # (N, 2)
    heading: Array  # (N,)
    speed: Array  # (N,) v, m/s
    turn: Array  # (N,) ω, rad/s
    waypoints: Array  # (N, M, 2)
    wp_cell: Array  # (N, M) int32 navigation cells of the waypoints
    reached: Array  # (N, M) bool
    ped_ring: Array  # (P,) int32 the building a pedestrian walks round
    ped_u: Array  # (P,) position along the ring, m
    ped_dir: Array  # (P,) +1 or -1
    veh_lane: Array  # (V,) int32 street centre line (horizontal ones first)
    veh_s: Array  # (V,) position along the lane, m
    veh_dir: Array  # (V,) +1 or -1
    covered: Array  # (Gy, Gx) bool
    line: comms.DelayLine  # payloads (L, N, NUM_MSG)
    inbox: Array  # (N, NUM_MSG) each robot's message as its receivers got it (delayed)
    received: Array  # (N, N) bool, rows are receivers
    link_q: Array  # (N, N) link quality
    contact: Array  # (N, 3) bool: in contact with a building/wall, vehicle, pedestrian last step
    pair_contact: Array  # (N, N) bool robot pairs in contact last step
    collisions: Array  # (4,) float32 robot pairs, static, vehicle, pedestrian contacts begun
    energy: Array  # (N,) J
    path: Array  # (N,) m
    bytes_sent: Array  # () total
    bytes_recv: Array  # () total
    done_time: Array  # () int32 step at which the mission completed, -1 before
    local: Array  # (N, local_dim) the local block last observed (the critic's input reuses it)


class UrbanEnv(MultiAgentEnv[UrbanState, UrbanParams]):
    """See the module docstring."""

    default_metric = "mission_complete"

    env_id = "urban-v0"

    def __init__(self, **overrides: Any):
        self._configure(UrbanConfig, UrbanParams, overrides)
        cfg = self.config
        b, s, w = cfg.blocks, cfg.building_size, cfg.street_width
        self.size = float(b * s + (b + 1) * w)
        lo = w + np.arange(b) * (s + w)
        rects = np.array([(x, y, x + s, y + s) for y in lo for x in lo], np.float32)
        self.rects = rects
        self.lanes = (w / 2 + np.arange(b + 1) * (s + w)).astype(np.float32)  # centre lines
        half = cfg.sidewalk_width / 2
        self.rings = np.concatenate([rects[:, :2] - half, rects[:, 2:] + half], 1)  # (B, 4)
        self.ring_side = float(s + 2 * half)
        # Navigation: robots keep their radius plus a margin from buildings and walls.
        cols = max(1, round(self.size / cfg.nav_cell))
        centre = (np.arange(cols) + 0.5) * (self.size / cols)
        near_lane = np.min(np.abs(centre[:, None] - self.lanes[None, :]), 1) < cfg.lane_halfwidth
        on_lane = near_lane[None, :] | near_lane[:, None]  # (rows: y, cols: x)
        self.nav = navigation.build_nav_grid(
            self.size,
            self.size,
            cfg.nav_cell,
            rects,
            clearance=0.5,
            cost=np.where(on_lane, cfg.lane_cost, 1.0),
        )
        self._free_cells = self.nav.free_cells
        if self._free_cells.size < cfg.num_agents * (cfg.waypoints_per_robot + 1) // 4 + 1:
            raise ValueError(
                f"urban-v0: only {self._free_cells.size} free navigation cells for "
                f"'num_agents' = {cfg.num_agents} robots with 'waypoints_per_robot' = "
                f"{cfg.waypoints_per_robot}; use a larger block or fewer robots"
            )
        if self._free_cells.size < cfg.num_agents:
            raise ValueError(
                f"urban-v0: 'num_agents' = {cfg.num_agents} exceeds the {self._free_cells.size} "
                "free start cells of the block"
            )
        gx = max(1, round(self.size / cfg.coverage_cell))
        self.cov_shape = (gx, gx)
        cc = (np.arange(gx) + 0.5) * (self.size / gx)
        cxy = np.stack(np.meshgrid(cc, cc), -1).reshape(-1, 2)
        self.cov_free = (navigation.rect_clearance(cxy, rects) > 0).reshape(gx, gx)
        # The four quarters' targets: the free cell nearest to each quarter's centre.
        quarter = np.array([(1, 1), (3, 1), (1, 3), (3, 3)], np.float32) * self.size / 4
        centres = self.nav.centres[self._free_cells]
        pick = np.argmin(((centres[None] - quarter[:, None]) ** 2).sum(-1), 1)
        self.region_cells = self._free_cells[pick].astype(np.int32)
        self.region_pos = centres[pick].astype(np.float32)
        m = cfg.waypoints_per_robot
        self.num_options = m + NUM_REGIONS + 1
        self.local_dim = len(local_features(m, cfg.num_rays))
        self.graph_layout = (self.local_dim, NUM_MSG, cfg.num_agents) if cfg.graph_obs else None
        """``(local_dim, msg_dim, num_agents)`` of the graph block (see the module docstring) for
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

    # ------------------------------------------------------------------ geometry
    def _obstacles(self) -> Obstacles:
        r = jnp.asarray(self.rects)
        return Obstacles(
            circles=jnp.zeros((0, 3), jnp.float32),
            circle_active=jnp.zeros((0,), bool),
            rects=r,
            rect_active=jnp.ones((r.shape[0],), bool),
        )

    def pedestrian_pos(self, state: UrbanState) -> Array:
        """``(P, 2)`` pedestrians on their rings (the middle of a sidewalk)."""
        ring = jnp.asarray(self.rings)[state.ped_ring]  # (P, 4)
        side = self.ring_side
        u = jnp.mod(state.ped_u, 4 * side)
        k = jnp.floor(u / side).astype(jnp.int32)
        t = u - k * side
        x0, y0, x1, y1 = ring[:, 0], ring[:, 1], ring[:, 2], ring[:, 3]
        x = jnp.select([k == 0, k == 1, k == 2], [x0 + t, x1, x1 - t], x0)
        y = jnp.select([k == 0, k == 1, k == 2], [y0, y0 + t, y1], y1 - t)
        return jnp.stack([x, y], -1)

    def vehicle_pos(self, state: UrbanState) -> Array:
        """``(V, 2)`` vehicles on their centre lines."""
        nl = len(self.lanes)
        line = jnp.asarray(self.lanes)[state.veh_lane % nl]
        horizontal = state.veh_lane < nl
        return jnp.where(
            horizontal[:, None],
            jnp.stack([state.veh_s, line], -1),
            jnp.stack([line, state.veh_s], -1),
        )

    def _geodesic(self, pos: Array, goals: Array, cells: Array) -> tuple[Array, Array]:
        """Lengths ``(N, K)`` and directions ``(N, K, 2)`` from each robot to ``K`` goals each."""
        n, k = goals.shape[:2]
        dist = jnp.asarray(self.nav.dist)
        length, direction = navigation.geodesic(
            self.nav,
            dist,
            jnp.repeat(pos, k, axis=0),
            goals.reshape(n * k, 2),
            cells.reshape(n * k),
        )
        return length.reshape(n, k), direction.reshape(n, k, 2)

    def option_targets(self, state: UrbanState) -> tuple[Array, Array, Array]:
        """The coarse options' geodesics: ``(length (N, K'), direction (N, K', 2), valid (N, K'))``
        for the ``K' = M + 4`` options with a target (the k-th nearest remaining waypoint, then
        the four quarters)."""
        m = self.config.waypoints_per_robot
        n = self.num_agents
        wp_len, wp_dir = self._geodesic(state.pos, state.waypoints, state.wp_cell)
        masked = jnp.where(state.reached, jnp.inf, wp_len)
        order = jnp.argsort(masked, axis=1)  # remaining first, nearest first
        left = jnp.sum(~state.reached, axis=1)  # (N,)
        rank = jnp.minimum(jnp.arange(m)[None, :], jnp.maximum(left - 1, 0)[:, None])
        idx = jnp.take_along_axis(order, rank, axis=1)  # (N, M)
        r_len = jnp.take_along_axis(wp_len, idx, axis=1)
        r_dir = jnp.take_along_axis(wp_dir, idx[..., None], axis=1)
        r_valid = jnp.broadcast_to((left > 0)[:, None], (n, m))
        reg_goal = jnp.broadcast_to(jnp.asarray(self.region_pos)[None], (n, NUM_REGIONS, 2))
        reg_cell = jnp.broadcast_to(jnp.asarray(self.region_cells)[None], (n, NUM_REGIONS))
        g_len, g_dir = self._geodesic(state.pos, reg_goal, reg_cell)
        length = jnp.concatenate([r_len, g_len], 1)
        direction = jnp.concatenate([r_dir, g_dir], 1)
        valid = jnp.concatenate([r_valid, jnp.ones((n, NUM_REGIONS), bool)], 1)
        return length, direction, valid

    def _nearest_remaining(self, state: UrbanState) -> tuple[Array, Array]:
        """Geodesic length to the nearest remaining waypoint ``(N,)`` (0 when none) and its index."""
        wp_len, _ = self._geodesic(state.pos, state.waypoints, state.wp_cell)
        masked = jnp.where(state.reached, jnp.inf, wp_len)
        idx = jnp.argmin(masked, axis=1)
        length = jnp.where(jnp.any(~state.reached, 1), jnp.min(masked, 1), 0.0)
        return length, idx

    def _length_to(self, state: UrbanState, idx: Array) -> Array:
        """Geodesic length from each robot to its waypoint ``idx (N,)``."""
        goal = jnp.take_along_axis(state.waypoints, idx[:, None, None], 1)  # (N, 1, 2)
        cell = jnp.take_along_axis(state.wp_cell, idx[:, None], 1)
        return self._geodesic(state.pos, goal, cell)[0][:, 0]

    def _braking(self, state: UrbanState, params: UrbanParams) -> Array:
        """``(V,)`` bool: an alive robot is in the vehicle's lane within ``vehicle_brake_distance``
        of its front (the vehicle holds this step)."""
        if self.config.num_vehicles == 0:
            return jnp.zeros((0,), bool)
        nl = len(self.lanes)
        horizontal = state.veh_lane < nl
        vp = self.vehicle_pos(state)
        rel = state.pos[None, :, :] - vp[:, None, :]  # (V, N, 2)
        along = jnp.where(horizontal[:, None], rel[..., 0], rel[..., 1]) * state.veh_dir[:, None]
        across = jnp.where(horizontal[:, None], rel[..., 1], rel[..., 0])
        reach = params.vehicle_radius + params.robot_radius
        ahead = (along > 0) & (along < reach + params.vehicle_brake_distance)
        in_lane = jnp.abs(across) < reach + 0.2
        return jnp.any(ahead & in_lane & state.alive[None, :], axis=1)

    def _clearance(self, state: UrbanState, params: UrbanParams) -> tuple[Array, Array]:
        """Gap from each robot's body to the nearest thing ``(N,)`` and the kinds in contact
        ``(N, 3)``: building or wall, vehicle, pedestrian (robot pairs are apart)."""
        r = params.robot_radius
        static = (
            jnp.minimum(
                rect_distance(state.pos, self._obstacles()),
                wall_distance(state.pos, self.size, self.size),
            )
            - r
        )
        kinds = [static]
        for centres, rad in (
            (self.vehicle_pos(state), params.vehicle_radius),
            (self.pedestrian_pos(state), params.pedestrian_radius),
        ):
            if centres.shape[0]:
                d = jnp.sqrt(jnp.sum((state.pos[:, None] - centres[None]) ** 2, -1))
                kinds.append(jnp.min(d, 1) - r - rad)
            else:
                kinds.append(jnp.full(state.pos.shape[:1], 1e6))
        gaps = jnp.stack(kinds, -1)  # (N, 3)
        rr = self._robot_gaps(state.pos, state.alive, params)
        gap = jnp.minimum(jnp.min(gaps, 1), jnp.min(rr, 1))
        return gap, gaps < CONTACT_TOL

    def _robot_gaps(self, pos: Array, alive: Array, params: UrbanParams) -> Array:
        """``(N, N)`` body gaps between robots (large on the diagonal and for dead robots)."""
        n = pos.shape[0]
        d = jnp.sqrt(jnp.sum((pos[:, None] - pos[None]) ** 2, -1) + 1e-12) - 2 * params.robot_radius
        ok = alive[:, None] & alive[None, :] & ~jnp.eye(n, dtype=bool)
        return jnp.where(ok, d, 1e6)

    # ------------------------------------------------------------------ observation
    def _message(self, state: UrbanState) -> Array:
        """``(N, NUM_MSG)`` what each robot broadcasts now."""
        m = self.config.waypoints_per_robot
        left = jnp.sum(~state.reached, 1) / m
        return jnp.stack(
            [
                state.pos[:, 0] / self.size,
                state.pos[:, 1] / self.size,
                jnp.cos(state.heading),
                jnp.sin(state.heading),
                state.speed,
                left,
            ],
            -1,
        ).astype(jnp.float32)

    def option_features(self, state: UrbanState) -> Array:
        """``(N, M + 4, 4)``: per coarse option the geodesic bearing relative to the heading (sin,
        cos), its length within 5 m / 5 and its length / size; zeros for an option without target."""
        length, direction, valid = self.option_targets(state)
        ch, sh = jnp.cos(state.heading)[:, None], jnp.sin(state.heading)[:, None]
        dx, dy = direction[..., 0], direction[..., 1]
        rel_cos = dx * ch + dy * sh
        rel_sin = dy * ch - dx * sh
        near = jnp.clip(length, 0.0, NEAR) / NEAR
        far = jnp.clip(length / self.size, 0.0, 4.0)
        return jnp.stack([rel_sin, rel_cos, near, far], -1) * valid[..., None]

    def _local(self, key: Array, state: UrbanState, params: UrbanParams) -> Array:
        cfg = self.config
        n, m = self.num_agents, cfg.waypoints_per_robot
        opt = self.option_features(state)  # (N, K', 4)
        ch, sh = jnp.cos(state.heading)[:, None], jnp.sin(state.heading)[:, None]
        angles = state.heading[:, None] + jnp.linspace(0, 2 * jnp.pi, cfg.num_rays, endpoint=False)
        rng = params.lidar_range
        d = jnp.minimum(
            raycast_walls(state.pos, angles, rng, self.size, self.size),
            raycast_rects(state.pos, angles, self._obstacles(), rng),
        )
        centres = jnp.concatenate([self.vehicle_pos(state), self.pedestrian_pos(state), state.pos])
        radii = jnp.concatenate(
            [
                jnp.full((cfg.num_vehicles,), params.vehicle_radius),
                jnp.full((cfg.num_pedestrians,), params.pedestrian_radius),
                jnp.full((n,), params.robot_radius),
            ]
        )
        others = state.alive[None, :] & ~jnp.eye(n, dtype=bool)
        visible = jnp.concatenate(
            [jnp.ones((n, cfg.num_vehicles + cfg.num_pedestrians), bool), others], 1
        )
        d = jnp.minimum(d, raycast_discs(state.pos, angles, centres, radii, visible, rng))
        lidar = add_noise(key, 1.0 - jnp.clip(d, 0.0, rng) / rng, params.lidar_noise)
        lidar = jnp.clip(lidar, 0.0, 1.0)
        gx = self.cov_shape[0]
        cell = self.size / gx
        ahead = state.pos[:, None, :] + cell * jnp.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
        ix = jnp.floor(ahead[..., 0] / cell).astype(jnp.int32)
        iy = jnp.floor(ahead[..., 1] / cell).astype(jnp.int32)
        inside = (ix >= 0) & (ix < gx) & (iy >= 0) & (iy < gx)
        ixc, iyc = jnp.clip(ix, 0, gx - 1), jnp.clip(iy, 0, gx - 1)
        free = jnp.asarray(self.cov_free)[iyc, ixc]
        hint = jnp.where(inside & free, state.covered[iyc, ixc], True).astype(jnp.float32)
        t = state.time.astype(jnp.float32) * (1.0 / params.max_steps)
        own = jnp.stack(
            [
                state.pos[:, 0] / self.size,
                state.pos[:, 1] / self.size,
                sh[:, 0],
                ch[:, 0],
                # Times the reciprocal: XLA may turn a division by a traced scalar into that in
                # one program and not in another, and global_state must match across programs.
                state.speed * (1.0 / params.v_max),
                state.turn * (1.0 / params.omega_max),
                jnp.sum(~state.reached, 1) / m,
                jnp.broadcast_to(t, (n,)),
            ],
            -1,
        )
        priority = jnp.arange(n, dtype=jnp.float32) / max(n - 1, 1)
        local = jnp.concatenate(
            [own, opt.reshape(n, -1), lidar, hint, priority[:, None]], 1
        ).astype(jnp.float32)
        suggested = coarse_command(opt, scripted_option(local, m))
        return jnp.concatenate([local, suggested], 1)

    def _observe(
        self, key: Array, state: UrbanState, params: UrbanParams
    ) -> tuple[Array, UrbanState]:
        """The observation, and the state holding its local block."""
        local = self._local(key, state, params)
        state = state.replace(local=local)
        if not self.config.graph_obs:
            return local, state
        sender = state.inbox[None, :, :2] * self.size  # delivered positions (1, N, 2)
        d = jnp.sqrt(jnp.sum((state.pos[:, None, :] - sender) ** 2, -1))
        rec = state.received.astype(jnp.float32)
        prox = jnp.clip(1.0 - d / params.comm_range, 0.0, 1.0) * rec
        quality = state.link_q * rec
        obs = jnp.concatenate([local, state.inbox, rec, quality, prox], 1).astype(jnp.float32)
        return obs, state

    # ------------------------------------------------------------------ reset / step
    def reset_env(self, key: Array, params: UrbanParams) -> tuple[Array, UrbanState]:
        cfg = self.config
        n, m = self.num_agents, cfg.waypoints_per_robot
        p, v = cfg.num_pedestrians, cfg.num_vehicles
        ks = jax.random.split(key, 10)
        free = jnp.asarray(self._free_cells)
        centres = jnp.asarray(self.nav.centres)
        start = jax.random.choice(ks[0], free, (n,), replace=False)
        jitter = (jax.random.uniform(ks[1], (n, 2)) - 0.5) * 0.3 * self.nav.cell
        pos = centres[start] + jitter
        heading = jax.random.uniform(ks[2], (n,), minval=-jnp.pi, maxval=jnp.pi)
        # Each waypoint: the first of 8 random free cells farther than 2 reach radii from the start
        # (else the farthest of them), so no waypoint is reached before the robot moves.
        cand = jax.random.choice(ks[3], free, (n, m, 8))
        gap = jnp.sqrt(jnp.sum((centres[cand] - pos[:, None, None, :]) ** 2, -1))
        far = gap > 2.0 * params.reach_radius
        pick = jnp.where(jnp.any(far, -1), jnp.argmax(far, -1), jnp.argmax(gap, -1))
        wp_cell = jnp.take_along_axis(cand, pick[..., None], -1)[..., 0]
        waypoints = centres[wp_cell]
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
        state = state.replace(covered=self._cover(state.covered, pos, state.alive))
        return self._observe(ks[9], state, params)

    def _cover(self, covered: Array, pos: Array, alive: Array) -> Array:
        gx = self.cov_shape[0]
        cell = self.size / gx
        ix = jnp.clip(jnp.floor(pos[:, 0] / cell).astype(jnp.int32), 0, gx - 1)
        iy = jnp.clip(jnp.floor(pos[:, 1] / cell).astype(jnp.int32), 0, gx - 1)
        hit = jnp.zeros(self.cov_shape, bool).at[iy, ix].max(alive)
        return covered | (hit & jnp.asarray(self.cov_free))

    def command(self, state: UrbanState, actions: Array, params: UrbanParams) -> Array:
        """The ``(N, 2)`` command-mode action (fractions of ``v_max``, ``omega_max``) that
        ``actions`` give in this env's action mode."""
        mode = self.config.action_mode
        if mode == "command":
            return jnp.clip(jnp.asarray(actions, jnp.float32).reshape(-1, 2), -1.0, 1.0)
        opt = self.option_features(state)
        if mode == "coarse":
            return coarse_command(opt, jnp.asarray(actions, jnp.int32).reshape(-1))
        left = jnp.any(~state.reached, 1)
        option = jnp.where(left, 0, self.config.waypoints_per_robot + NUM_REGIONS)
        delta = jnp.clip(jnp.asarray(actions, jnp.float32).reshape(-1, 2), -1.0, 1.0)
        return refined(coarse_command(opt, option), delta, params.refine_scale)

    def step_env(
        self, key: Array, state: UrbanState, actions: Array, params: UrbanParams
    ) -> StepOut:
        cfg = self.config
        n = self.num_agents
        dt = params.dt
        k_loss, k_lat, k_ped, k_obs = jax.random.split(key, 4)
        cmd = self.command(state, actions, params)
        v_cmd = jnp.clip(
            jnp.where(cmd[:, 0] >= 0, cmd[:, 0] * params.v_max, -cmd[:, 0] * params.v_min),
            params.v_min,
            params.v_max,
        )
        w_cmd = cmd[:, 1] * params.omega_max
        alive = state.alive
        v = state.speed + jnp.clip(
            v_cmd - state.speed, -params.accel_max * dt, params.accel_max * dt
        )
        w = state.turn + jnp.clip(w_cmd - state.turn, -params.alpha_max * dt, params.alpha_max * dt)
        v, w = jnp.where(alive, v, 0.0), jnp.where(alive, w, 0.0)
        # Inverse dynamics: the wheel torques that produce this step's accelerations.
        force = params.mass * (v - state.speed) / dt + params.lin_damping * v
        moment = params.inertia * (w - state.turn) / dt + params.ang_damping * w
        half = params.wheel_radius / 2.0
        tau_r = half * (force + 2.0 * moment / params.wheel_base)
        tau_l = half * (force - 2.0 * moment / params.wheel_base)
        w_l, w_r = kinematics.unicycle_to_wheels(v, w, params.wheel_base)
        power = (
            jnp.abs(tau_l * w_l / params.wheel_radius)
            + jnp.abs(tau_r * w_r / params.wheel_radius)
            + params.copper_loss * (tau_l**2 + tau_r**2)
        )
        torque_term = (jnp.abs(tau_l) + jnp.abs(tau_r)) / params.t_max
        old_pos = state.pos
        pos, heading = kinematics.unicycle_step(state.pos, state.heading, v, w, dt)
        pos = jnp.where(alive[:, None], pos, old_pos)
        pos, _ = resolve_agent_collisions(
            pos, alive, params.robot_radius, world_size=(self.size, self.size)
        )
        # Traffic moves (a vehicle brakes for a robot in its lane ahead); robots are pushed out of
        # vehicles and pedestrians, then buildings.
        veh_s = state.veh_s + state.veh_dir * params.vehicle_speed * dt * ~self._braking(
            state, params
        )
        lo, hi = params.vehicle_radius, self.size - params.vehicle_radius
        veh_dir = jnp.where((veh_s > hi) | (veh_s < lo), -state.veh_dir, state.veh_dir)
        veh_s = jnp.clip(veh_s, lo, hi)
        turn_back = jax.random.bernoulli(
            k_ped, jnp.clip(params.pedestrian_turn_rate * dt, 0.0, 1.0), state.ped_dir.shape
        )
        ped_dir = jnp.where(turn_back, -state.ped_dir, state.ped_dir)
        ped_u = jnp.mod(state.ped_u + ped_dir * params.pedestrian_speed * dt, 4 * self.ring_side)
        moved = state.replace(veh_s=veh_s, veh_dir=veh_dir, ped_u=ped_u, ped_dir=ped_dir)
        movers = jnp.concatenate([self.vehicle_pos(moved), self.pedestrian_pos(moved)])
        m_rad = jnp.concatenate(
            [
                jnp.full((cfg.num_vehicles,), params.vehicle_radius),
                jnp.full((cfg.num_pedestrians,), params.pedestrian_radius),
            ]
        )
        if movers.shape[0]:
            diff = pos[:, None, :] - movers[None]
            dist = jnp.sqrt(jnp.sum(diff**2, -1) + 1e-12)
            depth = jnp.maximum(m_rad[None] + params.robot_radius - dist, 0.0)
            pos = pos + jnp.sum(diff / dist[..., None] * depth[..., None], 1)
        pos, _, _ = push_out(pos, params.robot_radius, self._obstacles(), self.size, self.size)
        pos = jnp.where(alive[:, None], pos, old_pos)
        step_len = jnp.sqrt(jnp.sum((pos - old_pos) ** 2, -1))
        covered = self._cover(state.covered, pos, alive)
        new_cells = jnp.sum(covered) - jnp.sum(state.covered)
        # Waypoints: progress along the geodesic towards the one that was nearest before the step.
        before_len, target = self._nearest_remaining(state)
        had_left = jnp.any(~state.reached, 1)
        moved = moved.replace(pos=pos, heading=heading, speed=v, turn=w, covered=covered)
        after_len = self._length_to(moved, target)
        dist_wp = jnp.sqrt(jnp.sum((pos[:, None] - state.waypoints) ** 2, -1))
        reached = state.reached | ((dist_wp <= params.reach_radius) & alive[:, None])
        newly = jnp.sum(reached & ~state.reached, 1).astype(jnp.float32)
        progress = jnp.where(had_left, (before_len - after_len) / (params.v_max * dt), 0.0)
        progress = jnp.clip(progress, -1.5, 1.5)
        # Radio: line of sight through the buildings, loss, then latency.
        talk = alive & (params.comm_rounds > 0)
        adj = comms.comm_graph(pos, talk, params.comm_range, obstacles=self._obstacles())
        sent = comms.drop_messages(k_loss, adj, params.packet_loss)
        moved = moved.replace(reached=reached)
        line = comms.delay_push(state.line, self._message(moved), sent)
        inbox, received = comms.delay_read_fractional(line, params.latency_ms / 1000.0 / dt, k_lat)
        received = received & alive[:, None] & alive[None, :]
        rate = params.link_quality_rate
        link_q = jnp.where(adj, (1 - rate) * state.link_q + rate * received, 0.0)
        msg_size = params.message_bytes + jnp.maximum(params.comm_rounds - 1, 0) * (
            params.extra_round_bytes
        )
        bytes_sent = jnp.sum(talk) * msg_size
        bytes_recv = jnp.sum(received) * msg_size
        # Safety and collisions.
        moved = moved.replace(line=line, inbox=inbox, received=received, link_q=link_q)
        gap, kinds = self._clearance(moved, params)
        pair = (self._robot_gaps(pos, alive, params) < CONTACT_TOL) & alive[:, None]
        begun_pairs = jnp.sum(jnp.triu(pair & ~state.pair_contact, 1))
        begun = jnp.sum(kinds & ~state.contact & alive[:, None], 0)
        collisions = state.collisions + jnp.concatenate([begun_pairs[None], begun]).astype(
            jnp.float32
        )
        safety = -jnp.exp(-(jnp.maximum(gap, 0.0) ** 2) / (2 * params.safety_sigma**2))
        n_alive = jnp.maximum(jnp.sum(alive), 1)
        reward = (
            params.w_coverage * new_cells / n_alive
            + params.w_safety * safety
            + params.w_energy * (-torque_term)
            + params.w_goal * (progress + params.reach_reward * newly)
        )
        time = state.time + 1
        # A robot hit by a vehicle is out: its waypoints stay unreached, so the mission fails;
        # the episode ends when every robot still in it is done.
        hit = kinds[:, 1] & alive & params.vehicle_hit_disables
        alive_next = alive & ~hit
        complete = jnp.all(reached)
        finished = jnp.all(reached | ~alive_next[:, None])
        done_time = jnp.where((state.done_time < 0) & complete, time, state.done_time)
        new_state = moved.replace(
            alive=alive_next,
            time=time,
            contact=kinds,
            pair_contact=pair,
            collisions=collisions,
            energy=state.energy + jnp.where(alive, power * dt, 0.0),
            path=state.path + step_len,
            bytes_sent=state.bytes_sent + bytes_sent,
            bytes_recv=state.bytes_recv + bytes_recv,
            done_time=done_time,
        )
        obs, new_state = self._observe(k_obs, new_state, params)
        terminated = jnp.broadcast_to(finished, (n,))
        truncated = jnp.broadcast_to(time >= params.max_steps, (n,)) & ~terminated
        info = {"metrics": self._metrics(new_state, params)}
        return obs, new_state, reward.astype(jnp.float32), terminated, truncated, info

    def _metrics(self, state: UrbanState, params: UrbanParams) -> dict[str, Array]:
        n = float(self.num_agents)  # every slot is a robot; a lost one's tallies stay in
        complete = state.done_time >= 0
        seconds = jnp.maximum(state.time, 1).astype(jnp.float32) * params.dt
        free = float(self.cov_free.sum())
        c = state.collisions
        return {
            "mission_complete": complete.astype(jnp.float32),
            "completion_time": jnp.where(complete, state.done_time, state.time) * params.dt,
            "waypoints_reached": jnp.mean(state.reached),
            "robots_lost": jnp.sum(~state.alive).astype(jnp.float32),
            "collisions": jnp.sum(c),
            "collisions_robot": c[0],
            "collisions_static": c[1],
            "collisions_vehicle": c[2],
            "collisions_pedestrian": c[3],
            "coverage": jnp.sum(state.covered) / free,
            "energy_per_robot": jnp.sum(state.energy) / n,
            "comm_bytes_per_robot_s": state.bytes_sent / n / seconds,
            "comm_recv_bytes_per_robot_s": state.bytes_recv / n / seconds,
            "path_per_robot": jnp.sum(state.path) / n,
        }

    def global_state(self, state: UrbanState, params: UrbanParams | None = None) -> Array:
        """Per robot: its local block (as last observed), then the swarm's coverage, time and share
        of waypoints done, every robot's position relative to it / size and its share of
        waypoints left."""
        params = self._params(params)
        n = self.num_agents
        local = state.local
        free = float(self.cov_free.sum())
        team = jnp.stack(
            [
                jnp.sum(state.covered) / free,
                state.time.astype(jnp.float32) * (1.0 / params.max_steps),
                jnp.mean(state.reached),
            ]
        )
        rel = (state.pos[None, :, :] - state.pos[:, None, :]) / self.size  # (N, N, 2)
        left = jnp.sum(~state.reached, 1) / self.config.waypoints_per_robot
        return jnp.concatenate(
            [
                local,
                jnp.broadcast_to(team, (n, 3)),
                rel.reshape(n, 2 * n),
                jnp.broadcast_to(left[None], (n, n)),
            ],
            1,
        ).astype(jnp.float32)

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
