"""``mpe-simple-spread-v0``'s types: the static config, the traced params and the simulator state
(see ``docs/scenarios/mpe.md``). Defaults are JaxMARL's ``MPE_simple_spread_v3`` (which follows
PettingZoo's MPE), except where a field's doc says otherwise."""

from __future__ import annotations

from dataclasses import dataclass

import jax
from flax import struct

from stigmax.core.env import EnvState
from stigmax.core.params import param

Array = jax.Array

NUM_MOVES = 5  # no-op, -x, +x, -y, +y
COMM_DIM = 2  # the silent communication channel every agent observes (zeros in simple_spread)


@dataclass(frozen=True)
class MPEConfig:
    """Static settings: they fix array shapes or compiled structure."""

    num_agents: int = param(3, lo=1, hi=256, doc="Agents.")
    num_landmarks: int = param(3, lo=1, hi=256, doc="Landmarks to cover.")
    action_type: str = param(
        "discrete",
        choices=("discrete", "continuous"),
        doc="discrete: 5 moves (no-op, -x, +x, -y, +y); continuous: 5 values in [0, 1], force "
        "(a2 - a1, a4 - a3) · accel (JaxMARL's two action types).",
    )


@struct.dataclass
class MPEParams:
    """Traced constants: ``vmap`` over them for sweeps with one compile."""

    max_steps: int = param(
        26,
        lo=1,
        hi=1_000_000,
        doc="Steps per episode. 26 is JaxMARL's MAX_STEPS = 25, whose done test runs before the "
        "step counter advances; PettingZoo's max_cycles = 25 is 25.",
    )
    local_ratio: float = param(
        0.5, lo=0.0, hi=1.0, doc="Weight of the agent's own collision penalty in its reward."
    )
    agent_size: float = param(0.15, lo=1e-4, hi=10.0, doc="Agent radius.")
    landmark_size: float = param(0.05, lo=1e-4, hi=10.0, doc="Landmark radius.")
    accel: float = param(5.0, lo=0.0, hi=1000.0, doc="Force of a full action (sensitivity).")
    mass: float = param(1.0, lo=1e-4, hi=1000.0, doc="Agent mass.")
    damping: float = param(0.25, lo=0.0, hi=1.0, doc="Share of the velocity lost per step.")
    dt: float = param(0.1, lo=1e-4, hi=10.0, doc="Integration step.")
    contact_force: float = param(100.0, lo=0.0, hi=1e6, doc="Contact force scale.")
    contact_margin: float = param(
        1e-3, lo=1e-6, hi=1.0, doc="Softness of the contact: softplus width of the penetration."
    )
    spawn_range: float = param(
        1.0, lo=0.0, hi=100.0, doc="Agents and landmarks start uniform in [-r, r]^2."
    )
    occupied_distance: float = param(
        0.1, lo=0.0, hi=100.0, doc="A landmark counts as occupied with an agent this close."
    )


@struct.dataclass
class MPEState(EnvState):
    """Full simulator state of one environment (landmarks never move)."""

    pos: Array  # (N, 2) agent positions
    vel: Array  # (N, 2) agent velocities
    landmarks: Array  # (L, 2) landmark positions
    collisions: Array  # () int32 colliding agent pairs summed over the episode's steps
