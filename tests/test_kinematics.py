"""Motion models (stigmax.core.kinematics) against fine-grained float64 integration and hand sums."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.core import kinematics

N = 16  # one shape for every call: one compile per function

unicycle_step = jax.jit(kinematics.unicycle_step)
holonomic_step = jax.jit(kinematics.holonomic_step)
clip_norm = jax.jit(kinematics.clip_norm)


def euler_unicycle(pos, heading, v, omega, dt, substeps=20_000):
    """Midpoint-rule integration of x' = v cos θ, y' = v sin θ, θ' = ω in float64."""
    pos = np.asarray(pos, np.float64).copy()
    th = np.asarray(heading, np.float64).copy()
    v = np.asarray(v, np.float64)
    omega = np.asarray(omega, np.float64)
    h = dt / substeps
    for _ in range(substeps):
        mid = th + 0.5 * omega * h
        pos[:, 0] += v * np.cos(mid) * h
        pos[:, 1] += v * np.sin(mid) * h
        th += omega * h
    return pos, th


def wrap(theta):
    return (np.asarray(theta, np.float64) + np.pi) % (2 * np.pi) - np.pi


def angle_diff(a, b):
    return np.abs(wrap(np.asarray(a, np.float64) - np.asarray(b, np.float64)))


def f32(x):
    return jnp.asarray(np.asarray(x, np.float32))


# ----------------------------------------------------------------------------- unicycle
@pytest.mark.parametrize("dt", [0.25, 1.0])
def test_unicycle_matches_fine_euler_integration(dt):
    rng = np.random.default_rng(int(dt * 100))
    pos = rng.uniform(-5, 5, (N, 2))
    heading = rng.uniform(-np.pi, np.pi, N)
    v = rng.uniform(-1.0, 2.0, N)
    # Large turns (up to ±3 rad per step), moderate ones and very small ones.
    omega = (
        np.concatenate(
            [
                rng.uniform(-3, 3, 6),
                rng.uniform(-0.3, 0.3, 4),
                [1e-3, -1e-4, 1e-5, -3e-6, 1e-7, 0.0],
            ]
        )
        / dt
    )
    got_pos, got_head = unicycle_step(f32(pos), f32(heading), f32(v), f32(omega), dt)
    want_pos, want_head = euler_unicycle(pos, heading, v, omega, dt)
    assert got_pos.shape == (N, 2) and got_head.shape == (N,)
    np.testing.assert_allclose(np.asarray(got_pos), want_pos, atol=2e-5)
    assert np.all(angle_diff(got_head, want_head) < 2e-6)


def test_unicycle_straight_line_limit():
    heading = np.linspace(-3.0, 3.0, N)
    v = np.full(N, 1.5)
    straight = np.stack([1.5 * np.cos(heading), 1.5 * np.sin(heading)], -1)
    pos, head = unicycle_step(jnp.zeros((N, 2)), f32(heading), f32(v), jnp.zeros(N), 1.0)
    np.testing.assert_allclose(np.asarray(pos), straight, atol=1e-6)
    np.testing.assert_allclose(np.asarray(head), heading, atol=1e-6)
    # As ω → 0 the arc tends to the straight segment: the chord deviates from the tangent by the
    # angle dθ/2, i.e. at most |v·dt|·|dθ|/2 in position.
    for omega in [1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-9]:
        pos, _ = unicycle_step(jnp.zeros((N, 2)), f32(heading), f32(v), jnp.full(N, omega), 1.0)
        err = np.linalg.norm(np.asarray(pos, np.float64) - straight, axis=1)
        assert np.all(err <= 1.5 * omega / 2 * 1.01 + 1e-6), (omega, err.max())


def test_unicycle_arc_geometry():
    """A half turn ends one diameter to the side; a full turn comes back to the start."""
    v, dt = 1.0, 2.0
    heading = np.linspace(-3.0, 3.0, N)
    omega = np.full(N, np.pi / dt)  # dθ = π: radius v/ω, end point 2·v/ω to the left
    pos, head = unicycle_step(jnp.zeros((N, 2)), f32(heading), jnp.full(N, v), f32(omega), dt)
    r = v / omega[0]
    left = np.stack([-np.sin(heading), np.cos(heading)], -1)
    np.testing.assert_allclose(np.asarray(pos), 2 * r * left, atol=1e-5)
    assert np.all(angle_diff(head, heading + np.pi) < 1e-5)
    pos, head = unicycle_step(jnp.ones((N, 2)), f32(heading), jnp.full(N, v), f32(2 * omega), dt)
    np.testing.assert_allclose(np.asarray(pos), 1.0, atol=1e-5)
    assert np.all(angle_diff(head, heading) < 1e-5)


