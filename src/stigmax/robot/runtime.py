"""The robot runtime: telemetry → odometry → the simulator's observation → policy → wheels.

What runs on each robot's Raspberry Pi: :class:`RobotRuntime` does one control step against a
serial link and an optional Mission Control client (it does no networking itself), and
:meth:`RobotRuntime.run` repeats it every control period on an injectable clock. The observation,
motion, policy and constant modules it builds on are re-exported here; ``docs/robot.md`` explains
the design. numpy only (onnxruntime for :class:`OnnxPolicy`): no JAX on a robot.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from stigmax.robot.motion import Odometry, _wrap, action_to_wheels
from stigmax.robot.observation import (
    FEATURES,
    RAY_ANGLES,
    FoodReading,
    NeighbourReading,
    ObservationBuilder,
    PheromonePatch,
    sample_antennae,
)
from stigmax.robot.policies import OnnxPolicy, RobotPolicy, RulesPolicy, rules_actions
from stigmax.robot.sim_params import SimParams

__all__ = [
    "FEATURES",
    "RAY_ANGLES",
    "FoodReading",
    "MissionClient",
    "NeighbourReading",
    "ObservationBuilder",
    "Odometry",
    "OnnxPolicy",
    "PheromonePatch",
    "RobotPolicy",
    "RobotRuntime",
    "RulesPolicy",
    "RuntimeConfig",
    "SerialLinkLike",
    "SimParams",
    "StepResult",
    "action_to_wheels",
    "rules_actions",
    "sample_antennae",
]


class SerialLinkLike(Protocol):
    """What the runtime needs from :class:`stigmax.robot.serial_link.SerialLink`."""

    def poll(self) -> list[dict[str, Any]]:
        """``state``/``hello`` frames received since the last call."""
        ...

    def send_command(self, left: float, right: float) -> bool:
        """Sets the wheel speeds (m/s); True once acknowledged."""
        ...


class MissionClient(Protocol):
    """What the runtime asks of a Mission Control client (which owns the networking).

    Each method must return at once (a client keeps its socket on its own thread or event loop and
    hands the runtime its latest data); None means "nothing known".
    """

    def patch(self) -> Any:
        """The latest pheromone patch: a ``mission.messages.Patch``, a :class:`PheromonePatch` or
        None."""
        ...

    def neighbours(self) -> NeighbourReading | None:
        """Other robots near this one, or None."""
        ...

    def deposit(self, x: float, y: float, amount: float) -> None:
        """Queues a pheromone deposit at ``(x, y)`` (the client resends it until acked)."""
        ...

    def telemetry(
        self, x: float, y: float, heading: float, carrying: bool, v: float, omega: float
    ) -> None:
        """Queues the robot's pose and motion."""
        ...


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    """Robot constants the observation does not contain.

    Attributes:
        wheel_base, wheel_radius, ticks_per_rev: the drive; None takes the MCU's ``hello`` values.
        max_wheel_speed: wheel speed limit for :func:`action_to_wheels`; None takes ``hello``'s
            ``vmax`` (no limit without one).
        tof_max_range: the ToF sensor's "no echo" reading, m; readings at or above it count as
            nothing seen (important when it is shorter than ``ray_range``).
        contact_distance: a ToF reading at or below this (m, from the robot's centre) counts as
            touching a wall or obstacle; a *new* touch is the ``collided`` feature.
        start_pose: the odometry's initial pose (the robot is placed in the nest, as in training).
        auto_grip: drive the gripper by the simulator's rules when the MCU has one (its ``hello``
            says ``grip``, or its ``state`` reports ``hold``): close when not holding and the food
            detector sees an item within ``pickup_radius``; open when holding inside the nest
            (by odometry). The policy only chooses moves and deposits, as in training.
    """

    wheel_base: float | None = None
    wheel_radius: float | None = None
    ticks_per_rev: int | None = None
    max_wheel_speed: float | None = None
    tof_max_range: float = math.inf
    contact_distance: float = 0.0
    start_pose: tuple[float, float, float] | None = None
    auto_grip: bool = True


@dataclasses.dataclass(frozen=True)
class StepResult:
    """What one control step saw and did.

    Attributes:
        acted: False when no telemetry has arrived yet (the wheels were stopped instead).
        obs: the observation given to the policy (None when not acted).
        action: the policy's ``(move, deposit)`` (None when not acted).
        wheels: the ``(left, right)`` command sent, m/s.
        acked: whether the MCU acknowledged it.
        deposited: whether a deposit was sent to Mission Control.
        pose: the odometry pose after the update.
        grip: the gripper command sent this step: True close, False open, None none.
    """

    acted: bool
    obs: np.ndarray | None
    action: np.ndarray | None
    wheels: tuple[float, float]
    acked: bool
    deposited: bool
    pose: tuple[float, float, float]
    grip: bool | None = None


