"""``boxes-v0``: modular dynamic foraging with small, big and moving boxes (source: seeds/001).

E-puck-like differential-drive robots search a walled arena for boxes that emit light, grip them
and carry them to a nest. A small box needs one robot; a big one needs two gripping together. Boxes
may move unpredictably until gripped. The env holds the physical rules (gripping on contact, the
anchored wait at a big box, release at the nest); which behaviour drives a robot when is the
controller's business: the document's finite-state machine with PPO, PSO or scripted modules
(:mod:`stigmax.scenarios.boxes.baselines`) or an end-to-end policy.

World (defaults are the document's where it gives them)
    A walled ``arena_size`` square (3 × 3 m), a nest disc of ``nest_radius`` 0.2 m at
    (``nest_x``, ``nest_y``), ``num_boxes`` of the ``max_boxes`` slots in play (10), the first
    ``num_big_boxes`` of them big; with ``min_boxes`` > 0 each episode draws its count in
    [``min_boxes``, ``num_boxes``] (a module trained on a full arena only never meets the sparse
    one that the end of every foraging run leaves). Robots (``robot_radius`` 0.037 m, the e-puck's) start within
    ``spawn_radius`` of the nest; boxes at least ``box_min_nest_distance`` from it. With
    ``moving_boxes`` a free box drives at ``box_speed`` with a heading that diffuses
    (``box_turn_std`` rad/√s) and reflects off the walls; a gripped box stops moving. With
    ``respawn`` a delivered box reappears at a random place, so the episode runs to ``max_steps``.
    The control step ``dt`` is 32 ms: the document does not state it, but every time in its
    table 2 is a multiple of 32 ms, the Webots e-puck world's basic time step.

Actions (per robot, ``Box(2)`` in [-1, 1]): left and right wheel speed as a fraction of ``v_max``.
    ``v = clip((l + r)/2 · v_max, 0, v_max)`` (the document's V ∈ [0, 0.25] m/s: no reverse) and
    ``ω = clip((r − l) · v_max / wheel_base, ±omega_max)`` (W ∈ [−3.14, 3.14] rad/s).

Light model (the e-puck's eight light sensors LS0–LS7, at :data:`LIGHT_ANGLES` around the body)
    Sensor ``i`` of a robot at ``x`` with heading ``h`` reads, normalized to [0, 1] (raw 0–4095)::

        LS_i = min(1, Σ_b e_b · I_b · max(0, cos(φ_ib)) / (1 + (g_b / light_falloff)²))

    over box slots ``b``: ``e_b`` is 1 while the box emits (free, or big and waiting for its second
    gripper; a full or delivered box is dark, as the document's gripped boxes turn red), ``I_b`` the
    intensity (``small_intensity`` or ``big_intensity``), ``φ_ib`` the angle between the sensor's
    direction ``h + LIGHT_ANGLES[i]`` and the direction from ``x`` to the box, and ``g_b`` the gap
    between the robot's body and the box's. Facing a box at contact, the front pair reads cos(0.3) =
    0.955; they pass the document's FindThreshold 0.85 within about 0.1 m of it. Occlusion is not
    modelled. ``light_noise`` adds N(0, σ²) to the readings, which are then clipped to [0, 1].

Proximity (the e-puck's eight IR sensors at the same angles)
    ``1 − d / prox_range`` to the nearest wall, other robot or solid box along each direction
    (the robot's own gripped box excluded), plus N(0, ``prox_noise``²).

Mechanics
    * Gripping (``task`` "forage"): a robot that grips nothing, whose body gap to an emitting box is
      at most ``grip_distance`` with the box within ``grip_angle`` of its heading, grips it (lowest
      robot index first when several reach one box in the same step). A small box is carried in
      front of its robot. The first gripper of a big box is anchored (it can turn, not drive): the
      document's Waiting. When a second robot grips it, both drive freely and the box sits at their
      midpoint; if the gap between their bodies exceeds ``carry_max_gap`` the box drops (counted in
      ``drops``) and both are free.
    * Release: a small box whose carrier's centre, or a big box whose midpoint, is within
      ``nest_radius`` of the nest centre is delivered and its carriers freed.
    * Robots push each other apart and are pushed out of boxes other than their own; boxes do not
      collide with each other.

Tasks (static ``task``; the observation is the same in all three, so modules trained on a sub-task
act in the whole one)
    * ``forage``: the whole task. Ends (terminated) when every box in play is home, unless
      ``respawn``. Reward per robot: the search reward while it grips nothing, the transport reward
      while it carries, 0 while it waits, plus ``delivery_reward`` to each carrier on delivery.
    * ``search``: the searching module's sub-task: robots start anywhere, nothing is gripped, the
      reward is eq. 1–2.
    * ``transport``: the transporting module's sub-task: every robot starts gripping a box at a
      random place, the first ``2 · min(num_big_boxes, N // 2)`` robots in pairs on big boxes, the
      rest alone on small ones. A delivered box reappears, gripped by the same robots, at a new
      random place. The reward is eq. 3–7.

Rewards (the document's eq. 1–7; distances in metres)
    * search (eq. 1–2): ``((LS0 − LS0') + (LS7 − LS7'))/2 + find_reward · [LS0 > FT or LS7 > FT]``
      on noise-free readings, ``'`` the previous step, FT = ``find_threshold``.
    * transport (eq. 3–7): ``(d' − d) + r_nest + cos(α)/1000 + dis_reward`` with ``d`` the robot's
      distance to the nest, ``α`` the nest's bearing from its heading, ``r_nest`` = ``nest_reward``
      (0.1) inside the nest alone, ``nest_reward_pair`` (0.15) inside it with a partner on a big
      box, and, with a partner, eq. 5's ``dis_reward`` on the gap ``g`` between the two bodies:
      ``pair_reward`` (0.01) for ``pair_gap_lo ≤ g ≤ pair_gap_hi`` (0.035–0.1 m),
      −``pair_close_penalty`` (0.001) below, ``−g · pair_far_scale`` (g/100) above. The document
      measures ``d_robots`` in Webots between two robot frames; with e-puck bodies 0.074 m wide
      the centre distance can never be 0.035, so we read it as the gap between the bodies.

Observation (per robot, 31 float32 features, :data:`OBS_FEATURES`): the eight light readings, the
eight proximity readings, the nest's distance / ``arena_size`` and bearing (sin, cos, relative to
the heading), position / ``arena_size`` and heading (sin, cos) from GPS and compass (the PSO
searcher needs them), whether it grips a box, whether that box is big, whether its big box has a
partner, the partner's gap / ``carry_max_gap`` and bearing, and the last step's v / v_max and
ω / omega_max.

Metrics (``info["metrics"]``, episode so far)
    ``items_delivered`` N, ``all_delivered``, ``completion_time`` ΔT (s: the last delivery when
    every box is home, else the time elapsed), ``path_length`` P_N (mean distance driven per robot
    up to then, m), ``efficiency`` E = N / (ΔT · P_N) (the document's eq. 10), ``grips``, ``drops``,
    ``collisions`` (new robot–robot contacts), ``found_rate`` (share of robot-steps in which a
    robot that grips nothing has a front reading above FindThreshold), and per delivered item ``k`` (in order of delivery, without
    ``respawn``) ``time_item_kk`` (s) and ``path_item_kk`` (P at that moment, m), NaN when fewer
    items were delivered: the document's table 2.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from stigmax.core import kinematics
from stigmax.core.collisions import resolve_agent_collisions
from stigmax.core.env import EnvState, MultiAgentEnv, StepOut
from stigmax.core.params import param
from stigmax.core.registry import register
from stigmax.core.sensors import add_noise, raycast_agents, raycast_discs, raycast_walls
from stigmax.core.spaces import Box

Array = jax.Array

LIGHT_ANGLES = np.array([-0.30, -0.80, -1.57, -2.64, 2.64, 1.57, 0.80, 0.30], np.float32)
"""Sensor directions relative to the heading (rad, counter-clockwise): the e-puck's ps0–ps7;
0 (front-right) and 7 (front-left) are the pair the document's eq. 1–2 read."""

