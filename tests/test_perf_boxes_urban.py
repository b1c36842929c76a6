"""The fast paths of ``boxes-v0`` and ``urban-v0`` against the straightforward versions they replace."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from stigmax.core import comms
from stigmax.core.sensors import raycast_agents, raycast_discs, raycast_rects, raycast_walls
from stigmax.scenarios.boxes import mechanics
from stigmax.scenarios.boxes import observation as boxes_obs
from stigmax.scenarios.boxes.types import FREE, HELD, LIGHT_ANGLES
from stigmax.scenarios.urban import observation as urban_obs
from stigmax.scenarios.urban import radio as urban_radio
from stigmax.scenarios.urban import world as urban_world

pytestmark = pytest.mark.xdist_group("perf_boxes_urban")


def _boxes_state(seed: int, steps: int = 30):
    env = stigmax.make("boxes-v0", num_agents=6, num_boxes=8, num_big_boxes=2)
    params = env.default_params
    key = jax.random.key(seed)
    _, state = env.reset(key, params)
    space = env.action_space()
    step = jax.jit(lambda k, s: env.step(k, s, space.sample(k, 6), params)[1])
    for i in range(steps):
        state = step(jax.random.fold_in(key, i), state)
    return env, params, state


@pytest.mark.parametrize("seed", [0, 1])
def test_light_matches_direct_formula(seed: int) -> None:
    _, params, s = _boxes_state(seed)
    radius = mechanics.box_radius(s.box_big, params)
    emit = mechanics.emitting(s.box_status, s.box_big, mechanics.grippers(s.grip, 10))
    intensity = jnp.where(s.box_big, params.big_intensity, params.small_intensity)
    args = (s.pos, s.heading, s.box_pos, emit.astype(jnp.float32), intensity, radius, params)
    fast = np.asarray(boxes_obs.light_readings(*args))
    ref = np.asarray(boxes_obs.light_readings_reference(*args))
    np.testing.assert_allclose(fast, ref, rtol=0, atol=2e-6)
    # A box exactly on a robot's centre reads as straight ahead in both.
    on_top = s.box_pos.at[0].set(s.pos[0])
    args = (s.pos, s.heading, on_top, jnp.ones(10), intensity, radius, params)
    np.testing.assert_allclose(
        boxes_obs.light_readings(*args), boxes_obs.light_readings_reference(*args), atol=2e-6
    )


def _proximity_reference(s, radius, params, size: float) -> jax.Array:
    """The IR readings by the three core raycasts (the code before the fast path)."""
    angles = s.heading[:, None] + jnp.asarray(LIGHT_ANGLES)[None, :]
    rng = params.prox_range
    n, b = s.pos.shape[0], s.box_pos.shape[0]
    d_wall = raycast_walls(s.pos, angles, rng, size, size)
    d_bot = raycast_agents(s.pos, angles, s.pos, params.robot_radius, jnp.ones((n,), bool), rng)
    solid = (s.box_status == FREE) | (s.box_status == HELD)
    own = s.grip[:, None] == jnp.arange(b)[None, :]
    d_box = raycast_discs(s.pos, angles, s.box_pos, radius, solid[None, :] & ~own, rng)
    return 1.0 - jnp.minimum(jnp.minimum(d_wall, d_bot), d_box) / rng


@pytest.mark.parametrize("seed", [0, 1])
def test_proximity_equals_core_raycasts(seed: int) -> None:
    env, params, s = _boxes_state(seed)
    size = env.config.arena_size
    radius = mechanics.box_radius(s.box_big, params)
    # Also robots pressed into each other and into a box, where rays start inside a disc.
    pressed = s.replace(pos=s.pos.at[1].set(s.pos[0] + 0.01).at[2].set(s.box_pos[0]))
    for state in (s, pressed):
        fast = jax.jit(lambda st: boxes_obs.proximity(st, radius, params, size))(state)
        ref = jax.jit(lambda st: _proximity_reference(st, radius, params, size))(state)
        assert np.array_equal(np.asarray(fast), np.asarray(ref))


def test_gripper_sum_equals_matrix_product() -> None:
    key = jax.random.key(3)
    grip = jnp.array([0, 0, 3, -1, 2, 2, 5, -1], jnp.int32)
    pos = jax.random.uniform(key, (8, 2), minval=-5.0, maxval=5.0)
    one_hot = (grip[:, None] == jnp.arange(6)[None, :]).astype(jnp.float32)
    assert np.array_equal(
        np.asarray(mechanics.gripper_sum(one_hot, pos)), np.asarray(one_hot.T @ pos)
    )


def _urban_state(seed: int, steps: int = 12, **overrides):
    env = stigmax.make("urban-v0", num_agents=6, num_pedestrians=6, num_vehicles=3, **overrides)
    params = env.replace_params(latency_ms=300.0, packet_loss=0.2)
    key = jax.random.key(seed)
    _, state = env.reset(key, params)
    space = env.action_space()
    step = jax.jit(lambda k, s: env.step(k, s, space.sample(k, 6), params)[1])
    for i in range(steps):
        state = step(jax.random.fold_in(key, i), state)
    return env, params, state


@pytest.mark.parametrize("seed", [0, 1])
def test_lidar_equals_core_raycasts(seed: int) -> None:
    env, params, s = _urban_state(seed)
    blk = env.block
    n, nr = s.pos.shape[0], env.config.num_rays
    angles = s.heading[:, None] + jnp.linspace(0, 2 * jnp.pi, nr, endpoint=False)
    rng = params.lidar_range
    d = jnp.minimum(
        raycast_walls(s.pos, angles, rng, blk.size, blk.size),
        raycast_rects(s.pos, angles, urban_world.obstacles(blk), rng),
    )
    centres = jnp.concatenate(
        [urban_world.vehicle_pos(blk, s), urban_world.pedestrian_pos(blk, s), s.pos]
    )
    radii = jnp.concatenate(
        [
            jnp.full((3,), params.vehicle_radius),
            jnp.full((6,), params.pedestrian_radius),
            jnp.full((n,), params.robot_radius),
        ]
    )
    visible = jnp.concatenate(
        [jnp.ones((n, 9), bool), s.alive[None, :] & ~jnp.eye(n, dtype=bool)], 1
    )
    d = jnp.minimum(d, raycast_discs(s.pos, angles, centres, radii, visible, rng))
    ref = jnp.clip(1.0 - jnp.clip(d, 0.0, rng) / rng, 0.0, 1.0)
    key = jax.random.key(9)
    fast = jax.jit(lambda st: urban_obs.lidar(key, blk, st, params, nr))(s)
    assert np.array_equal(np.asarray(fast), np.asarray(ref))


def test_delay_line_equals_core() -> None:
    key = jax.random.key(5)
    n = 5
    core_line = local_line = comms.delay_init(n, (3,), 2)
    for i in range(6):
        k1, k2, k3 = jax.random.split(jax.random.fold_in(key, i), 3)
        payload = jax.random.normal(k1, (n, 3))
        rec = jax.random.bernoulli(k2, 0.6, (n, n))
        core_line = comms.delay_push(core_line, payload, rec)
        local_line = urban_radio.delay_push(local_line, payload, rec)
        for a, b in zip(jax.tree.leaves(core_line), jax.tree.leaves(local_line), strict=True):
            assert np.array_equal(np.asarray(a), np.asarray(b))
        for lat in (0.0, 0.4, 1.0, 1.7, 2.0):
            want = comms.delay_read_fractional(core_line, lat, k3)
            got = comms.delay_read_fractional(local_line, lat, k3, read=urban_radio.delay_read)
            for a, b in zip(want, got, strict=True):
                assert np.array_equal(np.asarray(a), np.asarray(b))


def test_cover_equals_scatter() -> None:
    env, _, s = _urban_state(2)
    blk = env.block
    gx = blk.cov_shape[0]
    cell = blk.size / gx
    pos = jnp.concatenate([s.pos, jnp.array([[-1.0, 3.0], [blk.size + 2.0, blk.size]])])
    alive = jnp.concatenate([s.alive.at[0].set(False), jnp.array([True, True])])
    ix = jnp.clip(jnp.floor(pos[:, 0] / cell).astype(jnp.int32), 0, gx - 1)
    iy = jnp.clip(jnp.floor(pos[:, 1] / cell).astype(jnp.int32), 0, gx - 1)
    hit = jnp.zeros(blk.cov_shape, bool).at[iy, ix].max(alive)
    ref = s.covered | (hit & jnp.asarray(blk.cov_free))
    assert np.array_equal(
        np.asarray(urban_world.cover(blk, s.covered, pos, alive)), np.asarray(ref)
    )
