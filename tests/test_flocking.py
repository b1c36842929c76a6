"""Behaviour of flocking-v0: observation layout, raycasts against a numpy reference, swarm counts, every
reward term, dynamics, the leader, moving obstacles, episode ends, the alive mask, the extended block.

Situations are built by editing a reset state; one jitted reset and one jitted step (params traced, light
XLA optimisation: compiles dominate on CPU) serve every test. In a "still world" the leader is stationary,
obstacles do not drift and followers have zero velocity and act zero, so the state a step observes and
rewards is exactly the one built.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from fast_jit import FAST
from stigmax.core import arena
from stigmax.render.frames import render_frame
from stigmax.scenarios.flocking import env as F

N = 6
SIZE = 60.0
ENV = stigmax.make(
    "flocking-v0",
    num_agents=N,
    arena_size=SIZE,
    max_circle_obstacles=3,
    max_rect_obstacles=1,
    num_circle_obstacles=3,
    num_rect_obstacles=1,
    max_steps=100,
)
EXT = stigmax.make("flocking-v0", num_agents=N, arena_size=SIZE, extended_obs=True)

RESET = jax.jit(ENV.reset, compiler_options=FAST)
STEP = jax.jit(ENV._masked_step, compiler_options=FAST)  # no auto-reset: the step's own outputs
OBSERVE_EXT = jax.jit(lambda s, p: EXT._observe(s, s.sensed, p)[0], compiler_options=FAST)

WEIGHTS = {
    "swarm": "reward_swarm",
    "proximity_gradient": "reward_proximity_gradient",
    "good_region": "reward_good_region",
    "sensing_zone": "reward_sensing_zone",
    "survival": "reward_survival",
    "obstacle_gradient": "reward_obstacle_gradient",
    "obstacle_collision": "reward_obstacle_collision",
    "boundary": "reward_boundary",
    "disintegration": "reward_disintegration",
    "drone_collision": "reward_drone_collision",
    "too_close": "reward_too_close",
    "bad_region": "reward_bad_region",
    "stagnation": "reward_stagnation",
}
DEFAULTS = ENV.default_params
STILL = ENV.replace_params(
    leader_stationary=True,
    obstacle_speed=0.0,
    end_on_collision=False,
    end_on_disintegration=False,
    reward_scale=1.0,
)
ZERO = ENV.replace_params(STILL, **dict.fromkeys(WEIGHTS.values(), 0.0))
ZERO_ACT = jnp.zeros((N, 2), jnp.float32)
FAR = (55.0, 55.0)  # leader parking spot, beyond r_sense of every test formation


def only(term: str, **changes) -> F.FlockingParams:
    """Params where only ``term`` pays (its document value), in a still world."""
    name = WEIGHTS[term]
    return ENV.replace_params(ZERO, **{name: getattr(DEFAULTS, name)}, **changes)


@pytest.fixture(scope="module")
def base() -> F.FlockingState:
    _, state = RESET(jax.random.key(0), STILL)
    return state


def build(
    base: F.FlockingState,
    pos: list[tuple[float, float]],
    *,
    vel: list[tuple[float, float]] | None = None,
    leader: tuple[float, float] = FAR,
    circles: list[tuple[float, float, float]] = (),
    rects: list[tuple[float, float, float, float]] = (),
    sensed: list[int] | None = None,
) -> F.FlockingState:
    """The first ``len(pos)`` slots active at ``pos``, the others inactive; the listed obstacles only."""
    k = len(pos)
    p = np.full((N, 2), 1.0, np.float32)
    p[:k] = pos
    v = np.zeros((N, 2), np.float32)
    if vel is not None:
        v[:k] = vel
    alive = np.arange(N) < k
    circ = np.zeros((3, 3), np.float32)
    if circles:
        circ[: len(circles)] = circles
    rect = np.zeros((1, 4), np.float32)
    if rects:
        rect[: len(rects)] = rects
    obstacles = arena.Obstacles(
        circles=jnp.asarray(circ),
        circle_active=jnp.arange(3) < len(circles),
        rects=jnp.asarray(rect),
        rect_active=jnp.arange(1) < len(rects),
    )
    s = np.zeros(N, np.int32) if sensed is None else np.asarray(sensed + [0] * (N - k), np.int32)
    return base.replace(
        time=jnp.zeros((), jnp.int32),
        pos=jnp.asarray(p),
        vel=jnp.asarray(v),
        alive=jnp.asarray(alive),
        active=jnp.asarray(alive),
        fail_time=jnp.full((N,), jnp.iinfo(jnp.int32).max, jnp.int32),
        leader_pos=jnp.asarray(leader, jnp.float32),
        waypoint=jnp.asarray(leader, jnp.float32) - 5.0,
        obstacles=obstacles,
        sensed=jnp.asarray(s),
        ever_sensed=jnp.zeros((N, N + 1), bool),
    )


def step(state, params, actions=ZERO_ACT, seed=1):
    return STEP(jax.random.key(seed), state, actions, params)


# ----------------------------------------------------------------------------- numpy reference
def _ray_disc(o, d, c, r):
    f = o - c
    if f @ f <= r * r:
        return 0.0
    b = f @ d
    disc = b * b - (f @ f - r * r)
    if disc < 0:
        return math.inf
    t = -b - math.sqrt(disc)
    return t if t >= 0 else math.inf


def _ray_box(o, d, lo, hi):
    t_in, t_out = -math.inf, math.inf
    for a in range(2):
        if abs(d[a]) < 1e-12:
            if not lo[a] <= o[a] <= hi[a]:
                return math.inf
            continue
        t1, t2 = (lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]
        t_in, t_out = max(t_in, min(t1, t2)), min(t_out, max(t1, t2))
    if t_in > t_out or t_out < 0:
        return math.inf
    return max(t_in, 0.0)


def _ray_wall(o, d, size):
    ts = []
    for a in range(2):
        if d[a] > 1e-12:
            ts.append((size - o[a]) / d[a])
        elif d[a] < -1e-12:
            ts.append(-o[a] / d[a])
    return min(ts)


def reference_rays(
    state: F.FlockingState, params: F.FlockingParams
) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle and drone ray readings / r_sense of every alive follower, one ray at a time."""
    pos, alive = np.asarray(state.pos, np.float64), np.asarray(state.alive)
    leader = np.asarray(state.leader_pos, np.float64)
    ob = state.obstacles
    circles = np.asarray(ob.circles)[np.asarray(ob.circle_active)]
    rects = np.asarray(ob.rects)[np.asarray(ob.rect_active)]
    rs, rad = params.r_sense, params.drone_radius
    obst = np.ones((N, F.NUM_RAYS))
    drone = np.ones((N, F.NUM_RAYS))
    for i in np.nonzero(alive)[0]:
        others = [pos[j] for j in range(N) if j != i and alive[j]] + [leader]
        for k, ang in enumerate(np.arange(F.NUM_RAYS) * 2 * math.pi / F.NUM_RAYS):
            d = np.array([math.cos(ang), math.sin(ang)])
            t = _ray_wall(pos[i], d, SIZE)
            for c in circles:
                t = min(t, _ray_disc(pos[i], d, c[:2], c[2]))
            for r in rects:
                t = min(t, _ray_box(pos[i], d, r[:2], r[2:]))
            obst[i, k] = min(t, rs) / rs
            t = min([_ray_disc(pos[i], d, c, rad) for c in others])
            drone[i, k] = min(t, rs) / rs
    return obst, drone