OBS_FEATURES: tuple[str, ...] = (
    *(f"light_{i}" for i in range(8)),
    *(f"prox_{i}" for i in range(8)),
    "nest_distance",
    "nest_sin",
    "nest_cos",
    "pos_x",
    "pos_y",
    "heading_sin",
    "heading_cos",
    "attached",
    "big",
    "partner",
    "partner_gap",
    "partner_sin",
    "partner_cos",
    "lin_speed",
    "ang_speed",
)
OBS = {name: i for i, name in enumerate(OBS_FEATURES)}
NUM_OBS = len(OBS_FEATURES)
NUM_GLOBAL = NUM_OBS + 8

# Box status codes.
FREE, HELD, DELIVERED, UNUSED = 0, 1, 2, 3
TASKS = ("forage", "search", "transport")
_FAR = 1e6


@dataclass(frozen=True)
class BoxesConfig:
    """Static settings: they fix array shapes or compiled structure."""

    num_agents: int = param(8, lo=1, hi=256, doc="Robots (the document's swarm: 8 e-pucks).")
    max_boxes: int = param(10, lo=1, hi=64, doc="Box slots.")
    task: str = param("forage", choices=TASKS, doc="Whole task or one module's sub-task.")
    arena_size: float = param(3.0, lo=0.5, hi=50.0, doc="Side of the square arena, m.")


@struct.dataclass
class BoxesParams:
    """Traced constants: ``vmap`` over them for sweeps with one compile."""

    max_steps: int = param(15_000, lo=1, hi=10_000_000, doc="Steps before truncation (480 s).")
    dt: float = param(0.032, lo=1e-4, hi=1.0, doc="Control step, s.")
    num_boxes: int = param(10, lo=0, hi=64, doc="Boxes in play (<= max_boxes).")
    num_big_boxes: int = param(2, lo=0, hi=64, doc="Of those, big ones (two grippers).")
    min_boxes: int = param(
        0, lo=0, hi=64, doc="> 0: each episode draws its box count in [min_boxes, num_boxes]."
    )
    moving_boxes: bool = param(False, doc="Free boxes wander until gripped.")
    box_speed: float = param(0.05, lo=0.0, hi=1.0, doc="Speed of a wandering box, m/s.")
    box_turn_std: float = param(2.0, lo=0.0, hi=50.0, doc="Heading diffusion of a box, rad/√s.")
    respawn: bool = param(False, doc="A delivered box reappears at a random place.")
    v_max: float = param(0.25, lo=0.0, hi=5.0, doc="Top linear (and wheel) speed, m/s.")
    omega_max: float = param(3.14, lo=0.0, hi=50.0, doc="Top angular speed, rad/s.")
    wheel_base: float = param(0.053, lo=0.01, hi=1.0, doc="Distance between the wheels, m.")
    robot_radius: float = param(0.037, lo=0.005, hi=0.5, doc="Body radius, m.")
    small_box_radius: float = param(0.04, lo=0.005, hi=0.5, doc="Small box (as a disc), m.")
    big_box_radius: float = param(0.08, lo=0.005, hi=0.5, doc="Big box (as a disc), m.")
    small_intensity: float = param(1.0, lo=0.0, hi=100.0, doc="Light of a small box.")
    big_intensity: float = param(1.0, lo=0.0, hi=100.0, doc="Light of a big box.")
    light_falloff: float = param(0.3, lo=1e-3, hi=50.0, doc="Gap at which light halves, m.")
    light_noise: float = param(0.0, lo=0.0, hi=1.0, doc="Std of light reading noise.")
    prox_range: float = param(0.1, lo=0.005, hi=5.0, doc="IR proximity range, m.")
    prox_noise: float = param(0.0, lo=0.0, hi=1.0, doc="Std of proximity reading noise.")
    find_threshold: float = param(0.85, lo=0.0, hi=1.0, doc="Reading where a box is found.")
    find_reward: float = param(1.1, doc="Eq. 2: reward when a front reading passes it.")
    grip_distance: float = param(0.01, lo=0.0, hi=1.0, doc="Body gap at which a robot grips, m.")
    grip_angle: float = param(0.8, lo=0.0, hi=3.15, doc="Box bearing within which it grips, rad.")
    carry_max_gap: float = param(0.25, lo=0.0, hi=5.0, doc="Carrier gap that drops a big box, m.")
    nest_x: float = param(0.5, lo=0.0, hi=50.0, doc="Nest centre x, m.")
    nest_y: float = param(0.5, lo=0.0, hi=50.0, doc="Nest centre y, m.")
    nest_radius: float = param(0.2, lo=0.01, hi=10.0, doc="Nest radius, m (eq. 3's threshold).")
    spawn_radius: float = param(0.5, lo=0.0, hi=50.0, doc="Robots start this close to the nest.")
    box_min_nest_distance: float = param(0.8, lo=0.0, hi=50.0, doc="Box spawn to nest, m.")
    nest_reward: float = param(0.1, doc="Eq. 3: in the nest with a small box.")
    nest_reward_pair: float = param(0.15, doc="Eq. 6: in the nest with a partner.")
    cos_scale: float = param(0.001, doc="Eq. 4: weight of cos(angle to nest).")
    pair_gap_lo: float = param(0.035, lo=0.0, hi=5.0, doc="Eq. 5: closest good pair gap, m.")
    pair_gap_hi: float = param(0.1, lo=0.0, hi=5.0, doc="Eq. 5: farthest good pair gap, m.")
    pair_reward: float = param(0.01, doc="Eq. 5: reward inside the pair range.")
    pair_close_penalty: float = param(0.001, doc="Eq. 5: penalty below it.")
    pair_far_scale: float = param(0.01, doc="Eq. 5: penalty per m of gap above it.")
    delivery_reward: float = param(1.0, doc="Task forage: reward to each carrier on delivery.")


