"""Differential-drive motion: the simulator's discrete moves as wheel speeds, and odometry.

:func:`action_to_wheels` turns a ``(move, deposit)`` action into wheel rim speeds that drive the
simulator's arc in one control period; :class:`Odometry` dead-reckons the pose back from the
encoders along exact arcs, as the simulated agents' odometry does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "FORWARD",
    "ROTATE_LEFT",
    "ROTATE_RIGHT",
    "VEER_LEFT",
    "VEER_RIGHT",
    "Odometry",
    "action_to_wheels",
]

FORWARD, VEER_LEFT, VEER_RIGHT, ROTATE_LEFT, ROTATE_RIGHT = range(5)


def action_to_wheels(
    action: Sequence[int] | np.ndarray,
    speed: float,
    turn_rate: float,
    sharp_turn: float,
    wheel_base: float,
    dt: float,
    max_wheel_speed: float | None = None,
) -> tuple[tuple[float, float], bool]:
    """Wheel rim speeds for a foraging action: ``((left, right) m/s, deposit)``.

    The moves are the simulator's: forward ``v = speed / dt``; veer left/right, the same ``v`` with
    ``ω = ±turn_rate / dt``; rotate left/right in place, ``ω = ±sharp_turn / dt``. Held for ``dt``
    seconds, the robot then travels exactly the simulator's arc. Differential drive:
    ``left = v − ω·wheel_base/2``, ``right = v + ω·wheel_base/2``.

    Args:
        action: ``(move, deposit)`` (a bare move is accepted too, deposit 0).
        speed: metres per step; turn_rate, sharp_turn: radians per step.
        wheel_base: distance between the wheels, m.
        dt: control period, s.
        max_wheel_speed: if given, both wheels are scaled down together so neither exceeds it: the
            arc keeps its curvature (the robot steers as the policy meant, only slower), where the
            MCU's per-wheel clamp would change the turn.

    Returns:
        ``((left, right), deposit)``.
    """
    act = np.asarray(action).reshape(-1)
    move = int(act[0])
    if not 0 <= move < 5:
        raise ValueError(f"move must be 0..4 (forward, veer l/r, rotate l/r), got {move}")
    deposit = bool(act[1]) if act.size > 1 else False
    v = (speed if move <= VEER_RIGHT else 0.0) / dt
    w = (0.0, turn_rate, -turn_rate, sharp_turn, -sharp_turn)[move] / dt
    left, right = v - w * wheel_base / 2.0, v + w * wheel_base / 2.0
    if max_wheel_speed is not None:
        peak = max(abs(left), abs(right))
        if peak > max_wheel_speed > 0:
            left, right = left * max_wheel_speed / peak, right * max_wheel_speed / peak
        elif max_wheel_speed <= 0:
            left = right = 0.0
    return (float(left), float(right)), deposit


class Odometry:
    """Dead reckoning from cumulative wheel encoder counts (the ``state`` frame's ``enc_l/r``).

    Each update integrates the exact arc of the distance each wheel rolled since the last one, as
    the simulated agents' odometry does. Counter wrap-around of the signed 32-bit counts is handled.
    The first update only sets the reference counts. Like the simulator's, it drifts; call
    :meth:`reset` with a known pose (inside the nest, say) to recalibrate.
    """

    def __init__(
        self,
        wheel_base: float,
        wheel_radius: float,
        ticks_per_rev: int,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        if not (wheel_base > 0 and wheel_radius > 0 and ticks_per_rev > 0):
            raise ValueError(
                f"wheel_base, wheel_radius and ticks_per_rev must be > 0, got {wheel_base}, "
                f"{wheel_radius}, {ticks_per_rev}"
            )
        self.wheel_base = float(wheel_base)
        self.metres_per_tick = 2.0 * math.pi * wheel_radius / ticks_per_rev
        self.pose = (float(pose[0]), float(pose[1]), _wrap(float(pose[2])))
        self._last: tuple[int, int] | None = None

    def reset(self, pose: tuple[float, float, float]) -> None:
        """Sets the pose estimate (the encoder reference is kept)."""
        self.pose = (float(pose[0]), float(pose[1]), _wrap(float(pose[2])))

    def update(self, enc_l: int, enc_r: int) -> tuple[float, float, float]:
        """Integrates the wheels' travel since the last counts; returns the new pose."""
        if self._last is None:
            self._last = (enc_l, enc_r)
            return self.pose
        d_l = _tick_delta(enc_l, self._last[0]) * self.metres_per_tick
        d_r = _tick_delta(enc_r, self._last[1]) * self.metres_per_tick
        self._last = (enc_l, enc_r)
        x, y, h = self.pose
        dtheta = (d_r - d_l) / self.wheel_base
        half = 0.5 * dtheta
        chord = 0.5 * (d_l + d_r) * (1.0 if abs(half) < 1e-9 else math.sin(half) / half)
        self.pose = (
            x + chord * math.cos(h + half),
            y + chord * math.sin(h + half),
            _wrap(h + dtheta),
        )
        return self.pose


def _tick_delta(now: int, before: int) -> int:
    return (now - before + 2**31) % 2**32 - 2**31


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
