"""Neighbour queries against a brute-force Python double loop."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.core import spatial

WORLD = (12.0, 10.0)


def nbrs(pos, alive, radius, k, **static):
    """Jitted ``neighbours_within``: eager dispatch of the grid path is several times slower."""
    fn = functools.partial(spatial.neighbours_within, radius=radius, k=k, **static)
    return jax.jit(fn)(pos, alive)


def grid_cands(pos, alive, **static):
    return jax.jit(functools.partial(spatial.grid_candidates, **static))(pos, alive)


def ref_neighbours(pos: np.ndarray, alive: np.ndarray, radius: float, k: int):
    """Per agent: sorted (dist, j) of its k nearest alive others within radius, and the count."""
    pos = pos.astype(np.float64)
    out = []
    for i in range(len(pos)):
        found = []
        if alive[i]:
            for j in range(len(pos)):
                if j != i and alive[j]:
                    d = math.hypot(pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1])
                    if d <= radius:
                        found.append((d, j))
        found.sort()
        out.append((found[:k], len(found)))
    return out


def check_against_ref(nb: spatial.Neighbours, pos, alive, radius, k):
    ref = ref_neighbours(np.asarray(pos), np.asarray(alive), radius, k)
    idx, valid, dist, count = map(np.asarray, (nb.idx, nb.valid, nb.dist, nb.count))
    assert idx.shape == valid.shape == dist.shape == (len(ref), k)
    assert idx.dtype == np.int32 and count.dtype == np.int32 and dist.dtype == np.float32
    for i, (found, n_in) in enumerate(ref):
        assert count[i] == n_in, i
        m = len(found)
        assert valid[i, :m].all() and not valid[i, m:].any(), i
        np.testing.assert_array_equal(idx[i, :m], [j for _, j in found])
        np.testing.assert_allclose(dist[i, :m], [d for d, _ in found], rtol=1e-5, atol=1e-5)
        assert (idx[i, m:] == i).all()  # invalid slots point at self, in bounds


def random_swarm(seed: int, n: int, dead_frac: float = 0.15, margin: float = 0.0):
    rng = np.random.default_rng(seed)
    lo = np.array([-margin, -margin])
    hi = np.array(WORLD) + margin
    pos = rng.uniform(lo, hi, (n, 2)).astype(np.float32)
    alive = rng.uniform(size=n) > dead_frac
    return jnp.asarray(pos), jnp.asarray(alive)


def test_allpairs_matches_reference():
    pos, alive = random_swarm(0, 40)
    nb = nbrs(pos, alive, 2.5, 5, world_size=WORLD, method="allpairs")
    check_against_ref(nb, pos, alive, 2.5, 5)
    assert int(nb.overflow) == 0
    dead = ~np.asarray(alive)
    assert dead.any()
    assert not np.asarray(nb.valid)[dead].any() and (np.asarray(nb.count)[dead] == 0).all()
    # Dead agents are nobody's neighbour.
    assert not np.isin(np.asarray(nb.idx)[np.asarray(nb.valid)], np.flatnonzero(dead)).any()


def test_k_larger_than_swarm_pads_invalid():
    pos, alive = random_swarm(1, 6, dead_frac=0.0)
    nb = nbrs(pos, alive, 100.0, 9, world_size=WORLD, method="allpairs")
    check_against_ref(nb, pos, alive, 100.0, 9)
    assert (np.asarray(nb.count) == 5).all()
    np.testing.assert_array_equal(np.asarray(nb.dist)[:, 5:], 100.0)


def test_grid_matches_reference_including_outside_positions():
    # 150 > 128 agents: "auto" picks the grid. Some positions lie outside the world (clipped cells).
    pos, alive = random_swarm(2, 150, margin=1.0)
    outside = np.any((np.asarray(pos) < 0) | (np.asarray(pos) > np.array(WORLD)), axis=1)
    assert outside.sum() > 5
    nb = nbrs(pos, alive, 1.5, 6, world_size=WORLD, cap=16)
    assert int(nb.overflow) == 0
    check_against_ref(nb, pos, alive, 1.5, 6)
    # A cell larger than the radius only changes the cost.
    nb2 = nbrs(pos, alive, 1.5, 6, world_size=WORLD, cell_size=2.0, cap=32, method="grid")
    np.testing.assert_array_equal(nb2.idx, nb.idx)
    np.testing.assert_array_equal(nb2.count, nb.count)


def test_grid_candidates_properties():
    pos, alive = random_swarm(3, 90, margin=0.5)
    cs = 1.7
    idx, valid, overflow = grid_cands(pos, alive, cell_size=cs, world_size=WORLD, cap=16)
    idx, valid, p, a = np.asarray(idx), np.asarray(valid), np.asarray(pos), np.asarray(alive)
    assert idx.shape == valid.shape == (90, 9 * 16) and idx.dtype == np.int32
    assert int(overflow) == 0
    nx, ny = spatial.grid_shape(cs, WORLD)
    cell = np.stack(
        [np.clip(np.floor(p[:, 0] / cs), 0, nx - 1), np.clip(np.floor(p[:, 1] / cs), 0, ny - 1)], 1
    )
    for i in range(90):
        cands = idx[i, valid[i]]
        assert len(set(cands.tolist())) == len(cands)  # no duplicates
        assert i not in cands and a[cands].all()  # never self, never dead
        assert (np.abs(cell[cands] - cell[i]).max(axis=1, initial=0) <= 1).all()  # 3×3 block
        # Every alive agent within cell_size is a candidate (dead rows are filled too).
        near = [
            j for j in range(90) if j != i and a[j] and math.dist(p[i].tolist(), p[j].tolist()) < cs
        ]
        assert set(near) <= set(cands.tolist()), i


def test_grid_overflow_is_counted_and_drops_highest_indices():
    rng = np.random.default_rng(4)
    pos = rng.uniform(0.5, 9.5, (20, 2)).astype(np.float32)
    pos[:10] = rng.uniform(3.1, 3.9, (10, 2))  # ten agents in the cell [3, 4)²
    alive = np.ones(20, bool)
    alive[2] = False  # a dead agent in the crowded cell takes no slot and is not counted
    pos, alive = jnp.asarray(pos), jnp.asarray(alive)
    idx, valid, overflow = grid_cands(pos, alive, cell_size=1.0, world_size=(10.0, 10.0), cap=4)
    assert int(overflow) == 9 - 4
    seen = set(np.asarray(idx)[np.asarray(valid)].tolist())
    kept = [0, 1, 3, 4]  # the cap lowest alive indices of that cell
    assert set(kept) <= seen and not seen & {5, 6, 7, 8, 9}
    nb = nbrs(pos, alive, 1.0, 3, world_size=(10.0, 10.0), cap=4, method="grid")
    assert int(nb.overflow) == 5


def test_static_checks():
    pos, alive = random_swarm(5, 8)
    with pytest.raises(ValueError, match="cell_size"):
        spatial.neighbours_within(
            pos, alive, 2.0, 2, world_size=WORLD, cell_size=1.0, method="grid"
        )
    with pytest.raises(ValueError, match="method"):
        spatial.neighbours_within(pos, alive, 2.0, 2, world_size=WORLD, method="kdtree")
    with pytest.raises(ValueError, match="cell_size"):
        jax.jit(
            lambda r: spatial.neighbours_within(pos, alive, r, 2, world_size=WORLD, method="grid")
        )(2.0)
    assert spatial.resolve_method("auto", 128) == "allpairs"
    assert spatial.resolve_method("auto", 129) == "grid"


def test_jit_vmap_traced_radius():
    batch = [random_swarm(10 + b, 30) for b in range(2)]
    pos = jnp.stack([p for p, _ in batch])
    alive = jnp.stack([a for _, a in batch])
    radii = jnp.array([1.5, 2.5], jnp.float32)

    @jax.jit
    def both(pos, alive, radius):
        g = spatial.neighbours_within(
            pos, alive, radius, 4, world_size=WORLD, cell_size=3.0, cap=16, method="grid"
        )
        a = spatial.neighbours_within(pos, alive, radius, 4, world_size=WORLD, method="allpairs")
        return g, a

    g, a = jax.vmap(both)(pos, alive, radii)
    assert g.idx.shape == (2, 30, 4) and g.overflow.shape == (2,)
    for b in range(2):
        for nb in (g, a):
            one = jax.tree_util.tree_map(lambda x, b=b: x[b], nb)
            check_against_ref(one, pos[b], alive[b], float(radii[b]), 4)