@struct.dataclass
class BoxesState(EnvState):
    """Full simulator state of one environment."""

    pos: Array  # (N, 2) robot centres, m
    heading: Array  # (N,) rad
    lin_vel: Array  # (N,) m/s commanded last step
    ang_vel: Array  # (N,) rad/s
    grip: Array  # (N,) int32 box slot gripped, -1 for none
    box_pos: Array  # (B, 2) box centres
    box_heading: Array  # (B,) wander direction of a free box
    box_big: Array  # (B,) bool
    box_status: Array  # (B,) int32 FREE, HELD, DELIVERED or UNUSED
    delivery_time: Array  # (B,) float32 s of the slot's first delivery (-1 if none)
    delivery_path: Array  # (B,) float32 mean path per robot at that delivery (-1 if none)
    path: Array  # (N,) distance driven, m
    prev_light: Array  # (N, 2) noise-free LS0, LS7 of the last step (eq. 1)
    prev_nest: Array  # (N,) distance to the nest after the last step (eq. 4)
    in_contact: Array  # (N,) bool, touching another robot after the last step
    delivered: Array  # () int32 deliveries
    grips: Array  # () int32
    drops: Array  # () int32 big boxes lost by a pair drifting apart
    collisions: Array  # () int32 new robot-robot contacts
    found_steps: Array  # () int32 robot-steps with a front reading above FindThreshold
    done_time: Array  # () float32 s at which every box was home (-1 until then)
    last_obs: Array  # (N, 31) noise-free observation (global state)


