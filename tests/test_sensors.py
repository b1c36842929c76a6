"""Raycasts against per-ray Python loops doing closed-form geometry in float64, and sensor noise."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core import sensors, spatial
from stigmax.core.arena import Obstacles

W, H = 10.0, 8.0
# Rays passing within this of a tangent or a corner may round either way in float32: not compared.
GRAZE = 1e-3


def ray_segment(o, d, a, b):
    """Ray parameter t >= 0 where o + t·d crosses segment a–b, the segment parameter, or None."""
    e = b - a
    den = d[0] * e[1] - d[1] * e[0]
    if abs(den) < 1e-15:
        return None
    w = a - o
    t = (w[0] * e[1] - w[1] * e[0]) / den
    s = (w[0] * d[1] - w[1] * d[0]) / den
    if t >= 0 and 0 <= s <= 1:
        return t, s
    return None


def ref_box_edges(o, d, box):
    """First crossing of the four edges of box (x0, y0, x1, y1); (t, grazes_a_corner)."""
    x0, y0, x1, y1 = box
    corners = [np.array(c, float) for c in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
    best, graze = math.inf, False
    for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
        hit = ray_segment(o, d, a, b)
        if hit is not None:
            t, s = hit
            length = np.linalg.norm(b - a)
            graze |= min(s, 1 - s) * length < GRAZE
            best = min(best, t)
    return best, graze


def ref_walls(origins, angles, max_range):
    out = np.empty(angles.shape)
    for i, o in enumerate(origins.astype(np.float64)):
        for r, a in enumerate(angles[i].astype(np.float64)):
            t, _ = ref_box_edges(o, np.array([math.cos(a), math.sin(a)]), (0, 0, W, H))
            out[i, r] = min(t, max_range)
    return out


def ref_discs(origins, angles, discs, max_range):
    """discs[i] lists (cx, cy, r) seen by origin i; returns (dist, ambiguous)."""
    out = np.empty(angles.shape)
    amb = np.zeros(angles.shape, bool)
    for i, o in enumerate(origins.astype(np.float64)):
        for r, a in enumerate(angles[i].astype(np.float64)):
            d = np.array([math.cos(a), math.sin(a)])
            best = math.inf
            for cx, cy, rad in discs[i]:
                f = o - np.array([cx, cy])
                if f @ f <= rad * rad:
                    best = 0.0
                    continue
                b, c = 2 * (f @ d), f @ f - rad * rad  # |f + t d|² = r², a = 1
                disc = b * b - 4 * c
                miss = math.sqrt(abs(f @ f - (f @ d) ** 2))  # closest approach of the line
                amb[i, r] |= abs(miss - rad) < GRAZE
                if disc >= 0:
                    t = (-b - math.sqrt(disc)) / 2
                    if t >= 0:
                        best = min(best, t)
            out[i, r] = min(best, max_range)
    return out, amb


def ref_rects(origins, angles, rects, active, max_range):
    out = np.empty(angles.shape)
    amb = np.zeros(angles.shape, bool)
    for i, o in enumerate(origins.astype(np.float64)):
        for r, a in enumerate(angles[i].astype(np.float64)):
            d = np.array([math.cos(a), math.sin(a)])
            best = math.inf
            for box, on in zip(rects.astype(np.float64), active, strict=True):
                if not on:
                    continue
                if box[0] <= o[0] <= box[2] and box[1] <= o[1] <= box[3]:
                    best = 0.0
                    continue
                t, graze = ref_box_edges(o, d, box)
                amb[i, r] |= graze
                best = min(best, t)
            out[i, r] = min(best, max_range)
    return out, amb


def make_obstacles():
    circles = np.array(
        [[3.0, 3.0, 1.0], [7.0, 5.0, 1.5], [2.0, 6.5, 0.7], [5.0, 1.0, 2.0], [8.0, 2.0, 0.5]],
        np.float32,
    )
    circle_active = np.array([True, True, True, False, True])  # slot 3 would cover several origins
    rects = np.array(
        [[4.5, 4.5, 5.5, 7.5], [0.5, 0.5, 1.5, 1.2], [6.0, 0.2, 9.5, 0.8], [1.0, 1.0, 9.0, 7.0]],
        np.float32,
    )
    rect_active = np.array([True, True, True, False])
    return Obstacles(
        jnp.asarray(circles),
        jnp.asarray(circle_active),
        jnp.asarray(rects),
        jnp.asarray(rect_active),
    )


def rays(seed: int, n: int, num_rays: int):
    rng = np.random.default_rng(seed)
    origins = rng.uniform([0.2, 0.2], [W - 0.2, H - 0.2], (n, 2)).astype(np.float32)
    heading = rng.uniform(-math.pi, math.pi, (n, 1))
    fan = np.linspace(-math.pi, math.pi, num_rays, endpoint=False)[None]
    angles = (heading + fan).astype(np.float32)
    angles[0] = np.linspace(0, 2 * math.pi, num_rays, endpoint=False)  # exact axis directions
    return origins, angles


def test_walls_match_reference():
    origins, angles = rays(0, 12, 8)
    got = jax.jit(sensors.raycast_walls)(origins, angles, 6.0, W, H)
    assert got.shape == (12, 8) and got.dtype == jnp.float32
    ref = ref_walls(origins, angles, 6.0)
    assert (ref < 6.0).mean() > 0.5 and (ref == 6.0).any()  # both hits and range cut-offs
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_circles_match_reference_and_inside_reads_zero():
    obs = make_obstacles()
    origins, angles = rays(1, 16, 12)
    origins[1] = [3.2, 3.1]  # inside active circle 0
    origins[2] = [5.0, 0.5]  # inside inactive circle 3: ignored
    got = np.asarray(jax.jit(sensors.raycast_circles)(origins, angles, obs, 5.0))
    c = np.asarray(obs.circles, np.float64)[np.asarray(obs.circle_active)]
    ref, amb = ref_discs(origins, angles, [c] * len(origins), 5.0)
    assert amb.mean() < 0.05 and 0.2 < (ref < 5.0).mean() < 0.9
    np.testing.assert_allclose(got[~amb], ref[~amb], atol=1e-4)
    np.testing.assert_array_equal(got[1], 0.0)
    assert (got[2] > 0).all()


def test_rects_match_reference_including_axis_parallel_rays():
    obs = make_obstacles()
    origins, angles = rays(2, 16, 12)
    origins[1] = [5.0, 6.0]  # inside active rect 0
    origins[2] = [1.0, 4.0]  # inside inactive rect 3 only
    origins[0] = [5.0, 3.0]  # axis rays from here hit rect 0 (+y) and rect 2's column (-y misses)
    got = np.asarray(jax.jit(sensors.raycast_rects)(origins, angles, obs, 7.0))
    ref, amb = ref_rects(origins, angles, np.asarray(obs.rects), np.asarray(obs.rect_active), 7.0)
    assert amb.mean() < 0.05 and 0.2 < (ref < 7.0).mean() < 0.9
    np.testing.assert_allclose(got[~amb], ref[~amb], atol=1e-4)
    np.testing.assert_array_equal(got[1], 0.0)
    assert (got[2] > 0).all()
    np.testing.assert_allclose(got[0, 3], 1.5, atol=1e-5)  # angle π/2 exactly: dx = cos ≠ 0 in f32
    np.testing.assert_allclose(got[0, 0], 7.0)  # angle 0: dy = 0 exactly, parallel to the slabs


def test_obstacles_is_min_and_empty_reads_max_range():
    obs = make_obstacles()
    origins, angles = rays(3, 8, 6)
    fns = (sensors.raycast_obstacles, sensors.raycast_circles, sensors.raycast_rects)
    both, circ, rect = jax.jit(lambda o, a: [f(o, a, obs, 4.0) for f in fns])(origins, angles)
    np.testing.assert_allclose(both, np.minimum(circ, rect), rtol=1e-6)
    assert (np.asarray(circ) != np.asarray(rect)).any()
    cast = jax.jit(sensors.raycast_obstacles)
    np.testing.assert_array_equal(cast(origins, angles, Obstacles.empty(), 4.0), 4.0)
    np.testing.assert_array_equal(cast(origins, angles, Obstacles.empty(3, 2), 4.0), 4.0)


def test_agents_allpairs_and_candidates_match_reference():
    rng = np.random.default_rng(4)
    n, radius, max_range = 40, 0.25, 2.0
    pos = rng.uniform(0, W, (n, 2)).astype(np.float32)
    pos[1] = pos[0] + [0.1, 0.0]  # origin 0 lies inside agent 1's disc
    alive = rng.uniform(size=n) > 0.2
    alive[:2] = True
    angles = rng.uniform(-math.pi, math.pi, (n, 16)).astype(np.float32)
    others = [[(*pos[j], radius) for j in range(n) if j != i and alive[j]] for i in range(n)]
    ref, amb = ref_discs(pos, angles, others, max_range)
    assert (ref < max_range).sum() > 20

    cast_fn = functools.partial(sensors.raycast_agents, agent_radius=radius)
    cast = jax.jit(cast_fn)
    got = np.asarray(cast(pos, angles, agent_pos=pos, alive=alive, max_range=max_range))
    np.testing.assert_allclose(got[~amb], ref[~amb], atol=1e-4)
    np.testing.assert_array_equal(got[0], 0.0)

    # With candidates from a cell list wide enough to hold every disc within range.
    grid = functools.partial(
        spatial.grid_candidates, cell_size=max_range + radius, world_size=(W, W), cap=16
    )
    idx, valid, overflow = jax.jit(grid)(pos, alive)
    assert int(overflow) == 0
    got_c = cast(
        pos, angles, agent_pos=pos, alive=alive, max_range=max_range, candidates=(idx, valid)
    )
    np.testing.assert_allclose(got_c, got, atol=1e-6)

    # Without exclude_self every origin sits inside its own disc.
    own = jax.jit(functools.partial(cast_fn, exclude_self=False))(
        pos, angles, agent_pos=pos, alive=alive, max_range=max_range
    )
    np.testing.assert_array_equal(np.asarray(own)[alive], 0.0)


def test_add_noise():
    x = jnp.linspace(-1.0, 1.0, 20000, dtype=jnp.float32).reshape(100, 200)
    key = jax.random.PRNGKey(0)
    noisy = jax.jit(sensors.add_noise)
    np.testing.assert_array_equal(noisy(key, x, 0.0), x)
    y = np.asarray(noisy(key, x, 0.5)) - np.asarray(x)
    assert abs(y.std() - 0.5) < 0.02 and abs(y.mean()) < 0.02
    np.testing.assert_array_equal(noisy(key, x, 0.5), noisy(key, x, 0.5))  # pure in the key
    assert not np.array_equal(noisy(jax.random.PRNGKey(1), x, 0.5), noisy(key, x, 0.5))


def test_jit_vmap():
    obs = make_obstacles()
    batch = [rays(10 + b, 10, 6) for b in range(2)]
    origins = jnp.stack([o for o, _ in batch])
    angles = jnp.stack([a for _, a in batch])
    alive = jnp.ones((2, 10), bool).at[1, 3].set(False)
    max_range = jnp.array([3.0, 5.0], jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)

    def sense(key, o, a, alive, max_range):
        return (
            sensors.raycast_walls(o, a, max_range, W, H),
            sensors.raycast_obstacles(o, a, obs, max_range),
            sensors.raycast_agents(o, a, o, 0.3, alive, max_range),
            sensors.add_noise(key, sensors.raycast_walls(o, a, max_range, W, H), 0.1),
        )

    out = jax.jit(jax.vmap(sense))(keys, origins, angles, alive, max_range)
    assert out[0].shape == (2, 10, 6)
    c = np.asarray(obs.circles, np.float64)[np.asarray(obs.circle_active)]
    for b in range(2):
        o, a, mr = np.asarray(origins[b]), np.asarray(angles[b]), float(max_range[b])
        np.testing.assert_allclose(out[0][b], ref_walls(o, a, mr), atol=1e-4)
        rd, amb_d = ref_discs(o, a, [c] * len(o), mr)
        rr, amb_r = ref_rects(o, a, np.asarray(obs.rects), np.asarray(obs.rect_active), mr)
        ok = ~(amb_d | amb_r)
        np.testing.assert_allclose(out[1][b][ok], np.minimum(rd, rr)[ok], atol=1e-4)
        live = np.asarray(alive[b])
        others = [
            [(*o[j], 0.3) for j in range(len(o)) if j != i and live[j]] for i in range(len(o))
        ]
        ra, amb_a = ref_discs(o, a, others, mr)
        np.testing.assert_allclose(out[2][b][~amb_a], ra[~amb_a], atol=1e-4)
        noise = np.asarray(out[3][b]) - np.asarray(out[0][b])
        assert 0.0 < np.abs(noise).max() < 0.6
    assert not np.allclose(out[3][0] - out[0][0], out[3][1] - out[0][1])  # per-env keys