# ----------------------------------------------------------------------------- layout
def test_observation_layout_and_ranges() -> None:
    assert F.NUM_OBS == 54 == len(F.OBS_FEATURES) == len(set(F.OBS_FEATURES))
    assert F.OBS_FEATURES[:2] == ("vel_x", "vel_y")
    assert F.OBS_FEATURES[F.OBSTACLE_RAYS][0] == "obstacle_ray_00"
    assert F.OBS_FEATURES[F.DRONE_RAYS][-1] == "drone_ray_23"
    assert F.OBS_FEATURES[F.SWARM_INFO] == (
        "prev_sensed",
        "current_sensed",
        "total_sensed",
        "swarm_size",
    )
    assert ENV.observation_space().shape == (54,)
    assert ENV.action_space().shape == (2,)
    assert "flocking-v0" in stigmax.list_envs()
    for key in range(3):
        obs, state = RESET(jax.random.key(key), DEFAULTS)
        obs, alive = np.asarray(obs), np.asarray(state.alive)
        assert obs.shape == (N, 54) and obs.dtype == np.float32
        assert bool(ENV.observation_space().contains(obs))
        live = obs[alive]
        np.testing.assert_array_equal(live[:, F.VEL], 0.0)
        assert np.all((live[:, 2:] >= 0.0) & (live[:, 2:] <= 1.0))
        np.testing.assert_allclose(live[:, 53], alive.sum() / N)
        np.testing.assert_array_equal(live[:, 50], live[:, 51])  # reset: prev = current
        np.testing.assert_array_equal(live[:, 52], live[:, 51])  # ... = total
        # Every follower starts in sensing range of something (the start square is compact).
        assert np.all(live[:, 51] > 0.0)


