"""Motion models shared by every scenario.

* :func:`holonomic_step` — a point mass pushed by a force, with drag, a force limit and a speed limit
  (flocking drones, pedestrians).
* :func:`unicycle_step` — differential drive commanded by linear and angular speed (ants, e-pucks,
  urban robots), integrated exactly along the circular arc so large turns per step stay accurate.
* :func:`wheels_to_unicycle` / :func:`unicycle_to_wheels` — left/right wheel speeds ↔ (v, ω).

All functions act on whole swarms: ``(N, 2)`` positions, ``(N,)`` headings.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def clip_norm(v: Array, max_norm: Array | float) -> Array:
    """Scales rows of ``v`` down so that their Euclidean norm is at most ``max_norm``."""
    norm = jnp.sqrt(jnp.sum(v**2, axis=-1, keepdims=True))
    scale = jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-12))
    return v * scale


def holonomic_step(
    pos: Array,
    vel: Array,
    force: Array,
    dt: Array | float,
    *,
    mass: Array | float = 1.0,
    max_force: Array | float = jnp.inf,
    max_speed: Array | float = jnp.inf,
    drag: Array | float = 0.0,
) -> tuple[Array, Array]:
    """Semi-implicit Euler step of a point mass.

    ``v' = clip(v·(1 − drag·dt) + clip(F)/m·dt, max_speed)``, ``x' = x + v'·dt``.

    Returns:
        ``(new_pos, new_vel)``.
    """
    force = clip_norm(force, max_force)
    vel = vel * (1.0 - drag * dt) + force / mass * dt
    vel = clip_norm(vel, max_speed)
    return pos + vel * dt, vel


def wrap_angle(theta: Array) -> Array:
    """Maps angles to ``[-π, π)``."""
    return (theta + jnp.pi) % (2 * jnp.pi) - jnp.pi


def unicycle_step(
    pos: Array,
    heading: Array,
    v: Array,
    omega: Array,
    dt: Array | float,
    *,
    max_speed: Array | float = jnp.inf,
    min_speed: Array | float = -jnp.inf,
    max_omega: Array | float = jnp.inf,
) -> tuple[Array, Array]:
    """Exact arc integration of differential-drive motion.

    With constant (v, ω) over ``dt`` the robot moves along a circle of radius v/ω; for ω → 0 this
    falls back to a straight line. Speeds are clipped to their limits first.

    Returns:
        ``(new_pos (N, 2), new_heading (N,))`` with the heading wrapped to ``[-π, π)``.
    """
    v = jnp.clip(v, min_speed, max_speed)
    omega = jnp.clip(omega, -max_omega, max_omega)
    dtheta = omega * dt
    half = 0.5 * dtheta
    small = jnp.abs(half) < 1e-6
    safe = jnp.where(small, 1.0, half)
    # The chord of the arc per unit of v·dt: (sin(θ+dθ) − sin θ)/dθ = cos(θ+dθ/2)·sin(dθ/2)/(dθ/2),
    # and its cosine twin. The half-angle form avoids the float32 cancellation of the difference of
    # sines, which for small turns put errors of a few % of the step (dθ = 2e-6), 0.2% (1e-5) on it.
    chord = jnp.where(small, 1.0, jnp.sin(half) / safe)
    sx = jnp.cos(heading + half) * chord
    sy = jnp.sin(heading + half) * chord
    step = v * dt
    new_pos = pos + jnp.stack([step * sx, step * sy], axis=-1)
    return new_pos, wrap_angle(heading + dtheta)


def wheels_to_unicycle(left: Array, right: Array, wheel_base: Array | float) -> tuple[Array, Array]:
    """Wheel rim speeds (m/s) to ``(v, ω)``: ``v = (l + r)/2``, ``ω = (r − l)/wheel_base``."""
    return (left + right) / 2.0, (right - left) / wheel_base


def unicycle_to_wheels(v: Array, omega: Array, wheel_base: Array | float) -> tuple[Array, Array]:
    """Inverse of :func:`wheels_to_unicycle`: ``(left, right)`` rim speeds."""
    half = omega * wheel_base / 2.0
    return v - half, v + half
