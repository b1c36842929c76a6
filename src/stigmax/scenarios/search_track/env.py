"""``search-track-v0``: find and track moving targets, relay what is seen to a base (source: seeds/002).

Drones on a grid search for moving targets and must get what they see to a base control node at the
centre; they know only what they sensed or heard over short-range links. Each drone (and the base)
keeps five decaying maps that it merges with every node in communication range, and optionally a
stigmergic potential field (SPF) computed from them, after the document's Method section. Units are
cells; time is steps.

World
    A ``grid_size × grid_size`` grid (32 × 32, the document's). Positions are integer cells ``(x, y)``
    (x = column, y = row, row 0 at y = 0); maps are indexed ``[y, x]``. The base sits at cell
    ``(grid_size // 2, grid_size // 2)`` (for an even size the centre lies on a cell corner; we take
    the cell above-right of it) and never moves. There are no obstacles and no collisions: any number
    of drones and targets may share a cell (the document has neither).

Drones (the agents; ``num_agents`` slots, 4 by default, the document's largest swarm)
    Spawn uniformly (independently) among the cells within Chebyshev distance ``spawn_radius`` (2)
    of the base: they launch from the base, and the random start makes episodes differ. ``num_active_agents``
    (0 = all) slots are active; ``agent_loss`` loses that share of them at random steps, as in
    ``foraging-v0``. Dead or inactive drones do not move, sense, send or receive, are invisible to the
    ally sensors, observe zeros and earn nothing.

Actions (``Discrete(5)``, or ``Discrete(9)`` with ``diagonal_moves``)
    The document does not give its move set; DSSE, which it follows, moves one cell per step. 0 stay,
    1 east (+x), 2 west (−x), 3 north (+y), 4 south (−y); with ``diagonal_moves`` also 5 north-east,
    6 north-west, 7 south-east, 8 south-west. A move off the grid leaves the drone on the edge.

Targets (``num_targets`` = 3, the document's "red agents")
    The document only says they move; we use a lazy random walk: each step, independently, a target
    moves with probability ``target_move_prob`` (0.5: half the drones' speed, so they can be tracked)
    to one of its 4 neighbours chosen uniformly, clipped at the edges (a move off the grid is a stay).
    They spawn uniformly among the cells at Euclidean distance ≥ ``target_min_distance`` (0) from
    the base and ignore the drones.

Sensing (Euclidean distance between cell centres, ``d ≤ radius``)
    A drone senses targets within ``target_sensor_radius`` (3, "red sensor radius") and other alive
    drones within ``ally_sensor_radius`` (5, "blue sensor radius"). The base has no sensors.

Maps (per node; nodes are the N drones and the base, node N)
    Five ``(H, W)`` arrays, the document's list, in this channel order (:data:`CHANNELS`):

    ==  ====================  ===================================================================
    0   searched_targets      cells within the target sensor's disc, 1 when searched this step
    1   targets               cells where a target was detected, 1 when seen this step
    2   searched_allies       cells within the ally sensor's disc, 1 when searched this step
    3   allies                cells where another drone was detected, 1 when seen this step
    4   self_base             1 at the drone's own cell and at the base (recomputed every step)
    ==  ====================  ===================================================================

    Channels 0–3 decay back to their initial 0 every step, ``m ← m · exp(−1 / map_decay_tau)``
    (τ = 50 steps by default, the time constant of eq. 1), so a value is ``exp(−age / τ)``: recency is
    encoded, and the freshest knowledge is the largest value. Order within a step: the world moves,
    maps decay, drones sense (``m ← max(m, marks)``), then nodes communicate. Channel 4 is the node's
    own, never sent or merged; a drone also clears its own cell in channel 3 after merging (others saw
    it there, but it is not its own ally). The base keeps channels 0–3 too (its channel 4 is the base).

Communication (the core model, :mod:`stigmax.core.comms`)
    Every step every alive node broadcasts its channels 0–3 and its target timestamps (below). Links:
    :func:`~stigmax.core.comms.comm_graph` over the drones and the base with ``comm_radius`` (10);
    each directed message is lost with probability ``message_loss`` (:func:`drop_messages`, 0 = off)
    and delivered ``latency`` steps later (a :class:`~stigmax.core.comms.DelayLine` of ``max_latency``
    + 1 slots; 0 = off). A receiver merges by element-wise maximum (:func:`max_merge`); a delayed map
    is first decayed by ``exp(−latency / τ)`` so its values keep meaning ``exp(−age / τ)``. One
    exchange per step: information travels one hop per step, as in the document ("at the end of the
    communications step each pair should share their most up-to-date version"). Bandwidth:
    :attr:`SearchTrackEnv.message_size_bytes` = 4·H·W float32 maps + ``num_targets`` int32
    timestamps per message, counted by :func:`message_bytes` for the delivered messages.

Target timestamps and hops (what eq. 1 needs and the maps do not carry)
    Maps are anonymous, but eq. 1 needs each target's last detection time. Each node also keeps, per
    target, the time of the freshest detection it knows and the number of hops it travelled (0 for
    its own sensing), packed into one int32 (``time · 256 + 255 − hops``, hops capped at 255) so that
    the core ``max_merge`` keeps the freshest detection, fewer hops on ties. A sender adds one hop.
    Never detected: time −1.

Reward (eq. 1, τ = ``reward_tau`` = 50)
    ``R(node) = (1 / #targets) Σ_k exp(−(t − t_k) / τ)``, ``t_k`` the node's last known detection of
    target k (a never-detected target adds 0). The base's value ``R(base)`` is the document's reward
    and its evaluation metric ("only the reward at the control node"); each drone's own ``R(drone)``
    is its "additional reward ... based on the same metric". The training reward of drone i is
    ``base_reward_weight · R(base) + drone_reward_weight · R(drone i)`` (1 and 1) plus, in
    ``spf_mode = "obs_reward"``, the SPF shaping ``spf_reward_weight · (Φ_i(p_old) − Φ_i(p_new))``:
    the drop of the potential it observed (the SPF of the previous step) along the move it made, so
    moving downhill, to where it is needed, pays. ``info["reward_terms"]`` holds the unweighted
    ``base``, ``drone`` and ``spf`` terms, ``(N,)`` each.

SPF (stigmergic potential field; ``spf_mode`` static: "obs_reward", "obs" or "none")
    The document gives its idea, not its kernels: negative where another drone would help, positive
    where it would not; allies repel where sensors would overlap and attract within communication
    range. From drone i's merged maps ``S`` (ch 0), ``T`` (ch 1), ``A`` (ch 3)::

        Φ = tanh(w_s · S − K_t ⊛ T + K_a ⊛ A)
        K_t(d) = w_t · max(0, 1 − d / r_t)                          targets attract (a cone)
        K_a(d) = w_o · (1 − d / D)                       for d < D  allies repel (sensor overlap)
               = −w_c · max(0, 1 − |d − m| / h)     for D ≤ d ≤ R_c  ... and attract (a link well)

    with ``w_s = spf_searched_weight`` (0.5: recently searched cells need nobody),
    ``w_t = spf_target_weight`` (1), ``r_t = spf_target_radius`` (6 cells = twice the target
    sensor's reach), ``w_o = spf_overlap_weight`` (1), ``D = spf_overlap_radius`` (6: two target
    discs of radius 3 overlap), ``w_c = spf_link_weight`` (0.5), ``R_c = comm_radius``,
    ``m = (D + R_c) / 2``, ``h = (R_c − D) / 2``; ``d`` is the Euclidean cell offset and ``⊛`` a
    zero-padded 2-D correlation (the kernels are symmetric) over offsets up to ``spf_kernel_radius``
    (static, 10 cells; every kernel radius, ``comm_radius`` included, must fit in it). The tanh keeps
    Φ in (−1, 1). "obs_reward": Φ is an observation channel and shapes the reward; "obs": channel
    only; "none": neither (and it is not computed).

Observation (per drone, ``Box([−1, 1], (C · H · W,))``, float32)
    The channels above stacked as ``(C, H, W)`` and flattened in C order (channel-major, then rows y,
    then columns x): ``obs.reshape(N, *env.obs_shape_chw)`` gives the CNN input. ``C`` = 6 (the five
    maps, then Φ) with the SPF in the observation, 5 with ``spf_mode = "none"``. Maps lie in [0, 1].

Global state (per drone, for a centralized critic; ``env.state_shape_chw`` = ``(C + 7, H, W)``)
    Flattened like the observation: the drone's own observation (C channels), the base's maps 0–3 (4),
    the true cells of the alive drones (1) and of the targets (1), and ``t / max_steps`` as a constant
    channel (1, so a CNN knows how far the time limit is). Dead drones' rows are zero.

Episode
    Never ends for a task reason (tracking goes on): ``terminated`` only for lost drones,
    ``truncated`` after ``max_steps`` (500; the document gives none). ``info["metrics"]`` (episode so
    far, scalars): base_reward (mean per step of R(base), the evaluation reward), drone_reward (mean
    per step of the alive drones' mean R), spf_reward (mean over active drones of the summed shaping
    term, unweighted), cumulative_reward (mean return of the active drones), detections (target-steps
    in which at least one drone sensed the target, reset included), base_updates (target-steps in
    which the base learned a fresher detection), relay_chains (those of them that arrived over two or
    more hops, i.e. through at least one relaying drone: the document's chains), relay_fraction
    (relay_chains / base_updates), base_known_targets (share of targets the base has ever heard of),
    coverage (share of cells searched for targets at least once), messages (delivered messages) and
    bytes (their size), alive_agents, episode_length.

Cost: the maps are ``(N + 1) · 4 · H · W`` floats per env; the SPF is two FFT correlations per drone
with ``(2 · spf_kernel_radius + 1)²``-tap kernels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from stigmax.core import comms
from stigmax.core.env import EnvState, MultiAgentEnv, StepOut
from stigmax.core.params import param
from stigmax.core.registry import register
from stigmax.core.spaces import Box, Discrete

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
_TARGET_MOVES = MOVES[1:5]

# Packed detection stamps: time · 256 + (255 − hops), so max-merge keeps the freshest, fewest hops.
HOP_BASE = 256
HOP_CAP = HOP_BASE - 1
NEVER = -HOP_BASE  # time −1, hops 255
_EPS = 1e-6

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


# --------------------------------------------------------------------------- pure helpers
def pack_stamp(time: Array, hops: Array) -> Array:
    """Packs a detection time and its hop count into one max-mergeable int32."""
    hops = jnp.clip(hops, 0, HOP_CAP)
    return (jnp.asarray(time, jnp.int32) * HOP_BASE + (HOP_CAP - hops)).astype(jnp.int32)


def stamp_time(stamp: Array) -> Array:
    """The detection time of packed stamps (−1: never detected)."""
    return jnp.floor_divide(stamp, HOP_BASE)


def stamp_hops(stamp: Array) -> Array:
    """The hop count of packed stamps (0: the node's own detection)."""
    return HOP_CAP - jnp.mod(stamp, HOP_BASE)


def forwarded(stamp: Array) -> Array:
    """What a sender puts on the air: the same stamps one hop further (never-detected ones as is)."""
    return jnp.where(stamp_hops(stamp) < HOP_CAP, stamp - 1, stamp)


def eq1_reward(stamps: Array, time: Array, tau: Array | float) -> Array:
    """Eq. 1: mean over targets of ``exp(−(t − t_k) / τ)``, 0 for never-detected targets.

    Args:
        stamps: ``(..., T)`` packed stamps.
        time: current step.
        tau: time constant, steps.

    Returns:
        ``(...)`` float32.
    """
    t_k = stamp_time(stamps)
    age = (jnp.asarray(time, jnp.float32) - t_k.astype(jnp.float32)) / tau
    return jnp.mean(jnp.where(t_k >= 0, jnp.exp(-age), 0.0), axis=-1).astype(jnp.float32)


def cell_grid(h: int, w: int) -> tuple[Array, Array]:
    """``(ys (H, 1), xs (1, W))`` float32 cell coordinates."""
    ys = jnp.arange(h, dtype=jnp.float32)[:, None]
    xs = jnp.arange(w, dtype=jnp.float32)[None, :]
    return ys, xs


def discs(pos: Array, radius: Array | float, h: int, w: int) -> Array:
    """``(P, H, W)`` bool: cells within Euclidean ``radius`` of each of the ``P`` cells ``pos``."""
    ys, xs = cell_grid(h, w)
    p = pos.astype(jnp.float32)
    d2 = (xs[None] - p[:, 0, None, None]) ** 2 + (ys[None] - p[:, 1, None, None]) ** 2
    return d2 <= jnp.asarray(radius, jnp.float32) ** 2


def one_hot_cells(pos: Array, h: int, w: int) -> Array:
    """``(P, H, W)`` bool: the cell of each position."""
    ys = jnp.arange(h)[None, :, None]
    xs = jnp.arange(w)[None, None, :]
    return (ys == pos[:, 1, None, None]) & (xs == pos[:, 0, None, None])


def pair_within(a: Array, b: Array, radius: Array | float) -> Array:
    """``(A, B)`` bool: Euclidean cell distance ``<= radius``."""
    a, b = a.astype(jnp.float32), b.astype(jnp.float32)
    d2 = (a[:, 0, None] - b[None, :, 0]) ** 2 + (a[:, 1, None] - b[None, :, 1]) ** 2
    return d2 <= jnp.asarray(radius, jnp.float32) ** 2


def spf_kernels(params: SearchTrackParams, radius: int) -> Array:
    """The SPF kernels ``(2, K, K)``, K = 2·radius + 1: the target cone ``K_t`` and the ally kernel
    ``K_a`` (repulsive peak inside ``D``, attractive ring between ``D`` and ``comm_radius``)."""
    off = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    d = jnp.sqrt(off[:, None] ** 2 + off[None, :] ** 2)
    k_t = params.spf_target_weight * jnp.maximum(0.0, 1.0 - d / params.spf_target_radius)
    big_d, r_c = params.spf_overlap_radius, params.comm_radius
    mid = 0.5 * (big_d + r_c)
    half = jnp.maximum(0.5 * (r_c - big_d), _EPS)
    repel = jnp.where(d < big_d, params.spf_overlap_weight * (1.0 - d / big_d), 0.0)
    ring = (d >= big_d) & (d <= r_c)
    well = jnp.where(
        ring, -params.spf_link_weight * jnp.maximum(0.0, 1.0 - jnp.abs(d - mid) / half), 0.0
    )
    return jnp.stack([k_t, repel + well]).astype(jnp.float32)


def spf_field(maps: Array, params: SearchTrackParams, radius: int) -> Array:
    """Φ ``(N, H, W)`` of drones' merged maps ``(N, 4, H, W)`` (see the module docstring).

    The two correlations go through the FFT on a grid padded to ``H + 2·radius`` (so the circular
    convolution equals the zero-padded linear one; the kernels are symmetric, so convolution equals
    correlation). On a CPU that is ~45× faster than ``lax.conv`` with 21 × 21 depthwise kernels
    (4.6 ms against 205 ms for 64 drones on 32 × 32, float32 error ~1e-6), which made the SPF 90 %
    of an env step. The kernels' transforms do not depend on the drone, so under ``vmap`` over
    envs with shared params they are computed once.
    """
    h, w = maps.shape[-2:]
    size = (h + 2 * radius, w + 2 * radius)
    kf = jnp.fft.rfft2(spf_kernels(params, radius), s=size)  # (2, Ph, Pw // 2 + 1)
    x = jnp.stack([maps[:, TARGETS], maps[:, ALLIES]], axis=1)  # (N, 2, H, W)
    y = jnp.fft.irfft2(jnp.fft.rfft2(x, s=size) * kf, s=size)[
        ..., radius : radius + h, radius : radius + w
    ]
    phi = params.spf_searched_weight * maps[:, SEARCHED_TARGETS] - y[:, 0] + y[:, 1]
    return jnp.tanh(phi).astype(jnp.float32)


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


def sample_cells(key: Array, mask: Array, num: int) -> Array:
    """``num`` cells ``(num, 2)`` int32 ``(x, y)`` drawn uniformly (with replacement) where ``mask``."""
    w = mask.shape[1]
    logits = jnp.where(mask.reshape(-1), 0.0, -jnp.inf)
    flat = jax.random.categorical(key, logits, shape=(num,))
    return jnp.stack([flat % w, flat // w], axis=-1).astype(jnp.int32)


# --------------------------------------------------------------------------- the scenario
class SearchTrackEnv(MultiAgentEnv[SearchTrackState, SearchTrackParams]):
    """Search, track and relay with decaying merged maps; see the module docstring."""

    default_metric = "base_reward"

    env_id = "search-track-v0"

    def __init__(self, **overrides: Any):
        self._configure(SearchTrackConfig, SearchTrackParams, overrides)
        c = self.config
        g = c.grid_size
        self.use_spf = c.spf_mode != "none"
        self.num_channels = 6 if self.use_spf else 5
        self.channels = CHANNELS[: self.num_channels]
        self.obs_shape_chw = (self.num_channels, g, g)
        self.obs_dim = self.num_channels * g * g
        self.state_shape_chw = (self.num_channels + len(STATE_EXTRA), g, g)
        self.state_dim = int(np.prod(self.state_shape_chw))
        self.base = np.array([g // 2, g // 2], np.int32)
        self.num_moves = 9 if c.diagonal_moves else 5
        # One message: channels 0–3 as float32 plus one int32 stamp per target.
        self.message_size_bytes = 4 * NUM_SHARED * g * g + 4 * c.num_targets

    @property
    def num_agents(self) -> int:
        return self.config.num_agents

    def check_params(self, params: SearchTrackParams) -> None:
        c = self.config

        def fail(msg: str) -> None:
            raise ValueError(f"{self.env_id}: {msg}")

        def known(v: Any) -> bool:
            return isinstance(v, (int, float))

        if known(params.num_active_agents) and params.num_active_agents > c.num_agents:
            fail(
                f"'num_active_agents' = {params.num_active_agents} is out of range; allowed: "
                f"0 <= num_active_agents <= num_agents ({c.num_agents})"
            )
        if known(params.latency) and params.latency > c.max_latency:
            fail(
                f"'latency' = {params.latency} exceeds 'max_latency' = {c.max_latency} "
                "(the delay buffer's size); raise max_latency"
            )
        if known(params.target_min_distance):
            g = c.grid_size
            far = math.hypot(g // 2, g // 2)  # the corner (0, 0) is the farthest cell
            if params.target_min_distance > far:
                fail(
                    f"'target_min_distance' = {params.target_min_distance} leaves no cell for "
                    f"targets; the farthest cell is {far:.2f} from the base"
                )
        if c.spf_mode != "none":
            for name in ("spf_target_radius", "spf_overlap_radius", "comm_radius"):
                value = getattr(params, name)
                if known(value) and value > c.spf_kernel_radius:
                    fail(
                        f"'{name}' = {value} exceeds 'spf_kernel_radius' = {c.spf_kernel_radius}: "
                        "the SPF kernel would be cut off; raise spf_kernel_radius"
                    )

    # ------------------------------------------------------------------ spaces
    def observation_space(self, params: SearchTrackParams | None = None) -> Box:
        """Maps in [0, 1], Φ in (−1, 1): flattened ``(C, H, W)``, see :attr:`obs_shape_chw`."""
        return Box(low=-1.0, high=1.0, shape=(self.obs_dim,))

    def observation_prefixes(self) -> tuple[int, ...]:
        """With the SPF in the observation, its first 5·H·W features (the five maps, channel-major)
        are exactly the ``spf_mode = "none"`` observation, so a policy trained without the SPF plays
        in an env that computes it, and every SPF mode is evaluated on the same episodes."""
        g = self.config.grid_size
        return (self.obs_dim, 5 * g * g) if self.use_spf else (self.obs_dim,)

    def action_space(self, params: SearchTrackParams | None = None) -> Discrete:
        return Discrete(self.num_moves)

    # ------------------------------------------------------------------ knowledge
    def _knowledge_step(
        self,
        key: Array,
        state: SearchTrackState,
        pos: Array,
        alive: Array,
        targets: Array,
        time: Array,
        params: SearchTrackParams,
    ) -> tuple[dict[str, Any], dict[str, Array]]:
        """Decay, sensing and one communication round at step ``time``.

        Returns the updated knowledge fields and per-step statistics.
        """
        c = self.config
        n, g = c.num_agents, c.grid_size
        decay = jnp.exp(-1.0 / params.map_decay_tau)
        maps = state.maps * decay

        # Sensing: alive drones mark the discs they searched and what they saw in them.
        disc_t = discs(pos, params.target_sensor_radius, g, g) & alive[:, None, None]
        disc_a = discs(pos, params.ally_sensor_radius, g, g) & alive[:, None, None]
        seen_t = pair_within(pos, targets, params.target_sensor_radius) & alive[:, None]  # (N, T)
        seen_a = (
            pair_within(pos, pos, params.ally_sensor_radius)
            & alive[:, None]
            & alive[None, :]
            & ~jnp.eye(n, dtype=bool)
        )  # (N, N)
        t_cells = one_hot_cells(targets, g, g)  # (T, H, W)
        a_cells = one_hot_cells(pos, g, g)  # (N, H, W)
        mark_t = jnp.any(seen_t[:, :, None, None] & t_cells[None], axis=1)
        mark_a = jnp.any(seen_a[:, :, None, None] & a_cells[None], axis=1)
        marks = jnp.stack([disc_t, mark_t, disc_a, mark_a], axis=1).astype(jnp.float32)
        marks = jnp.concatenate([marks, jnp.zeros((1, NUM_SHARED, g, g), jnp.float32)])
        maps = jnp.maximum(maps, marks)
        own = jnp.where(seen_t, pack_stamp(time, 0), NEVER)
        stamps = jnp.maximum(state.stamps, jnp.concatenate([own, jnp.full_like(own[:1], NEVER)]))

        # Communication among the drones and the base (node n), through the core model.
        nodes = jnp.concatenate([pos, jnp.asarray(self.base)[None]]).astype(jnp.float32)
        node_alive = jnp.concatenate([alive, jnp.ones((1,), bool)])
        adj = comms.comm_graph(nodes, node_alive, params.comm_radius)
        sent = comms.drop_messages(key, adj, params.message_loss)
        line_maps = comms.delay_push(state.line_maps, maps, sent)
        line_stamps = comms.delay_push(state.line_stamps, forwarded(stamps), sent)
        heard_maps, received = comms.delay_read(line_maps, params.latency)
        heard_stamps, _ = comms.delay_read(line_stamps, params.latency)
        # Delayed maps have aged since they were sent.
        age = jnp.clip(params.latency, 0, c.max_latency).astype(jnp.float32)
        heard_maps = heard_maps * jnp.exp(-age / params.map_decay_tau)
        maps = comms.max_merge(maps, received, heard_maps)
        new_stamps = comms.max_merge(stamps, received, heard_stamps)
        # A drone is not its own ally: clear its own cell, where others saw it.
        own_cell = jnp.concatenate([a_cells, jnp.zeros((1, g, g), bool)])
        maps = maps.at[:, ALLIES].set(jnp.where(own_cell, 0.0, maps[:, ALLIES]))

        base_old, base_new = state.stamps[n], new_stamps[n]
        # A fresher detection time; the same time over fewer hops is not a new detection.
        updated = stamp_time(base_new) > stamp_time(base_old)
        _, total_bytes = comms.message_bytes(received, float(self.message_size_bytes))
        knowledge = {
            "maps": maps,
            "stamps": new_stamps,
            "line_maps": line_maps,
            "line_stamps": line_stamps,
            "visited": state.visited | jnp.any(disc_t, axis=0),
        }
        stats = {
            "detections": jnp.sum(jnp.any(seen_t, axis=0)).astype(jnp.int32),
            "base_updates": jnp.sum(updated).astype(jnp.int32),
            "relay_chains": jnp.sum(updated & (stamp_hops(base_new) >= 2)).astype(jnp.int32),
            "messages": jnp.sum(received).astype(jnp.int32),
            "bytes": total_bytes,
        }
        return knowledge, stats

    def _spf(self, maps: Array, params: SearchTrackParams) -> Array:
        c = self.config
        if not self.use_spf:
            return jnp.zeros((c.num_agents, c.grid_size, c.grid_size), jnp.float32)
        return spf_field(maps[: c.num_agents], params, c.spf_kernel_radius)

    def _observe(self, state: SearchTrackState) -> Array:
        """``(N, C, H, W)`` observation channels (unflattened, unmasked)."""
        c = self.config
        n, g = c.num_agents, c.grid_size
        self_base = one_hot_cells(state.pos, g, g) | one_hot_cells(
            jnp.asarray(self.base)[None], g, g
        )
        chans = [state.maps[:n], self_base[:, None].astype(jnp.float32)]
        if self.use_spf:
            chans.append(state.spf[:, None])
        return jnp.concatenate(chans, axis=1).astype(jnp.float32)

    # ------------------------------------------------------------------ reset
    def reset_env(self, key: Array, params: SearchTrackParams) -> tuple[Array, SearchTrackState]:
        c = self.config
        n, g, t = c.num_agents, c.grid_size, c.num_targets
        k_pos, k_tgt, k_loss, k_fail, k_comm = jax.random.split(key, 5)
        ys, xs = cell_grid(g, g)
        bx, by = float(self.base[0]), float(self.base[1])
        cheb = jnp.maximum(jnp.abs(xs - bx), jnp.abs(ys - by))
        pos = sample_cells(k_pos, cheb <= params.spawn_radius, n)
        far = (xs - bx) ** 2 + (ys - by) ** 2 >= jnp.asarray(params.target_min_distance) ** 2
        targets = sample_cells(k_tgt, far, t)

        n_active = jnp.where(params.num_active_agents > 0, params.num_active_agents, n)
        active = jnp.arange(n) < n_active
        score = jnp.where(active, jax.random.uniform(k_loss, (n,)), 2.0)
        rank = jnp.argsort(jnp.argsort(score))
        n_lost = jnp.round(params.agent_loss * n_active).astype(jnp.int32)
        when = jax.random.randint(k_fail, (n,), 1, jnp.maximum(params.max_steps, 2))
        fail_time = jnp.where(rank < n_lost, when, jnp.iinfo(jnp.int32).max).astype(jnp.int32)

        state = SearchTrackState(
            time=jnp.zeros((), jnp.int32),
            alive=active,
            pos=pos,
            heading=jnp.zeros((n,), jnp.float32),
            active=active,
            fail_time=fail_time,
            targets=targets,
            maps=jnp.zeros((n + 1, NUM_SHARED, g, g), jnp.float32),
            stamps=jnp.full((n + 1, t), NEVER, jnp.int32),
            spf=jnp.zeros((n, g, g), jnp.float32),
            line_maps=comms.delay_init(n + 1, (NUM_SHARED, g, g), c.max_latency),
            line_stamps=comms.delay_init(n + 1, (t,), c.max_latency, jnp.int32),
            visited=jnp.zeros((g, g), bool),
            **episode_counters(n),
        )
        knowledge, stats = self._knowledge_step(
            k_comm, state, pos, active, targets, state.time, params
        )
        state = state.replace(**knowledge, **stats)
        state = state.replace(spf=self._spf(state.maps, params))
        return self._observe(state).reshape(n, -1), state

    # ------------------------------------------------------------------ step
    def step_env(
        self, key: Array, state: SearchTrackState, actions: Array, params: SearchTrackParams
    ) -> StepOut:
        c = self.config
        n, g, t = c.num_agents, c.grid_size, c.num_targets
        k_move, k_dir, k_comm = jax.random.split(key, 3)
        alive = state.alive

        # Drones move one cell (dead ones stay); targets random-walk.
        act = jnp.clip(jnp.asarray(actions, jnp.int32).reshape(n), 0, self.num_moves - 1)
        step = jnp.asarray(MOVES)[act] * alive[:, None]
        pos = jnp.clip(state.pos + step, 0, g - 1)
        moved = jnp.any(step != 0, axis=1)
        heading = jnp.where(
            moved, jnp.arctan2(step[:, 1], step[:, 0]).astype(jnp.float32), state.heading
        )
        go = jax.random.uniform(k_move, (t,)) < params.target_move_prob
        dirs = jnp.asarray(_TARGET_MOVES)[jax.random.randint(k_dir, (t,), 0, 4)]
        targets = jnp.clip(state.targets + dirs * go[:, None], 0, g - 1)

        time = state.time + 1
        now_alive = alive & (time < state.fail_time)
        knowledge, stats = self._knowledge_step(
            k_comm, state, pos, now_alive, targets, time, params
        )
        maps = knowledge["maps"]
        spf = self._spf(maps, params)

        # Rewards: eq. 1 at the base and on each drone's own knowledge, plus SPF shaping.
        stamps = knowledge["stamps"]
        r_base = eq1_reward(stamps[n], time, params.reward_tau)
        r_drone = eq1_reward(stamps[:n], time, params.reward_tau)
        if c.spf_mode == "obs_reward":
            idx = jnp.arange(n)
            phi = state.spf  # the field the drone observed when it chose its move
            shaping = phi[idx, state.pos[:, 1], state.pos[:, 0]] - phi[idx, pos[:, 1], pos[:, 0]]
            shaping = jnp.where(alive, shaping, 0.0)
            spf_weight = params.spf_reward_weight
        else:
            shaping = jnp.zeros((n,), jnp.float32)
            spf_weight = 0.0
        reward = (
            params.base_reward_weight * r_base
            + params.drone_reward_weight * r_drone
            + spf_weight * shaping
        )
        reward = jnp.where(alive, reward, 0.0).astype(jnp.float32)
        terms = {
            "base": jnp.where(alive, r_base, 0.0).astype(jnp.float32),
            "drone": jnp.where(alive, r_drone, 0.0).astype(jnp.float32),
            "spf": shaping.astype(jnp.float32),
        }

        alive_f = alive.astype(jnp.float32)
        drone_mean = jnp.sum(r_drone * alive_f) / jnp.maximum(jnp.sum(alive_f), 1.0)
        new_state = state.replace(
            time=time,
            alive=now_alive,
            pos=pos,
            heading=heading,
            targets=targets,
            spf=spf,
            **knowledge,
            reward_sum=state.reward_sum + reward,
            spf_sum=state.spf_sum + shaping,
            base_reward_sum=state.base_reward_sum + r_base,
            drone_reward_sum=state.drone_reward_sum + drone_mean,
            detections=state.detections + stats["detections"],
            base_updates=state.base_updates + stats["base_updates"],
            relay_chains=state.relay_chains + stats["relay_chains"],
            messages=state.messages + stats["messages"],
            bytes=state.bytes + stats["bytes"],
        )
        obs = self._observe(new_state).reshape(n, -1)
        terminated = ~now_alive
        truncated = jnp.full((n,), time >= params.max_steps)
        info = {"metrics": self._metrics(new_state), "reward_terms": terms}
        return obs, new_state, reward, terminated, truncated, info

    # ------------------------------------------------------------------ metrics
    def _metrics(self, state: SearchTrackState) -> dict[str, Array]:
        steps = jnp.maximum(state.time, 1).astype(jnp.float32)
        active = state.active.astype(jnp.float32)
        n_active = jnp.maximum(jnp.sum(active), 1.0)
        f32 = jnp.float32
        base_known = jnp.mean((stamp_time(state.stamps[-1]) >= 0).astype(f32))
        return {
            "base_reward": state.base_reward_sum / steps,
            "drone_reward": state.drone_reward_sum / steps,
            "spf_reward": jnp.sum(state.spf_sum * active) / n_active,
            "cumulative_reward": jnp.sum(state.reward_sum * active) / n_active,
            "detections": state.detections.astype(f32),
            "base_updates": state.base_updates.astype(f32),
            "relay_chains": state.relay_chains.astype(f32),
            "relay_fraction": state.relay_chains / jnp.maximum(state.base_updates, 1).astype(f32),
            "base_known_targets": base_known,
            "coverage": jnp.mean(state.visited.astype(f32)),
            "messages": state.messages.astype(f32),
            "bytes": state.bytes.astype(f32),
            "alive_agents": jnp.sum(state.alive).astype(f32),
            "episode_length": state.time.astype(f32),
        }

    # ------------------------------------------------------------------ critic input
    def global_state(
        self, state: SearchTrackState, params: SearchTrackParams | None = None
    ) -> Array:
        """Per drone, flattened ``state_shape_chw`` = ``(C + 7, H, W)``: its own observation (C), the
        base's maps 0–3 (4), the true alive-drone cells (1), the true target cells (1) and
        ``t / max_steps`` (1). Dead drones' rows are zero (MAPPO death masking)."""
        params = self._params(params)
        c = self.config
        n, g = c.num_agents, c.grid_size
        own = self._observe(state)  # (N, C, H, W)
        drones = jnp.any(one_hot_cells(state.pos, g, g) & state.alive[:, None, None], axis=0)
        targets = jnp.any(one_hot_cells(state.targets, g, g), axis=0)
        frac = state.time.astype(jnp.float32) / jnp.maximum(params.max_steps, 1)
        shared = jnp.concatenate(
            [
                state.maps[n],
                drones[None].astype(jnp.float32),
                targets[None].astype(jnp.float32),
                jnp.full((1, g, g), frac, jnp.float32),
            ]
        )
        gs = jnp.concatenate([own, jnp.broadcast_to(shared, (n, *shared.shape))], axis=1)
        gs = gs.reshape(n, -1)
        return jnp.where(state.alive[:, None], gs, 0.0).astype(jnp.float32)

    # ------------------------------------------------------------------ rendering
    def render_scene(self, state: SearchTrackState, params: SearchTrackParams | None = None) -> Any:
        """Drones as agents (orange while they sense a target), targets as items, the base as the
        nest, radio links (every alive pair of nodes within ``comm_radius``) as lines, so a relay
        chain shows as a path of links from a target's neighbourhood to the base; the field shows
        the base's knowledge: searched cells (green) and targets (magenta)."""
        from stigmax.core.scene import Scene

        s = jax.device_get(state)
        p = self._params(params)
        g = self.config.grid_size
        metrics = {k: float(v) for k, v in jax.device_get(self._metrics(state)).items()}
        pos = np.asarray(s.pos, np.float64) + 0.5
        targets = np.asarray(s.targets, np.float64) + 0.5
        alive = np.asarray(s.alive)
        d2 = ((pos[:, None] - targets[None]) ** 2).sum(-1)
        sensing = np.any(d2 <= float(p.target_sensor_radius) ** 2, axis=1) & alive
        base_maps = np.asarray(s.maps)[-1]
        # The env's own link rule (core.comms.comm_graph), on cell centres.
        nodes = np.concatenate([pos, np.asarray(self.base, np.float64)[None] + 0.5])
        up = np.concatenate([alive, [True]])
        adj = comms.comm_graph(jnp.asarray(nodes, jnp.float32), jnp.asarray(up), p.comm_radius)
        i, j = np.nonzero(np.triu(np.asarray(adj), k=1))
        links = np.concatenate([nodes[i], nodes[j]], axis=1)  # (L, 4)
        return Scene(
            width=float(g),
            height=float(g),
            agent_pos=pos,
            agent_heading=np.asarray(s.heading),
            agent_radius=0.4,
            agent_alive=alive,
            agent_load=sensing,
            field=base_maps[[SEARCHED_TARGETS, TARGETS]],
            links=links,
            nest=(float(self.base[0]) + 0.5, float(self.base[1]) + 0.5, 0.6),
            items=targets,
            title=f"{self.env_id}  t={int(s.time)}",
            lines=[
                f"base reward {metrics['base_reward']:.2f}  relays {metrics['relay_chains']:.0f}",
                f"coverage {metrics['coverage']:.2f}  alive {metrics['alive_agents']:.0f}",
            ],
        )


def _make(**overrides: Any) -> SearchTrackEnv:
    return SearchTrackEnv(**overrides)


register(
    "search-track-v0",
    _make,
    "Search and track moving targets with merged decaying maps and an SPF (seeds/002).",
)

__all__ = [
    "CHANNELS",
    "MOVES",
    "REWARD_TERMS",
    "SPF_MODES",
    "STATE_EXTRA",
    "SearchTrackConfig",
    "SearchTrackEnv",
    "SearchTrackParams",
    "SearchTrackState",
    "eq1_reward",
    "pack_stamp",
    "spf_field",
    "spf_kernels",
    "stamp_hops",
    "stamp_time",
]