def test_extended_layout() -> None:
    names = F.extended_feature_names(6)
    assert len(names) == 3 + 5 * 6 and names[:3] == ("leader_dx", "leader_dy", "leader_seen")
    assert EXT.observation_space().shape == (54 + 33,)
    assert EXT.obs_features[:54] == F.OBS_FEATURES and EXT.obs_features[54:] == names


# ----------------------------------------------------------------------------- sensors
def test_raycasts_match_numpy_reference(base) -> None:
    rng = np.random.default_rng(0)
    circles = [(20.0, 20.0, 3.0), (40.0, 35.0, 2.0), (15.0, 45.0, 4.0)]
    rects = [(30.0, 10.0, 36.0, 14.0)]
    probe = build(base, [(0, 0)], circles=circles, rects=rects)
    while True:  # random drones clear of obstacles, walls and each other
        pts = rng.uniform(1.0, SIZE - 1.0, (6, 2))
        pts[1] = pts[0] + [3.0, 0.0]  # a neighbour on follower 0's ray 0: some drone rays hit
        clear = np.asarray(arena.obstacle_distance(jnp.asarray(pts), probe.obstacles))
        walls = np.minimum(pts, SIZE - pts).min(1)
        pair = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + 10 * np.eye(6)
        if clear.min() > 1.0 and walls.min() > 1.0 and pair.min() > 1.5:
            break
    # Five followers (slot 5 inactive), the sixth point carries the leader.
    state = build(
        base, [tuple(p) for p in pts[:5]], circles=circles, rects=rects, leader=tuple(pts[5])
    )
    obs, new, *_ = step(state, ZERO)
    np.testing.assert_allclose(np.asarray(new.pos), np.asarray(state.pos), atol=1e-6)
    obst, drone = reference_rays(state, ZERO)
    obs = np.asarray(obs)
    alive = np.asarray(state.alive)
    np.testing.assert_allclose(obs[alive][:, F.OBSTACLE_RAYS], obst[alive], atol=2e-4)
    np.testing.assert_allclose(obs[alive][:, F.DRONE_RAYS], drone[alive], atol=2e-4)
    assert (obst[alive] < 1.0).sum() > 10 and (drone[alive] < 1.0).sum() >= 2  # not all misses
    assert np.all(obs[~alive] == 0.0)  # inactive slots observe nothing ...
    # ... and are invisible: a ray through an inactive slot's position reads a miss there.
    state2 = state.replace(pos=state.pos.at[5].set(state.pos[0] + jnp.array([2.0, 0.0])))
    obs2, *_ = step(state2, ZERO)
    assert float(obs2[0, F.DRONE_RAYS.start]) == pytest.approx(float(obs[0, F.DRONE_RAYS.start]))


def test_sensor_noise_perturbs_rays_only(base) -> None:
    state = build(base, [(10, 10), (14, 10)], circles=[(20.0, 10.0, 2.0)])
    clean, *_ = step(state, ZERO)
    noisy, *_ = step(state, ENV.replace_params(ZERO, sensor_noise=1.0))
    clean, noisy = np.asarray(clean)[:2], np.asarray(noisy)[:2]
    rays = slice(F.OBSTACLE_RAYS.start, F.DRONE_RAYS.stop)
    assert not np.allclose(clean[:, rays], noisy[:, rays])
    assert np.all((noisy[:, rays] >= 0.0) & (noisy[:, rays] <= 1.0))
    np.testing.assert_array_equal(clean[:, F.VEL], noisy[:, F.VEL])
    np.testing.assert_array_equal(clean[:, F.SWARM_INFO], noisy[:, F.SWARM_INFO])


def test_swarm_counts_prev_current_total(base) -> None:
    # Followers 0 and 1 ten apart (sensed), 2 far from both; the leader far away.
    state = build(base, [(10, 10), (20, 10), (40, 10)], sensed=[0, 0, 0])
    info_of = lambda o: np.round(np.asarray(o)[:3, F.SWARM_INFO] * N).astype(int)  # noqa: E731
    obs, state, *_ = step(state, ZERO)
    np.testing.assert_array_equal(info_of(obs), [[0, 1, 1, 3], [0, 1, 1, 3], [0, 0, 0, 3]])
    state = state.replace(pos=state.pos.at[2].set(jnp.array([22.0, 10.0])))
    obs, state, *_ = step(state, ZERO)
    np.testing.assert_array_equal(info_of(obs), [[1, 2, 2, 3], [1, 2, 2, 3], [0, 2, 2, 3]])
    state = state.replace(pos=state.pos.at[2].set(jnp.array([40.0, 10.0])))
    obs, state, *_ = step(state, ZERO)
    np.testing.assert_array_equal(info_of(obs), [[2, 1, 2, 3], [2, 1, 2, 3], [2, 0, 2, 3]])
    state = state.replace(leader_pos=jnp.array([5.0, 18.0]))  # the leader joins follower 0 only
    obs, state, *_ = step(state, ZERO)
    np.testing.assert_array_equal(info_of(obs), [[1, 2, 3, 3], [1, 1, 2, 3], [0, 0, 2, 3]])