def test_unicycle_clips_speeds_to_limits():
    rng = np.random.default_rng(1)
    pos = f32(rng.uniform(-1, 1, (N, 2)))
    heading = f32(rng.uniform(-np.pi, np.pi, N))
    v = rng.uniform(-3, 3, N)
    omega = rng.uniform(-4, 4, N)
    limits = dict(max_speed=1.0, min_speed=-0.5, max_omega=2.0)
    got = unicycle_step(pos, heading, f32(v), f32(omega), 0.5, **limits)
    want = unicycle_step(
        pos, heading, f32(np.clip(v, -0.5, 1.0)), f32(np.clip(omega, -2.0, 2.0)), 0.5
    )
    assert np.any(v > 1.0) and np.any(v < -0.5) and np.any(np.abs(omega) > 2.0)
    np.testing.assert_allclose(np.asarray(got[0]), np.asarray(want[0]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(got[1]), np.asarray(want[1]), atol=1e-6)
    # Independent check of the clipped motion against the integrator.
    ref_pos, _ = euler_unicycle(
        np.asarray(pos),
        np.asarray(heading),
        np.clip(v, -0.5, 1.0),
        np.clip(omega, -2, 2),
        0.5,
        substeps=5000,
    )
    np.testing.assert_allclose(np.asarray(got[0]), ref_pos, atol=2e-5)
    # Within the limits nothing changes.
    free = unicycle_step(pos, heading, f32(v), f32(omega), 0.5)
    inside = unicycle_step(pos, heading, f32(v), f32(omega), 0.5, max_speed=5.0, max_omega=5.0)
    np.testing.assert_array_equal(np.asarray(free[0]), np.asarray(inside[0]))


def test_unicycle_wraps_heading():
    heading = np.concatenate([np.full(8, 3.0), np.full(8, -3.0)])
    omega = np.concatenate([np.linspace(0.2, 40.0, 8), -np.linspace(0.2, 40.0, 8)])
    _, head = unicycle_step(jnp.zeros((N, 2)), f32(heading), jnp.zeros(N), f32(omega), 1.0)
    head = np.asarray(head)
    assert np.all(head >= -np.float32(np.pi)) and np.all(head < np.float32(np.pi))
    assert np.all(angle_diff(head, heading + omega) < 1e-4)
    assert head[0] == pytest.approx(3.2 - 2 * np.pi, abs=1e-5)  # crossed +π: now negative
    assert head[8] == pytest.approx(-3.2 + 2 * np.pi, abs=1e-5)


def test_wrap_angle_range():
    theta = np.linspace(-50, 50, 1001).astype(np.float32)
    out = np.asarray(kinematics.wrap_angle(jnp.asarray(theta)))
    assert np.all(out >= -np.float32(np.pi)) and np.all(out < np.float32(np.pi))
    assert np.all(angle_diff(out, theta) < 1e-4)
    assert float(kinematics.wrap_angle(jnp.float32(np.pi))) == pytest.approx(-np.pi)


# ----------------------------------------------------------------------------- wheels
def test_wheels_and_unicycle_are_inverse():
    rng = np.random.default_rng(2)
    left, right = f32(rng.uniform(-1, 1, N)), f32(rng.uniform(-1, 1, N))
    base = 0.053
    v, omega = kinematics.wheels_to_unicycle(left, right, base)
    np.testing.assert_allclose(np.asarray(v), (np.asarray(left) + np.asarray(right)) / 2, rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(omega), (np.asarray(right) - np.asarray(left)) / base, rtol=1e-5
    )
    l2, r2 = kinematics.unicycle_to_wheels(v, omega, base)
    np.testing.assert_allclose(np.asarray(l2), np.asarray(left), atol=1e-6)
    np.testing.assert_allclose(np.asarray(r2), np.asarray(right), atol=1e-6)
    v0, w0 = f32(rng.uniform(-1, 1, N)), f32(rng.uniform(-5, 5, N))
    v2, w2 = kinematics.wheels_to_unicycle(*kinematics.unicycle_to_wheels(v0, w0, base), base)
    np.testing.assert_allclose(np.asarray(v2), np.asarray(v0), atol=1e-6)
    np.testing.assert_allclose(np.asarray(w2), np.asarray(w0), atol=1e-4)


def test_wheels_special_cases():
    v, w = kinematics.wheels_to_unicycle(jnp.array([0.3, -0.2]), jnp.array([0.3, 0.2]), 0.1)
    np.testing.assert_allclose(np.asarray(v), [0.3, 0.0], atol=1e-7)  # straight; spin in place
    np.testing.assert_allclose(np.asarray(w), [0.0, 4.0], atol=1e-6)  # right faster: turn left


# ----------------------------------------------------------------------------- holonomic
def ref_holonomic(pos, vel, force, dt, mass=1.0, max_force=math.inf, max_speed=math.inf, drag=0.0):
    pos, vel, force = (np.asarray(a, np.float64) for a in (pos, vel, force))
    out_p, out_v = np.zeros_like(pos), np.zeros_like(vel)
    for i in range(len(pos)):
        f = force[i]
        norm = math.hypot(*f)
        if norm > max_force:
            f = f * max_force / norm
        v = vel[i] * (1.0 - drag * dt) + f / mass * dt
        speed = math.hypot(*v)
        if speed > max_speed:
            v = v * max_speed / speed
        out_v[i] = v
        out_p[i] = pos[i] + v * dt
    return out_p, out_v


def test_holonomic_hand_computation():
    pos = jnp.zeros((N, 2)).at[0].set(jnp.array([1.0, 2.0]))
    vel = jnp.zeros((N, 2)).at[0].set(jnp.array([1.0, 0.0]))
    force = jnp.zeros((N, 2)).at[0].set(jnp.array([3.0, 4.0]))
    new_pos, new_vel = holonomic_step(
        pos, vel, force, 0.1, mass=2.0, max_force=2.5, max_speed=1.0, drag=0.5
    )
    # F (3, 4) clipped to norm 2.5 → (1.5, 2); a = F/m = (0.75, 1); v·(1 − 0.05) + a·0.1 = (1.025, 0.1);
    # clipped to speed 1 → (1.025, 0.1)/|(1.025, 0.1)|; x' = x + v'·0.1.
    raw = np.array([1.025, 0.1])
    v_want = raw / np.linalg.norm(raw)
    np.testing.assert_allclose(np.asarray(new_vel[0]), v_want, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(new_pos[0]), [1.0, 2.0] + 0.1 * v_want, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(new_vel[1:]), 0.0)
    np.testing.assert_allclose(np.asarray(new_pos[1:]), 0.0)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"mass": 0.5},
        {"max_force": 0.7},
        {"max_speed": 0.4},
        {"drag": 2.0},
        {"mass": 3.0, "max_force": 1.0, "max_speed": 0.8, "drag": 0.3},
    ],
)
def test_holonomic_matches_reference(kwargs):
    rng = np.random.default_rng(len(kwargs))
    pos, vel, force = (rng.uniform(-1, 1, (N, 2)) for _ in range(3))
    dt = 0.2
    full = {"mass": 1.0, "max_force": math.inf, "max_speed": math.inf, "drag": 0.0, **kwargs}
    got_p, got_v = holonomic_step(f32(pos), f32(vel), f32(force), dt, **full)
    want_p, want_v = ref_holonomic(pos, vel, force, dt, **kwargs)
    np.testing.assert_allclose(np.asarray(got_v), want_v, atol=1e-6)
    np.testing.assert_allclose(np.asarray(got_p), want_p, atol=1e-6)
    if "max_speed" in kwargs:
        speeds = np.linalg.norm(np.asarray(got_v), axis=1)
        assert speeds.max() <= kwargs["max_speed"] * (1 + 1e-6)
        assert np.any(speeds > 0.99 * kwargs["max_speed"])  # the limit was active somewhere


