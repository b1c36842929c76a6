"""Agent–agent contacts against a Python double loop."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.core import collisions

WORLD = (8.0, 8.0)


def contacts(pos, alive, radius, **static):
    fn = functools.partial(collisions.agent_contacts, radius=radius, world_size=WORLD, **static)
    return jax.jit(fn)(pos, alive)


def ref_contacts(pos: np.ndarray, alive: np.ndarray, radius: float):
    pos = pos.astype(np.float64)
    n = len(pos)
    push = np.zeros((n, 2))
    count = np.zeros(n, int)
    for i in range(n):
        for j in range(n):
            if i == j or not (alive[i] and alive[j]):
                continue
            d = math.hypot(*(pos[i] - pos[j]))
            if d < 2 * radius:
                count[i] += 1
                push[i] += 0.5 * (2 * radius - d) * (pos[i] - pos[j]) / d
    return push, count


def random_swarm(seed: int, n: int, size: float):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, size, (n, 2)).astype(np.float32)
    alive = rng.uniform(size=n) > 0.15
    return jnp.asarray(pos), jnp.asarray(alive)


def test_allpairs_matches_reference():
    pos, alive = random_swarm(0, 40, 5.0)
    push, count = contacts(pos, alive, 0.45, method="allpairs")
    ref_push, ref_count = ref_contacts(np.asarray(pos), np.asarray(alive), 0.45)
    assert ref_count.sum() > 20  # the test exercises many contacts, some agents with several
    assert ref_count.max() >= 3
    np.testing.assert_array_equal(count, ref_count)
    np.testing.assert_allclose(push, ref_push, atol=1e-5)
    assert push.dtype == jnp.float32 and count.dtype == jnp.int32
    dead = ~np.asarray(alive)
    assert (np.asarray(push)[dead] == 0).all() and (np.asarray(count)[dead] == 0).all()
    # Pair pushes are equal and opposite: the swarm's centre of mass does not move.
    np.testing.assert_allclose(np.asarray(push).sum(0), 0.0, atol=1e-4)


def test_dead_agents_do_not_push():
    pos = jnp.array([[1.0, 1.0], [1.5, 1.0], [1.0, 1.4]], jnp.float32)
    alive = jnp.array([True, False, True])
    push, count = contacts(pos, alive, 0.3, method="allpairs")
    np.testing.assert_array_equal(count, [1, 0, 1])
    np.testing.assert_allclose(push, [[0.0, -0.1], [0.0, 0.0], [0.0, 0.1]], atol=1e-6)


def test_grid_matches_allpairs_and_reference():
    pos, alive = random_swarm(1, 200, 8.0)  # 200 > 128: "auto" is the grid
    push_g, count_g = contacts(pos, alive, 0.3, cap=16)
    push_a, count_a = contacts(pos, alive, 0.3, method="allpairs")
    ref_push, ref_count = ref_contacts(np.asarray(pos), np.asarray(alive), 0.3)
    assert ref_count.sum() > 50
    np.testing.assert_array_equal(count_g, ref_count)
    np.testing.assert_array_equal(count_a, ref_count)
    np.testing.assert_allclose(push_g, ref_push, atol=1e-5)
    np.testing.assert_allclose(push_a, push_g, atol=1e-6)


def test_isolated_pair_separates_exactly_and_coincident_centres_split_along_x():
    pos = jnp.array([[2.0, 2.0], [2.3, 2.4], [5.0, 5.0], [5.0, 5.0]], jnp.float32)
    alive = jnp.ones(4, bool)
    new_pos, count = jax.jit(
        functools.partial(
            collisions.resolve_agent_collisions, radius=0.5, world_size=WORLD, method="allpairs"
        )
    )(pos, alive)
    np.testing.assert_array_equal(count, [1, 1, 1, 1])
    new_pos = np.asarray(new_pos)
    assert math.dist(new_pos[0].tolist(), new_pos[1].tolist()) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(new_pos[:2].mean(0), [2.15, 2.2], atol=1e-6)  # symmetric split
    # Coincident centres: lower index to -x, higher to +x, each by the radius.
    np.testing.assert_allclose(new_pos[2:], [[4.5, 5.0], [5.5, 5.0]], atol=1e-6)


def test_resolve_iterates_and_reports_first_pass_contacts():
    pos, alive = random_swarm(2, 30, 3.0)  # crowded: one pass leaves overlap
    radius = 0.3
    resolve = functools.partial(
        collisions.resolve_agent_collisions, radius=radius, world_size=WORLD, method="allpairs"
    )
    new_pos, count = jax.jit(functools.partial(resolve, iterations=4))(pos, alive)
    manual = np.asarray(pos, np.float64)
    for _ in range(4):
        manual += ref_contacts(manual.astype(np.float32), np.asarray(alive), radius)[0]
    np.testing.assert_allclose(new_pos, manual, atol=1e-4)
    np.testing.assert_array_equal(
        count, ref_contacts(np.asarray(pos), np.asarray(alive), radius)[1]
    )

    def worst_overlap(p):
        _, c = ref_contacts(np.asarray(p), np.asarray(alive), radius)
        p = np.asarray(p, np.float64)[np.asarray(alive)]
        d = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1)) + np.eye(len(p)) * 9
        return max(0.0, 2 * radius - d.min()), c.sum()

    before, after = worst_overlap(pos), worst_overlap(new_pos)
    assert after[0] < 0.5 * before[0] and after[1] < before[1]
    same, _ = jax.jit(functools.partial(resolve, iterations=0))(pos, alive)
    np.testing.assert_array_equal(same, pos)


def test_static_checks():
    pos, alive = random_swarm(3, 5, 3.0)
    with pytest.raises(ValueError, match="cell_size"):
        jax.jit(
            lambda r: collisions.agent_contacts(pos, alive, r, world_size=WORLD, method="grid")
        )(0.3)
    with pytest.raises(ValueError, match="cell_size"):
        collisions.agent_contacts(pos, alive, 0.3, world_size=WORLD, method="grid", cell_size=0.5)


def test_jit_vmap_traced_radius():
    batch = [random_swarm(10 + b, 24, 3.0) for b in range(2)]
    pos = jnp.stack([p for p, _ in batch])
    alive = jnp.stack([a for _, a in batch])
    radii = jnp.array([0.2, 0.35], jnp.float32)

    @jax.jit
    def both(pos, alive, radius):
        g = collisions.agent_contacts(
            pos, alive, radius, world_size=WORLD, method="grid", cell_size=1.0, cap=24
        )
        a = collisions.agent_contacts(pos, alive, radius, world_size=WORLD, method="allpairs")
        return g, a

    (push_g, count_g), (push_a, count_a) = jax.vmap(both)(pos, alive, radii)
    for b in range(2):
        ref_push, ref_count = ref_contacts(
            np.asarray(pos[b]), np.asarray(alive[b]), float(radii[b])
        )
        for push, count in ((push_g, count_g), (push_a, count_a)):
            np.testing.assert_array_equal(count[b], ref_count)
            np.testing.assert_allclose(push[b], ref_push, atol=1e-5)