# ----------------------------------------------------------------------------- rewards
def _paid(state, term, **changes):
    _, new, reward, _, _, info = step(state, only(term, **changes))
    terms = {k: np.asarray(v) for k, v in info["reward_terms"].items()}
    assert set(terms) == set(F.REWARD_TERMS)
    np.testing.assert_allclose(np.asarray(reward), terms[term], rtol=1e-6, atol=1e-4)
    return terms[term], new, info


@pytest.mark.parametrize(
    ("term", "gap", "value"),
    [
        ("too_close", 1.2, -50.0),
        ("bad_region", 2.0, -30.0),
        ("good_region", 5.0, 80.0),
        ("sensing_zone", 10.0, 20.0),
        ("good_region", 10.0, 0.0),
        ("sensing_zone", 5.0, 0.0),
        ("too_close", 2.0, 0.0),
    ],
)
def test_zone_of_the_nearest_drone(base, term, gap, value) -> None:
    state = build(base, [(10, 10), (10 + gap, 10)])
    paid, *_ = _paid(state, term)
    np.testing.assert_allclose(paid, [value, value, 0, 0, 0, 0])


def test_zones_count_the_leader_and_nothing_in_range_pays_nothing(base) -> None:
    state = build(base, [(10, 10), (40, 40)], leader=(14.0, 10.0))
    paid, *_ = _paid(state, "good_region")
    np.testing.assert_allclose(paid[:2], [80.0, 0.0])
    paid, *_ = _paid(state, "sensing_zone")
    np.testing.assert_allclose(paid[:2], [0.0, 0.0])


def test_proximity_gradient(base) -> None:
    # Follower 0 has neighbours at 5 (middle of the good zone: 1), 4 (0.5) and 8 (outside: 0).
    state = build(base, [(10, 10), (15, 10), (10, 14), (2, 10)])
    paid, *_ = _paid(state, "proximity_gradient")
    # 1: d(0)=5 → 1, d(2)=sqrt(41)=6.40 → 0.30; 2: d(0)=4 → 0.5, d(1)=6.40 → 0.30; 3: 8, 13, 8.9 → 0.
    g = 1.0 - abs(math.sqrt(41.0) - 5.0) / 2.0
    np.testing.assert_allclose(paid[:4], 20.0 * np.array([1.5, 1 + g, 0.5 + g, 0.0]), rtol=1e-5)


def test_survival_and_stagnation(base) -> None:
    state = build(base, [(10, 10), (20, 10)], vel=[(0.0, 0.0), (2.0, 0.0)])
    paid, *_ = _paid(state, "survival")
    np.testing.assert_allclose(paid, [20, 20, 0, 0, 0, 0])
    paid, *_ = _paid(state, "stagnation")
    np.testing.assert_allclose(paid, [-5, 0, 0, 0, 0, 0])
    paid, *_ = _paid(state, "stagnation", stagnation_speed=3.0)
    np.testing.assert_allclose(paid, [-5, -5, 0, 0, 0, 0])


def test_swarm_formation_and_rebound(base) -> None:
    # A chain 0-1-2 (links of 5 < r_out), follower 3 with the leader, follower 4 alone.
    pos = [(10, 10), (15, 10), (20, 10), (40, 40), (10, 50)]
    state = build(base, pos, leader=(40.0, 45.0))
    paid, _, info = _paid(state, "swarm")
    np.testing.assert_allclose(paid, [240, 240, 240, 220, 0, 0], rtol=1e-6)
    paid, *_ = _paid(state, "swarm", rr_factor=0.5)
    np.testing.assert_allclose(paid[:5], [400, 400, 400, 300, 0], rtol=1e-6)
    assert float(info["metrics"]["fragmentation"]) == pytest.approx(3.0)


def test_disintegration_penalises_lost_contacts_only(base) -> None:
    state = build(base, [(10, 10), (20, 10), (40, 40)], sensed=[3, 0, 1])
    paid, *_ = _paid(state, "disintegration")
    # Now 0 and 1 sense one drone each, 2 none: losses 2, 0 (a gain), 1.
    np.testing.assert_allclose(paid[:3], [-1500.0, 0.0, -750.0])