def test_holonomic_drag_decays_velocity():
    vel = f32(np.tile([[2.0, -1.0]], (N, 1)))
    pos = jnp.zeros((N, 2))
    for _ in range(10):
        pos, vel = holonomic_step(pos, vel, jnp.zeros((N, 2)), 0.1, drag=1.0)
    np.testing.assert_allclose(np.asarray(vel[0]), np.array([2.0, -1.0]) * 0.9**10, rtol=1e-5)
    # x = Σ v0·0.9^k·0.1 for k = 1..10.
    dist = 0.1 * sum(0.9**k for k in range(1, 11))
    np.testing.assert_allclose(np.asarray(pos[0]), np.array([2.0, -1.0]) * dist, rtol=1e-5)


# ----------------------------------------------------------------------------- clip_norm
def test_clip_norm():
    rng = np.random.default_rng(4)
    v = rng.uniform(-3, 3, (N, 2))
    v[0] = 0.0
    v[1] = [0.3, 0.4]  # norm 0.5, below the limit
    got = np.asarray(clip_norm(f32(v), 1.0))
    norms = np.linalg.norm(v, axis=1)
    want = v * np.minimum(1.0, 1.0 / np.maximum(norms, 1e-12))[:, None]
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    assert np.all(np.isfinite(got)) and np.all(got[0] == 0.0)
    np.testing.assert_allclose(got[1], [0.3, 0.4], rtol=1e-6)
    # Directions are kept.
    big = norms > 1.0
    np.testing.assert_allclose(np.linalg.norm(got[big], axis=1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(got[big] / 1.0, v[big] / norms[big, None], rtol=1e-5)
    # Per-row limits broadcast; an infinite limit changes nothing.
    limits = rng.uniform(0.1, 2.0, (N, 1))
    got = np.asarray(clip_norm(f32(v), f32(limits)))
    want = v * np.minimum(1.0, limits[:, 0] / np.maximum(norms, 1e-12))[:, None]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(clip_norm(f32(v), jnp.inf)), np.asarray(f32(v)))
