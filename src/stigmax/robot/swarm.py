"""Simulated robots: each one the full robot stack against a simulated body, on one machine.

A :class:`SimulatedRobot` is everything a real robot runs (runtime, serial link over a real pty,
Mission Control link over a real WebSocket) with only the physics simulated (a
:class:`~stigmax.robot.esp32_sim.SimulatedEsp32` each, one shared
:class:`~stigmax.robot.world.FoodWorld`). :func:`run_simulated_swarm` runs a swarm either in real
time (a control thread per robot) or in lockstep simulated time (``realtime=False``: every robot
steps once per ``dt`` of simulated physics, however fast the machine is). See ``docs/robot.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from stigmax.robot.esp32_sim import SimulatedEsp32
from stigmax.robot.mission_link import LoopThread, MissionLink
from stigmax.robot.runtime import (
    FEATURES,
    ObservationBuilder,
    RobotPolicy,
    RobotRuntime,
    RuntimeConfig,
    SimParams,
)
from stigmax.robot.serial_link import SerialLink, open_link
from stigmax.robot.world import FoodWorld, Layout

__all__ = ["RobotStats", "SimulatedRobot", "SwarmResult", "run_simulated_swarm", "start_poses"]

log = logging.getLogger(__name__)
_NEIGHBOURS = FEATURES.index("neighbours")
_TELEMETRY_WAIT_S = 5.0  # lockstep: longest wall wait for a state frame already sent (a hang guard)
_LOCKSTEP_ACK_TIMEOUT_S = 0.5  # lockstep: nothing simulated waits on an ack, so be patient


def start_poses(
    n: int, nest: tuple[float, float], nest_radius: float, seed: int = 0
) -> list[tuple[float, float, float]]:
    """``n`` poses inside the nest: a sunflower spiral over 60% of its radius (spread out, all
    inside), random headings; as the simulator starts its agents in and around the nest."""
    rng = np.random.default_rng(seed)
    golden = math.pi * (3.0 - math.sqrt(5.0))
    out = []
    for i in range(n):
        r = 0.6 * nest_radius * math.sqrt((i + 0.5) / n)
        a = i * golden
        heading = float(rng.uniform(-math.pi, math.pi))
        out.append((nest[0] + r * math.cos(a), nest[1] + r * math.sin(a), heading))
    return out


def _wheel_speed_needed(p: SimParams, wheel_base: float) -> float:
    """The fastest wheel of any of the simulator's moves at control period ``p.dt``."""
    v, w_veer, w_rot = p.speed / p.dt, p.turn_rate / p.dt, p.sharp_turn / p.dt
    return max(v + w_veer * wheel_base / 2.0, w_rot * wheel_base / 2.0)


@dataclasses.dataclass
class RobotStats:
    """What one simulated robot did.

    ``max_pheromone`` and ``max_neighbours`` are the largest pheromone-antenna and neighbour
    features its policy saw: both are only non-zero if Mission Control's patches reached it.
    ``stale_steps``: lockstep steps taken without the newest telemetry (it never arrived).
    """

    robot_id: str
    steps: int = 0
    acted: int = 0
    deposits: int = 0
    grips: int = 0
    max_pheromone: float = 0.0
    max_neighbours: float = 0.0
    unacked: int = 0
    failed_sends: int = 0
    stale_steps: int = 0
    serial: dict[str, int] = dataclasses.field(default_factory=dict)
    mcu: dict[str, int] = dataclasses.field(default_factory=dict)
    error: str | None = None


