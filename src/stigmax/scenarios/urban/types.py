"""``urban-v0``'s types: message layout and constants, static config, traced params, state."""

from __future__ import annotations

from dataclasses import dataclass

import jax
from flax import struct

from stigmax.core import comms
from stigmax.core.env import EnvState
from stigmax.core.params import param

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
    action_mode: str = param(
        "command", choices=ACTION_MODES, doc="Action space: command, coarse or refine."
    )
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
