"""A simulated ESP32 on a pseudo-terminal, so the robot stack runs and is tested without hardware.

:class:`SimulatedEsp32` answers the serial protocol (:class:`~stigmax.robot.mcu_protocol.McuProtocol`)
on a pty and drives a differential-drive robot in a walled arena with obstacles: encoders, a
scanning ToF sensor, an optional gripper against a shared world (:class:`Gripper`), and injectable
faults. Physics runs in fixed ticks, either against a clock (real time) or only when the owner
steps it (``realtime=False``: simulated time). See ``docs/robot.md``.
"""

from __future__ import annotations

import math
import os
import random
import select
import threading
import time
import tty
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from stigmax.robot.framing import FRAME_START, MAX_RAYS
from stigmax.robot.mcu_protocol import McuProtocol

__all__ = ["Gripper", "SimulatedEsp32", "cast_ray", "integrate_pose", "wrap_angle"]

_TX_CAP = 64 * 1024  # bytes of unsent output kept while the host is not reading
_MAX_CATCHUP = 10  # physics ticks run back to back when the thread was held up
_IO_WAIT_S = 0.05  # longest select() wait of the I/O thread when no physics tick is due


class Gripper(Protocol):
    """The world's side of the simulated gripper: which items exist and which one is in reach.

    Why a protocol: the items belong to the world (a foraging arena with food and a nest), which
    many :class:`SimulatedEsp32` instances share, each on its own thread. The simulator only knows
    when its servo closes or opens and where the robot truly is; the world decides reach and does
    its own locking. Both methods are called from the simulator's thread while it holds its own
    lock, so they must not call back into that :class:`SimulatedEsp32` (its lock is re-entrant for
    that thread, but another simulator's is not: keep world calls free of simulator calls).
    """

    def grab(self, x: float, y: float) -> bool:
        """The gripper closed at the robot's true position ``(x, y)`` (m) holding nothing.

        Returns whether an item was taken (the world removes it from the floor); False when
        nothing was in reach, and the robot may try again later.
        """
        ...

    def release(self, x: float, y: float) -> None:
        """The gripper opened at ``(x, y)`` (m) while holding an item; the world takes it back
        (e.g. delivered when in the nest, dropped on the floor elsewhere)."""
        ...


