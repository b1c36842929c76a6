"""``flocking-v0``: learned flocking around a non-learning leader (source: seeds/003, sections 5.1–5.9).

Follower drones (the agents) learn to form and keep a swarm around a leader drone that flies through
random waypoints in a bounded plane with obstacles, from local raycasts only (the document's
54-feature observation) and the document's eight-component reward. Units are the document's "units"
(its zones are 1.5 / 3 / 7 / 15 units); time is seconds, one step lasting ``dt``.

World
    A walled square plane of ``arena_size`` units (80 by default: the R_sense = 15 disc of a drone
    covers ~11 % of it, so the leader has room to lead), altitude fixed: the document's X-Z plane is
    our x-y plane, origin at the bottom-left corner. ``num_circle_obstacles`` discs (radii in
    [``circle_min_radius``, ``circle_max_radius``]) and ``num_rect_obstacles`` axis-aligned
    rectangles are active out of ``max_circle_obstacles`` / ``max_rect_obstacles`` slots (the
    density knob), placed by :func:`stigmax.core.arena.spawn_discs` clear of the walls, of each
    other by ``obstacle_gap`` and of the start area by ``start_clearance``. With ``obstacle_speed``
    > 0 every obstacle drifts in a random fixed direction at that speed and bounces off the walls
    (reflecting the velocity component normal to the wall); obstacles pass through each other, and a
    drone they run into is pushed out like any contact.

Leader (not an agent slot: it lives in the state)
    Spawns uniformly in the central square of side ``leader_spawn_frac · arena_size``. It flies at
    ``leader_speed`` towards its waypoint along ``unit(goal) + leader_avoid_gain · Σ w_k (n_k +
    t_k)``, where for every obstacle and wall with clearance ``s_k < leader_avoid_range`` the weight
    is ``w_k = 1 − s_k / leader_avoid_range``, ``n_k`` the outward normal and ``t_k`` the tangent
    turned towards the goal (walls: no tangent), so it slides around obstacles rather than stalling
    in front of them; it is then pushed out of anything it overlaps. Waypoints are uniform in the
    square inset by ``waypoint_margin`` and clear of obstacles by ``leader_avoid_range``; a new one
    is drawn when the leader comes within ``waypoint_radius`` or after ``waypoint_timeout`` steps on
    the same one (a stall or a waypoint a moving obstacle covered). ``leader_stationary``
    (curriculum phase 1) keeps it still. The leader is a drone of ``drone_radius``: it is seen by
    the drone rays, counts as a sensed drone and as a member of swarms, and touching it is a drone
    collision.

Followers (the agents; ``num_agents`` slots)
    ``num_active_agents`` of them are active per episode (0 = all slots). With ``num_active_agents``
    = 0 and ``min_active_agents`` > 0 the count is drawn per episode uniformly in
    [``min_active_agents``, ``max_active_agents``] (0 = all slots): the document's randomised drone
    count, e.g. 2 to 12. The draw is off by default so that every slot plays in every episode (the
    PettingZoo contract that all ``possible_agents`` finish); training presets turn it on. The
    others are dead from the start. Followers spawn clear of each other by ``spawn_gap`` in a square
    of half-side ``spawn_half_width`` around the leader (widened with √N so large swarms fit).
    ``agent_loss`` disables that share of the active followers at random steps, as in
    ``foraging-v0``. Dead and unused slots are inert: they do not move, are invisible to every
    sensor, collide with nothing, observe zeros and earn nothing.

Dynamics (holonomic point mass, :func:`stigmax.core.kinematics.holonomic_step`)
    ``v ← clip_norm(v·(1 − drag·dt) + a · max_force · dt, max_speed)``, ``x ← x + v·dt``, with the
    action ``a`` clipped to [−1, 1]² and applied per axis (action[0] along x, action[1] along y, the
    document's X and Z), unit mass. The document clamps "the velocity"; we clamp its norm, so no
    direction is faster than another. Drones keep a fixed orientation (they never yaw, as the Unity
    model's world-axis actions imply), so their "local" frame is the world frame.

Collisions (contact: centre distance below the sum of radii, after the move)
    Three kinds, each needing an overlap of more than 1e-4 units (float rounding): drone–drone
    (followers and leader), drone–obstacle (signed distance to the surface < ``drone_radius``) and
    drone–boundary (distance to a wall < ``drone_radius``). Resolution:
    overlapping followers push each other apart symmetrically
    (:func:`stigmax.core.collisions.resolve_agent_collisions`), a follower overlapping the leader is
    pushed fully out (the leader is not moved), then obstacles and walls push out
    (:func:`stigmax.core.arena.push_out`, the last word: nobody ends inside a wall or an obstacle).
    A drone that touched anything stops (its velocity is zeroed: a crash). A drone resting against a
    surface after such a stop is not in contact (distance = radius); it collides again only by
    moving into it, so the contact penalties are paid per step of pushing into something.

Observation (per follower, 54 float32 features, :data:`OBS_FEATURES`, every one in [−1, 1]):

    ======  ==================  ==============================================================
    0–1     vel_x, vel_y        velocity / ``max_speed`` (world frame = local frame, see above)
    2–25    obstacle_ray_00..23 distance to the nearest wall or obstacle along ray k / ``r_sense``
    26–49   drone_ray_00..23    distance to the nearest other drone's disc (alive followers and the
                                leader) along ray k / ``r_sense``
    50      prev_sensed         drones sensed on the previous step / ``num_agents``
    51      current_sensed      drones within ``r_sense`` now / ``num_agents``
    52      total_sensed        distinct drones sensed at least once this episode / ``num_agents``
    53      swarm_size          alive followers / ``num_agents``
    ======  ==================  ==============================================================

    Ray k points at angle ``k · 15°`` (0 = +x, counter-clockwise), 24 rays over 360°; a miss reads
    1.0 (= ``r_sense``, the document's convention). Drone rays see drones through obstacles (the
    document's layer-masked raycasts). "Sensed" = centre within ``r_sense`` (a proximity count, not
    a ray hit); the leader counts, so every count is at most ``num_agents``. At reset, prev_sensed =
    current_sensed. ``swarm_size`` is the alive follower count (the size of the drone roster the
    Unity model's ``swarmDrones`` list holds); the per-drone component size is what the swarm reward
    uses, below. ``sensor_noise`` adds N(0, σ²) (σ in units) to every ray distance and to the
    extended relative positions, clipped back to the sensor range.

    ``extended_obs`` (beyond the document; the learned policies use the 54 only by default) appends,
    for the classical flocking models that need what rays cannot give: the leader's relative
    position / r_sense and a seen flag (3, zero when its centre is beyond r_sense), then for each of
    the ``extended_neighbours`` nearest sensed followers, nearest first: relative position / r_sense
    (2), relative velocity / ``max_speed`` (2, in [−2, 2]) and a valid flag (1), zero-padded
    (:func:`extended_feature_names`).

Actions
    ``Box([−1, 1]²)`` per follower: acceleration command along x and y, scaled by ``max_force``.

Rewards (per follower and step, the document's values)
    ``reward_scale`` (0.01) multiplies the total the env returns, for training stability; the values
    below, and ``info["reward_terms"]`` (every term, ``(N,)`` each), are unscaled. Distances are
    centre to centre; "drones" are the other alive followers and the leader.

    * swarm: ``reward_swarm · (1 + rr_factor · (count − 1))`` when the drone's swarm has count ≥ 2
      members, else 0. Its swarm is its connected component in the graph linking drones (followers
      and the leader) closer than ``r_out``; count includes itself and the leader if connected. The
      document leaves ``rr_factor`` open; 0.1 here.
    * zones, from the distance d to the nearest drone (each drone is in exactly one zone, or none
      when nothing is within ``r_sense``): too close d < ``r_too_close`` → ``reward_too_close``
      (−50); bad ``r_too_close`` ≤ d < ``r_in`` → ``reward_bad_region`` (−30); good ``r_in`` ≤ d <
      ``r_out`` → ``reward_good_region`` (+80); sensing ``r_out`` ≤ d < ``r_sense`` →
      ``reward_sensing_zone`` (+20).
    * proximity gradient: ``reward_proximity_gradient`` (20) × Σ over drones j with ``r_in`` ≤ d_j <
      ``r_out`` of ``1 − |d_j − m| / h``, m = (r_in + r_out)/2, h = (r_out − r_in)/2: 1 at the
      middle of the good zone, 0 at its edges (the document does not give its gradient_reward).
    * survival ``reward_survival`` (+20) every step alive.
    * obstacle gradient: ``reward_obstacle_gradient`` (120) × Σ over obstacle rays with distance d <
      ratio of ``(d / ratio − 1)``, ratio = ``obstacle_gradient_ratio`` (1.5) × ``r_out``: a penalty
      in [−120, 0] per ray (the document's 120·(1/ratio)·(d − ratio)). Walls count only with
      ``gradient_includes_walls`` (off: the boundary has its own penalty, and a 10.5-unit wall band
      would cover half the arena).
    * obstacle collision ``reward_obstacle_collision`` (−100), boundary ``reward_boundary`` (−100)
      and drone collision ``reward_drone_collision`` (−180) per step in contact (see Collisions).
    * disintegration ``reward_disintegration`` (−750) × max(prev_sensed − current_sensed, 0): only
      losses are penalised, gains are not rewarded.
    * stagnation ``reward_stagnation`` (−5) when the speed after the step is below
      ``stagnation_speed``.

Episode
    Ends with ``terminated`` (all slots) when ``end_on_collision`` and any alive follower touched
    anything, or when ``end_on_disintegration`` and any alive follower has no drone within
    ``r_sense`` (it left the swarm: the document's "loss of connectivity"); ``truncated`` after
    ``max_steps`` (2000, the document's) steps. ``info["metrics"]`` (episode so far, scalars):
    cumulative_reward (mean return of the episode's followers, scaled as returned), episode_length,
    collisions (follower-steps in contact with anything), order (time mean of |mean unit velocity|
    of alive followers), cohesion (time mean of the mean distance to the followers' centroid),
    min_separation (minimum over time of the smallest centre distance between drones, leader
    included), leader_error (time mean of the centroid to leader distance), fragmentation (time mean
    of the number of connected components of the r_out graph over alive followers and the leader),
    active_agents, alive_agents, waypoints_reached, and ``reward_<term>`` for each of
    :data:`REWARD_TERMS` (mean over the episode's followers of the unscaled episode sum).

Choices where the document is vague or silent (each one a param where it is a number)
    1. Scale: drone radius 0.5, ``dt`` 0.1 s, ``max_force`` 10 units/s², ``max_speed`` 5 units/s,
       leader 2 units/s, arena 80 units (the document gives only the zone radii and 2000 steps).
    2. The velocity limit clamps the norm, not each component; drones never yaw (world = local
       frame).
    3. "Sensed" means centre within ``r_sense``, counted over followers and the leader; the fourth
       swarm feature is the alive follower count.
    4. Zones are those of the nearest drone and pay once per step; the gradient_reward is the
       triangular bump above; ``rr_factor`` = 0.1; a swarm is an ``r_out``-connected component.
    5. The obstacle gradient uses obstacle rays only (walls optional); contact penalties are per
       step of contact; a collision stops the drone; disintegration pays only for drones lost.
    6. Termination on disintegration = some follower has no drone within ``r_sense``; on collision =
       any contact of a follower (obstacle, wall, drone or leader).
    7. The leader is a disc drone like the followers, flown by the avoidance heuristic above; drone
       rays are not occluded by obstacles.
    8. Beyond the document: sensor noise (it has none), moving obstacles (its phase 3, "yet to be
       implemented"), rectangles, agent loss, the extended block and ``reward_scale``.

Cost: distances, zones and swarms are all-pairs over the N + 1 drones (the swarm components by
``⌈log2(N + 1)⌉`` boolean matrix squarings), fine for the document's swarms (≤ 15) and a few
hundred.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from stigmax.core import arena, kinematics
from stigmax.core.collisions import resolve_agent_collisions
from stigmax.core.env import EnvState, MultiAgentEnv, StepOut
from stigmax.core.params import param
from stigmax.core.registry import register
from stigmax.core.sensors import add_noise, raycast_agents, raycast_obstacles, raycast_walls
from stigmax.core.spaces import Box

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

_LEADER_FEATURES = ("leader_dx", "leader_dy", "leader_seen")
_NEIGHBOUR_FEATURES = ("dx", "dy", "dvx", "dvy", "valid")
_EPS = 1e-6
# Contacts need an overlap beyond float rounding: a drone left exactly touching by a push is not in
# contact on the next step unless it moves into the surface again.
_CONTACT_TOL = 1e-4


def extended_feature_names(k: int) -> tuple[str, ...]:
    """Names of the extended block (appended after the 54 when ``extended_obs``) for ``k`` neighbours."""
    nb = tuple(f"nb{i}_{f}" for i in range(k) for f in _NEIGHBOUR_FEATURES)
    return _LEADER_FEATURES + nb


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


# --------------------------------------------------------------------------- pure helpers
def _unit(v: Array) -> Array:
    """Rows of ``v`` scaled to unit length; zero rows stay zero."""
    norm = jnp.sqrt(jnp.sum(v**2, axis=-1, keepdims=True))
    return jnp.where(norm > _EPS, v / jnp.maximum(norm, _EPS), 0.0)


def drone_distances(pos: Array, alive: Array, leader_pos: Array) -> tuple[Array, Array]:
    """Centre distances between all drones, followers first and the leader last.

    Returns:
        ``(dist (N + 1, N + 1), node_alive (N + 1,))``; the diagonal and pairs with a dead drone
        hold ``inf``.
    """
    nodes = jnp.concatenate([pos, leader_pos[None]], axis=0)
    node_alive = jnp.concatenate([alive, jnp.ones((1,), bool)])
    dx = nodes[:, 0, None] - nodes[None, :, 0]
    dy = nodes[:, 1, None] - nodes[None, :, 1]
    d = jnp.sqrt(dx * dx + dy * dy)
    ok = node_alive[:, None] & node_alive[None, :] & ~jnp.eye(nodes.shape[0], dtype=bool)
    return jnp.where(ok, d, jnp.inf), node_alive


def component_sizes(adj: Array) -> Array:
    """Size of each node's connected component in the undirected graph ``adj`` ``(M, M)`` bool.

    Nodes with a false diagonal (dead) get 0. Reachability by repeated squaring: after ``k``
    squarings paths of up to ``2^k`` edges are covered, and no simple path is longer than ``M − 1``.
    """
    m = adj.shape[0]
    reach = adj.astype(jnp.float32)
    for _ in range(max(1, math.ceil(math.log2(max(m, 2))))):
        reach = (reach @ reach > 0.5).astype(jnp.float32)
    return jnp.sum(reach, axis=1)


def zone_masks(d_min: Array, params: FlockingParams) -> tuple[Array, Array, Array, Array]:
    """``(too_close, bad, good, sensing)`` from the distance to the nearest drone (inf: none)."""
    too_close = d_min < params.r_too_close
    bad = (d_min >= params.r_too_close) & (d_min < params.r_in)
    good = (d_min >= params.r_in) & (d_min < params.r_out)
    sensing = (d_min >= params.r_out) & (d_min < params.r_sense)
    return too_close, bad, good, sensing


def proximity_gradient(dist: Array, params: FlockingParams) -> Array:
    """Σ over drones in the good zone of ``1 − |d − m| / h`` (m, h: middle and half-width): ``(N,)``."""
    mid = 0.5 * (params.r_in + params.r_out)
    half = jnp.maximum(0.5 * (params.r_out - params.r_in), _EPS)
    good = (dist >= params.r_in) & (dist < params.r_out)
    g = 1.0 - jnp.abs(dist - mid) / half
    return jnp.sum(jnp.where(good, jnp.clip(g, 0.0, 1.0), 0.0), axis=1)


def obstacle_gradient(rays: Array, params: FlockingParams) -> Array:
    """Σ over rays with distance d < ratio of ``d / ratio − 1`` (each in [−1, 0]): ``(N,)``."""
    ratio = params.obstacle_gradient_ratio * params.r_out
    pen = rays / jnp.maximum(ratio, _EPS) - 1.0
    return jnp.sum(jnp.where(rays < ratio, pen, 0.0), axis=1)


def _move_obstacles(
    obstacles: arena.Obstacles,
    circle_dir: Array,
    rect_dir: Array,
    step: Array,
    size: float,
) -> tuple[arena.Obstacles, Array, Array]:
    """Drifts every obstacle by ``step`` units along its direction, bouncing off the walls."""
    c = obstacles.circles
    if c.shape[0]:
        r = c[:, 2:3]
        xy = c[:, :2] + circle_dir * step
        low, high = xy < r, xy > size - r
        circle_dir = jnp.where(
            low, jnp.abs(circle_dir), jnp.where(high, -jnp.abs(circle_dir), circle_dir)
        )
        xy = jnp.clip(xy, r, size - r)
        obstacles = obstacles.replace(circles=jnp.concatenate([xy, r], axis=1))
    rc = obstacles.rects
    if rc.shape[0]:
        lo, hi = rc[:, :2] + rect_dir * step, rc[:, 2:] + rect_dir * step
        extent = hi - lo
        low, high = lo < 0.0, hi > size
        rect_dir = jnp.where(low, jnp.abs(rect_dir), jnp.where(high, -jnp.abs(rect_dir), rect_dir))
        lo = jnp.clip(lo, 0.0, size - extent)
        obstacles = obstacles.replace(rects=jnp.concatenate([lo, lo + extent], axis=1))
    return obstacles, circle_dir, rect_dir


def leader_avoidance(
    pos: Array, goal_dir: Array, obstacles: arena.Obstacles, size: float, params: FlockingParams
) -> Array:
    """The leader's repulsion ``Σ w_k (n_k + t_k)`` from obstacles and walls, ``(2,)``.

    ``w_k = max(0, 1 − s_k / range)`` for clearance ``s_k`` (surface distance minus the drone radius),
    ``n_k`` the outward normal, ``t_k`` the tangent on the side of the goal (none for walls).
    """
    rng = params.leader_avoid_range
    r = params.drone_radius
    normals, weights = [], []
    if obstacles.circles.shape[0]:
        c = obstacles.circles
        vec = pos[None] - c[:, :2]
        d = jnp.sqrt(jnp.sum(vec**2, -1))
        n = jnp.where(
            (d > _EPS)[:, None], vec / jnp.maximum(d, _EPS)[:, None], jnp.array([1.0, 0.0])
        )
        s = d - c[:, 2] - r
        normals.append(n)
        weights.append(jnp.where(obstacles.circle_active, jnp.maximum(0.0, 1.0 - s / rng), 0.0))
    if obstacles.rects.shape[0]:
        rc = obstacles.rects
        q = jnp.clip(pos[None], rc[:, :2], rc[:, 2:])
        vec = pos[None] - q
        d = jnp.sqrt(jnp.sum(vec**2, -1))
        centre = 0.5 * (rc[:, :2] + rc[:, 2:])
        n = jnp.where(
            (d > _EPS)[:, None], vec / jnp.maximum(d, _EPS)[:, None], _unit(pos[None] - centre)
        )
        s = d - r
        normals.append(n)
        weights.append(jnp.where(obstacles.rect_active, jnp.maximum(0.0, 1.0 - s / rng), 0.0))
    rep = jnp.zeros((2,), jnp.float32)
    if normals:
        n = jnp.concatenate(normals)
        w = jnp.concatenate(weights)
        t = jnp.stack([-n[:, 1], n[:, 0]], -1)
        side = jnp.where(t @ goal_dir >= 0.0, 1.0, -1.0)
        rep = rep + jnp.sum(w[:, None] * (n + side[:, None] * t), axis=0)
    walls = jnp.stack([pos[0] - r, size - pos[0] - r, pos[1] - r, size - pos[1] - r])
    wall_n = jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    w_wall = jnp.maximum(0.0, 1.0 - walls / rng)
    return rep + jnp.sum(w_wall[:, None] * wall_n, axis=0)


# --------------------------------------------------------------------------- the scenario
class FlockingEnv(MultiAgentEnv[FlockingState, FlockingParams]):
    """Learned flocking around a leader; see the module docstring for the full specification."""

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
        return self.config.num_agents

    def check_params(self, params: FlockingParams) -> None:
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

    # ------------------------------------------------------------------ spaces
    def observation_space(self, params: FlockingParams | None = None) -> Box:
        """Every feature of the 54 lies in [−1, 1]; with the extended block, [−2, 2] (velocities)."""
        bound = 2.0 if self.config.extended_obs else 1.0
        return Box(low=-bound, high=bound, shape=(self.obs_dim,))

    def observation_prefixes(self) -> tuple[int, ...]:
        """The document's 54 features come first, so a policy trained on them (no extended block)
        acts in an env with the block on as well."""
        return tuple(sorted({NUM_OBS, self.obs_dim}))

    def action_space(self, params: FlockingParams | None = None) -> Box:
        return Box(low=-1.0, high=1.0, shape=(2,))

    # ------------------------------------------------------------------ reset
    def _draw_waypoint(
        self, key: Array, obstacles: arena.Obstacles, params: FlockingParams
    ) -> Array:
        size = self.config.arena_size
        m = params.waypoint_margin
        region = jnp.array([m, m, size - m, size - m], jnp.float32)
        wp, _ = arena.spawn_discs(
            key,
            1,
            params.drone_radius,
            region,
            obstacles,
            size,
            size,
            gap=params.leader_avoid_range,
            tries=8,
        )
        return wp[0]

    def reset_env(self, key: Array, params: FlockingParams) -> tuple[Array, FlockingState]:
        c = self.config
        n, size = c.num_agents, c.arena_size
        ks = jax.random.split(key, 12)
        r = params.drone_radius
        bounds = jnp.array([0.0, 0.0, size, size], jnp.float32)

        # Leader in the centre square; the followers' start square around it.
        centre_half = 0.5 * params.leader_spawn_frac * size
        leader_pos = (
            size / 2 + jax.random.uniform(ks[0], (2,), minval=-1.0, maxval=1.0) * centre_half
        )
        leader_pos = leader_pos.astype(jnp.float32)
        # Wide enough for random placement to succeed (about 30 % of the square covered).
        pitch = 2.0 * r + params.spawn_gap
        half = jnp.maximum(params.spawn_half_width, 0.5 * pitch * math.sqrt(n * math.pi / 1.2))
        keep = jnp.concatenate(
            [leader_pos, (half * math.sqrt(2.0) + params.start_clearance)[None]]
        )[None]

        obstacles = arena.random_obstacles(
            ks[1],
            ks[2],
            ks[3],
            c.max_circle_obstacles,
            c.max_rect_obstacles,
            params,
            bounds,
            size,
            keep,
        )
        angle_c = jax.random.uniform(ks[4], (c.max_circle_obstacles,), maxval=2 * jnp.pi)
        angle_r = jax.random.uniform(ks[5], (c.max_rect_obstacles,), maxval=2 * jnp.pi)
        circle_dir = jnp.stack([jnp.cos(angle_c), jnp.sin(angle_c)], -1).astype(jnp.float32)
        rect_dir = jnp.stack([jnp.cos(angle_r), jnp.sin(angle_r)], -1).astype(jnp.float32)

        region = jnp.clip(
            jnp.concatenate([leader_pos - half, leader_pos + half]), r, size - r
        ).astype(jnp.float32)
        pos, _ = arena.spawn_discs(
            ks[6],
            n,
            r,
            region,
            obstacles,
            size,
            size,
            gap=params.spawn_gap,
            keep_out=jnp.concatenate([leader_pos, jnp.reshape(r, (1,))])[None],
        )

        hi = jnp.where(params.max_active_agents > 0, params.max_active_agents, n)
        lo = jnp.clip(params.min_active_agents, 1, hi)
        drawn = jnp.where(
            params.min_active_agents > 0, jax.random.randint(ks[7], (), lo, hi + 1), n
        )
        n_active = jnp.where(params.num_active_agents > 0, params.num_active_agents, drawn)
        active = jnp.arange(n) < n_active
        score = jnp.where(active, jax.random.uniform(ks[8], (n,)), 2.0)
        rank = jnp.argsort(jnp.argsort(score))
        n_lost = jnp.round(params.agent_loss * n_active).astype(jnp.int32)
        when = jax.random.randint(ks[9], (n,), 1, jnp.maximum(params.max_steps, 2))
        fail_time = jnp.where(rank < n_lost, when, jnp.iinfo(jnp.int32).max).astype(jnp.int32)

        waypoint = self._draw_waypoint(ks[10], obstacles, params)
        vel = jnp.zeros((n, 2), jnp.float32)
        dist, _ = drone_distances(pos, active, leader_pos)
        sensed_now = dist[:n] < params.r_sense  # (N, N + 1)
        sensed = jnp.sum(sensed_now, axis=1).astype(jnp.int32)
        state = FlockingState(
            time=jnp.zeros((), jnp.int32),
            alive=active,
            pos=pos,
            vel=vel,
            active=active,
            fail_time=fail_time,
            contact=jnp.zeros((n,), bool),
            leader_pos=leader_pos,
            leader_vel=jnp.zeros((2,), jnp.float32),
            waypoint=waypoint,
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

    # ------------------------------------------------------------------ step
    def _move_leader(
        self, key: Array, state: FlockingState, obstacles: arena.Obstacles, params: FlockingParams
    ) -> tuple[Array, Array, Array, Array, Array]:
        """``(leader_pos, leader_vel, waypoint, waypoint_time, reached)`` after one step."""
        size = self.config.arena_size
        pos, wp = state.leader_pos, state.waypoint
        to_goal = wp - pos
        goal_dir = _unit(to_goal[None])[0]
        steer = goal_dir + params.leader_avoid_gain * leader_avoidance(
            pos, goal_dir, obstacles, size, params
        )
        direction = jnp.where(jnp.sum(steer**2) > _EPS, _unit(steer[None])[0], goal_dir)
        speed = jnp.where(params.leader_stationary, 0.0, params.leader_speed)
        # Never overshoot the waypoint (a long dt would make the leader oscillate around it).
        travel = jnp.minimum(speed * params.dt, jnp.sqrt(jnp.sum(to_goal**2)))
        moved = pos + direction * travel
        moved, _, _ = arena.push_out(moved[None], params.drone_radius, obstacles, size, size)
        new_pos = jnp.where(params.leader_stationary, pos, moved[0])
        vel = (new_pos - pos) / params.dt
        reached = (jnp.sum((wp - new_pos) ** 2) < params.waypoint_radius**2) & ~jnp.asarray(
            params.leader_stationary
        )
        renew = reached | (state.waypoint_time + 1 >= params.waypoint_timeout)
        wp = jnp.where(renew, self._draw_waypoint(key, obstacles, params), wp)
        wp_time = jnp.where(renew, 0, state.waypoint_time + 1).astype(jnp.int32)
        return new_pos, vel.astype(jnp.float32), wp, wp_time, reached

    def step_env(
        self, key: Array, state: FlockingState, actions: Array, params: FlockingParams
    ) -> StepOut:
        c = self.config
        n, size = c.num_agents, c.arena_size
        k_noise, k_wp = jax.random.split(key)
        alive = state.alive
        r = params.drone_radius

        # The world moves first: obstacles, then the leader (from the obstacles' new places).
        obstacles, circle_dir, rect_dir = _move_obstacles(
            state.obstacles,
            state.circle_dir,
            state.rect_dir,
            params.obstacle_speed * params.dt,
            size,
        )
        leader_pos, leader_vel, waypoint, wp_time, reached = self._move_leader(
            k_wp, state, obstacles, params
        )

        # Followers: holonomic point masses; dead slots stay where they are, still.
        force = jnp.clip(actions.astype(jnp.float32), -1.0, 1.0) * params.max_force
        pos, vel = kinematics.holonomic_step(
            state.pos, state.vel, force, params.dt, max_speed=params.max_speed, drag=params.drag
        )
        pos = jnp.where(alive[:, None], pos, state.pos)
        vel = jnp.where(alive[:, None], vel, 0.0)

        # Contacts on the moved positions, then their resolution.
        dist, _ = drone_distances(pos, alive, leader_pos)
        hit_drone = jnp.any(dist[:n] < 2.0 * r - _CONTACT_TOL, axis=1) & alive
        hit_obstacle = (arena.obstacle_distance(pos, obstacles) < r - _CONTACT_TOL) & alive
        hit_wall = (arena.wall_distance(pos, size, size) < r - _CONTACT_TOL) & alive
        touching = hit_drone | hit_obstacle | hit_wall
        pos, _ = resolve_agent_collisions(pos, alive, r, world_size=(size, size), method="allpairs")
        off = pos - leader_pos[None]
        d_leader = jnp.sqrt(jnp.sum(off**2, -1))
        normal = jnp.where(
            (d_leader > _EPS)[:, None],
            off / jnp.maximum(d_leader, _EPS)[:, None],
            jnp.array([1.0, 0.0]),
        )
        pos = pos + jnp.where(
            (alive & (d_leader < 2.0 * r))[:, None], normal * (2.0 * r - d_leader)[:, None], 0.0
        )
        pos, _, _ = arena.push_out(pos, r, obstacles, size, size)
        pos = jnp.where(alive[:, None], pos, state.pos)
        vel = jnp.where(touching[:, None], 0.0, vel)

        # Agent loss: a follower reaching its failure time drops out for good.
        time = state.time + 1
        now_alive = alive & (time < state.fail_time)
        vel = jnp.where(now_alive[:, None], vel, 0.0)

        new_state = state.replace(
            time=time,
            alive=now_alive,
            pos=pos,
            vel=vel,
            contact=touching,
            leader_pos=leader_pos,
            leader_vel=leader_vel,
            waypoint=waypoint,
            waypoint_time=wp_time,
            waypoints_reached=state.waypoints_reached + reached.astype(jnp.int32),
            obstacles=obstacles,
            circle_dir=circle_dir,
            rect_dir=rect_dir,
        )
        obs_clean, aux = self._observe(new_state, state.sensed, params)
        obs = self._add_noise(k_noise, obs_clean, params)

        # Rewards, each term unscaled (document values) and zero for the dead.
        dist, node_alive = aux["dist"], aux["node_alive"]
        d_min = jnp.min(dist[:n], axis=1)
        too_close, bad, good, sensing = zone_masks(d_min, params)
        adj = (dist < params.r_out) | (jnp.eye(n + 1, dtype=bool) & node_alive[:, None])
        sizes = component_sizes(adj)
        swarm_count = sizes[:n]
        speed = jnp.sqrt(jnp.sum(vel**2, -1))
        lost_contact = jnp.maximum(state.sensed - aux["sensed"], 0).astype(jnp.float32)
        grad_rays = jnp.where(
            params.gradient_includes_walls,
            jnp.minimum(aux["obstacle_d"], aux["wall_d"]),
            aux["obstacle_d"],
        )
        f32 = jnp.float32
        terms = {
            "swarm": jnp.where(
                swarm_count >= 2,
                params.reward_swarm * (1.0 + params.rr_factor * (swarm_count - 1.0)),
                0.0,
            ),
            "proximity_gradient": params.reward_proximity_gradient
            * proximity_gradient(dist[:n], params),
            "good_region": params.reward_good_region * good.astype(f32),
            "sensing_zone": params.reward_sensing_zone * sensing.astype(f32),
            "survival": jnp.full((n,), params.reward_survival, f32),
            "obstacle_gradient": params.reward_obstacle_gradient
            * obstacle_gradient(grad_rays, params),
            "obstacle_collision": params.reward_obstacle_collision * hit_obstacle.astype(f32),
            "boundary": params.reward_boundary * hit_wall.astype(f32),
            "disintegration": params.reward_disintegration * lost_contact,
            "drone_collision": params.reward_drone_collision * hit_drone.astype(f32),
            "too_close": params.reward_too_close * too_close.astype(f32),
            "bad_region": params.reward_bad_region * bad.astype(f32),
            "stagnation": params.reward_stagnation * (speed < params.stagnation_speed).astype(f32),
        }
        terms = {k: jnp.where(now_alive, v, 0.0).astype(f32) for k, v in terms.items()}
        total = sum(terms.values())
        reward = (params.reward_scale * total).astype(f32)

        # Episode end.
        crashed = jnp.any(touching)
        isolated = jnp.any(now_alive & (aux["sensed"] == 0))
        ended = (params.end_on_collision & crashed) | (params.end_on_disintegration & isolated)
        terminated = jnp.full((n,), ended) | ~now_alive
        truncated = jnp.full((n,), time >= params.max_steps)

        # Episode statistics.
        alive_f = now_alive.astype(f32)
        n_alive = jnp.sum(alive_f)
        denom = jnp.maximum(n_alive, 1.0)
        # Relative to the leader: sums of arena-scale coordinates would round differently in batched
        # and single programs by an ulp of the coordinates, a large relative error on a small distance.
        rel = (pos - leader_pos[None]) * alive_f[:, None]
        centroid = jnp.sum(rel, 0) / denom  # relative to the leader
        order = jnp.sqrt(jnp.sum(jnp.sum(_unit(vel) * alive_f[:, None], 0) ** 2)) / denom
        cohesion = jnp.sum(jnp.sqrt(jnp.sum((rel - centroid) ** 2, -1)) * alive_f) / denom
        leader_error = jnp.where(n_alive > 0, jnp.sqrt(jnp.sum(centroid**2)), 0.0)
        fragments = jnp.sum(jnp.where(node_alive, 1.0 / jnp.maximum(sizes, 1.0), 0.0))
        term_vec = jnp.stack([terms[k] for k in REWARD_TERMS], axis=1)
        new_state = new_state.replace(
            sensed=aux["sensed"],
            ever_sensed=aux["ever_sensed"],
            last_obs=obs_clean,
            reward_sum=state.reward_sum + reward,
            term_sums=state.term_sums + term_vec,
            collisions=state.collisions + jnp.sum(touching).astype(jnp.int32),
            order_sum=state.order_sum + order,
            cohesion_sum=state.cohesion_sum + cohesion,
            leader_error_sum=state.leader_error_sum + leader_error,
            fragmentation_sum=state.fragmentation_sum + fragments,
            min_separation=jnp.minimum(state.min_separation, jnp.min(dist)),
        )
        info = {"metrics": self._metrics(new_state), "reward_terms": terms}
        return obs, new_state, reward, terminated, truncated, info

    # ------------------------------------------------------------------ observation
    def _observe(
        self, state: FlockingState, prev_sensed: Array, params: FlockingParams
    ) -> tuple[Array, dict[str, Array]]:
        """The noiseless observation ``(N, D)`` of ``state`` and what rewards reuse (distances, rays,
        sensed counts, the updated ever-sensed table).

        ``prev_sensed`` is the sensed count of the step before (at reset: the current one).
        """
        c = self.config
        n, size = c.num_agents, c.arena_size
        pos, alive = state.pos, state.alive
        r_sense = params.r_sense
        dist, node_alive = drone_distances(pos, alive, state.leader_pos)
        sensed_now = dist[:n] < r_sense  # (N, N + 1)
        sensed = jnp.sum(sensed_now, axis=1).astype(jnp.int32)
        ever = state.ever_sensed | (sensed_now & alive[:, None])

        angles = jnp.broadcast_to(jnp.asarray(RAY_ANGLES)[None], (n, NUM_RAYS))
        # Cast as far as the obstacle gradient reaches, which may exceed the sensing range.
        reach = jnp.maximum(r_sense, params.obstacle_gradient_ratio * params.r_out)
        wall_d = raycast_walls(pos, angles, reach, size, size)
        obstacle_d = raycast_obstacles(pos, angles, state.obstacles, reach)
        nodes = jnp.concatenate([pos, state.leader_pos[None]], axis=0)
        idx = jnp.broadcast_to(jnp.arange(n + 1, dtype=jnp.int32)[None], (n, n + 1))
        not_self = idx != jnp.arange(n, dtype=jnp.int32)[:, None]
        drone_d = raycast_agents(
            pos,
            angles,
            nodes,
            params.drone_radius,
            node_alive,
            r_sense,
            exclude_self=False,
            candidates=(idx, not_self),
        )
        scale = 1.0 / n
        cols = [
            jnp.clip(state.vel / params.max_speed, -1.0, 1.0),
            jnp.minimum(jnp.minimum(wall_d, obstacle_d), r_sense) / r_sense,
            drone_d / r_sense,
            (prev_sensed * scale)[:, None],
            (sensed * scale)[:, None],
            (jnp.sum(ever, axis=1) * scale)[:, None],
            jnp.broadcast_to(jnp.sum(alive) * scale, (n, 1)),
        ]
        if c.extended_obs:
            cols.append(self._extended(state, dist, params))
        obs = jnp.concatenate(cols, axis=1).astype(jnp.float32)
        aux = {
            "dist": dist,
            "node_alive": node_alive,
            "sensed": sensed,
            "ever_sensed": ever,
            "wall_d": wall_d,
            "obstacle_d": obstacle_d,
        }
        return obs, aux

    def _extended(self, state: FlockingState, dist: Array, params: FlockingParams) -> Array:
        """The extended block ``(N, 3 + 5k)``: leader, then the k nearest sensed followers."""
        n, k = self.config.num_agents, self.config.extended_neighbours
        r_sense = params.r_sense
        rel_leader = state.leader_pos[None] - state.pos
        seen = dist[:n, n] < r_sense
        leader = jnp.concatenate(
            [
                jnp.where(seen[:, None], rel_leader / r_sense, 0.0),
                seen[:, None].astype(jnp.float32),
            ],
            axis=1,
        )
        d = jnp.where(dist[:n, :n] < r_sense, dist[:n, :n], jnp.inf)  # (N, N) followers only
        if k > n:  # pad so top_k always has k columns
            d = jnp.concatenate([d, jnp.full((n, k - n), jnp.inf)], axis=1)
        neg, idx = jax.lax.top_k(-d, k)
        valid = jnp.isfinite(neg)
        idx = jnp.where(valid, idx, 0)
        rel_p = (state.pos[idx] - state.pos[:, None]) / r_sense
        rel_v = (state.vel[idx] - state.vel[:, None]) / params.max_speed
        nb = jnp.concatenate([rel_p, rel_v, valid[..., None].astype(jnp.float32)], axis=-1)
        nb = jnp.where(valid[..., None], nb, 0.0)
        return jnp.concatenate([leader, nb.reshape(n, 5 * k)], axis=1)

    def _add_noise(self, key: Array, obs: Array, params: FlockingParams) -> Array:
        """Gaussian noise on the ray distances (and the extended relative positions), in units."""
        std = params.sensor_noise / params.r_sense
        rays = slice(OBSTACLE_RAYS.start, DRONE_RAYS.stop)
        k_rays, k_ext = jax.random.split(key)
        obs = obs.at[:, rays].set(jnp.clip(add_noise(k_rays, obs[:, rays], std), 0.0, 1.0))
        if self.config.extended_obs:
            k = self.config.extended_neighbours
            cols = np.array(
                [NUM_OBS, NUM_OBS + 1] + [NUM_OBS + 3 + 5 * i + j for i in range(k) for j in (0, 1)]
            )
            flags = np.array(
                [NUM_OBS + 2] * 2 + [NUM_OBS + 3 + 5 * i + 4 for i in range(k) for _ in (0, 1)]
            )
            ext = obs[:, cols]
            noisy = jnp.clip(add_noise(k_ext, ext, std), -1.0, 1.0)
            obs = obs.at[:, cols].set(jnp.where(obs[:, flags] > 0.5, noisy, ext))
        return obs

    # ------------------------------------------------------------------ metrics
    def _metrics(self, state: FlockingState) -> dict[str, Array]:
        steps = jnp.maximum(state.time, 1).astype(jnp.float32)
        active = state.active.astype(jnp.float32)
        n_active = jnp.maximum(jnp.sum(active), 1.0)
        per_term = jnp.sum(state.term_sums * active[:, None], axis=0) / n_active
        out = {
            "cumulative_reward": jnp.sum(state.reward_sum * active) / n_active,
            "episode_length": state.time.astype(jnp.float32),
            "collisions": state.collisions.astype(jnp.float32),
            "order": state.order_sum / steps,
            "cohesion": state.cohesion_sum / steps,
            "min_separation": state.min_separation,
            "leader_error": state.leader_error_sum / steps,
            "fragmentation": state.fragmentation_sum / steps,
            "active_agents": jnp.sum(active),
            "alive_agents": jnp.sum(state.alive).astype(jnp.float32),
            "waypoints_reached": state.waypoints_reached.astype(jnp.float32),
        }
        for i, name in enumerate(REWARD_TERMS):
            out[f"reward_{name}"] = per_term[i]
        return out

    # ------------------------------------------------------------------ critic input
    def global_state(self, state: FlockingState, params: FlockingParams | None = None) -> Array:
        """Agent-specific global state, ``(N, D + 10 + 5N)``.

        Per agent: its own noiseless observation (D); its position relative to the leader / arena size
        (2); its velocity / max_speed (2). Shared: the leader's position / arena size (2), its velocity
        / max_speed (2), the vector from the leader to its waypoint / arena size (2); then every slot's
        position relative to the leader / arena size (2N), velocity / max_speed (2N) and alive flag
        (N), zero for dead slots. Dead agents' rows are zero (MAPPO death masking).
        """
        params = self._params(params)
        n, size = self.config.num_agents, self.config.arena_size
        alive = state.alive[:, None]
        rel = jnp.where(alive, (state.pos - state.leader_pos[None]) / size, 0.0)
        vel = jnp.where(alive, state.vel / params.max_speed, 0.0)
        shared = jnp.concatenate(
            [
                state.leader_pos / size,
                state.leader_vel / params.max_speed,
                (state.waypoint - state.leader_pos) / size,
                rel.reshape(-1),
                vel.reshape(-1),
                state.alive.astype(jnp.float32),
            ]
        )
        own = jnp.concatenate([state.last_obs, rel, vel], axis=1)
        gs = jnp.concatenate([own, jnp.broadcast_to(shared, (n, shared.shape[0]))], axis=1)
        return jnp.where(alive, gs, 0.0).astype(jnp.float32)

    # ------------------------------------------------------------------ rendering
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
    "NUM_OBS",
    "NUM_RAYS",
    "OBS",
    "OBS_FEATURES",
    "RAY_ANGLES",
    "REWARD_TERMS",
    "FlockingConfig",
    "FlockingEnv",
    "FlockingParams",
    "FlockingState",
    "extended_feature_names",
]
