"""``search-track-v0``'s types: channel and stamp constants, static config, traced params, state."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from stigmax.core import comms
from stigmax.core.env import EnvState
from stigmax.core.params import param

Array = jax.Array

#: Observation channels, in order (the SPF only when ``spf_mode`` is not "none").
CHANNELS: tuple[str, ...] = (
    "searched_targets",
    "targets",
    "searched_allies",
    "allies",
    "self_base",
    "spf",
)
SEARCHED_TARGETS, TARGETS, SEARCHED_ALLIES, ALLIES, SELF_BASE, SPF = range(6)
NUM_SHARED = 4  # channels 0–3 decay, are sent and merged
STATE_EXTRA: tuple[str, ...] = (
    "base_searched_targets",
    "base_targets",
    "base_searched_allies",
    "base_allies",
    "true_drones",
    "true_targets",
    "time",
)
SPF_MODES = ("obs_reward", "obs", "none")

#: Moves ``(dx, dy)``: stay, E, W, N, S, then the diagonals NE, NW, SE, SW.
MOVES = np.array(
    [[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [-1, 1], [1, -1], [-1, -1]], np.int32
)
TARGET_MOVES = MOVES[1:5]  # the targets' 4-neighbour steps

# Packed detection stamps: time · 256 + (255 − hops), so max-merge keeps the freshest, fewest hops.
HOP_BASE = 256
HOP_CAP = HOP_BASE - 1
NEVER = -HOP_BASE  # time −1, hops 255

REWARD_TERMS = ("base", "drone", "spf")


@dataclass(frozen=True)
class SearchTrackConfig:
    """Static settings: they fix array shapes or compiled structure."""

    num_agents: int = param(4, lo=1, hi=256, doc="Drone slots.")
    grid_size: int = param(32, lo=4, hi=256, doc="Cells per side of the square grid.")
    num_targets: int = param(3, lo=1, hi=64, doc="Moving targets ('red agents').")
    diagonal_moves: bool = param(False, doc="Discrete(9) with diagonals instead of Discrete(5).")
    spf_mode: str = param(
        "obs_reward",
        choices=SPF_MODES,
        doc="SPF in the observation and the reward, in the observation only, or not at all.",
    )
    spf_kernel_radius: int = param(
        10, lo=1, hi=128, doc="Largest cell offset of the SPF kernels (kernel side 2r + 1)."
    )
    max_latency: int = param(0, lo=0, hi=64, doc="Longest message latency, steps (buffer size).")


@struct.dataclass
class SearchTrackParams:
    """Traced constants: ``vmap`` over them for sweeps with one compile."""

    max_steps: int = param(500, lo=1, hi=1_000_000, doc="Steps before truncation.")
    num_active_agents: int = param(0, lo=0, hi=256, doc="Active drones; 0 = all slots.")
    agent_loss: float = param(0.0, lo=0.0, hi=1.0, doc="Share of active drones lost mid-episode.")
    spawn_radius: int = param(
        2, lo=0, hi=256, doc="Drones spawn within this Chebyshev distance of the base, cells."
    )
    target_min_distance: float = param(
        0.0, lo=0.0, hi=512.0, doc="Targets spawn at least this far from the base, cells."
    )
    target_move_prob: float = param(
        0.5, lo=0.0, hi=1.0, doc="Chance per step that a target moves to a random neighbour."
    )
    target_sensor_radius: float = param(
        3.0, lo=0.0, hi=512.0, doc="Target ('red') sensor range, cells."
    )
    ally_sensor_radius: float = param(
        5.0, lo=0.0, hi=512.0, doc="Ally ('blue') sensor range, cells."
    )
    comm_radius: float = param(10.0, lo=0.0, hi=512.0, doc="Communication range, cells.")
    message_loss: float = param(
        0.0, lo=0.0, hi=1.0, doc="Probability that one directed message is lost."
    )
    latency: int = param(0, lo=0, hi=64, doc="Steps before a message arrives (<= max_latency).")
    map_decay_tau: float = param(
        50.0, lo=1e-3, hi=1e9, doc="Map decay time constant: m <- m·exp(-1/tau), steps."
    )
    reward_tau: float = param(50.0, lo=1e-3, hi=1e9, doc="Time constant of eq. 1, steps.")
    base_reward_weight: float = param(1.0, doc="Weight of eq. 1 at the base in the reward.")
    drone_reward_weight: float = param(1.0, doc="Weight of eq. 1 on the drone's own maps.")
    spf_reward_weight: float = param(
        0.1, doc="Weight of the SPF shaping term (spf_mode 'obs_reward' only)."
    )
    spf_searched_weight: float = param(0.5, doc="w_s: potential of a freshly searched cell.")
    spf_target_weight: float = param(1.0, doc="w_t: depth of a detected target's well.")
    spf_target_radius: float = param(
        6.0, lo=1e-3, hi=512.0, doc="r_t: reach of the target cone, cells."
    )
    spf_overlap_weight: float = param(1.0, doc="w_o: height of an ally's repulsive peak.")
    spf_overlap_radius: float = param(
        6.0, lo=1e-3, hi=512.0, doc="D: ally repulsion reach (sensor overlap), cells."
    )
    spf_link_weight: float = param(
        0.5, doc="w_c: depth of the attractive ring between D and comm_radius."
    )


@struct.dataclass
class SearchTrackState(EnvState):
    """Full simulator state of one environment (N drone slots; node N is the base)."""

    pos: Array  # (N, 2) int32 drone cells (x, y)
    heading: Array  # (N,) float32 direction of the last move, radians (rendering only)
    active: Array  # (N,) bool, slot in use this episode
    fail_time: Array  # (N,) int32 step at which the drone is lost (large = never)
    targets: Array  # (T, 2) int32 target cells (x, y)
    maps: Array  # (N + 1, 4, H, W) float32 channels 0–3 of every node, base last
    stamps: Array  # (N + 1, T) int32 packed freshest detection time and hops per node and target
    spf: Array  # (N, H, W) float32 Φ of each drone after the last step (zeros in mode "none")
    line_maps: comms.DelayLine  # payloads (L, N + 1, 4, H, W)
    line_stamps: comms.DelayLine  # payloads (L, N + 1, T) int32
    visited: Array  # (H, W) bool, searched for targets this episode
    reward_sum: Array  # (N,) float32 return this episode
    spf_sum: Array  # (N,) float32 unweighted SPF shaping this episode
    base_reward_sum: Array  # () float32 Σ over steps of R(base)
    drone_reward_sum: Array  # () float32 Σ over steps of the alive drones' mean R(drone)
    detections: Array  # () int32 target-steps sensed by at least one drone
    base_updates: Array  # () int32 target-steps the base learned a fresher detection
    relay_chains: Array  # () int32 those that arrived over >= 2 hops
    messages: Array  # () int32 messages delivered
    bytes: Array  # () float32 bytes delivered


def episode_counters(n: int) -> dict[str, Array]:
    """The :class:`SearchTrackState` episode counters of ``n`` drones, zeroed (what a reset sets)."""
    zero_i, zero_f = jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32)
    return {
        "reward_sum": jnp.zeros((n,), jnp.float32),
        "spf_sum": jnp.zeros((n,), jnp.float32),
        "base_reward_sum": zero_f,
        "drone_reward_sum": zero_f,
        "detections": zero_i,
        "base_updates": zero_i,
        "relay_chains": zero_i,
        "messages": zero_i,
        "bytes": zero_f,
    }