class RobotRuntime:
    """One robot's control loop: telemetry → odometry → observation → policy → wheels.

    Call :meth:`step` once per control period ``builder.params.dt`` (or :meth:`run`). Each step
    polls the link, updates the odometry from the newest encoder counts, builds the observation from
    the newest ToF scan and the optional sensors and Mission Control data, asks the policy, sends the
    wheel command and, when the action says so and a client is attached, a deposit at the odometry
    position. The previous step's *commanded* speeds feed the speed features, as in the simulator.

    Differences from the simulator a deployment must handle: odometry is not recalibrated by itself
    (the simulator resets it inside the nest; call ``runtime.odometry.reset(pose)`` or
    :meth:`reset_episode` when a fix is available, e.g. from Mission Control's tracking); the
    ``collided`` feature comes from the ToF rays (``contact_distance``, set it to the robot's radius
    plus a margin) and an optional bumper, so a touch outside the rays' directions goes unseen; the
    antennae read the virtual field at the odometry position, where the deposits are laid too.

    Args:
        policy: a :class:`RobotPolicy`.
        builder: the :class:`ObservationBuilder` (its params fix the moves and normalisations).
        link: a :class:`SerialLinkLike` (a :class:`~stigmax.robot.serial_link.SerialLink`).
        mission_client: a :class:`MissionClient`, or None to run without pheromone or neighbours.
        config: a :class:`RuntimeConfig`.
        food_sensor: returns the food detector's :class:`FoodReading` (or None) when called.
        carrying_sensor: returns whether the gripper holds an item.
        bump_sensor: returns True while a bumper is pressed (or-ed with the ToF contact test).
        position_fix: returns an absolute ``(x, y)`` when one is available (a nest beacon, an
            overhead tracker), else None; the odometry position is reset to it (the heading is
            kept). The simulator resets odometry to the true position inside the nest: a beacon
            there gives the robot the same information.
    """

    def __init__(
        self,
        policy: RobotPolicy,
        builder: ObservationBuilder,
        link: SerialLinkLike,
        mission_client: MissionClient | None = None,
        *,
        config: RuntimeConfig | None = None,
        food_sensor: Callable[[], FoodReading | None] | None = None,
        carrying_sensor: Callable[[], bool] | None = None,
        bump_sensor: Callable[[], bool] | None = None,
        position_fix: Callable[[], tuple[float, float] | None] | None = None,
    ) -> None:
        self.policy = policy
        self.builder = builder
        self.link = link
        self.client = mission_client
        self.config = config or RuntimeConfig()
        self.food_sensor = food_sensor
        self.carrying_sensor = carrying_sensor
        self.bump_sensor = bump_sensor
        self.position_fix = position_fix
        self.hello: dict[str, Any] | None = None
        self.state: dict[str, Any] | None = None
        self.odometry: Odometry | None = None
        self._ray_index: list[int] | None = None
        self._touching = False
        self._v = 0.0
        self._w = 0.0
        self.steps = 0

    # -------------------------------------------------------------------- telemetry
    def _drive(self, key: str, hello_key: str) -> float:
        value = getattr(self.config, key)
        if value is None and self.hello is not None:
            value = self.hello.get(hello_key)
        if value is None:
            raise RuntimeError(
                f"{key} unknown: set RuntimeConfig.{key} or let the MCU send a hello with "
                f"'{hello_key}' (a ping makes it send one)"
            )
        return float(value)

    def _ensure_odometry(self) -> Odometry:
        if self.odometry is None:
            p = self.builder.params
            start = self.config.start_pose or (p.nest[0], p.nest[1], 0.0)
            self.odometry = Odometry(
                self._drive("wheel_base", "wb"),
                self._drive("wheel_radius", "wr"),
                int(self._drive("ticks_per_rev", "tpr")),
                start,
            )
        return self.odometry

    def _rays(self, tof: Sequence[float]) -> list[float | None]:
        if self._ray_index is None:
            angles = self.hello.get("ang") if self.hello else (self.state or {}).get("ang")
            if angles is None:
                if len(tof) != len(RAY_ANGLES):
                    raise RuntimeError(
                        f"ToF scan has {len(tof)} rays and no 'ang' list to place them; need the "
                        f"MCU's hello or exactly {len(RAY_ANGLES)} rays at -60..60 deg"
                    )
                self._ray_index = list(range(len(RAY_ANGLES)))
            else:
                index = []
                for want in RAY_ANGLES:
                    best = int(np.argmin([abs(_wrap(a - want)) for a in angles]))
                    if abs(_wrap(angles[best] - want)) > math.radians(1.0):
                        raise RuntimeError(
                            f"the ToF scan has no ray within 1 deg of {math.degrees(want):.0f} deg "
                            f"(scan angles {[round(math.degrees(a), 1) for a in angles]})"
                        )
                    index.append(best)
                self._ray_index = index
        out: list[float | None] = []
        for i in self._ray_index:
            d = float(tof[i]) if i < len(tof) else math.nan
            out.append(None if not d < self.config.tof_max_range else d)
        return out

    # -------------------------------------------------------------------- step
    def reset_episode(self, pose: tuple[float, float, float] | None = None) -> None:
        """Starts a new episode: the policy forgets, speeds and contact reset, odometry optionally
        recalibrated to ``pose``."""
        self.policy.reset()
        self._v = self._w = 0.0
        self._touching = False
        if pose is not None:
            self._ensure_odometry().reset(pose)

    def step(self) -> StepResult:
        """One control step (see the class docstring)."""
        if self.hello is None and getattr(self.link, "hello", None):
            self.hello = self.link.hello  # a SerialLink keeps the newest hello it has read
        for frame in self.link.poll():
            if frame.get("t") == "hello":
                self.hello = frame
                self._ray_index = None
            elif frame.get("t") == "state":
                self.state = frame
        if self.state is None:
            acked = self.link.send_command(0.0, 0.0)
            pose = self.odometry.pose if self.odometry else (math.nan,) * 3
            return StepResult(False, None, None, (0.0, 0.0), acked, False, pose)
        odo = self._ensure_odometry()
        x, y, heading = odo.update(int(self.state["enc_l"]), int(self.state["enc_r"]))
        fix = self.position_fix() if self.position_fix is not None else None
        if fix is not None:
            x, y = float(fix[0]), float(fix[1])
            odo.reset((x, y, heading))
        rays = self._rays(self.state["tof"])
        seen = [d for d in rays if d is not None]
        touching = bool(seen) and min(seen) <= self.config.contact_distance
        if self.bump_sensor is not None:
            touching = touching or bool(self.bump_sensor())
        collided = touching and not self._touching
        self._touching = touching
        hold = self.state.get("hold")
        if hold is not None:  # the gripper's own sensor wins over an external one
            carrying = bool(hold)
        else:
            carrying = bool(self.carrying_sensor()) if self.carrying_sensor else False
        food = self.food_sensor() if self.food_sensor else None
        neighbours = patch = None
        if self.client is not None:
            neighbours = self.client.neighbours()
            patch = self.client.patch()
            if patch is not None and not isinstance(patch, PheromonePatch):
                patch = PheromonePatch.from_message(patch)
        obs = self.builder.build(
            pose=(x, y, heading),
            carrying=carrying,
            food=food,
            rays=rays,
            neighbours=neighbours,
            collided=collided,
            v=self._v,
            omega=self._w,
            patch=patch,
        )
        action = np.asarray(self.policy.act(obs), np.int64).reshape(-1)
        p = self.builder.params
        vmax = self.config.max_wheel_speed
        if vmax is None and self.hello is not None and "vmax" in self.hello:
            vmax = float(self.hello["vmax"])
        wheel_base = odo.wheel_base
        (left, right), deposit = action_to_wheels(
            action, p.speed, p.turn_rate, p.sharp_turn, wheel_base, p.dt, vmax
        )
        acked = self.link.send_command(left, right)
        # The speed features are the commanded (v, ω) of the move, as the simulator records them.
        self._v, self._w = (left + right) / 2.0, (right - left) / wheel_base
        grip = self._grip(carrying, food, x, y)
        deposited = False
        if self.client is not None:
            cx = min(max(x, 0.0), p.arena_size)
            cy = min(max(y, 0.0), p.arena_size)
            if deposit and p.deposit_amount > 0:
                self.client.deposit(cx, cy, p.deposit_amount)
                deposited = True
            self.client.telemetry(cx, cy, heading, carrying, self._v, self._w)
        self.steps += 1
        return StepResult(True, obs, action, (left, right), acked, deposited, (x, y, heading), grip)

    def _grip(self, carrying: bool, food: FoodReading | None, x: float, y: float) -> bool | None:
        """The simulator's pick-up and delivery rules, sent to the gripper (see ``auto_grip``)."""
        has_gripper = bool((self.hello or {}).get("grip")) or "hold" in (self.state or {})
        grip_fn = getattr(self.link, "grip", None)
        if not (self.config.auto_grip and has_gripper and grip_fn is not None):
            return None
        p = self.builder.params
        if carrying:
            if math.hypot(x - p.nest[0], y - p.nest[1]) > p.nest_radius:
                return None
            close = False
        elif food is not None and food.count > 0 and food.distance <= p.pickup_radius:
            close = True
        else:
            return None
        grip_fn(close)
        return close

    def run(
        self,
        steps: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        """Steps every ``dt`` seconds of ``clock`` (``steps`` times, or until interrupted).

        Between steps it calls ``sleep`` with the time left to the next one; a step that overran
        its period is not caught up with a burst (the schedule restarts from now). Pass a fake
        ``clock`` and a ``sleep`` that advances it to run the loop in simulated time.
        """
        period = self.builder.params.dt
        next_t = clock()
        done = 0
        while steps is None or done < steps:
            self.step()
            done += 1
            next_t += period
            delay = next_t - clock()
            if delay > 0:
                sleep(delay)
            else:
                next_t = clock()  # overran: do not try to catch up with a burst of steps