@dataclasses.dataclass
class SwarmResult:
    """What a simulated swarm run did.

    Attributes:
        delivered: items brought into the nest.
        pickups: items picked up.
        items: items in the world.
        seconds: wall-clock duration of the control loops.
        robots: per-robot :class:`RobotStats`.
        sim_seconds: simulated seconds the physics ran (lockstep: control steps times ``dt``).
    """

    delivered: int
    pickups: int
    items: int
    seconds: float
    robots: list[RobotStats]
    sim_seconds: float = 0.0

    @property
    def deposits(self) -> int:
        """Deposits sent to Mission Control by all robots."""
        return sum(r.deposits for r in self.robots)

    @property
    def unacked(self) -> int:
        """Deposits Mission Control never acknowledged (0 unless it was unreachable)."""
        return sum(r.unacked for r in self.robots)

    @property
    def errors(self) -> list[str]:
        """Robots whose control loop failed, with why."""
        return [f"{r.robot_id}: {r.error}" for r in self.robots if r.error]

    def summary(self) -> str:
        """One line for people."""
        acted = sum(r.acted for r in self.robots)
        crc = sum(r.serial.get("crc_errors", 0) for r in self.robots)
        retries = sum(r.serial.get("resent", 0) for r in self.robots)
        return (
            f"{len(self.robots)} robots, {self.seconds:.1f} s ({self.sim_seconds:.1f} s "
            f"simulated), {acted} control steps: "
            f"{self.delivered}/{self.items} items delivered ({self.pickups} picked up), "
            f"{self.deposits} deposits ({self.unacked} un-acked), serial: {crc} bad frames, "
            f"{retries} resends; {len(self.errors)} robot failures"
        )