class BoxesEnv(MultiAgentEnv[BoxesState, BoxesParams]):
    """Modular dynamic foraging; see the module docstring for the full specification."""

    env_id = "boxes-v0"
    nan_metrics = ("time_item_", "path_item_")
    default_metric = "items_delivered"

    def __init__(self, **overrides: Any):
        self._configure(BoxesConfig, BoxesParams, overrides)

    @property
    def num_agents(self) -> int:
        return self.config.num_agents

    def check_params(self, params: BoxesParams) -> None:
        c = self.config
        n_box, n_big = params.num_boxes, params.num_big_boxes
        if isinstance(n_box, int) and n_box > c.max_boxes:
            raise ValueError(
                f"{self.env_id}: 'num_boxes' = {n_box} is out of range; allowed: "
                f"0 <= num_boxes <= max_boxes ({c.max_boxes})"
            )
        lo_n = params.min_boxes
        if isinstance(lo_n, int) and isinstance(n_box, int) and lo_n > n_box:
            raise ValueError(
                f"{self.env_id}: 'min_boxes' = {lo_n} must not exceed 'num_boxes' = {n_box}"
            )
        if isinstance(n_big, int) and isinstance(n_box, int) and n_big > n_box:
            raise ValueError(
                f"{self.env_id}: 'num_big_boxes' = {n_big} must not exceed 'num_boxes' = {n_box}"
            )
        if isinstance(n_big, int) and n_big > 0 and c.num_agents < 2 and c.task != "search":
            raise ValueError(
                f"{self.env_id}: 'num_big_boxes' = {n_big} needs num_agents >= 2 (a big box takes "
                f"two robots), got num_agents = {c.num_agents}"
            )
        if c.task == "transport" and isinstance(n_big, int):
            pairs = min(n_big, c.num_agents // 2)
            need = pairs + c.num_agents - 2 * pairs
            if need > c.max_boxes:
                raise ValueError(
                    f"{self.env_id}: task 'transport' grips one box per robot or pair, "
                    f"{need} boxes, but max_boxes = {c.max_boxes}; allowed: max_boxes >= {need}"
                )
        lo, hi = params.pair_gap_lo, params.pair_gap_hi
        if isinstance(lo, float) and isinstance(hi, float) and lo > hi:
            raise ValueError(
                f"{self.env_id}: 'pair_gap_lo' = {lo} must not exceed 'pair_gap_hi' = {hi}"
            )
        for name in ("nest_x", "nest_y"):
            v = getattr(params, name)
            if isinstance(v, float) and not 0.0 <= v <= c.arena_size:
                raise ValueError(
                    f"{self.env_id}: '{name}' = {v} lies outside the arena; allowed: "
                    f"0 <= {name} <= arena_size ({c.arena_size})"
                )

    # ------------------------------------------------------------------ spaces
    def observation_space(self, params: BoxesParams | None = None) -> Box:
        return Box(low=-np.inf, high=np.inf, shape=(NUM_OBS,))

    def action_space(self, params: BoxesParams | None = None) -> Box:
        return Box(low=-1.0, high=1.0, shape=(2,))

    # ------------------------------------------------------------------ helpers
    def _nest(self, params: BoxesParams) -> Array:
        return jnp.stack([params.nest_x, params.nest_y]).astype(jnp.float32)

    def _box_radius(self, big: Array, params: BoxesParams) -> Array:
        return jnp.where(big, params.big_box_radius, params.small_box_radius)

    def _random_spots(self, key: Array, num: int, radius: Array, params: BoxesParams) -> Array:
        """``num`` points inside the walls by ``radius`` and at least ``box_min_nest_distance`` from
        the nest: the first of 16 uniform candidates that qualifies (else the farthest)."""
        size = self.config.arena_size
        lo = radius + 0.02
        cand = jax.random.uniform(key, (num, 16, 2), minval=lo, maxval=size - lo)
        d = jnp.sqrt(jnp.sum((cand - self._nest(params)) ** 2, -1))
        good = d >= params.box_min_nest_distance
        pick = jnp.where(jnp.any(good, 1), jnp.argmax(good, 1), jnp.argmax(d, 1))
        return cand[jnp.arange(num), pick]

    def _grippers(self, grip: Array) -> Array:
        """``(B,)`` number of robots gripping each box slot."""
        one_hot = grip[:, None] == jnp.arange(self.config.max_boxes)[None, :]
        return jnp.sum(one_hot, axis=0)

    def _carry_layout(
        self,
        grip: Array,
        pos: Array,
        heading: Array,
        state_box_pos: Array,
        box_big: Array,
        params: BoxesParams,
    ) -> tuple[Array, Array]:
        """Where each gripped box sits and how many grip it: a small box in front of its robot, a
        big one with two grippers at their midpoint; a waiting big box stays put."""
        b = self.config.max_boxes
        one_hot = (grip[:, None] == jnp.arange(b)[None, :]).astype(jnp.float32)  # (N, B)
        count = jnp.sum(one_hot, 0)
        mean_pos = self._carrier_mean(grip, pos, count)
        front = pos + (params.robot_radius + params.small_box_radius) * jnp.stack(
            [jnp.cos(heading), jnp.sin(heading)], -1
        )
        small_pos = (one_hot.T @ front) / jnp.maximum(count, 1.0)[:, None]
        carried = jnp.where(box_big, count >= 2, count >= 1)
        new_pos = jnp.where(
            carried[:, None], jnp.where(box_big[:, None], mean_pos, small_pos), state_box_pos
        )
        return new_pos, count

    def _partner(self, grip: Array, pos: Array) -> tuple[Array, Array]:
        """Each robot's partner on its big box: ``(index (N,), present (N,) bool)``."""
        n = self.config.num_agents
        same = (grip[:, None] == grip[None, :]) & (grip[:, None] >= 0) & ~jnp.eye(n, dtype=bool)
        present = jnp.any(same, 1)
        return jnp.argmax(same, 1), present

    # ------------------------------------------------------------------ sensors
    def light_readings(
        self,
        pos: Array,
        heading: Array,
        box_pos: Array,
        emit: Array,
        intensity: Array,
        box_radius: Array,
        params: BoxesParams,
    ) -> Array:
        """Noise-free normalized light readings ``(N, 8)`` (the model of the module docstring)."""
        dx = box_pos[None, :, 0] - pos[:, None, 0]  # (N, B)
        dy = box_pos[None, :, 1] - pos[:, None, 1]
        dist = jnp.sqrt(dx**2 + dy**2)
        gap = jnp.maximum(dist - params.robot_radius - box_radius[None, :], 0.0)
        fall = 1.0 / (1.0 + (gap / params.light_falloff) ** 2)
        to_box = jnp.arctan2(dy, dx)  # (N, B)
        sensor = heading[:, None] + jnp.asarray(LIGHT_ANGLES)[None, :]  # (N, 8)
        cos = jnp.maximum(jnp.cos(sensor[:, :, None] - to_box[:, None, :]), 0.0)  # (N, 8, B)
        gain = (emit * intensity)[None, None, :] * fall[:, None, :]
        return jnp.minimum(jnp.sum(cos * gain, -1), 1.0).astype(jnp.float32)

    def _observe(self, state: BoxesState, params: BoxesParams) -> Array:
        """Noise-free observation ``(N, 31)`` of a state."""
        c = self.config
        size = c.arena_size
        pos, heading = state.pos, state.heading
        radius = self._box_radius(state.box_big, params)
        count = self._grippers(state.grip)
        emit = (state.box_status == FREE) | (
            (state.box_status == HELD) & state.box_big & (count < 2)
        )
        intensity = jnp.where(state.box_big, params.big_intensity, params.small_intensity)
        light = self.light_readings(
            pos, heading, state.box_pos, emit.astype(jnp.float32), intensity, radius, params
        )

        angles = heading[:, None] + jnp.asarray(LIGHT_ANGLES)[None, :]
        d_wall = raycast_walls(pos, angles, params.prox_range, size, size)
        alive = jnp.ones((c.num_agents,), bool)
        d_bot = raycast_agents(pos, angles, pos, params.robot_radius, alive, params.prox_range)
        solid = (state.box_status == FREE) | (state.box_status == HELD)
        own = state.grip[:, None] == jnp.arange(c.max_boxes)[None, :]
        d_box = raycast_discs(
            pos, angles, state.box_pos, radius, solid[None, :] & ~own, params.prox_range
        )
        prox = 1.0 - jnp.minimum(jnp.minimum(d_wall, d_bot), d_box) / params.prox_range

        cos_h, sin_h = jnp.cos(heading), jnp.sin(heading)

        def bearing(vec: Array) -> tuple[Array, Array]:
            x = cos_h * vec[:, 0] + sin_h * vec[:, 1]
            y = -sin_h * vec[:, 0] + cos_h * vec[:, 1]
            norm = jnp.maximum(jnp.sqrt(x**2 + y**2), 1e-6)
            return y / norm, x / norm

        nvec = self._nest(params)[None] - pos
        n_sin, n_cos = bearing(nvec)
        n_dist = jnp.sqrt(jnp.sum(nvec**2, -1))
        attached = state.grip >= 0
        gripped = jnp.maximum(state.grip, 0)
        big = attached & state.box_big[gripped]
        mate, has_mate = self._partner(state.grip, pos)
        has_mate = has_mate & big
        pvec = pos[mate] - pos
        p_sin, p_cos = bearing(pvec)
        p_gap = jnp.maximum(jnp.sqrt(jnp.sum(pvec**2, -1)) - 2 * params.robot_radius, 0.0)
        f = jnp.float32
        cols = [
            light,
            prox,
            (n_dist / size)[:, None],
            n_sin[:, None],
            n_cos[:, None],
            pos / size,
            sin_h[:, None],
            cos_h[:, None],
            attached.astype(f)[:, None],
            big.astype(f)[:, None],
            has_mate.astype(f)[:, None],
            jnp.where(has_mate, p_gap / jnp.maximum(params.carry_max_gap, 1e-6), 0.0)[:, None],
            jnp.where(has_mate, p_sin, 0.0)[:, None],
            jnp.where(has_mate, p_cos, 0.0)[:, None],
            (state.lin_vel / jnp.maximum(params.v_max, 1e-6))[:, None],
            (state.ang_vel / jnp.maximum(params.omega_max, 1e-6))[:, None],
        ]
        return jnp.concatenate(cols, axis=1).astype(jnp.float32)

    def _add_noise(self, key: Array, obs: Array, params: BoxesParams) -> Array:
        k1, k2 = jax.random.split(key)
        light = jnp.clip(add_noise(k1, obs[:, 0:8], params.light_noise), 0.0, 1.0)
        prox = add_noise(k2, obs[:, 8:16], params.prox_noise)
        return jnp.concatenate([light, prox, obs[:, 16:]], axis=1)

    # ------------------------------------------------------------------ reset
    def reset_env(self, key: Array, params: BoxesParams) -> tuple[Array, BoxesState]:
        c = self.config
        n, b = c.num_agents, c.max_boxes
        size = c.arena_size
        k_box, k_bh, k_pos, k_head, k_noise = jax.random.split(key, 5)
        slot = jnp.arange(b)
        nest = self._nest(params)
        grip = jnp.full((n,), -1, jnp.int32)

        if c.task == "transport":
            pairs = jnp.minimum(params.num_big_boxes, n // 2)
            robot = jnp.arange(n)
            paired = robot < 2 * pairs
            grip = jnp.where(paired, robot // 2, pairs + robot - 2 * pairs).astype(jnp.int32)
            box_big = slot < pairs
            used = slot < pairs + n - 2 * pairs
            radius = self._box_radius(box_big, params)
            box_pos = self._random_spots(k_box, b, jnp.max(radius) + 0.12, params)
            heading = jax.random.uniform(k_head, (n,), minval=-jnp.pi, maxval=jnp.pi)
            box_head = heading[jnp.minimum(2 * slot, n - 1)]  # a pair shares its first robot's
            heading = jnp.where(paired, box_head[grip], heading)
            pos, heading = self._place_carriers(grip, box_pos, heading, box_big, params)
            status = jnp.where(used, HELD, UNUSED).astype(jnp.int32)
        else:
            # A drawn box count (min_boxes > 0) keeps the big ones first, as many as fit.
            lo_n = jnp.where(params.min_boxes > 0, params.min_boxes, params.num_boxes)
            n_used = jax.random.randint(
                jax.random.fold_in(k_box, 2), (), lo_n, params.num_boxes + 1
            )
            box_big = slot < jnp.minimum(params.num_big_boxes, n_used)
            used = slot < n_used
            radius = self._box_radius(box_big, params)
            box_pos = self._random_spots(k_box, b, jnp.max(radius), params)
            if c.task == "search":
                lo = params.robot_radius + 0.02
                pos = jax.random.uniform(k_pos, (n, 2), minval=lo, maxval=size - lo)
            else:
                r = params.spawn_radius * jnp.sqrt(jax.random.uniform(k_pos, (n,)))
                a = jax.random.uniform(jax.random.fold_in(k_pos, 1), (n,), maxval=2 * jnp.pi)
                pos = nest + jnp.stack([r * jnp.cos(a), r * jnp.sin(a)], -1)
                lo = params.robot_radius
                pos = jnp.clip(pos, lo, size - lo)
            pos, _ = resolve_agent_collisions(
                pos,
                jnp.ones((n,), bool),
                params.robot_radius,
                world_size=(size, size),
                iterations=4,
            )
            pos = jnp.clip(pos, params.robot_radius, size - params.robot_radius)
            heading = jax.random.uniform(k_head, (n,), minval=-jnp.pi, maxval=jnp.pi)
            status = jnp.where(used, FREE, UNUSED).astype(jnp.int32)

        state = BoxesState(
            time=jnp.zeros((), jnp.int32),
            alive=jnp.ones((n,), bool),
            pos=pos.astype(jnp.float32),
            heading=heading.astype(jnp.float32),
            lin_vel=jnp.zeros((n,), jnp.float32),
            ang_vel=jnp.zeros((n,), jnp.float32),
            grip=grip,
            box_pos=box_pos.astype(jnp.float32),
            box_heading=jax.random.uniform(k_bh, (b,), minval=-jnp.pi, maxval=jnp.pi),
            box_big=box_big,
            box_status=status,
            delivery_time=jnp.full((b,), -1.0, jnp.float32),
            delivery_path=jnp.full((b,), -1.0, jnp.float32),
            path=jnp.zeros((n,), jnp.float32),
            prev_light=jnp.zeros((n, 2), jnp.float32),
            prev_nest=jnp.zeros((n,), jnp.float32),
            in_contact=jnp.zeros((n,), bool),
            delivered=jnp.zeros((), jnp.int32),
            grips=jnp.zeros((), jnp.int32),
            drops=jnp.zeros((), jnp.int32),
            collisions=jnp.zeros((), jnp.int32),
            found_steps=jnp.zeros((), jnp.int32),
            done_time=jnp.asarray(-1.0, jnp.float32),
            last_obs=jnp.zeros((n, NUM_OBS), jnp.float32),
        )
        box_pos, _ = self._carry_layout(
            grip, state.pos, state.heading, state.box_pos, box_big, params
        )
        state = state.replace(box_pos=box_pos)
        obs = self._observe(state, params)
        state = state.replace(
            last_obs=obs,
            prev_light=obs[:, jnp.array([0, 7])],
            prev_nest=obs[:, OBS["nest_distance"]] * size,
        )
        return self._add_noise(k_noise, obs, params), state

    def _place_carriers(
        self, grip: Array, box_pos: Array, heading: Array, box_big: Array, params: BoxesParams
    ) -> tuple[Array, Array]:
        """Robots around the boxes they grip: behind a small box, side by side behind a big one
        (body gap in the middle of eq. 5's range), facing the robot's heading."""
        g = jnp.maximum(grip, 0)
        fwd = jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)
        side = jnp.stack([-fwd[:, 1], fwd[:, 0]], -1)
        big = box_big[g]
        n = grip.shape[0]
        # The lower-indexed robot of a pair goes left, the other right.
        same = (grip[:, None] == grip[None, :]) & (grip[:, None] >= 0)
        first = jnp.argmax(same, 1) == jnp.arange(n)
        half = params.robot_radius + 0.5 * (params.pair_gap_lo + params.pair_gap_hi) / 2
        small_pos = box_pos[g] - (params.robot_radius + params.small_box_radius) * fwd
        big_pos = box_pos[g] + jnp.where(first, 1.0, -1.0)[:, None] * half * side
        pos = jnp.where(big[:, None], big_pos, small_pos)
        size = self.config.arena_size
        pos = jnp.clip(pos, params.robot_radius, size - params.robot_radius)
        return pos, heading

    # ------------------------------------------------------------------ step
    def step_env(
        self, key: Array, state: BoxesState, actions: Array, params: BoxesParams
    ) -> StepOut:
        c = self.config
        n, b = c.num_agents, c.max_boxes
        size = c.arena_size
        k_noise, k_turn, k_spot, k_head = jax.random.split(key, 4)
        slot = jnp.arange(b)
        dt = params.dt
        nest = self._nest(params)
        radius = self._box_radius(state.box_big, params)
        count = self._grippers(state.grip)

        # 1. Free boxes wander (moving_boxes) and reflect off the walls.
        free = state.box_status == FREE
        turn = params.box_turn_std * jnp.sqrt(dt) * jax.random.normal(k_turn, (b,))
        bh = kinematics.wrap_angle(state.box_heading + turn)
        step = jnp.where(free & params.moving_boxes, params.box_speed * dt, 0.0)
        bp = state.box_pos + step[:, None] * jnp.stack([jnp.cos(bh), jnp.sin(bh)], -1)
        lo, hi = radius[:, None], size - radius[:, None]
        out_lo, out_hi = bp < lo, bp > hi
        bp = jnp.where(out_lo, 2 * lo - bp, jnp.where(out_hi, 2 * hi - bp, bp))
        bp = jnp.clip(bp, lo, hi)
        flip_x = out_lo[:, 0] | out_hi[:, 0]
        flip_y = out_lo[:, 1] | out_hi[:, 1]
        bh = jnp.where(flip_x, jnp.pi - bh, bh)
        bh = kinematics.wrap_angle(jnp.where(flip_y, -bh, bh))
        box_pos = jnp.where(free[:, None], bp, state.box_pos)

        # 2. Wheels -> (v, ω); a lone gripper of a big box is anchored.
        act = jnp.clip(actions.astype(jnp.float32), -1.0, 1.0)
        left, right = act[:, 0] * params.v_max, act[:, 1] * params.v_max
        v, w = kinematics.wheels_to_unicycle(left, right, params.wheel_base)
        v = jnp.clip(v, 0.0, params.v_max)
        w = jnp.clip(w, -params.omega_max, params.omega_max)
        gripped = jnp.maximum(state.grip, 0)
        waiting = (state.grip >= 0) & state.box_big[gripped] & (count[gripped] < 2)
        v = jnp.where(waiting, 0.0, v)
        pos, heading = kinematics.unicycle_step(state.pos, state.heading, v, w, dt)

        # 3. Contacts: robots apart, out of boxes other than their own, inside the walls.
        alive = jnp.ones((n,), bool)
        pos, contacts = resolve_agent_collisions(
            pos, alive, params.robot_radius, world_size=(size, size)
        )
        solid = (state.box_status == FREE) | (state.box_status == HELD)
        own = state.grip[:, None] == slot[None, :]
        dx = pos[:, None, 0] - box_pos[None, :, 0]
        dy = pos[:, None, 1] - box_pos[None, :, 1]
        dist = jnp.sqrt(dx**2 + dy**2)
        safe = jnp.maximum(dist, 1e-6)
        depth = radius[None, :] + params.robot_radius - dist
        push = jnp.where(solid[None, :] & ~own & (depth > 0), depth, 0.0)
        pos = pos + jnp.stack([jnp.sum(push * dx / safe, 1), jnp.sum(push * dy / safe, 1)], -1)
        pos = jnp.where(waiting[:, None], state.pos, pos)  # the anchor holds
        pos = jnp.clip(pos, params.robot_radius, size - params.robot_radius)
        in_contact = contacts > 0
        new_contacts = jnp.sum(in_contact & ~state.in_contact)

        # 4. Gripped boxes follow their carriers; a pair drifting apart drops its big box.
        box_pos, count = self._carry_layout(
            state.grip, pos, heading, box_pos, state.box_big, params
        )
        mate, has_mate = self._partner(state.grip, pos)
        pair_gap = jnp.maximum(
            jnp.sqrt(jnp.sum((pos[mate] - pos) ** 2, -1)) - 2 * params.robot_radius, 0.0
        )
        lost = has_mate & (pair_gap > params.carry_max_gap)
        dropped_box = jnp.any(lost[:, None] & own, 0)  # (B,)
        if c.task == "transport":
            grip, status = state.grip, state.box_status  # the sub-task's layout is fixed
        else:
            grip = jnp.where(lost, -1, state.grip)
            status = jnp.where(dropped_box, FREE, state.box_status)
        count = self._grippers(grip)

        # 5. Delivery: a carried box whose carriers are home.
        carried = (status == HELD) & jnp.where(state.box_big, count >= 2, count >= 1)
        carrier_mean = self._carrier_mean(grip, pos, count)
        home = jnp.sqrt(jnp.sum((carrier_mean - nest) ** 2, -1)) <= params.nest_radius
        deliver = carried & home & ~dropped_box  # (B,)
        t_now = (state.time + 1).astype(jnp.float32) * dt
        path = state.path + jnp.sqrt(jnp.sum((pos - state.pos) ** 2, -1))
        first = deliver & (state.delivery_time < 0)
        delivery_time = jnp.where(first, t_now, state.delivery_time)
        delivery_path = jnp.where(first, jnp.mean(path), state.delivery_path)
        carrier_of = grip[:, None] == slot[None, :]  # (N, B)
        delivering = jnp.any(carrier_of & deliver[None, :], 1)  # (N,)
        # The transport reward reads where the carriers got to, before any re-placement.
        d_cur = jnp.sqrt(jnp.sum((pos - nest) ** 2, -1))
        nvec = nest[None] - pos
        cos_a = jnp.cos(jnp.arctan2(nvec[:, 1], nvec[:, 0]) - heading)
        spot = self._random_spots(k_spot, b, jnp.max(radius) + 0.12, params)

        if c.task == "transport":
            # Delivered or dropped: the same robots get the box back at a new place, a new
            # sub-episode of the module's task.
            again = deliver | dropped_box
            box_pos = jnp.where(again[:, None], spot, box_pos)
            new_head = jax.random.uniform(k_head, (b,), minval=-jnp.pi, maxval=jnp.pi)
            h_new = new_head[jnp.maximum(grip, 0)]
            placed, _ = self._place_carriers(grip, box_pos, h_new, state.box_big, params)
            moved = jnp.any(carrier_of & again[None, :], 1)
            pos = jnp.where(moved[:, None], placed, pos)
            heading = jnp.where(moved, h_new, heading)
            box_pos, _ = self._carry_layout(grip, pos, heading, box_pos, state.box_big, params)
        else:
            respawn = deliver & params.respawn
            status = jnp.where(respawn, FREE, jnp.where(deliver, DELIVERED, status))
            box_pos = jnp.where(respawn[:, None], spot, box_pos)
            grip = jnp.where(delivering, -1, grip)

        # 6. Gripping (task forage): the nearest reachable emitting box within the grip cone.
        grips_new = jnp.zeros((), jnp.int32)
        if c.task == "forage":
            count = self._grippers(grip)
            emit = (status == FREE) | ((status == HELD) & state.box_big & (count < 2))
            dx = box_pos[None, :, 0] - pos[:, None, 0]
            dy = box_pos[None, :, 1] - pos[:, None, 1]
            gap = jnp.sqrt(dx**2 + dy**2) - params.robot_radius - radius[None, :]
            bearing = kinematics.wrap_angle(jnp.arctan2(dy, dx) - heading[:, None])
            reach = (
                emit[None, :]
                & (grip < 0)[:, None]
                & (gap <= params.grip_distance)
                & (jnp.abs(bearing) <= params.grip_angle)
            )
            choice = jnp.where(jnp.any(reach, 1), jnp.argmin(jnp.where(reach, gap, _FAR), 1), -1)
            capacity = jnp.where(state.box_big, 2, 1) - count  # (B,)
            same = (choice[:, None] == choice[None, :]) & (choice[:, None] >= 0)
            rank = jnp.sum(same & (jnp.arange(n)[None, :] < jnp.arange(n)[:, None]), 1)
            accept = (choice >= 0) & (rank < capacity[jnp.maximum(choice, 0)])
            grip = jnp.where(accept, choice, grip).astype(jnp.int32)
            status = jnp.where(
                jnp.any(accept[:, None] & (choice[:, None] == slot), 0), HELD, status
            )
            grips_new = jnp.sum(accept).astype(jnp.int32)
            box_pos, _ = self._carry_layout(grip, pos, heading, box_pos, state.box_big, params)

        new_state = state.replace(
            time=state.time + 1,
            pos=pos,
            heading=heading,
            lin_vel=v,
            ang_vel=w,
            grip=grip,
            box_pos=box_pos,
            box_heading=bh,
            box_status=status,
            delivery_time=delivery_time,
            delivery_path=delivery_path,
            path=path,
            in_contact=in_contact,
            delivered=state.delivered + jnp.sum(deliver).astype(jnp.int32),
            grips=state.grips + grips_new,
            drops=state.drops + jnp.sum(dropped_box).astype(jnp.int32),
            collisions=state.collisions + new_contacts.astype(jnp.int32),
        )
        obs = self._observe(new_state, params)
        light_now = obs[:, jnp.array([0, 7])]
        d_now = obs[:, OBS["nest_distance"]] * size

        # Rewards, from the robot's phase before this step (what its module was doing).
        found = jnp.any(light_now > params.find_threshold, 1)
        r_search = jnp.mean(light_now - state.prev_light, 1) + params.find_reward * found
        partner_now = has_mate & ~lost
        in_nest = d_cur < params.nest_radius
        r_nest = jnp.where(
            in_nest, jnp.where(partner_now, params.nest_reward_pair, params.nest_reward), 0.0
        )
        dis = jnp.where(
            (pair_gap >= params.pair_gap_lo) & (pair_gap <= params.pair_gap_hi),
            params.pair_reward,
            jnp.where(
                pair_gap < params.pair_gap_lo,
                -params.pair_close_penalty,
                -pair_gap * params.pair_far_scale,
            ),
        )
        r_transport = (
            (state.prev_nest - d_cur)
            + r_nest
            + params.cos_scale * cos_a
            + jnp.where(partner_now, dis, 0.0)
        )
        was_attached = state.grip >= 0
        moving_carrier = was_attached & ~waiting
        if c.task == "search":
            reward = r_search
        elif c.task == "transport":
            reward = jnp.where(moving_carrier, r_transport, 0.0)
        else:
            reward = (
                jnp.where(was_attached, jnp.where(waiting, 0.0, r_transport), r_search)
                + params.delivery_reward * delivering
            )

        # Next step's references: a re-placed carrier starts from its new place.
        found_steps = state.found_steps + jnp.sum(found & (grip < 0)).astype(jnp.int32)
        used = state.box_status != UNUSED
        all_home = (jnp.sum(used) > 0) & jnp.all(~used | (status == DELIVERED))
        done_time = jnp.where(all_home & (state.done_time < 0), t_now, state.done_time)
        new_state = new_state.replace(
            last_obs=obs,
            prev_light=light_now,
            prev_nest=d_now,
            found_steps=found_steps,
            done_time=done_time,
        )
        terminated = jnp.broadcast_to(all_home if c.task == "forage" else False, (n,))
        truncated = jnp.broadcast_to(new_state.time >= params.max_steps, (n,))
        info = {"metrics": self._metrics(new_state, params)}
        return self._add_noise(k_noise, obs, params), new_state, reward, terminated, truncated, info

    def _carrier_mean(self, grip: Array, pos: Array, count: Array) -> Array:
        one_hot = (grip[:, None] == jnp.arange(self.config.max_boxes)[None, :]).astype(jnp.float32)
        return (one_hot.T @ pos) / jnp.maximum(count, 1)[:, None]

    def _metrics(self, state: BoxesState, params: BoxesParams) -> dict[str, Array]:
        dt = params.dt
        elapsed = state.time.astype(jnp.float32) * dt
        finished = state.done_time >= 0
        delta_t = jnp.where(finished, state.done_time, elapsed)
        # Path up to completion: the episode ends there (without respawn), so the running total is it.
        p_n = jnp.mean(state.path)
        n_del = state.delivered.astype(jnp.float32)
        eff = jnp.where((delta_t > 0) & (p_n > 0), n_del / jnp.maximum(delta_t * p_n, 1e-9), 0.0)
        n = self.config.num_agents
        out = {
            "items_delivered": n_del,
            "all_delivered": finished.astype(jnp.float32),
            "completion_time": delta_t,
            "path_length": p_n,
            "efficiency": eff,
            "grips": state.grips.astype(jnp.float32),
            "drops": state.drops.astype(jnp.float32),
            "collisions": state.collisions.astype(jnp.float32),
            "found_rate": state.found_steps / jnp.maximum(state.time * n, 1).astype(jnp.float32),
        }
        order = jnp.argsort(jnp.where(state.delivery_time >= 0, state.delivery_time, jnp.inf))
        times = state.delivery_time[order]
        paths = state.delivery_path[order]
        for k in range(self.config.max_boxes):
            ok = times[k] >= 0
            out[f"time_item_{k + 1:02d}"] = jnp.where(ok, times[k], jnp.nan)
            out[f"path_item_{k + 1:02d}"] = jnp.where(ok, paths[k], jnp.nan)
        return out

    # ------------------------------------------------------------------ critic input
    def global_state(self, state: BoxesState, params: BoxesParams | None = None) -> Array:
        """Agent-specific global state ``(N, 31 + 8)``: the robot's own noise-free observation, then
        shared: shares of boxes home, free and held; time / max_steps; mean robot position /
        arena_size (2); and the robot's vector to the nearest emitting box / arena_size (2)."""
        params = self._params(params)
        size = self.config.arena_size
        used = state.box_status != UNUSED
        n_used = jnp.maximum(jnp.sum(used), 1)
        count = self._grippers(state.grip)
        emit = (state.box_status == FREE) | (
            (state.box_status == HELD) & state.box_big & (count < 2)
        )
        d2 = jnp.sum((state.pos[:, None, :] - state.box_pos[None]) ** 2, -1)
        d2 = jnp.where(emit[None], d2, jnp.inf)
        nearest = jnp.argmin(d2, 1)
        to_box = jnp.where(jnp.any(emit), state.box_pos[nearest] - state.pos, 0.0) / size
        shared = jnp.stack(
            [
                jnp.sum(state.box_status == DELIVERED) / n_used,
                jnp.sum(state.box_status == FREE) / n_used,
                jnp.sum(state.box_status == HELD) / n_used,
                state.time / jnp.maximum(params.max_steps, 1),
                jnp.mean(state.pos[:, 0]) / size,
                jnp.mean(state.pos[:, 1]) / size,
            ]
        ).astype(jnp.float32)
        n = self.num_agents
        gs = jnp.concatenate(
            [state.last_obs, jnp.broadcast_to(shared, (n, shared.shape[0])), to_box], axis=1
        )
        return gs.astype(jnp.float32)

    # ------------------------------------------------------------------ rendering
    def render_scene(self, state: BoxesState, params: BoxesParams | None = None) -> Any:
        from stigmax.core.scene import Scene

        params = self._params(params)
        s = jax.device_get(state)
        size = self.config.arena_size
        m = {k: float(v) for k, v in jax.device_get(self._metrics(state, params)).items()}
        status = np.asarray(s.box_status)
        big = np.asarray(s.box_big)
        r = np.where(big, float(params.big_box_radius), float(params.small_box_radius))
        shown = (status == FREE) | (status == HELD)
        circles = np.concatenate([np.asarray(s.box_pos), r[:, None]], 1)[shown]
        grip = np.asarray(s.grip)
        return Scene(
            width=size,
            height=size,
            agent_pos=np.asarray(s.pos),
            agent_heading=np.asarray(s.heading),
            agent_radius=float(params.robot_radius),
            agent_alive=np.ones(grip.shape, bool),
            agent_load=grip >= 0,
            circles=circles,
            nest=(float(params.nest_x), float(params.nest_y), float(params.nest_radius)),
            items=np.asarray(s.box_pos)[status == FREE],
            title=f"{self.env_id}  t={float(s.time) * float(params.dt):.1f} s",
            lines=[
                f"delivered {m['items_delivered']:.0f}  grips {m['grips']:.0f}",
                f"path {m['path_length']:.2f} m  drops {m['drops']:.0f}",
            ],
        )


def _make(**overrides: Any) -> BoxesEnv:
    return BoxesEnv(**overrides)


register("boxes-v0", _make, "Modular dynamic foraging: small, big and moving boxes (seeds/001).")

__all__ = [
    "DELIVERED",
    "FREE",
    "HELD",
    "LIGHT_ANGLES",
    "NUM_OBS",
    "OBS",
    "OBS_FEATURES",
    "UNUSED",
    "BoxesConfig",
    "BoxesEnv",
    "BoxesParams",
    "BoxesState",
]
