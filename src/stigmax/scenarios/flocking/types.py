"""``flocking-v0``'s types: the observation layout and reward term names, the static config, the
traced params and the simulator state (see ``docs/scenarios/flocking.md``)."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np
from flax import struct

from stigmax.core import arena
from stigmax.core.env import EnvState
from stigmax.core.params import param

Array = jax.Array

NUM_RAYS = 24
#: Absolute ray angles (the drones never yaw): ray k at k · 15°, counter-clockwise from +x.
RAY_ANGLES = (np.arange(NUM_RAYS) * (2.0 * np.pi / NUM_RAYS)).astype(np.float32)

OBS_FEATURES: tuple[str, ...] = (
    "vel_x",
    "vel_y",
    *(f"obstacle_ray_{k:02d}" for k in range(NUM_RAYS)),
    *(f"drone_ray_{k:02d}" for k in range(NUM_RAYS)),
    "prev_sensed",
    "current_sensed",
    "total_sensed",
    "swarm_size",
)
OBS = {name: i for i, name in enumerate(OBS_FEATURES)}
NUM_OBS = len(OBS_FEATURES)  # 54
VEL = slice(0, 2)
OBSTACLE_RAYS = slice(2, 2 + NUM_RAYS)
DRONE_RAYS = slice(2 + NUM_RAYS, 2 + 2 * NUM_RAYS)
SWARM_INFO = slice(2 + 2 * NUM_RAYS, NUM_OBS)

REWARD_TERMS: tuple[str, ...] = (
    "swarm",
    "proximity_gradient",
    "good_region",
    "sensing_zone",
    "survival",
    "obstacle_gradient",
    "obstacle_collision",
    "boundary",
    "disintegration",
    "drone_collision",
    "too_close",
    "bad_region",
    "stagnation",
)

LEADER_FEATURES = ("leader_dx", "leader_dy", "leader_seen")
NEIGHBOUR_FEATURES = ("dx", "dy", "dvx", "dvy", "valid")
EPS = 1e-6
# Contacts need an overlap beyond float rounding: a drone left exactly touching by a push is not in
# contact on the next step unless it moves into the surface again.
CONTACT_TOL = 1e-4


def extended_feature_names(k: int) -> tuple[str, ...]:
    """Names of the extended block (appended after the 54 when ``extended_obs``) for ``k`` neighbours."""
    nb = tuple(f"nb{i}_{f}" for i in range(k) for f in NEIGHBOUR_FEATURES)
    return LEADER_FEATURES + nb


@dataclass(frozen=True)
class FlockingConfig:
    """Static settings: they fix array shapes or compiled structure."""

    num_agents: int = param(12, lo=1, hi=256, doc="Follower slots (the leader is not an agent).")
    arena_size: float = param(80.0, lo=10.0, hi=1000.0, doc="Side of the square plane, units.")
    max_circle_obstacles: int = param(8, lo=0, hi=64, doc="Circular obstacle slots.")
    max_rect_obstacles: int = param(4, lo=0, hi=64, doc="Rectangular obstacle slots.")
    extended_obs: bool = param(
        False, doc="Append the leader/neighbour block for classical models (beyond the document)."
    )
    extended_neighbours: int = param(
        6, lo=1, hi=64, doc="Nearest sensed followers in the extended block."
    )


@struct.dataclass
class FlockingParams:
    """Traced constants: ``vmap`` over them for sweeps with one compile."""

    max_steps: int = param(2000, lo=1, hi=1_000_000, doc="Steps before truncation.")
    num_active_agents: int = param(
        0,
        lo=0,
        hi=256,
        doc="Active followers; 0 = all slots, or drawn when min_active_agents > 0.",
    )
    min_active_agents: int = param(
        0, lo=0, hi=256, doc="Fewest active followers drawn per episode; 0 = no draw."
    )
    max_active_agents: int = param(
        0, lo=0, hi=256, doc="Most active followers drawn; 0 = all slots."
    )
    agent_loss: float = param(
        0.0, lo=0.0, hi=1.0, doc="Share of active followers lost mid-episode."
    )
    dt: float = param(0.1, lo=1e-3, hi=10.0, doc="Step duration, s.")
    max_force: float = param(10.0, lo=0.0, hi=1e4, doc="Acceleration per unit action, units/s².")
    max_speed: float = param(5.0, lo=1e-3, hi=1e3, doc="Follower speed limit, units/s.")
    drag: float = param(0.0, lo=0.0, hi=100.0, doc="Linear drag, 1/s (drag·dt must stay below 1).")
    drone_radius: float = param(0.5, lo=0.01, hi=5.0, doc="Radius of every drone's disc, units.")
    r_too_close: float = param(
        1.5, lo=0.0, hi=1e3, doc="R_tooclose: outer edge of the too-close zone."
    )
    r_in: float = param(3.0, lo=0.0, hi=1e3, doc="R_in: inner edge of the good zone, units.")
    r_out: float = param(
        7.0, lo=0.0, hi=1e3, doc="R_out: outer edge of the good zone; swarm links."
    )
    r_sense: float = param(
        15.0, lo=0.1, hi=1e3, doc="R_sense: ray range and sensing radius, units."
    )
    sensor_noise: float = param(0.0, lo=0.0, hi=100.0, doc="Std of ray distance noise, units.")
    num_circle_obstacles: int = param(4, lo=0, hi=64, doc="Active circular obstacles.")
    num_rect_obstacles: int = param(2, lo=0, hi=64, doc="Active rectangular obstacles.")
    circle_min_radius: float = param(1.0, lo=0.01, hi=100.0, doc="Smallest circle radius, units.")
    circle_max_radius: float = param(3.0, lo=0.01, hi=100.0, doc="Largest circle radius, units.")
    rect_min_length: float = param(2.0, lo=0.01, hi=200.0, doc="Shortest long side, units.")
    rect_max_length: float = param(8.0, lo=0.01, hi=200.0, doc="Longest long side, units.")
    rect_min_width: float = param(1.0, lo=0.01, hi=200.0, doc="Shortest short side, units.")
    rect_max_width: float = param(2.5, lo=0.01, hi=200.0, doc="Longest short side, units.")
    obstacle_gap: float = param(3.0, lo=0.0, hi=100.0, doc="Free space between obstacles, units.")
    obstacle_speed: float = param(0.0, lo=0.0, hi=100.0, doc="Obstacle drift speed; 0 = static.")
    start_clearance: float = param(
        3.0, lo=0.0, hi=100.0, doc="Obstacle-free ring around the start area, units."
    )
    spawn_half_width: float = param(
        6.0, lo=0.1, hi=500.0, doc="Half-side of the follower start square around the leader."
    )
    spawn_gap: float = param(2.0, lo=0.0, hi=100.0, doc="Free space between spawned drones, units.")
    leader_spawn_frac: float = param(
        0.3, lo=0.0, hi=1.0, doc="Side of the central leader spawn square / arena side."
    )
    leader_stationary: bool = param(
        False, doc="Leader stays where it spawned (curriculum phase 1)."
    )
    leader_speed: float = param(2.0, lo=0.0, hi=1e3, doc="Leader speed, units/s.")
    leader_avoid_range: float = param(
        4.0, lo=1e-3, hi=100.0, doc="Clearance below which the leader steers away, units."
    )
    leader_avoid_gain: float = param(2.0, lo=0.0, hi=100.0, doc="Weight of the avoidance steer.")
    waypoint_radius: float = param(2.0, lo=0.0, hi=100.0, doc="Distance that counts as reached.")
    waypoint_margin: float = param(10.0, lo=0.0, hi=500.0, doc="Waypoint inset from the walls.")
    waypoint_timeout: int = param(
        600, lo=1, hi=1_000_000, doc="Steps on one waypoint before a new one is drawn."
    )
    end_on_collision: bool = param(True, doc="Any follower contact terminates the episode.")
    end_on_disintegration: bool = param(
        True, doc="A follower with no drone within r_sense terminates the episode."
    )
    reward_scale: float = param(0.01, lo=0.0, hi=1e3, doc="Multiplier of the returned total.")
    reward_swarm: float = param(200.0, doc="swarmationReward.")
    rr_factor: float = param(0.1, lo=0.0, hi=100.0, doc="Intra-swarm rebound factor.")
    reward_proximity_gradient: float = param(20.0, doc="Scale of the good-zone gradient.")
    reward_good_region: float = param(80.0, doc="insideGoodRegionReward.")
    reward_sensing_zone: float = param(20.0, doc="insideSensingZoneReward.")
    reward_survival: float = param(20.0, doc="survivalReward per step.")
    reward_obstacle_gradient: float = param(120.0, doc="Obstacle gradient scale (per ray).")
    obstacle_gradient_ratio: float = param(
        1.5, lo=0.0, hi=100.0, doc="Obstacle gradient range / r_out."
    )
    gradient_includes_walls: bool = param(False, doc="Walls count in the obstacle gradient.")
    reward_obstacle_collision: float = param(-100.0, doc="obstacleCollisionPenalty.")
    reward_boundary: float = param(-100.0, doc="boundaryCollisionPenalty.")
    reward_disintegration: float = param(-750.0, doc="disintegrationPenalty per drone lost.")
    reward_drone_collision: float = param(-180.0, doc="intraSwarmCollisionPenalty.")
    reward_too_close: float = param(-50.0, doc="tooClosePenalty.")
    reward_bad_region: float = param(-30.0, doc="insideBadRegionPenalty.")
    reward_stagnation: float = param(-5.0, doc="stagnationPenalty.")
    stagnation_speed: float = param(0.5, lo=0.0, hi=1e3, doc="Speed below which a drone stagnates.")


@struct.dataclass
class FlockingState(EnvState):
    """Full simulator state of one environment (N follower slots, leader separate)."""

    pos: Array  # (N, 2) follower positions, units
    vel: Array  # (N, 2) follower velocities, units/s
    active: Array  # (N,) bool, slot in use this episode
    fail_time: Array  # (N,) int32 step at which the follower is lost (large = never)
    contact: Array  # (N,) bool, touched a drone, obstacle or wall on the last step
    leader_pos: Array  # (2,)
    leader_vel: Array  # (2,) units/s, as actually moved on the last step
    waypoint: Array  # (2,) the leader's current goal
    waypoint_time: Array  # () int32 steps spent on the current waypoint
    waypoints_reached: Array  # () int32 this episode
    obstacles: arena.Obstacles
    circle_dir: Array  # (Mc, 2) unit drift direction of each circle (speed is a param)
    rect_dir: Array  # (Mr, 2) unit drift direction of each rectangle
    sensed: Array  # (N,) int32 drones within r_sense after the last step
    ever_sensed: Array  # (N, N + 1) bool, drone j (column N = leader) sensed this episode
    last_obs: Array  # (N, D) noiseless observation of the last step (for global_state)
    reward_sum: Array  # (N,) float32 scaled return this episode
    term_sums: Array  # (N, len(REWARD_TERMS)) float32 unscaled per-term sums this episode
    collisions: Array  # () int32 follower-steps in contact this episode
    order_sum: Array  # () float32 Σ over steps of the order parameter
    cohesion_sum: Array  # () float32
    leader_error_sum: Array  # () float32
    fragmentation_sum: Array  # () float32
    min_separation: Array  # () float32 smallest drone distance seen this episode
