"""Grid fields (stigmax.core.field) against slow float64 per-point / per-cell loops."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.core import arena, field

CELL = 0.5
S2, S3 = (6, 7), (3, 4, 5)  # few distinct shapes: each new one is a compile

# Jitted once per shape; eager dispatch of every primitive is far slower on CPU.
deposit = jax.jit(field.deposit, static_argnames="mode")
diffuse = jax.jit(field.diffuse)
sample_points = jax.jit(field.sample_points)
sample_patch = jax.jit(field.sample_patch, static_argnames="size")


# ----------------------------------------------------------------------------- references
def ref_corners(point, spatial, cell, mode):
    """[(grid index tuple, weight)] for one point, in grid-axis order (z, y, x)."""
    d = len(spatial)
    coords = [float(point[d - 1 - k]) for k in range(d)]  # grid axis k <- coordinate d-1-k
    per_axis = []
    for k, n in enumerate(spatial):
        if mode == "nearest":
            per_axis.append([(min(max(math.floor(coords[k] / cell), 0), n - 1), 1.0)])
        else:
            u = coords[k] / cell - 0.5
            i0 = math.floor(u)
            f = u - i0
            clamp = lambda i, n=n: min(max(i, 0), n - 1)  # noqa: E731
            per_axis.append([(clamp(i0), 1.0 - f), (clamp(i0 + 1), f)])
    out = []
    for combo in itertools.product(*per_axis):
        idx = tuple(c[0] for c in combo)
        w = math.prod(c[1] for c in combo)
        out.append((idx, w))
    return out


def ref_deposit(grid, points, amounts, cell, mode="bilinear", open_mask=None):
    grid = np.asarray(grid, np.float64).copy()
    amounts = np.asarray(amounts, np.float64)
    if amounts.ndim == 1:
        amounts = amounts[:, None]
    spatial = grid.shape[1:]
    for p, a in zip(np.asarray(points, np.float64), amounts, strict=True):
        for idx, w in ref_corners(p, spatial, cell, mode):
            if open_mask is not None and not open_mask[idx]:
                continue
            for c in range(grid.shape[0]):
                grid[(c, *idx)] += a[c] * w
    return grid


def ref_diffuse(grid, rate, open_mask=None):
    grid = np.asarray(grid, np.float64)
    spatial = grid.shape[1:]
    if open_mask is None:
        open_mask = np.ones(spatial, bool)
    out = grid.copy()
    for idx in itertools.product(*(range(n) for n in spatial)):
        if not open_mask[idx]:
            continue
        for k in range(len(spatial)):
            for step in (-1, 1):
                j = list(idx)
                j[k] += step
                j = tuple(j)
                if not 0 <= j[k] < spatial[k] or not open_mask[j]:
                    continue  # the border and closed cells exchange nothing
                for c in range(grid.shape[0]):
                    out[(c, *idx)] += rate * (grid[(c, *j)] - grid[(c, *idx)])
    return out


def ref_sample_points(grid, points, cell):
    """Multilinear interpolation between cell centres, coordinates clamped to the edge centres."""
    grid = np.asarray(grid, np.float64)
    spatial = grid.shape[1:]
    d = len(spatial)
    out = np.zeros((len(points), grid.shape[0]))
    for n, p in enumerate(np.asarray(points, np.float64)):
        per_axis = []
        for k, size in enumerate(spatial):
            u = min(max(p[d - 1 - k] / cell - 0.5, 0.0), size - 1.0)  # centre coordinates
            i0 = min(math.floor(u), size - 2)
            f = u - i0
            per_axis.append([(i0, 1.0 - f), (i0 + 1, f)])
        for combo in itertools.product(*per_axis):
            idx = tuple(c[0] for c in combo)
            w = math.prod(c[1] for c in combo)
            out[n] += w * grid[(slice(None), *idx)]
    return out


def ref_sample_patch(grid, points, cell, size):
    grid = np.asarray(grid, np.float64)
    spatial = grid.shape[1:]
    d = len(spatial)
    half = size // 2
    out = np.zeros((len(points), grid.shape[0], *([size] * d)))
    for n, p in enumerate(np.asarray(points, np.float64)):
        centre = [min(max(math.floor(p[d - 1 - k] / cell), 0), spatial[k] - 1) for k in range(d)]
        for off in itertools.product(range(size), repeat=d):
            idx = tuple(centre[k] + off[k] - half for k in range(d))
            if all(0 <= idx[k] < spatial[k] for k in range(d)):
                out[(n, slice(None), *off)] = grid[(slice(None), *idx)]
    return out


def random_points(rng, n, spatial, cell, margin=0.0):
    d = len(spatial)
    extent = np.array([spatial[d - 1 - k] * cell for k in range(d)])  # (x, y[, z]) extents
    return rng.uniform(-margin, extent + margin, (n, d)).astype(np.float32)


# ----------------------------------------------------------------------------- deposit
@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
@pytest.mark.parametrize("spatial", [S2, S3])
def test_deposit_matches_per_point_loop(mode, spatial):
    channels = 2
    rng = np.random.default_rng(10 * len(spatial) + (mode == "nearest"))
    grid = rng.uniform(0, 1, (channels, *spatial)).astype(np.float32)
    points = random_points(rng, 16, spatial, CELL, margin=0.7)  # some outside: clamped
    amounts = rng.uniform(0.1, 2.0, (16, channels)).astype(np.float32)
    got = deposit(jnp.asarray(grid), jnp.asarray(points), jnp.asarray(amounts), CELL, mode=mode)
    want = ref_deposit(grid, points, amounts, CELL, mode)
    assert got.shape == grid.shape and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)
    # Every open target: the mass added is exactly the amounts deposited, per channel.
    added = np.asarray(got, np.float64).reshape(channels, -1).sum(1) - grid.reshape(
        channels, -1
    ).astype(np.float64).sum(1)
    np.testing.assert_allclose(added, amounts.astype(np.float64).sum(0), rtol=1e-5)


def test_deposit_bilinear_splits_between_centres():
    grid = jnp.zeros((1, *S2))
    # x = 0.875 is a quarter of the way from centre 1 (0.75) to centre 2 (1.25); y = 0.75 is centre 1.
    got = deposit(grid, jnp.array([[0.875, 0.75]]), jnp.array([2.0]), CELL)
    want = np.zeros((1, *S2))
    want[0, 1, 1] = 1.5
    want[0, 1, 2] = 0.5
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-6)


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_deposit_one_dim_amounts_go_to_channel_zero(mode):
    rng = np.random.default_rng(3)
    points = random_points(rng, 16, S2, CELL)
    amounts = rng.uniform(0, 1, 16).astype(np.float32)
    got = deposit(jnp.zeros((1, *S2)), jnp.asarray(points), jnp.asarray(amounts), CELL, mode=mode)
    np.testing.assert_allclose(
        np.asarray(got), ref_deposit(np.zeros((1, *S2)), points, amounts, CELL, mode), atol=1e-6
    )


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
@pytest.mark.parametrize("spatial", [S2, S3])
def test_deposit_into_closed_cells_is_discarded(mode, spatial):
    rng = np.random.default_rng(7)
    open_mask = rng.uniform(size=spatial) > 0.35
    points = random_points(rng, 16, spatial, CELL, margin=0.3)
    amounts = rng.uniform(0.5, 1.5, (16, 2)).astype(np.float32)
    grid = np.zeros((2, *spatial), np.float32)
    got = np.asarray(
        deposit(
            jnp.asarray(grid),
            jnp.asarray(points),
            jnp.asarray(amounts),
            CELL,
            mode=mode,
            open_mask=jnp.asarray(open_mask),
        )
    )
    want = ref_deposit(grid, points, amounts, CELL, mode, open_mask)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert np.all(got[:, ~open_mask] == 0.0)
    assert got.sum() < amounts.sum() - 1e-3  # something was really discarded


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_deposit_outside_points_land_in_border_cells(mode):
    h, w = S2
    pts = np.zeros((16, 2), np.float32)
    pts[:4] = [[-5.0, -5.0], [100.0, 1.0], [1.1, -3.0], [100.0, 100.0]]
    amounts = np.zeros((16, 2), np.float32)
    amounts[:4] = [[1, 0], [0, 1], [0, 0], [0, 0]]
    amounts2 = np.zeros((16, 2), np.float32)
    amounts2[:4] = [[0, 0], [0, 0], [1, 0], [0, 1]]
    got = np.asarray(
        deposit(jnp.zeros((2, h, w)), jnp.asarray(pts), jnp.asarray(amounts), CELL, mode=mode)
    )
    got2 = np.asarray(
        deposit(jnp.zeros((2, h, w)), jnp.asarray(pts), jnp.asarray(amounts2), CELL, mode=mode)
    )
    assert got[0, 0, 0] == pytest.approx(1.0)  # below-left corner
    assert got2[1, h - 1, w - 1] == pytest.approx(1.0)  # above-right corner
    assert got[1, :, w - 1].sum() == pytest.approx(1.0) and got[1, :, : w - 1].sum() == 0
    assert got2[0, 0, :].sum() == pytest.approx(1.0) and got2[0, 1:, :].sum() == 0
    np.testing.assert_allclose(got.reshape(2, -1).sum(1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(got2.reshape(2, -1).sum(1), 1.0, rtol=1e-6)


# ----------------------------------------------------------------------------- evaporate
def test_evaporate_is_exponential_decay():
    g = jnp.asarray(np.random.default_rng(0).uniform(0, 3, (2, *S2)).astype(np.float32))
    np.testing.assert_allclose(np.asarray(field.evaporate(g, 0.1)), np.asarray(g) * 0.9, rtol=1e-6)
    assert np.all(np.asarray(field.evaporate(g, 1.0)) == 0.0)
    assert np.array_equal(np.asarray(field.evaporate(g, 0.0)), np.asarray(g))
    out = g
    for _ in range(10):
        out = field.evaporate(out, 0.2)
    np.testing.assert_allclose(np.asarray(out), np.asarray(g) * 0.8**10, rtol=1e-5)


# ----------------------------------------------------------------------------- diffuse
@pytest.mark.parametrize("spatial", [S2, S3])
@pytest.mark.parametrize("masked", [False, True])
def test_diffuse_matches_flux_loop(spatial, masked):
    rng = np.random.default_rng(len(spatial) * 10 + masked)
    grid = rng.uniform(0, 2, (2, *spatial)).astype(np.float32)
    mask = rng.uniform(size=spatial) > 0.3 if masked else None
    rate = 0.1
    got = diffuse(jnp.asarray(grid), rate, None if mask is None else jnp.asarray(mask))
    want = ref_diffuse(grid, rate, mask)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
    # Mass is conserved exactly (up to float32 rounding), per channel.
    np.testing.assert_allclose(
        np.asarray(got, np.float64).reshape(2, -1).sum(1),
        grid.astype(np.float64).reshape(2, -1).sum(1),
        rtol=2e-6,
    )
    if mask is not None:
        # Closed cells neither give nor take.
        assert np.array_equal(np.asarray(got)[:, ~mask], grid[:, ~mask])


@pytest.mark.parametrize("spatial", [S2, S3])
@pytest.mark.parametrize("masked", [False, True])
def test_diffuse_at_stable_limit_is_non_negative_and_conserves_mass(spatial, masked):
    d = len(spatial)
    rate = 1.0 / (2 * d)
    rng = np.random.default_rng(11 + d)
    # Sparse spikes are the hardest case for positivity.
    grid = (rng.uniform(size=(2, *spatial)) > 0.8) * rng.uniform(1, 5, (2, *spatial))
    grid = grid.astype(np.float32)
    mask = jnp.asarray(rng.uniform(size=spatial) > 0.25) if masked else None
    out = jnp.asarray(grid)
    # Mathematically non-negative; float32 rounding of the flux sum may leave an ulp below zero.
    ulp = 4 * np.finfo(np.float32).eps * grid.max()
    for _ in range(20):
        out = diffuse(out, rate, mask)
        assert float(out.min()) >= -ulp
    np.testing.assert_allclose(
        np.asarray(field.total_mass(out)), grid.astype(np.float64).reshape(2, -1).sum(1), rtol=1e-5
    )


def test_diffuse_spike_spreads_to_face_neighbours_only():
    g = jnp.zeros((2, *S2)).at[0, 2, 2].set(1.0)
    out = np.asarray(diffuse(g, 0.1))[0]
    assert out[2, 2] == pytest.approx(0.6)
    for i, j in [(1, 2), (3, 2), (2, 1), (2, 3)]:
        assert out[i, j] == pytest.approx(0.1)
    assert out[1, 1] == 0.0 and out[3, 3] == 0.0 and out.sum() == pytest.approx(1.0)


def test_diffuse_grid_border_is_no_flux():
    g = jnp.zeros((2, *S2)).at[0, 0, 0].set(1.0)
    out = np.asarray(diffuse(g, 0.2))[0]
    # A corner has two neighbours: it keeps 1 - 2·rate, nothing leaves through the border.
    assert out[0, 0] == pytest.approx(0.6)
    assert out[0, 1] == pytest.approx(0.2) and out[1, 0] == pytest.approx(0.2)
    assert out.sum() == pytest.approx(1.0)


# ----------------------------------------------------------------------------- sampling
@pytest.mark.parametrize("spatial", [S2, S3])
def test_sample_points_matches_interpolation_loop(spatial):
    rng = np.random.default_rng(sum(spatial))
    grid = rng.uniform(-1, 1, (2, *spatial)).astype(np.float32)
    points = random_points(rng, 16, spatial, CELL, margin=0.6)  # beyond the edge centres too
    got = sample_points(jnp.asarray(grid), jnp.asarray(points), CELL)
    assert got.shape == (16, 2) and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), ref_sample_points(grid, points, CELL), atol=1e-5)


def test_sample_points_reads_cell_values_at_centres_and_edges():
    h, w = S2
    grid = np.stack([np.arange(h * w).reshape(h, w), -np.arange(h * w).reshape(h, w)])
    grid = jnp.asarray(grid.astype(np.float32))  # grid[0, y, x] = w·y + x, channel 1 negated
    cells = [(y, x) for y in range(h) for x in range(w)][::3][:16]
    centres = np.array([[(x + 0.5) * CELL, (y + 0.5) * CELL] for y, x in cells], np.float32)
    got = np.asarray(sample_points(grid, jnp.asarray(centres), CELL))
    np.testing.assert_allclose(got[:, 0], [w * y + x for y, x in cells], atol=1e-5)
    np.testing.assert_allclose(got[:, 1], -got[:, 0], atol=1e-5)
    # Beyond the outermost centres the edge value holds; midway between centres the mean.
    pts = np.zeros((16, 2), np.float32)
    pts[:5] = [[-1.0, 0.25], [0.1, 0.25], [10.0, 10.0], [0.5, 0.25], [0.25, 0.5]]
    got = np.asarray(sample_points(grid, jnp.asarray(pts), CELL))[:5, 0]
    np.testing.assert_allclose(got, [0.0, 0.0, h * w - 1.0, 0.5, w / 2], atol=1e-5)


@pytest.mark.parametrize("spatial", [S2, S3])
@pytest.mark.parametrize("size", [1, 3, 5])
def test_sample_patch_matches_loop(spatial, size):
    rng = np.random.default_rng(size + len(spatial))
    grid = rng.uniform(0, 1, (2, *spatial)).astype(np.float32)
    points = random_points(rng, 16, spatial, CELL, margin=0.8)
    got = sample_patch(jnp.asarray(grid), jnp.asarray(points), CELL, size=size)
    assert got.shape == (16, 2, *([size] * len(spatial)))
    np.testing.assert_allclose(np.asarray(got), ref_sample_patch(grid, points, CELL, size), atol=0)


def test_sample_patch_orientation_and_zero_padding():
    h, w = S2
    grid = np.arange(2 * h * w, dtype=np.float32).reshape(2, h, w)  # grid[0, y, x] = w·y + x
    pts = np.full((16, 2), 0.3, np.float32)
    pts[1] = [(w - 0.5) * CELL, 1.5 * CELL]  # cell (y=1, x=w-1)
    got = np.asarray(sample_patch(jnp.asarray(grid), jnp.asarray(pts), CELL, size=3))
    # Centre cell (y=0, x=0): the row below the grid and the column left of it read zero.
    np.testing.assert_array_equal(got[0, 0], [[0, 0, 0], [0, 0, 1], [0, w, w + 1]])
    np.testing.assert_array_equal(
        got[1, 0], [[w - 2, w - 1, 0], [2 * w - 2, 2 * w - 1, 0], [3 * w - 2, 3 * w - 1, 0]]
    )
    np.testing.assert_array_equal(got[1, 1], np.where(got[1, 0] > 0, got[1, 0] + h * w, 0))


@pytest.mark.parametrize("size", [0, 2, 4])
def test_sample_patch_rejects_even_size(size):
    with pytest.raises(ValueError, match="odd"):
        field.sample_patch(jnp.zeros((1, 4, 4)), jnp.zeros((1, 2)), CELL, size)


def test_point_to_cell_clamps():
    got = field.point_to_cell(jnp.array([[-1.0, 0.6], [9.9, 1.4], [0.49, 100.0]]), CELL, (3, 5))
    np.testing.assert_array_equal(np.asarray(got), [[1, 0], [2, 4], [2, 0]])


# ----------------------------------------------------------------------------- obstacles mask
def test_cell_mask_from_obstacles_matches_loop():
    obstacles = arena.Obstacles(
        circles=jnp.array([[1.2, 2.6, 0.7], [0.0, 0.0, 5.0]], jnp.float32),
        circle_active=jnp.array([True, False]),
        rects=jnp.array([[2.5, 0.3, 3.3, 1.1]], jnp.float32),
        rect_active=jnp.array([True]),
    )
    h, w, cell = 7, 9, 0.4  # not square: catches swapped axes

    def dist_fn(p):
        return arena.obstacle_distance(p, obstacles)

    mask_fn = jax.jit(lambda c: field.cell_mask_from_obstacles((h, w), cell, dist_fn, clearance=c))
    for clearance in (0.0, 0.25):
        got = np.asarray(mask_fn(clearance))
        assert got.shape == (h, w) and got.dtype == np.bool_
        want = np.zeros((h, w), bool)
        for i in range(h):
            for j in range(w):
                x, y = (j + 0.5) * cell, (i + 0.5) * cell
                dc = math.hypot(x - 1.2, y - 2.6) - 0.7
                inside_rect = 2.5 <= x <= 3.3 and 0.3 <= y <= 1.1
                dx = max(2.5 - x, 0.0, x - 3.3)
                dy = max(0.3 - y, 0.0, y - 1.1)
                dr = -1.0 if inside_rect else math.hypot(dx, dy)
                want[i, j] = min(dc, dr) > clearance
        np.testing.assert_array_equal(got, want)
        assert (~want).sum() >= 3  # both obstacles close cells
    assert (~got).sum() > (~np.asarray(mask_fn(0.0))).sum()  # clearance closes more cells


# ----------------------------------------------------------------------------- bad input
def test_bad_shapes_raise():
    pts2, pts3 = jnp.zeros((3, 2)), jnp.zeros((3, 3))
    with pytest.raises(ValueError, match="grid"):
        field.deposit(jnp.zeros((4, 4)), pts2, jnp.ones(3), CELL)
    with pytest.raises(ValueError, match="grid"):
        field.deposit(jnp.zeros((1, 2, 2, 2, 2)), pts3, jnp.ones(3), CELL)
    with pytest.raises(ValueError, match="coordinates"):
        field.deposit(jnp.zeros((1, 4, 4)), pts3, jnp.ones(3), CELL)
    with pytest.raises(ValueError, match="coordinates"):
        field.deposit(jnp.zeros((1, 3, 4, 4)), pts2, jnp.ones(3), CELL)
    with pytest.raises(ValueError, match="channels"):
        field.deposit(jnp.zeros((2, 4, 4)), pts2, jnp.ones(3), CELL)
    with pytest.raises(ValueError, match="channels"):
        field.deposit(jnp.zeros((2, 4, 4)), pts2, jnp.ones((3, 3)), CELL)
    with pytest.raises(ValueError, match="mode"):
        field.deposit(jnp.zeros((1, 4, 4)), pts2, jnp.ones(3), CELL, mode="cubic")
    with pytest.raises(ValueError, match="grid"):
        field.diffuse(jnp.zeros((4, 4)), 0.1)
    with pytest.raises(ValueError, match="grid"):
        field.sample_points(jnp.zeros((4,)), pts2, CELL)
    with pytest.raises(ValueError, match="grid"):
        field.sample_patch(jnp.zeros((4, 4)), pts2, CELL, 3)


# ----------------------------------------------------------------------------- jit + vmap
def test_jit_vmap_pipeline_matches_loop():
    """deposit → diffuse → evaporate → sample, batched over environments with per-env rates."""
    rng = np.random.default_rng(5)
    batch, spatial = 3, (6, 7)
    grids = rng.uniform(0, 1, (batch, 2, *spatial)).astype(np.float32)
    points = np.stack([random_points(rng, 5, spatial, CELL) for _ in range(batch)])
    amounts = rng.uniform(0, 1, (batch, 5, 2)).astype(np.float32)
    rates = np.array([0.0, 0.1, 0.25], np.float32)
    mask = rng.uniform(size=spatial) > 0.2

    @jax.jit
    @jax.vmap
    def pipeline(g, p, a, r):
        g = field.deposit(g, p, a, CELL, open_mask=jnp.asarray(mask))
        g = field.evaporate(field.diffuse(g, r, jnp.asarray(mask)), 0.1)
        return g, field.sample_points(g, p, CELL)

    got_g, got_s = pipeline(*map(jnp.asarray, (grids, points, amounts, rates)))
    for b in range(batch):
        g = ref_deposit(grids[b], points[b], amounts[b], CELL, open_mask=mask)
        g = ref_diffuse(g, float(rates[b]), mask) * 0.9
        np.testing.assert_allclose(np.asarray(got_g[b]), g, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(
            np.asarray(got_s[b]), ref_sample_points(g, points[b], CELL), rtol=1e-5, atol=1e-5
        )
