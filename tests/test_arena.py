"""Arena geometry (stigmax.core.arena) against numpy / float64 references."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stigmax.core import arena

W, H = 10.0, 10.0
R = 0.3  # disc radius for push_out
P = 64  # points per query: one shape, one compile

# Two active circles and two active rectangles, every pair (and every wall) further apart than a
# disc diameter, plus inactive slots that overlap the discs placed below.
OBST = arena.Obstacles(
    circles=jnp.array(
        [[3.0, 3.0, 1.0], [7.5, 6.5, 0.8], [5.0, 8.0, 1.0], [0.0, 0.0, 0.0]], jnp.float32
    ),
    circle_active=jnp.array([True, True, False, False]),
    rects=jnp.array(
        [[5.5, 1.5, 7.5, 3.0], [1.5, 6.0, 3.5, 8.0], [4.0, 4.5, 5.0, 5.5]], jnp.float32
    ),
    rect_active=jnp.array([True, True, False]),
)

circle_distance = jax.jit(arena.circle_distance)
rect_distance = jax.jit(arena.rect_distance)
obstacle_distance = jax.jit(arena.obstacle_distance)
wall_distance = jax.jit(arena.wall_distance)
push_out = jax.jit(arena.push_out)
spawn = jax.jit(arena.spawn_discs, static_argnames=("num", "tries"))


# ----------------------------------------------------------------------------- references
def np_obstacles(obstacles):
    circles = np.asarray(obstacles.circles, np.float64)[np.asarray(obstacles.circle_active)]
    rects = np.asarray(obstacles.rects, np.float64)[np.asarray(obstacles.rect_active)]
    return circles, rects


def ref_circle(points, obstacles):
    circles, _ = np_obstacles(obstacles)
    out = np.full(len(points), 1e9)
    for i, (x, y) in enumerate(np.asarray(points, np.float64)):
        for cx, cy, r in circles:
            out[i] = min(out[i], math.hypot(x - cx, y - cy) - r)
    return out


def ref_rect(points, obstacles):
    _, rects = np_obstacles(obstacles)
    out = np.full(len(points), 1e9)
    for i, (x, y) in enumerate(np.asarray(points, np.float64)):
        for x0, y0, x1, y1 in rects:
            if x0 <= x <= x1 and y0 <= y <= y1:
                d = -min(x - x0, x1 - x, y - y0, y1 - y)  # inside: to the nearest side
            else:
                d = math.hypot(x - min(max(x, x0), x1), y - min(max(y, y0), y1))
            out[i] = min(out[i], d)
    return out


def ref_obstacle(points, obstacles):
    return np.minimum(ref_circle(points, obstacles), ref_rect(points, obstacles))


def ref_wall(points, width=W, height=H):
    p = np.asarray(points, np.float64)
    return np.minimum(np.minimum(p[:, 0], width - p[:, 0]), np.minimum(p[:, 1], height - p[:, 1]))


def random_points(seed, lo=-1.0, hi=11.0):
    return np.random.default_rng(seed).uniform(lo, hi, (P, 2)).astype(np.float32)


# ----------------------------------------------------------------------------- distances
@pytest.mark.parametrize("seed", [0, 1])
def test_distances_match_numpy(seed):
    pts = random_points(seed)
    pts[:4] = [[3.0, 3.0], [6.0, 2.0], [7.5, 6.5], [4.5, 5.0]]  # inside / inactive
    c = np.asarray(circle_distance(jnp.asarray(pts), OBST))
    r = np.asarray(rect_distance(jnp.asarray(pts), OBST))
    o = np.asarray(obstacle_distance(jnp.asarray(pts), OBST))
    w = np.asarray(wall_distance(jnp.asarray(pts), W, H))
    np.testing.assert_allclose(c, ref_circle(pts, OBST), atol=1e-5)
    np.testing.assert_allclose(r, ref_rect(pts, OBST), atol=1e-5)
    np.testing.assert_allclose(o, ref_obstacle(pts, OBST), atol=1e-5)
    np.testing.assert_allclose(w, ref_wall(pts), atol=1e-5)
    assert c[0] == pytest.approx(-1.0) and c[2] == pytest.approx(-0.8)  # negative inside
    assert r[1] == pytest.approx(-0.5)  # 0.5 from the left side of rect 0
    assert o[3] > 0  # only an inactive rect there
    assert np.any(w < 0) and np.any(w > 0)  # negative outside the walls


def test_distances_with_no_active_or_no_slots():
    pts = jnp.asarray(random_points(3))
    for obstacles in (
        arena.Obstacles.empty(0, 0),
        arena.Obstacles.empty(3, 2),
        OBST.replace(circle_active=jnp.zeros(4, bool), rect_active=jnp.zeros(3, bool)),
    ):
        for fn in (arena.circle_distance, arena.rect_distance, arena.obstacle_distance):
            d = np.asarray(jax.jit(fn)(pts, obstacles))
            assert d.shape == (P,)
            np.testing.assert_allclose(d, 1e9)


def test_only_one_kind_active():
    pts = jnp.asarray(random_points(4))
    only_rects = OBST.replace(circle_active=jnp.zeros(4, bool))
    np.testing.assert_allclose(
        np.asarray(obstacle_distance(pts, only_rects)), ref_rect(pts, OBST), atol=1e-5
    )
    only_circles = OBST.replace(rect_active=jnp.zeros(3, bool))
    np.testing.assert_allclose(
        np.asarray(obstacle_distance(pts, only_circles)), ref_circle(pts, OBST), atol=1e-5
    )


# ----------------------------------------------------------------------------- push_out
CASES = [
    # (start, expected end or None when only the no-overlap check applies, hit_obstacle, hit_wall)
    ((3.0, 3.0), (4.3, 3.0), True, False),  # on a circle centre: pushed along +x
    ((2.5, 3.2), None, True, False),  # inside a circle, off centre: radially out
    ((3.0, 4.1), (3.0, 4.3), True, False),  # overlapping a circle from outside
    ((5.7, 2.0), (5.2, 2.0), True, False),  # centre inside a rect, nearest side left
    ((6.5, 2.9), (6.5, 3.3), True, False),  # centre inside a rect, nearest side top
    ((5.3, 1.3), None, True, False),  # overlapping a rect corner from outside
    ((2.4, 7.0), (1.2, 7.0), True, False),  # deep inside the other rect
    ((5.5, 2.2), (5.2, 2.2), True, False),  # centre exactly on a rect side
    ((7.6, 6.4), None, True, False),  # inside the second circle
    ((-1.0, 5.0), (R, 5.0), False, True),  # outside the left wall
    ((10.5, 12.0), (W - R, H - R), False, True),  # outside the top-right corner
    ((0.1, 5.0), (R, 5.0), False, True),  # overlapping the left wall
    ((5.0, 7.0), (5.0, 7.0), False, False),  # free
    ((5.0, 8.0), (5.0, 8.0), False, False),  # inside an inactive circle
    ((4.5, 5.0), (4.5, 5.0), False, False),  # inside an inactive rect
    ((3.0, 4.32), (3.0, 4.32), False, False),  # just clear of a circle
]


def check_clear(pos, tol=1e-5):
    pos = np.asarray(pos, np.float64)
    assert np.all(ref_obstacle(pos, OBST) >= R - tol), ref_obstacle(pos, OBST).min()
    assert np.all(ref_wall(pos) >= R - 1e-6)


def test_push_out_cases():
    start = np.array([c[0] for c in CASES] * (P // len(CASES)), np.float32)
    new, hit_obs, hit_wall = push_out(jnp.asarray(start), R, OBST, W, H)
    new, hit_obs, hit_wall = np.asarray(new), np.asarray(hit_obs), np.asarray(hit_wall)
    check_clear(new)
    for i, (s, end, want_obs, want_wall) in enumerate(CASES):
        assert hit_obs[i] == want_obs, (i, s)
        assert hit_wall[i] == want_wall, (i, s)
        if end is not None:
            np.testing.assert_allclose(new[i], end, atol=1e-5, err_msg=str(s))
    # Discs pushed out of a circle end up touching it (radial move, no more).
    for i in (1, 8):
        d = ref_circle(new[i : i + 1], OBST)[0]
        assert d == pytest.approx(R, abs=1e-5)
        c = np.asarray(OBST.circles)[0 if i == 1 else 1, :2]
        before, after = start[i] - c, new[i] - c
        cos = before @ after / np.linalg.norm(before) / np.linalg.norm(after)
        assert cos == pytest.approx(1.0, abs=1e-6)
    # The corner case moves along the diagonal to touch the corner.
    np.testing.assert_allclose(np.linalg.norm(new[5] - [5.5, 1.5]), R, atol=1e-5)
    np.testing.assert_allclose(new[5, 0] - 5.5, new[5, 1] - 1.5, atol=1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_push_out_random_discs_end_clear_and_flags_match(seed):
    start = random_points(10 + seed, -1.5, 11.5)
    new, hit_obs, hit_wall = push_out(jnp.asarray(start), R, OBST, W, H)
    new = np.asarray(new)
    check_clear(new)
    overlapped = ref_obstacle(start, OBST) < R - 1e-5
    assert np.array_equal(np.asarray(hit_obs)[overlapped], np.ones(overlapped.sum(), bool))
    clear = ref_obstacle(start, OBST) > R + 1e-5
    assert not np.any(np.asarray(hit_obs)[clear])
    # Obstacles are far from the walls, so the wall is hit exactly when the start is outside the
    # band of centres that fit: [R, W − R] × [R, H − R].
    outside = ref_wall(start) < R
    np.testing.assert_array_equal(np.asarray(hit_wall), outside)
    untouched = ~np.asarray(hit_obs) & ~np.asarray(hit_wall)
    np.testing.assert_array_equal(new[untouched], start[untouched])


def test_push_out_without_obstacle_slots_clips_to_walls():
    start = random_points(20, -2.0, 12.0)
    new, hit_obs, hit_wall = jax.jit(arena.push_out)(
        jnp.asarray(start), R, arena.Obstacles.empty(0, 0), W, H
    )
    np.testing.assert_allclose(np.asarray(new), np.clip(start, R, W - R), atol=1e-6)
    assert not np.any(np.asarray(hit_obs))
    np.testing.assert_array_equal(np.asarray(hit_wall), ref_wall(start) < R)


# ----------------------------------------------------------------------------- spawn_discs
NUM, TRIES = 10, 16
KEEP = jnp.array([[5.0, 5.0, 1.0], [8.5, 8.5, 0.0]], jnp.float32)  # the second is disabled


def clearances(centres, radius, obstacles, keep_out, width=W, height=H):
    """Clearance of disc i from obstacles, walls, keep-out discs and discs 0..i-1, in float64."""
    centres = np.asarray(centres, np.float64)
    static = np.minimum(ref_obstacle(centres, obstacles), ref_wall(centres, width, height)) - radius
    out = static.copy()
    for i, (x, y) in enumerate(centres):
        for kx, ky, kr in np.asarray(keep_out, np.float64):
            if kr > 0:
                out[i] = min(out[i], math.hypot(x - kx, y - ky) - kr - radius)
        for j in range(i):
            out[i] = min(out[i], math.hypot(x - centres[j, 0], y - centres[j, 1]) - 2 * radius)
    return out


def run_spawn(seed, radius, region, gap, obstacles=OBST, keep_out=KEEP):
    centres, ok = spawn(
        jax.random.key(seed),
        NUM,
        radius,
        jnp.asarray(region, jnp.float32),
        obstacles,
        W,
        H,
        gap=gap,
        keep_out=keep_out,
        tries=TRIES,
    )
    return np.asarray(centres), np.asarray(ok)


@settings(max_examples=30, deadline=None, database=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    radius=st.floats(0.05, 0.5),
    gap=st.floats(0.0, 0.4),
    x0=st.floats(-1.0, 6.0),
    y0=st.floats(-1.0, 6.0),
    size=st.floats(2.0, 6.0),
)
def test_spawn_discs_clear_when_ok(seed, radius, gap, x0, y0, size):
    region = np.array([x0, y0, x0 + size, y0 + size])
    centres, ok = run_spawn(seed, radius, region, gap)
    assert centres.shape == (NUM, 2) and centres.dtype == np.float32 and ok.shape == (NUM,)
    assert np.all(centres >= region[:2] - 1e-5) and np.all(centres <= region[2:] + 1e-5)
    clear = clearances(centres, radius, OBST, KEEP)
    tol = 1e-4
    # ok ⇔ the disc is clear by the gap of everything placed before it and of the static world.
    assert np.all(clear[ok] >= gap - tol), (clear[ok] - gap).min()
    assert np.all(clear[~ok] < gap + tol)
    # Hence every pair of ok discs is clear of each other by the gap.
    good = centres[ok].astype(np.float64)
    d = np.linalg.norm(good[:, None] - good[None], axis=-1) + np.eye(len(good)) * 1e9
    assert np.all(d >= 2 * radius + gap - tol)


@pytest.mark.parametrize("seed", range(5))
def test_spawn_discs_in_open_space_all_ok(seed):
    centres, ok = run_spawn(seed, 0.2, [0.0, 0.0, W, H], 0.1)
    assert ok.all()  # ten small discs in a mostly free 10 x 10 arena
    clear = clearances(centres, 0.2, OBST, KEEP)
    assert np.all(clear >= 0.1 - 1e-5)


def test_spawn_discs_crowded_region_reports_not_ok():
    # A 0.3 x 0.3 box holds one disc of radius 0.3, never two (centres < 0.43 apart).
    centres, ok = run_spawn(0, 0.3, [8.3, 4.0, 8.6, 4.3], 0.0)
    assert ok[0] and not ok[1:].any()
    clear = clearances(centres, 0.3, OBST, KEEP)
    assert np.all(clear[1:] < 0.0)
    assert np.all(centres >= [8.3, 4.0]) and np.all(centres <= [8.6, 4.3])


def test_spawn_discs_inside_obstacle_or_keep_out_not_ok():
    _, ok = run_spawn(1, 0.1, [2.8, 2.8, 3.2, 3.2], 0.0)  # inside the first circle
    assert not ok.any()
    _, ok = run_spawn(2, 0.1, [4.8, 4.8, 5.2, 5.2], 0.0)  # inside the keep-out disc
    assert not ok.any()
    # The same box inside a disabled (r <= 0) keep-out disc is fine for a single disc, and a
    # keep-out with a radius there blocks it.
    box = [8.4, 8.4, 8.6, 8.6]
    _, ok = run_spawn(3, 0.05, box, 0.0)
    assert ok[0]
    blocked = KEEP.at[1, 2].set(1.0)
    _, ok = run_spawn(3, 0.05, box, 0.0, keep_out=blocked)
    assert not ok.any()


def test_spawn_discs_respects_walls_by_gap():
    # Region reaching past the walls: accepted discs stay radius + gap inside.
    centres, ok = run_spawn(4, 0.25, [-1.0, -1.0, 1.5, 1.5], 0.2)
    assert ok.any()
    assert np.all(ref_wall(centres[ok]) >= 0.25 + 0.2 - 1e-5)
    assert np.all(clearances(centres, 0.25, OBST, KEEP)[ok] >= 0.2 - 1e-5)