def test_drone_collision_pushes_apart_and_stops(base) -> None:
    state = build(base, [(10, 10), (11.5, 10), (30, 30)], vel=[(5, 0), (-5, 0), (0, 0)])
    paid, new, info = _paid(state, "drone_collision")
    np.testing.assert_allclose(paid[:3], [-180, -180, 0])
    gap = float(jnp.linalg.norm(new.pos[0] - new.pos[1]))
    assert gap >= 2 * DEFAULTS.drone_radius - 1e-5
    np.testing.assert_array_equal(np.asarray(new.vel[:2]), 0.0)
    np.testing.assert_array_equal(np.asarray(new.contact), [1, 1, 0, 0, 0, 0])
    assert float(info["metrics"]["collisions"]) == 2.0
    # Resting in contact after the stop is no new collision.
    paid, *_ = _paid(new, "drone_collision")
    np.testing.assert_allclose(paid, 0.0)


def test_touching_the_leader_is_a_drone_collision(base) -> None:
    state = build(base, [(10, 10)], vel=[(5, 0)], leader=(11.3, 10.0))
    paid, new, _ = _paid(state, "drone_collision")
    assert paid[0] == -180.0
    assert float(jnp.linalg.norm(new.pos[0] - new.leader_pos)) >= 1.0 - 1e-5
    np.testing.assert_allclose(np.asarray(new.leader_pos), [11.3, 10.0])  # the leader is not moved


def test_obstacle_and_boundary_collisions(base) -> None:
    state = build(base, [(10, 10), (0.8, 30)], vel=[(5, 0), (-5, 0)], circles=[(12.8, 10.0, 2.0)])
    paid, new, _ = _paid(state, "obstacle_collision")
    np.testing.assert_allclose(paid[:2], [-100, 0])
    clear = float(arena.obstacle_distance(new.pos[:1], new.obstacles)[0])
    assert clear >= DEFAULTS.drone_radius - 1e-5
    paid, new, _ = _paid(state, "boundary")
    np.testing.assert_allclose(paid[:2], [0, -100])
    assert float(new.pos[1, 0]) == pytest.approx(DEFAULTS.drone_radius)


def test_obstacle_gradient_sums_near_rays(base) -> None:
    state = build(base, [(20, 20)], circles=[(25.0, 20.0, 2.0)])
    paid, *_ = _paid(state, "obstacle_gradient")
    obst, _ = reference_rays(state, ZERO)
    d = obst[0] * DEFAULTS.r_sense
    ratio = 1.5 * DEFAULTS.r_out
    want = 120.0 * np.sum(np.where(d < ratio, d / ratio - 1.0, 0.0))
    assert want < -100.0  # a few rays see the disc
    assert paid[0] == pytest.approx(want, rel=1e-4)
    # Walls count only when asked: a follower near a wall and no obstacle.
    wall = build(base, [(3, 30)])
    paid, *_ = _paid(wall, "obstacle_gradient")
    assert paid[0] == 0.0
    paid, *_ = _paid(wall, "obstacle_gradient", gradient_includes_walls=True)
    assert paid[0] < -100.0


def test_total_reward_is_scaled_sum_of_terms(base) -> None:
    state = build(base, [(10, 10), (14, 10), (10, 16)], vel=[(1, 0), (0, 0), (0, 0)])
    params = ENV.replace_params(DEFAULTS, leader_stationary=True, obstacle_speed=0.0)
    _, _, reward, *_, info = step(state, params)
    total = sum(np.asarray(v) for v in info["reward_terms"].values())
    np.testing.assert_allclose(np.asarray(reward), 0.01 * total, rtol=1e-6)
    assert np.all(np.asarray(reward)[3:] == 0.0)


# ----------------------------------------------------------------------------- dynamics
def test_action_scaling_and_speed_clamp(base) -> None:
    state = build(base, [(10, 10)])
    act = ZERO_ACT.at[0].set(jnp.array([0.5, -0.25]))
    _, new, *_ = step(state, ZERO, act)
    dv = np.array([0.5, -0.25]) * DEFAULTS.max_force * DEFAULTS.dt
    np.testing.assert_allclose(np.asarray(new.vel[0]), dv, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(new.pos[0]), np.array([10, 10]) + dv * DEFAULTS.dt)
    # Actions are clipped to [-1, 1] per axis.
    _, a, *_ = step(state, ZERO, ZERO_ACT.at[0].set(jnp.array([7.0, -3.0])))
    _, b, *_ = step(state, ZERO, ZERO_ACT.at[0].set(jnp.array([1.0, -1.0])))
    np.testing.assert_array_equal(np.asarray(a.vel), np.asarray(b.vel))
    # The speed saturates at max_speed, direction kept.
    fast = build(base, [(10, 10)], vel=[(4.9, 0.0)])
    obs, new, *_ = step(fast, ZERO, ZERO_ACT.at[0].set(jnp.array([1.0, 1.0])))
    v = np.asarray(new.vel[0])
    assert np.linalg.norm(v) == pytest.approx(DEFAULTS.max_speed, rel=1e-6)
    np.testing.assert_allclose(v / np.linalg.norm(v), np.array([5.9, 1.0]) / math.hypot(5.9, 1.0))
    np.testing.assert_allclose(np.asarray(obs[0, F.VEL]), v / DEFAULTS.max_speed, rtol=1e-6)