def wrap_angle(a: float) -> float:
    """``a`` wrapped to ``[-pi, pi)``."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def integrate_pose(
    x: float,
    y: float,
    heading: float,
    v_left: float,
    v_right: float,
    wheel_base: float,
    dt: float,
) -> tuple[float, float, float]:
    """The pose after ``dt`` seconds at constant wheel speeds: the exact circular arc.

    Written as chord = ``v dt sinc(w dt / 2)`` along ``heading + w dt / 2``, which is exact and has no
    0/0 at straight-line motion (the textbook ``R (sin - sin)`` form loses precision there).
    """
    v = 0.5 * (v_left + v_right)
    dtheta = (v_right - v_left) / wheel_base * dt
    half = 0.5 * dtheta
    sinc = 1.0 if abs(half) < 1e-9 else math.sin(half) / half
    chord = v * dt * sinc
    mid = heading + half
    return x + chord * math.cos(mid), y + chord * math.sin(mid), wrap_angle(heading + dtheta)


def cast_ray(
    x: float,
    y: float,
    angle: float,
    arena: tuple[float, float],
    obstacles: Sequence[tuple[float, float, float]],
    max_range: float,
    rects: Sequence[tuple[float, float, float, float]] = (),
) -> float:
    """Distance from ``(x, y)`` along world angle ``angle`` to the first wall or obstacle.

    ``obstacles`` are circles ``(cx, cy, r)``, ``rects`` axis-aligned boxes
    ``(x_min, y_min, x_max, y_max)``. Returns ``max_range`` when nothing is hit within it (what
    the ToF sensor reports for "no echo"), and 0 when the origin is inside an obstacle.
    """
    dx, dy = math.cos(angle), math.sin(angle)
    width, height = arena
    t = math.inf
    if dx > 1e-12:
        t = min(t, (width - x) / dx)
    elif dx < -1e-12:
        t = min(t, -x / dx)
    if dy > 1e-12:
        t = min(t, (height - y) / dy)
    elif dy < -1e-12:
        t = min(t, -y / dy)
    for cx, cy, r in obstacles:
        ox, oy = x - cx, y - cy
        c = ox * ox + oy * oy - r * r
        if c <= 0.0:
            return 0.0
        b = ox * dx + oy * dy
        disc = b * b - c
        if disc < 0.0 or b > 0.0:  # misses, or the circle is behind the origin
            continue
        t = min(t, -b - math.sqrt(disc))
    for x0, y0, x1, y1 in rects:  # slab method
        if x0 <= x <= x1 and y0 <= y <= y1:
            return 0.0
        t_near, t_far = -math.inf, math.inf
        for o, d, lo, hi in ((x, dx, x0, x1), (y, dy, y0, y1)):
            if abs(d) < 1e-12:
                if not lo <= o <= hi:
                    t_near = math.inf
                    break
                continue
            a, b = (lo - o) / d, (hi - o) / d
            t_near, t_far = max(t_near, min(a, b)), min(t_far, max(a, b))
        if t_near <= t_far and t_near >= 0.0:
            t = min(t, t_near)
    return min(max(t, 0.0), max_range)


def _is_finite_number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def _non_negative(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        raise ValueError(f"{name} must be a number >= 0, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def _check_circles(obstacles: Sequence[Sequence[float]]) -> tuple[tuple[float, float, float], ...]:
    out = []
    for i, o in enumerate(obstacles):
        if len(o) != 3:
            raise ValueError(f"obstacles[{i}] must be (cx, cy, radius) in m, got {o!r}")
        out.append(
            (
                _non_negative(f"obstacles[{i}] cx", o[0]),
                _non_negative(f"obstacles[{i}] cy", o[1]),
                _positive(f"obstacles[{i}] radius", o[2]),
            )
        )
    return tuple(out)


def _check_rects(
    rects: Sequence[Sequence[float]],
) -> tuple[tuple[float, float, float, float], ...]:
    out = []
    for i, r in enumerate(rects):
        if (
            len(r) != 4
            or not all(_is_finite_number(v) for v in r)
            or not (r[0] < r[2] and r[1] < r[3])
        ):
            raise ValueError(
                f"rects[{i}] must be (x_min, y_min, x_max, y_max) in m with min < max, got {r!r}"
            )
        out.append((float(r[0]), float(r[1]), float(r[2]), float(r[3])))
    return tuple(out)


def _scan_angles(
    n_rays: int, tof_fov_deg: float, tof_angles: Sequence[float] | None
) -> tuple[float, ...]:
    """The ToF scan angles (rad, rounded to 1e-6): explicit, or ``n_rays`` over the field of view."""
    if tof_angles is None:
        if isinstance(n_rays, bool) or not isinstance(n_rays, int) or not 1 <= n_rays <= MAX_RAYS:
            raise ValueError(f"n_rays must be an integer in 1..{MAX_RAYS}, got {n_rays!r}")
        fov = math.radians(_non_negative("tof_fov_deg", tof_fov_deg))
        angles = [0.0] if n_rays == 1 else list(np.linspace(-fov / 2, fov / 2, n_rays))
    else:
        angles = [float(a) for a in tof_angles]
        if not 1 <= len(angles) <= MAX_RAYS:
            raise ValueError(f"tof_angles must have 1..{MAX_RAYS} angles, got {len(angles)}")
        for i, a in enumerate(angles):
            if not -math.pi <= a <= math.pi:
                raise ValueError(f"tof_angles[{i}] must be in [-pi, pi] rad, got {a!r}")
    return tuple(round(float(a), 6) for a in angles)


class SimulatedEsp32:
    """A fake ESP32 speaking the serial protocol on a pty, with a simulated robot behind it.

    Use as a context manager (or :meth:`start` / :meth:`stop`) and open :attr:`port` with
    :func:`~stigmax.robot.serial_link.open_link`. Without :meth:`start`, :meth:`step` advances the
    physics by hand (deterministic tests; telemetry then just piles up unsent).

    At start it sends a ``hello`` (scan angles and robot constants); it sends another after every
    ``ping``, because a host that opens the port later (pyserial flushes the input on open) would
    otherwise never see one. ``state`` telemetry goes out every ``1 / telemetry_hz`` seconds.

    Time: physics runs in fixed ticks of ``1 / physics_hz`` simulated seconds; :attr:`sim_time` is
    the tick count over ``physics_hz``, and the protocol's watchdog and ``ms`` use it. With
    ``realtime=True`` the started thread schedules ticks against ``clock`` (missed ticks are caught
    up, up to 10 at a time), so simulated time tracks that clock. With ``realtime=False`` the
    thread only serves the pty and simulated time moves only through :meth:`step` and
    :meth:`advance`: a test (or a lockstep swarm) decides exactly how much time passes, however
    slow the machine is.

    Args:
        physics_hz: physics ticks per second.
        telemetry_hz: ``state`` frames per second (at most ``physics_hz``).
        wheel_base: distance between the wheels, m.
        wheel_radius: m.
        ticks_per_rev: encoder ticks per wheel revolution.
        max_wheel_speed: commands are clamped to +-this, m/s.
        watchdog_s: host silence before the motors stop, s.
        arena: (width, height) of the walled arena, m.
        obstacles: circles ``(cx, cy, radius)``, m.
        rects: axis-aligned boxes ``(x_min, y_min, x_max, y_max)``, m.
        start_pose: ``(x, y, heading)``; the robot disc must start clear of walls and obstacles.
        robot_radius: radius of the robot's disc for collisions, m.
        n_rays: number of ToF scan angles, evenly spread over ``tof_fov_deg``; ignored if
            ``tof_angles`` is given.
        tof_fov_deg: total scan field of view, degrees (120 gives -60, -30, 0, 30, 60 for 5 rays).
        tof_angles: explicit scan angles relative to the heading, radians.
        tof_range: longest distance reported (also the "no echo" reading), m.
        tof_noise_std: std of Gaussian noise added to each reading, m (readings stay in range).
        wheel_noise_std: std of multiplicative noise on each wheel's speed per tick.
        seed: seeds the noise generator (numpy) and the fault-injection positions.
        gripper: the world's item logic; with one, ``hello`` carries ``"grip": true``, every
            ``state`` carries ``hold``, and applied ``grip`` frames call :meth:`Gripper.grab`
            (``close: true`` while holding nothing) or :meth:`Gripper.release` (``close: false``
            while holding) at the true position. None: no gripper, ``grip`` frames are acked and
            ignored, and neither field is sent (as on an ESP32 without the servo).
        realtime: True: the thread runs the physics on ``clock``; False: only :meth:`step` and
            :meth:`advance` do (see Time above).
        clock: monotonic seconds the real-time thread schedules ticks on.
    """

    def __init__(
        self,
        *,
        physics_hz: float = 100.0,
        telemetry_hz: float = 20.0,
        wheel_base: float = 0.1,
        wheel_radius: float = 0.02,
        ticks_per_rev: int = 360,
        max_wheel_speed: float = 0.3,
        watchdog_s: float = 0.5,
        arena: tuple[float, float] = (2.0, 2.0),
        obstacles: Sequence[tuple[float, float, float]] = (),
        rects: Sequence[tuple[float, float, float, float]] = (),
        start_pose: tuple[float, float, float] = (1.0, 1.0, 0.0),
        robot_radius: float = 0.05,
        n_rays: int = 5,
        tof_fov_deg: float = 120.0,
        tof_angles: Sequence[float] | None = None,
        tof_range: float = 2.0,
        tof_noise_std: float = 0.0,
        wheel_noise_std: float = 0.0,
        seed: int = 0,
        gripper: Gripper | None = None,
        realtime: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.physics_hz = _positive("physics_hz", physics_hz)
        self.telemetry_hz = _positive("telemetry_hz", telemetry_hz)
        if self.telemetry_hz > self.physics_hz:
            raise ValueError(
                f"telemetry_hz ({telemetry_hz}) must be <= physics_hz ({physics_hz}): telemetry "
                "is sent from physics ticks"
            )
        self.wheel_base = _positive("wheel_base", wheel_base)
        self.wheel_radius = _positive("wheel_radius", wheel_radius)
        if (
            isinstance(ticks_per_rev, bool)
            or not isinstance(ticks_per_rev, int)
            or ticks_per_rev < 1
        ):
            raise ValueError(f"ticks_per_rev must be a positive integer, got {ticks_per_rev!r}")
        self.ticks_per_rev = ticks_per_rev
        self.max_wheel_speed = _non_negative("max_wheel_speed", max_wheel_speed)
        self.watchdog_s = _positive("watchdog_s", watchdog_s)
        if len(arena) != 2:
            raise ValueError(f"arena must be (width, height) in m, got {arena!r}")
        self.arena = (_positive("arena width", arena[0]), _positive("arena height", arena[1]))
        self.robot_radius = _positive("robot_radius", robot_radius)
        self.obstacles = _check_circles(obstacles)
        self.rects = _check_rects(rects)
        self.tof_angles = _scan_angles(n_rays, tof_fov_deg, tof_angles)
        self.tof_range = _positive("tof_range", tof_range)
        self.tof_noise_std = _non_negative("tof_noise_std", tof_noise_std)
        self.wheel_noise_std = _non_negative("wheel_noise_std", wheel_noise_std)

        x, y, heading = (float(v) for v in start_pose)
        if self._collide(x, y) != (x, y):
            raise ValueError(
                f"start_pose {start_pose!r} puts the robot (radius {robot_radius} m) into a wall "
                "or an obstacle"
            )
        self._pose = (x, y, wrap_angle(heading))
        self._rng = np.random.default_rng(seed)
        self._fault_rng = random.Random(seed)
        self.realtime = bool(realtime)
        self._clock = clock
        self._sim_time = 0.0
        self._last_state_seq: int | None = None
        self._next_telemetry = 0.0
        self._travel = [0.0, 0.0]  # metres rolled by each wheel
        self._lock = threading.RLock()
        self.gripper = gripper
        self._holding = False
        hello: dict[str, Any] = {
            "ang": list(self.tof_angles),
            "tpr": self.ticks_per_rev,
            "wr": self.wheel_radius,
            "wb": self.wheel_base,
            "vmax": self.max_wheel_speed,
            "wd_ms": max(1, round(self.watchdog_s * 1000)),
        }
        if gripper is not None:
            hello["grip"] = True
        self.protocol = McuProtocol(
            watchdog_s=self.watchdog_s,
            max_wheel_speed=self.max_wheel_speed,
            clock=lambda: self._sim_time,
            hello=hello,
            on_grip=self._on_grip if gripper is not None else None,
        )
        self._tx = bytearray()
        self._corrupt = 0
        self._counts = dict.fromkeys(("ticks", "corrupted", "tx_dropped", "overruns"), 0)
        self._master: int | None = None
        self._slave: int | None = None
        self._port: str | None = None
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()
        self._error: BaseException | None = None

    # ----------------------------------------------------------------------------- observation
    @property
    def port(self) -> str:
        """The pty slave path for the host to open, e.g. ``/dev/pts/3`` (after :meth:`start`)."""
        if self._port is None:
            raise RuntimeError("SimulatedEsp32 is not started; call start() or use it in a with")
        return self._port

    @property
    def pose(self) -> tuple[float, float, float]:
        """The true pose ``(x, y, heading)``: m, m, rad."""
        with self._lock:
            return self._pose

    @property
    def wheel_speeds(self) -> tuple[float, float]:
        """The commanded (clamped, watchdog-applied) wheel speeds, m/s, before noise."""
        with self._lock:
            return self.protocol.wheel_speeds

    @property
    def encoders(self) -> tuple[int, int]:
        """Cumulative encoder ticks (left, right), as in the ``state`` frame."""
        with self._lock:
            return self._ticks(0), self._ticks(1)

    @property
    def holding(self) -> bool:
        """Whether the gripper holds an item (the ``hold`` telemetry field); always False without
        a gripper."""
        with self._lock:
            return self._holding

    @property
    def gripper_closed(self) -> bool:
        """The last commanded gripper state (True = closed), whether or not it caught anything."""
        with self._lock:
            return self.protocol.gripper_closed

    @property
    def sim_time(self) -> float:
        """Simulated seconds since construction: physics ticks over ``physics_hz``."""
        with self._lock:
            return self._sim_time

    @property
    def last_state_seq(self) -> int | None:
        """The MCU seq of the newest ``state`` frame sent (None before the first): a host that
        has read the frame with this seq is up to date with the physics."""
        with self._lock:
            return self._last_state_seq

    @property
    def stats(self) -> dict[str, int]:
        """Simulator counters: ``ticks``, ``corrupted`` and ``tx_dropped`` outgoing frames,
        ``overruns`` (the thread fell too far behind and skipped time), plus the protocol's."""
        with self._lock:
            return {**self._counts, **self.protocol.stats}

    def scan(self) -> list[float]:
        """One ToF sweep from the current pose, m, noise included (what ``state`` reports)."""
        with self._lock:
            x, y, heading = self._pose
            out = []
            for a in self.tof_angles:
                d = cast_ray(
                    x, y, heading + a, self.arena, self.obstacles, self.tof_range, self.rects
                )
                if self.tof_noise_std:
                    d = min(max(d + self._rng.normal(0.0, self.tof_noise_std), 0.0), self.tof_range)
                out.append(round(d, 4))
            return out

    # --------------------------------------------------------------------------- fault injection
    def corrupt_next(self, n: int) -> None:
        """Flips one bit in each of the next ``n`` outgoing frames (their CRC then fails)."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"n must be an integer >= 0, got {n!r}")
        with self._lock:
            self._corrupt += n

    def drop_next(self, n: int) -> None:
        """Silently ignores the next ``n`` incoming frames, so the host's ack wait times out."""
        with self._lock:
            self.protocol.drop_next(n)

    # --------------------------------------------------------------------------------- physics
    def step(self) -> None:
        """One physics tick: watchdog, wheel noise, pose, collisions, encoders, telemetry."""
        with self._lock:
            dt = 1.0 / self.physics_hz
            self._counts["ticks"] += 1
            self._sim_time = self._counts["ticks"] / self.physics_hz  # no drift from summing dt
            self.protocol.check_watchdog()
            v_left, v_right = self.protocol.wheel_speeds
            if self.wheel_noise_std and (v_left or v_right):
                n_l, n_r = self._rng.normal(0.0, self.wheel_noise_std, 2)
                v_left *= 1.0 + n_l
                v_right *= 1.0 + n_r
            x, y, heading = integrate_pose(*self._pose, v_left, v_right, self.wheel_base, dt)
            x, y = self._collide(x, y)
            self._pose = (x, y, heading)
            self._travel[0] += v_left * dt
            self._travel[1] += v_right * dt
            if self._sim_time + 1e-9 >= self._next_telemetry:
                self._next_telemetry += 1.0 / self.telemetry_hz
                hold = self._holding if self.gripper is not None else None
                self._last_state_seq = self.protocol.next_frame_seq
                frame = self.protocol.state_frame(self._ticks(0), self._ticks(1), self.scan(), hold)
                self._queue(frame)

    def advance(self, seconds: float) -> int:
        """Runs the physics for ``seconds`` of simulated time (rounded to whole ticks) and, when
        started, sends the telemetry at once; returns the ticks run.

        The way to move time with ``realtime=False``; with a real-time thread running too, both
        advance the same simulation.
        """
        ticks = round(_non_negative("seconds", seconds) * self.physics_hz)
        with self._lock:
            for _ in range(ticks):
                self.step()
            if self._master is not None:
                self._flush()
        return ticks

    def _on_grip(self, close: bool) -> None:
        """Carries out an applied ``grip`` frame (the protocol calls it once per new seq).

        Runs inside :meth:`McuProtocol.feed`, which the firmware thread calls under the lock; the
        lock is taken again (re-entrant) so a test feeding :attr:`protocol` by hand is safe too.
        The world acts at once, before the ack goes out, so a host that got its ack sees the result
        in the very next ``state``. A close while holding and an open while empty change nothing.
        """
        assert self.gripper is not None
        with self._lock:
            x, y, _ = self._pose
            if close and not self._holding:
                self._holding = bool(self.gripper.grab(x, y))
            elif not close and self._holding:
                self.gripper.release(x, y)
                self._holding = False

    def _ticks(self, wheel: int) -> int:
        turns = self._travel[wheel] / (2.0 * math.pi * self.wheel_radius)
        return math.floor(turns * self.ticks_per_rev)

    def _collide(self, x: float, y: float) -> tuple[float, float]:
        """Clamps the robot's disc out of the walls and the obstacles (no bounce, no slide-back)."""
        rr = self.robot_radius
        width, height = self.arena
        x, y = min(max(x, rr), width - rr), min(max(y, rr), height - rr)
        for cx, cy, r in self.obstacles:
            dx, dy = x - cx, y - cy
            d = math.hypot(dx, dy)
            if d < r + rr:
                if d == 0.0:
                    dx, dy, d = 1.0, 0.0, 1.0
                x, y = cx + dx / d * (r + rr), cy + dy / d * (r + rr)
        for x0, y0, x1, y1 in self.rects:
            # Nearest point of the box; push the disc out along the line to it (or, from inside,
            # out of the nearest face).
            nx, ny = min(max(x, x0), x1), min(max(y, y0), y1)
            dx, dy = x - nx, y - ny
            d = math.hypot(dx, dy)
            if d >= rr:
                continue
            if d > 0.0:
                x, y = nx + dx / d * rr, ny + dy / d * rr
            else:
                faces = ((x - x0, -1, 0), (x1 - x, 1, 0), (y - y0, 0, -1), (y1 - y, 0, 1))
                gap, fx, fy = min(faces)
                x, y = x + fx * (gap + rr), y + fy * (gap + rr)
        return min(max(x, rr), width - rr), min(max(y, rr), height - rr)

    # ------------------------------------------------------------------------------------- I/O
    def _queue(self, frame: bytes) -> None:
        if self._corrupt:
            self._corrupt -= 1
            self._counts["corrupted"] += 1
            buf = bytearray(frame)
            star = buf.rindex(b"*")
            i = self._fault_rng.randrange(len(FRAME_START), star)  # keep the frame start intact
            buf[i] ^= 0x01
            frame = bytes(buf)
        if len(self._tx) + len(frame) > _TX_CAP:
            self._counts["tx_dropped"] += 1
            return
        self._tx += frame

    def _flush(self) -> None:
        with self._lock:
            while self._tx and self._master is not None:
                try:
                    n = os.write(self._master, self._tx)
                except BlockingIOError:
                    return
                del self._tx[:n]

    def start(self) -> SimulatedEsp32:
        """Opens the pty, queues the boot ``hello`` and starts the firmware thread."""
        if self._thread is not None:
            raise RuntimeError("SimulatedEsp32 already started")
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: bytes pass through untouched
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._port = os.ttyname(slave)
        with self._lock:
            self._queue(self.protocol.hello_frame())
        self._stop_event.clear()
        self._thread = threading.Thread(target=self._run, name="SimulatedEsp32", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stops the thread and closes the pty.

        Raises:
            RuntimeError: the firmware thread died with an exception (chained).
        """
        if self._thread is not None:
            self._stop_event.set()
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:  # advance() may be flushing from another thread
            fds, self._master, self._slave = (self._master, self._slave), None, None
            self._port = None
        for fd in fds:
            if fd is not None:
                os.close(fd)
        if self._error is not None:
            error, self._error = self._error, None
            raise RuntimeError("the simulated ESP32 thread failed") from error

    def __enter__(self) -> SimulatedEsp32:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as e:  # surfaced by stop()
            self._error = e

    def _loop(self) -> None:
        """The firmware's main loop: serve the pty and, in real time, run the physics ticks due."""
        assert self._master is not None
        master = self._master
        period = 1.0 / self.physics_hz
        next_tick = self._clock() + period
        while not self._stop_event.is_set():
            self._flush()
            if self.realtime:
                wait = min(max(0.0, next_tick - self._clock()), period)
            else:
                wait = _IO_WAIT_S
            writing = [master] if self._tx else []  # the host is slow to read: wait to write
            readable, _, _ = select.select([master], writing, [], wait)
            if readable:
                try:
                    data = os.read(master, 4096)
                except (BlockingIOError, InterruptedError):
                    data = b""
                if data:
                    with self._lock:
                        for frame in self.protocol.feed(data):
                            self._queue(frame)
            if self.realtime:
                next_tick = self._run_due_ticks(next_tick, period)

    def _run_due_ticks(self, next_tick: float, period: float) -> float:
        """Runs the ticks ``clock`` says are due (at most 10); returns when the next one is."""
        now = self._clock()
        done = 0
        while now >= next_tick and done < _MAX_CATCHUP:
            self.step()
            next_tick += period
            done += 1
        if now - next_tick > _MAX_CATCHUP * period:
            with self._lock:
                self._counts["overruns"] += 1
            next_tick = now + period
        return next_tick