class SimulatedRobot:
    """One robot: a simulated MCU on a pty, the serial link, the Mission Control link, the
    runtime, and (in real time) a control thread. Start with :meth:`start`, end with :meth:`stop`.

    ``realtime=False``: the MCU runs no physics of its own and there is no control thread; the
    owner alternates :meth:`advance` (physics) and :meth:`control_step` (one runtime step on the
    telemetry that physics produced), as :func:`run_simulated_swarm` does in lockstep.
    """

    def __init__(
        self,
        robot_id: str,
        token: str,
        url: str | None,
        policy: RobotPolicy,
        params: SimParams,
        world: FoodWorld,
        layout: Layout,
        pose: tuple[float, float, float],
        *,
        loop: LoopThread | None = None,
        seed: int = 0,
        esp32: Mapping[str, Any] | None = None,
        realtime: bool = True,
        tls_ca: str | os.PathLike[str] | None = None,
    ) -> None:
        self.robot_id = robot_id
        self.tls_ca = tls_ca
        self.params = params
        self.realtime = bool(realtime)
        radius = params.agent_radius
        wheel_base = 1.6 * radius
        opts: dict[str, Any] = {
            "physics_hz": max(50.0, 10.0 / params.dt),
            "telemetry_hz": max(5.0, 2.0 / params.dt),
            "wheel_base": wheel_base,
            "wheel_radius": 0.3 * radius,
            "max_wheel_speed": 1.25 * _wheel_speed_needed(params, wheel_base),
            "watchdog_s": max(0.5, 5.0 * params.dt),
            "arena": (layout.arena_size, layout.arena_size),
            "obstacles": layout.circles,
            "start_pose": pose,
            "robot_radius": radius,
            "tof_range": params.ray_range,
            "seed": seed,
            "gripper": world,
        }
        if layout.rects:
            opts["rects"] = layout.rects
        opts.update(esp32 or {})
        opts["physics_hz"] = max(opts["physics_hz"], opts["telemetry_hz"])
        opts["realtime"] = self.realtime
        self.mcu = SimulatedEsp32(**opts)
        self.world = world
        self.url, self.token, self.policy = url, token, policy
        self._loop = loop
        self.link: SerialLink | None = None
        self.mission: MissionLink | None = None
        self.runtime: RobotRuntime | None = None
        self.stats = RobotStats(robot_id)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pose0 = pose

    def _nest_fix(self) -> tuple[float, float] | None:
        x, y, _ = self.mcu.pose
        nx, ny = self.params.nest
        return (x, y) if math.hypot(x - nx, y - ny) <= self.params.nest_radius else None

    def start(self) -> None:
        """Boots the MCU, opens the serial port, connects to Mission Control, starts the loop
        (in real time; in lockstep the owner steps the robot)."""
        self.mcu.start()
        if self.realtime:
            self.link = open_link(self.mcu.port)
        else:
            self.link = open_link(self.mcu.port, ack_timeout=_LOCKSTEP_ACK_TIMEOUT_S)
        self.link.ping()  # the MCU answers with a hello (constants, scan angles, gripper)
        if self.url is not None:
            self.mission = MissionLink(
                self.url, self.robot_id, self.token, loop=self._loop, tls_ca=self.tls_ca
            )
            self.mission.connect()
            self.mission.check_params(self.params)
        self.policy.reset()  # a fresh episode, whatever the policy did before
        self.runtime = RobotRuntime(
            self.policy,
            ObservationBuilder(self.params),
            self.link,
            self.mission,
            config=RuntimeConfig(
                tof_max_range=self.params.ray_range,
                contact_distance=self.params.agent_radius * 1.05,
                start_pose=self._pose0,
            ),
            food_sensor=self.world.camera(lambda: self.mcu.pose),
            position_fix=self._nest_fix,
        )
        if self.realtime:
            self._thread = threading.Thread(
                target=self._run, name=f"robot-{self.robot_id}", daemon=True
            )
            self._thread.start()

    def advance(self, seconds: float) -> None:
        """Lockstep: runs the MCU's physics for ``seconds`` of simulated time."""
        self.mcu.advance(seconds)

    def control_step(self) -> bool:
        """One runtime step, counted in :attr:`stats`; False once the robot has failed.

        In lockstep it first reads the telemetry the last :meth:`advance` sent, so the policy
        acts on the pose the physics reached, not on whatever the pty had delivered so far.
        """
        if self.stats.error is not None:
            return False
        assert self.runtime is not None and self.link is not None
        try:
            if not self.realtime:
                link, want = self.link, self.mcu.last_state_seq
                fresh = want is None or link.wait(
                    lambda: (link.latest_state or {}).get("seq") == want, _TELEMETRY_WAIT_S
                )
                self.stats.stale_steps += int(not fresh)
            res = self.runtime.step()
        except Exception as exc:  # one robot's failure must not take the swarm down
            log.exception("robot %s: control loop failed", self.robot_id)
            self.stats.error = f"{type(exc).__name__}: {exc}"
            return False
        self.stats.steps += 1
        self.stats.acted += int(res.acted)
        self.stats.deposits += int(res.deposited)
        self.stats.grips += int(res.grip is not None)
        if res.obs is not None:
            self.stats.max_pheromone = max(self.stats.max_pheromone, float(res.obs[1:5].max()))
            self.stats.max_neighbours = max(self.stats.max_neighbours, float(res.obs[_NEIGHBOURS]))
        return True

    def _run(self) -> None:
        """The real-time control thread: a step every ``dt`` of the wall clock."""
        period = self.params.dt
        next_t = time.monotonic()
        while not self._stop.is_set() and self.control_step():
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()

    def stop(self, drain_s: float = 5.0) -> RobotStats:
        """Stops the loop and the motors, drains the deposits, closes everything."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10.0)
        if self.link is not None:
            with contextlib.suppress(Exception):
                self.link.stop()
            self.stats.serial = dict(self.link.stats)
            self.link.close()
        if self.mission is not None:
            self.stats.unacked = self.mission.close(drain_s)
            self.stats.failed_sends = self.mission.failed_sends
        self.stats.mcu = dict(self.mcu.stats)
        self.mcu.stop()
        return self.stats


def _finished(
    t: float,
    duration_s: float | None,
    until_delivered: int | None,
    world: FoodWorld,
    robots: list[SimulatedRobot],
) -> bool:
    if duration_s is not None and t >= duration_s - 1e-9:
        return True
    if until_delivered is not None and world.delivered >= until_delivered:
        return True
    return all(r.stats.error for r in robots)


def _run_realtime(
    robots: list[SimulatedRobot],
    world: FoodWorld,
    duration_s: float | None,
    until_delivered: int | None,
    progress: Callable[[FoodWorld, float], None] | None,
) -> float:
    """Watches the robots' control threads; returns the wall seconds they ran."""
    t0 = time.monotonic()
    next_report = 1.0
    while not _finished(time.monotonic() - t0, duration_s, until_delivered, world, robots):
        elapsed = time.monotonic() - t0
        if progress is not None and elapsed >= next_report:
            progress(world, elapsed)
            next_report += 1.0
        time.sleep(0.05)
    return time.monotonic() - t0


