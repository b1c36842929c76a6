"""``foraging-v0``'s types: the observation layout and item codes, the static config, the traced
params and the simulator state (see ``docs/scenarios/foraging.md``)."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np
from flax import struct

from stigmax.core import arena
from stigmax.core.env import EnvState
from stigmax.core.params import param
from stigmax.foraging_layout import OBS_FEATURES  # JAX-free: shared with the robot runtime

Array = jax.Array

OBS = {name: i for i, name in enumerate(OBS_FEATURES)}
NUM_OBS = len(OBS_FEATURES)
NUM_MOVES = 5
#: Proximity rays relative to the heading: −60°, −30°, 0°, +30°, +60°.
RAY_ANGLES = np.deg2rad(np.array([-60.0, -30.0, 0.0, 30.0, 60.0], np.float32))
NOISY = slice(1, 20)  # the features that come from sensors
FAR2 = 1e12  # squared distance standing for 'no item on the ground' (kept finite)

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