def test_leader_flies_to_waypoint_and_draws_a_new_one(base) -> None:
    moving = ENV.replace_params(ZERO, leader_stationary=False)
    state = build(base, [(10, 10)], leader=(30.0, 30.0)).replace(waypoint=jnp.array([40.0, 30.0]))
    _, new, *_ = step(state, moving)
    step_len = DEFAULTS.leader_speed * DEFAULTS.dt
    np.testing.assert_allclose(np.asarray(new.leader_pos), [30.0 + step_len, 30.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(new.leader_vel), [DEFAULTS.leader_speed, 0.0], rtol=1e-5)
    assert int(new.waypoints_reached) == 0 and int(new.waypoint_time) == 1
    # Within reach: reached, and a new waypoint inside the margins, clear of obstacles.
    near = state.replace(waypoint=jnp.array([31.0, 30.0]))
    _, new, *_, info = step(near, moving)
    assert int(new.waypoints_reached) == 1 and int(new.waypoint_time) == 0
    wp = np.asarray(new.waypoint)
    assert not np.allclose(wp, [31.0, 30.0])
    m = DEFAULTS.waypoint_margin
    assert np.all((wp >= m) & (wp <= SIZE - m))
    assert float(info["metrics"]["waypoints_reached"]) == 1.0
    # A stalled waypoint is replaced after waypoint_timeout steps.
    stalled = state.replace(waypoint_time=jnp.asarray(DEFAULTS.waypoint_timeout - 1, jnp.int32))
    _, new, *_ = step(stalled, moving)
    assert int(new.waypoint_time) == 0 and int(new.waypoints_reached) == 0
    # A stationary leader stays put.
    _, new, *_ = step(state, ZERO)
    np.testing.assert_array_equal(np.asarray(new.leader_pos), [30.0, 30.0])


def test_leader_steers_around_an_obstacle(base) -> None:
    moving = ENV.replace_params(ZERO, leader_stationary=False, waypoint_timeout=10**6)
    state = build(base, [(5, 5)], leader=(15.0, 30.0), circles=[(30.0, 30.0, 4.0)])
    state = state.replace(waypoint=jnp.array([45.0, 30.0]))
    closest = math.inf
    for t in range(300):
        _, state, *_ = step(state, moving, seed=t)
        closest = min(closest, float(jnp.linalg.norm(state.leader_pos - jnp.array([30.0, 30.0]))))
        if int(state.waypoints_reached):
            break
    assert int(state.waypoints_reached) == 1, "the leader never got past the obstacle"
    assert closest >= 4.0 + DEFAULTS.drone_radius - 1e-4


def test_moving_obstacles_drift_and_stay_inside(base) -> None:
    params = ENV.replace_params(ZERO, obstacle_speed=30.0)
    circles = [(20.0, 20.0, 3.0), (40.0, 35.0, 2.0), (15.0, 45.0, 4.0)]
    state = build(base, [(5, 5)], circles=circles, rects=[(30.0, 10.0, 36.0, 14.0)])
    state = state.replace(alive=jnp.zeros(N, bool))  # nobody to bump into
    start = np.asarray(state.obstacles.circles).copy()
    dirs = np.asarray(state.circle_dir).copy()
    flipped = np.zeros(3, bool)
    for t in range(60):
        _, state, *_ = step(state, params, seed=t)
        c = np.asarray(state.obstacles.circles)
        assert np.all(c[:, :2] >= c[:, 2:3] - 1e-4) and np.all(c[:, :2] <= SIZE - c[:, 2:3] + 1e-4)
        r = np.asarray(state.obstacles.rects)[0]
        assert r[0] >= -1e-4 and r[1] >= -1e-4 and r[2] <= SIZE + 1e-4 and r[3] <= SIZE + 1e-4
        np.testing.assert_allclose(r[2:] - r[:2], [6.0, 4.0], atol=1e-3)
        flipped |= np.any(np.sign(np.asarray(state.circle_dir)) != np.sign(dirs), axis=1)
    assert not np.allclose(np.asarray(state.obstacles.circles), start)
    np.testing.assert_array_equal(np.asarray(state.obstacles.circles)[:, 2], start[:, 2])
    assert flipped.all()  # 3 units a step for 60 steps: every circle met a wall


# ----------------------------------------------------------------------------- episode
def test_collision_ends_the_episode_when_enabled(base) -> None:
    state = build(base, [(10, 10), (11.5, 10), (30, 30)], vel=[(5, 0), (-5, 0), (0, 0)])
    _, _, _, terminated, truncated, info = step(state, ZERO)
    assert not np.asarray(terminated)[:3].any() and not bool(info["episode_done"])
    _, _, _, terminated, truncated, info = step(
        state, ENV.replace_params(ZERO, end_on_collision=True)
    )
    assert np.asarray(terminated).all() and not np.asarray(truncated).any()
    assert bool(info["episode_done"])


def test_disintegration_ends_the_episode_when_enabled(base) -> None:
    state = build(base, [(10, 10), (14, 10), (40, 40)])  # follower 2 has nobody within r_sense
    params = ENV.replace_params(ZERO, end_on_disintegration=True)
    _, _, _, terminated, *_ = step(state, params)
    assert np.asarray(terminated).all()
    together = build(base, [(10, 10), (14, 10), (18, 10)])
    _, _, _, terminated, *_ = step(together, params)
    assert not np.asarray(terminated)[:3].any()


def test_time_limit_truncates(base) -> None:
    state = build(base, [(10, 10), (14, 10)]).replace(time=jnp.asarray(99, jnp.int32))
    params = ENV.replace_params(STILL, end_on_collision=True, end_on_disintegration=True)
    _, _, _, terminated, truncated, info = step(state, params)
    assert np.asarray(truncated).all() and not np.asarray(terminated)[:2].any()
    assert bool(info["episode_done"])
    assert float(info["metrics"]["episode_length"]) == 100.0


def test_alive_mask_draws_swarm_sizes_and_masks_inactive_slots() -> None:
    # By default every slot plays; min_active_agents > 0 draws the swarm size per episode.
    assert int(RESET(jax.random.key(0), DEFAULTS)[1].alive.sum()) == N
    drawing = ENV.replace_params(DEFAULTS, min_active_agents=2)
    counts = []
    for seed in range(10):
        obs, state = RESET(jax.random.key(seed), drawing)
        alive = np.asarray(state.alive)
        counts.append(int(alive.sum()))
        np.testing.assert_array_equal(alive, np.arange(N) < counts[-1])
        assert np.all(np.asarray(obs)[~alive] == 0.0)
        assert np.all(np.abs(np.asarray(obs)[alive]).sum(1) > 0)
        _, _, reward, terminated, *_ = step(state, STILL, seed=seed)
        assert np.all(np.asarray(reward)[~alive] == 0.0) and np.all(np.asarray(terminated)[~alive])
        assert np.all(np.asarray(reward)[alive] != 0.0)
    assert min(counts) >= 2 and max(counts) <= N and len(set(counts)) >= 3
    fixed = ENV.replace_params(DEFAULTS, min_active_agents=3, max_active_agents=4)
    sizes = {int(RESET(jax.random.key(s), fixed)[1].alive.sum()) for s in range(8)}
    assert sizes == {3, 4}
    _, state = RESET(jax.random.key(0), ENV.replace_params(DEFAULTS, num_active_agents=5))
    assert int(state.alive.sum()) == 5


def test_metrics(base) -> None:
    # Two followers flying in parallel, the leader above them.
    state = build(base, [(10, 10), (14, 10)], vel=[(1, 0), (1, 0)], leader=(12.0, 13.0))
    _, new, *_, info = step(state, ZERO)
    m = {k: float(v) for k, v in info["metrics"].items()}
    for term in F.REWARD_TERMS:
        assert f"reward_{term}" in m
    pos = np.asarray(new.pos[:2])
    centroid = pos.mean(0)
    assert m["order"] == pytest.approx(1.0)
    assert m["cohesion"] == pytest.approx(2.0, rel=1e-5)
    assert m["leader_error"] == pytest.approx(np.linalg.norm(centroid - [12, 13]), rel=1e-5)
    assert m["min_separation"] == pytest.approx(np.linalg.norm(pos[0] - [12, 13]), rel=1e-5)
    assert m["fragmentation"] == pytest.approx(1.0)
    assert m["episode_length"] == 1.0 and m["collisions"] == 0.0
    assert m["active_agents"] == 2.0 and m["alive_agents"] == 2.0
    # Opposite headings: order 0; time averages over both steps.
    new = new.replace(
        vel=jnp.zeros((N, 2)).at[0].set(jnp.array([1.0, 0])).at[1].set(jnp.array([-1.0, 0]))
    )
    _, _, *_, info = step(new, ZERO)
    assert float(info["metrics"]["order"]) == pytest.approx(0.5)
    assert float(info["metrics"]["episode_length"]) == 2.0


def test_global_state_and_render(base) -> None:
    state = build(base, [(10, 10), (14, 10)], leader=(12.0, 13.0))
    gs = np.asarray(ENV.global_state(state, STILL))
    assert gs.shape == (N, 54 + 10 + 5 * N) and gs.dtype == np.float32
    assert np.all(gs[2:] == 0.0) and np.all(np.abs(gs[:2]).sum(1) > 0)
    scene = ENV.render_scene(state, STILL)
    assert scene.agent_pos.shape == (N + 1, 2) and scene.agent_load[-1] and scene.agent_alive[-1]
    frame = render_frame(scene, size=128)
    assert frame.dtype == np.uint8 and frame.shape == (128, 128, 3)


def test_extended_block(base) -> None:
    state = build(
        base, [(10, 10), (13, 10), (10, 16), (30, 30)], vel=[(0, 0), (1, 0), (0, 0), (0, 0)]
    )
    state = state.replace(leader_pos=jnp.array([10.0, 5.0]))
    obs = np.asarray(OBSERVE_EXT(state, STILL))
    assert obs.shape == (N, 87)
    assert bool(EXT.observation_space().contains(obs))
    np.testing.assert_allclose(obs[1, F.VEL], [1.0 / 5.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs[0, F.SWARM_INFO] * N, [0.0, 3.0, 3.0, 4.0], atol=1e-5)
    ext = obs[:, 54:]
    rs = DEFAULTS.r_sense
    np.testing.assert_allclose(ext[0, :3], [0.0, -5.0 / rs, 1.0], atol=1e-6)
    np.testing.assert_allclose(ext[0, 3:8], [3.0 / rs, 0.0, 1.0 / 5.0, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(ext[0, 8:13], [0.0, 6.0 / rs, 0.0, 0.0, 1.0], atol=1e-6)
    np.testing.assert_array_equal(ext[0, 13:], 0.0)  # only two followers within r_sense
    np.testing.assert_array_equal(ext[3], 0.0)  # nobody (leader included) near follower 3
    assert ext[1, 2] == 1.0 and ext[1, 7] == 1.0  # 1 sees the leader and its nearest is 0
    np.testing.assert_allclose(ext[1, 3:7], [-3.0 / rs, 0.0, -1.0 / 5.0, 0.0], atol=1e-6)


def test_check_params_rejects_inconsistent_settings() -> None:
    with pytest.raises(ValueError, match="'r_in'"):
        ENV.replace_params(r_in=8.0)
    with pytest.raises(ValueError, match="'num_active_agents' = 7"):
        ENV.replace_params(num_active_agents=7)
    with pytest.raises(ValueError, match="'min_active_agents' = 5"):
        ENV.replace_params(min_active_agents=5, max_active_agents=3)
    with pytest.raises(ValueError, match="num_circle_obstacles"):
        ENV.replace_params(num_circle_obstacles=4)
    with pytest.raises(ValueError, match="unknown key"):
        stigmax.make("flocking-v0", num_followers=3)


def test_a_policy_of_the_54_features_reads_them_as_a_prefix_of_the_extended_env():
    from stigmax.nets.core import Actor
    from stigmax.policies.learned import LearnedPolicy, observation_width_for

    assert ENV.observation_prefixes() == (54,)
    assert EXT.observation_prefixes() == (54, EXT.obs_dim) and EXT.obs_dim > 54
    assert observation_width_for(EXT, 54, "p") == 54
    assert observation_width_for(ENV, 54, "p") is None
    with pytest.raises(ValueError, match=r"p expects observations of 60 features, but flocking-v0"):
        observation_width_for(EXT, 60, "p")
    actor = Actor(hidden=8, recurrent=False, layer_norm=False, continuous_dim=2)
    obs = jax.random.uniform(jax.random.PRNGKey(0), (N, EXT.obs_dim), minval=-1.0, maxval=1.0)
    params = actor.init(
        jax.random.PRNGKey(1), actor.initialize_carry(N), obs[None, :, :54], jnp.zeros((1, N), bool)
    )
    on_prefix = LearnedPolicy(EXT, actor, params, obs_width=54)
    whole = LearnedPolicy(ENV, actor, params)
    a, _ = on_prefix.act(jax.random.PRNGKey(2), obs, on_prefix.init_carry(N))
    b, _ = whole.act(jax.random.PRNGKey(2), obs[:, :54], whole.init_carry(N))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The extended features are really cut: changing them changes nothing.
    c, _ = on_prefix.act(jax.random.PRNGKey(2), obs.at[:, 54:].set(0.0), on_prefix.init_carry(N))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