def _run_lockstep(
    robots: list[SimulatedRobot],
    world: FoodWorld,
    dt: float,
    duration_s: float | None,
    until_delivered: int | None,
    progress: Callable[[FoodWorld, float], None] | None,
) -> float:
    """Alternates ``dt`` of physics on every MCU with one control step of every robot, in robot
    order; returns the simulated seconds run."""
    steps = 0
    next_report = 1.0
    while not _finished(steps * dt, duration_s, until_delivered, world, robots):
        if progress is not None and steps * dt >= next_report - 1e-9:
            progress(world, steps * dt)
            next_report += 1.0
        for r in robots:
            r.advance(dt)
        for r in robots:
            r.control_step()
        steps += 1
    return steps * dt


def run_simulated_swarm(
    url: str | None,
    tokens: Mapping[str, str],
    policy_factory: Callable[[int], RobotPolicy],
    params: SimParams,
    layout: Layout,
    *,
    duration_s: float | None = None,
    until_delivered: int | None = None,
    seed: int = 0,
    esp32: Mapping[str, Any] | None = None,
    progress: Callable[[FoodWorld, float], None] | None = None,
    realtime: bool = True,
    tls_ca: str | os.PathLike[str] | None = None,
) -> SwarmResult:
    """Runs one simulated robot per entry of ``tokens`` against Mission Control at ``url``.

    Args:
        url: Mission Control's robot endpoint; None runs without it (no pheromone, no neighbours).
        tokens: robot_id -> token, one robot each, in this order.
        policy_factory: ``i -> policy`` for robot ``i`` (each robot needs its own memory).
        params: the robots' :class:`SimParams` (already scaled to ``layout``'s arena and ``dt``).
        layout: the arena (items, nest, obstacles) in the same metres.
        duration_s: stop after this many seconds; ``until_delivered``: stop once this many items
            are home. At least one of them must be given; whichever comes first ends the run.
        seed: start headings, MCU noise.
        esp32: overrides of the :class:`~stigmax.robot.esp32_sim.SimulatedEsp32` arguments.
        progress: called about once a second with the world and the elapsed seconds.
        realtime: True: each robot's loop runs on its own thread every ``dt`` of the wall clock,
            and ``duration_s`` and ``progress`` count wall seconds. False (lockstep): the calling
            thread runs ``dt`` of physics on every MCU, then one control step of every robot, and
            so on; ``duration_s`` and ``progress`` count simulated seconds, so every robot takes
            exactly ``duration_s / dt`` steps whatever the machine's speed or load. Mission
            Control still ticks on its own (wall) clock.
        tls_ca: PEM CA file that a ``wss://`` server's certificate must verify against (None:
            the system's CAs).
    """
    if duration_s is None and until_delivered is None:
        raise ValueError("give duration_s or until_delivered, or the swarm would never stop")
    if duration_s is not None and not duration_s > 0:
        raise ValueError(f"duration_s must be > 0 s, got {duration_s!r}")
    if not tokens:
        raise ValueError("tokens is empty: give one robot_id -> token per simulated robot")
    world = FoodWorld.from_layout(layout, params.pickup_radius, params.food_sense_radius)
    poses = start_poses(len(tokens), layout.nest, layout.nest_radius, seed)
    loop = LoopThread() if url is not None else None
    robots = [
        SimulatedRobot(
            rid, tok, url, policy_factory(i), params, world, layout, poses[i],
            loop=loop, seed=seed + i, esp32=esp32, realtime=realtime, tls_ca=tls_ca,
        )
        for i, (rid, tok) in enumerate(tokens.items())
    ]  # fmt: skip
    started: list[SimulatedRobot] = []
    seconds = sim_seconds = 0.0
    try:
        for r in robots:
            r.start()
            started.append(r)
        t0 = time.monotonic()
        if realtime:
            seconds = _run_realtime(started, world, duration_s, until_delivered, progress)
        else:
            sim_seconds = _run_lockstep(
                started, world, params.dt, duration_s, until_delivered, progress
            )
            seconds = time.monotonic() - t0
    finally:
        stats = [r.stop() for r in started]
        if loop is not None:
            loop.close()
    if realtime:
        sim_seconds = max((r.mcu.sim_time for r in started), default=0.0)
    stats += [r.stats for r in robots if r not in started]
    return SwarmResult(world.delivered, world.pickups, world.total, seconds, stats, sim_seconds)
