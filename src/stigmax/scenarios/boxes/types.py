"""``boxes-v0``'s types: observation layout, box status codes, static config, traced params, state."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np
from flax import struct

from stigmax.core.env import EnvState
from stigmax.core.params import param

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
