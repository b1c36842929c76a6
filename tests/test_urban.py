"""urban-v0: block geometry, action modes, radio (shadowing, loss, latency, bytes), the graph
block, wheel-torque energy, reward terms, coarse options, mission completion and collisions."""

from __future__ import annotations

import inspect
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from fast_jit import fast_jit
from stigmax.core import navigation
from stigmax.core.navigation import cell_index
from stigmax.core.spaces import Box, Discrete
from stigmax.scenarios.urban.env import (
    NUM_MSG,
    UrbanEnv,
    coarse_command,
    local_features,
    option_block,
)

pytestmark = pytest.mark.xdist_group("urban")

N, M = 4, 2
# lane_cost 1: routes in these tests are plain shortest paths (test_lane_cost_keeps_routes_off_lanes
# covers the weighting).
SMALL = {
    "num_agents": N,
    "waypoints_per_robot": M,
    "num_pedestrians": 3,
    "num_vehicles": 2,
    "lane_cost": 1.0,
}
# Street positions: A, B either side of the centre building (18..24 m), C, D in the street above
# it. A-C, B-D (x = 15, 27) and C-D (y = 27) see each other; A-B, A-D and B-C are shadowed.
A, B, C, D = (15.0, 21.0), (27.0, 21.0), (15.0, 27.0), (27.0, 27.0)
LINKS = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [1, 0, 0, 1], [0, 1, 1, 0]], bool)
FAR = (39.75, 39.75)  # a free cell centre in the far corner, away from every test position
NO_REWARD = {"w_coverage": 0.0, "w_safety": 0.0, "w_energy": 0.0, "w_goal": 0.0}


class Compiled:
    """The small env and its jitted reset and step, shared by the whole module."""

    def __init__(self, **overrides):
        self.env: UrbanEnv = stigmax.make("urban-v0", **{**SMALL, **overrides})
        self.params = self.env.default_params
        # Traffic parked (see place) and still, so it never touches the test positions.
        self.still = self.env.replace_params(
            vehicle_speed=0.0, pedestrian_speed=0.0, pedestrian_turn_rate=0.0
        )
        self.reset = fast_jit(self.env.reset_env)
        self.step = fast_jit(self.env.step_env)
        self.L = self.env.local_dim

    def with_params(self, **changes):
        return self.env.replace_params(self.still, **changes)

    def place(self, pos, heading=None, speed=None, turn=None, waypoints=None, key=0):
        """A reset state with robots at ``pos``, traffic parked in the corners, nothing covered."""
        _, s = self.reset(jax.random.PRNGKey(key), self.params)
        pos = jnp.asarray(pos, jnp.float32)
        zeros = jnp.zeros((N,), jnp.float32)
        wp = jnp.broadcast_to(jnp.asarray(FAR, jnp.float32), (N, M, 2))
        if waypoints is not None:
            wp = jnp.asarray(waypoints, jnp.float32).reshape(N, M, 2)
        return s.replace(
            pos=pos,
            heading=zeros if heading is None else jnp.asarray(heading, jnp.float32),
            speed=zeros if speed is None else jnp.asarray(speed, jnp.float32),
            turn=zeros if turn is None else jnp.asarray(turn, jnp.float32),
            waypoints=wp,
            wp_cell=cell_index(self.env.nav, wp),
            veh_lane=jnp.zeros_like(s.veh_lane),  # y = 3 m
            veh_s=jnp.full_like(s.veh_s, 40.0),  # (40, 3)
            ped_ring=jnp.full_like(s.ped_ring, 6),  # the top-left building
            ped_u=jnp.zeros_like(s.ped_u),  # (5.25, 29.25)
            covered=jnp.zeros_like(s.covered),
        )

    def run(self, s, actions, params, steps=1, key=0):
        out = None
        for t in range(steps):
            out = self.step(jax.random.PRNGKey(100 * key + t), s, jnp.asarray(actions), params)
            s = out[1]
        return out


@pytest.fixture(scope="module")
def urban() -> Compiled:
    return Compiled()


def zeros_action():
    return jnp.zeros((N, 2), jnp.float32)


def ring_dist(p, rect):
    """Chebyshev distance from ``p`` to ``rect``: the sidewalk ring is a square at
    ``sidewalk_width / 2`` (its corners are ``√2`` times that away in Euclidean distance)."""
    dx = max(rect[0] - p[0], 0.0, p[0] - rect[2])
    dy = max(rect[1] - p[1], 0.0, p[1] - rect[3])
    return max(dx, dy)


# ------------------------------------------------------------------------------------ geometry
def test_block_geometry_and_reset_placement(urban):
    env = urban.env
    assert env.size == 42.0 and env.rects.shape == (9, 4)
    np.testing.assert_allclose(env.rects[:, 2:] - env.rects[:, :2], 6.0)
    np.testing.assert_allclose(env.rects[0], [6, 6, 12, 12])
    np.testing.assert_allclose(env.rects[8], [30, 30, 36, 36])
    np.testing.assert_allclose(env.lanes, [3, 15, 27, 39])
    free = env.nav.free.reshape(-1)
    half = env.config.sidewalk_width / 2
    for k in range(3):
        _, s = urban.reset(jax.random.PRNGKey(k), urban.params)
        cells = np.asarray(cell_index(env.nav, s.pos))
        assert free[cells].all() and len(set(cells.tolist())) == N  # distinct free start cells
        assert free[np.asarray(s.wp_cell)].all()
        np.testing.assert_array_equal(cell_index(env.nav, s.waypoints), s.wp_cell)
        assert (np.asarray(s.wp_cell) != cells[:, None]).all()
        ped = np.asarray(env.pedestrian_pos(s))
        for p, ring in zip(ped, np.asarray(s.ped_ring), strict=True):
            assert ring_dist(p, env.rects[ring]) == pytest.approx(half, abs=1e-4)
        veh = np.asarray(env.vehicle_pos(s))
        horizontal = np.asarray(s.veh_lane) < 4
        lane = np.where(horizontal, veh[:, 1], veh[:, 0])
        assert np.isin(lane, env.lanes).all()
        assert (veh >= 0).all() and (veh <= env.size).all()


def test_traffic_stays_on_sidewalks_and_lanes_while_moving(urban):
    env = urban.env
    _, s = urban.reset(jax.random.PRNGKey(4), urban.params)
    u0, vs0 = np.asarray(s.ped_u), np.asarray(s.veh_s)
    out = urban.run(s, zeros_action(), urban.params, steps=3)
    s = out[1]
    assert not np.allclose(np.asarray(s.ped_u), u0) and not np.allclose(np.asarray(s.veh_s), vs0)
    for p, ring in zip(np.asarray(env.pedestrian_pos(s)), np.asarray(s.ped_ring), strict=True):
        assert ring_dist(p, env.rects[ring]) == pytest.approx(0.75, abs=1e-4)
    veh = np.asarray(env.vehicle_pos(s))
    lane = np.where(np.asarray(s.veh_lane) < 4, veh[:, 1], veh[:, 0])
    assert np.isin(lane, env.lanes).all()


# ------------------------------------------------------------------------ spaces and shapes
def test_dims_layout_prefixes_and_action_spaces(urban):
    env = urban.env
    local = local_features(M, 8)
    assert env.local_dim == len(local) == 8 + 4 * (M + 4) + 8 + 4 + 1 + 2
    assert local[-2:] == ("suggested_speed", "suggested_turn")
    assert env.obs_dim == env.local_dim + NUM_MSG + 3 * N
    assert env.graph_layout == (env.local_dim, NUM_MSG, N)
    assert env.observation_prefixes() == (env.local_dim, env.obs_dim)
    assert env.observation_space().shape == (env.obs_dim,)
    space = env.action_space()
    assert isinstance(space, Box) and space.shape == (2,)
    coarse = stigmax.make("urban-v0", **SMALL, action_mode="coarse").action_space()
    assert isinstance(coarse, Discrete) and coarse.n == M + 5
    refine = stigmax.make("urban-v0", **SMALL, action_mode="refine").action_space()
    assert isinstance(refine, Box) and refine.shape == (2,)
    bare = stigmax.make("urban-v0", **SMALL, graph_obs=False)
    assert bare.obs_dim == bare.local_dim == env.local_dim and bare.graph_layout is None
    assert bare.observation_prefixes() == (bare.local_dim,)


@pytest.mark.parametrize("mode", ["command", "coarse", "refine"])
def test_reset_and_step_shapes_in_every_action_mode(mode):
    env = stigmax.make("urban-v0", **SMALL, action_mode=mode)
    params = env.default_params
    key = jax.random.PRNGKey(0)
    obs, state = jax.eval_shape(env.reset_env, key, params)
    assert obs.shape == (N, env.obs_dim) and obs.dtype == jnp.float32
    acts = env.action_space().sample(key, N)
    assert acts.shape == ((N,) if mode == "coarse" else (N, 2))
    out = jax.eval_shape(env.step_env, key, state, acts, params)
    obs2, state2, reward, terminated, truncated, info = out
    assert obs2.shape == (N, env.obs_dim) and reward.shape == (N,) and reward.dtype == jnp.float32
    assert terminated.shape == truncated.shape == (N,) and terminated.dtype == jnp.bool_
    assert jax.tree.structure(state2) == jax.tree.structure(state)
    assert {
        "mission_complete",
        "completion_time",
        "waypoints_reached",
        "collisions",
        "collisions_static",
        "coverage",
        "energy_per_robot",
        "comm_bytes_per_robot_s",
        "comm_recv_bytes_per_robot_s",
        "path_per_robot",
    } <= set(info["metrics"])


def test_without_graph_obs_the_obs_is_the_local_prefix(urban):
    bare = stigmax.make("urban-v0", **SMALL, graph_obs=False)
    key = jax.random.PRNGKey(3)
    obs, state = urban.reset(key, urban.params)
    obs_bare, state_bare = fast_jit(bare.reset_env)(key, bare.default_params)
    assert obs_bare.shape == (N, urban.L)
    np.testing.assert_array_equal(obs_bare, np.asarray(obs)[:, : urban.L])
    np.testing.assert_array_equal(state_bare.pos, state.pos)


# ---------------------------------------------------------------------------------- radio
def test_buildings_shadow_links_and_the_graph_block(urban):
    s = urban.place([A, B, C, D])
    params = urban.with_params()
    obs, s1, *_ = urban.run(s, zeros_action(), params)
    np.testing.assert_array_equal(s1.received, LINKS)
    obs, L = np.asarray(obs), urban.L
    msg = np.asarray(urban.env._message(s1))
    np.testing.assert_allclose(msg[:, :2] * 42.0, [A, B, C, D], atol=1e-5)
    np.testing.assert_array_equal(obs[:, L : L + NUM_MSG], msg)  # latency 0: the own message
    rec = obs[:, L + NUM_MSG : L + NUM_MSG + N]
    quality = obs[:, L + NUM_MSG + N : L + NUM_MSG + 2 * N]
    prox = obs[:, L + NUM_MSG + 2 * N :]
    np.testing.assert_array_equal(rec, LINKS.astype(np.float32))
    np.testing.assert_allclose(quality, 0.2 * LINKS, atol=1e-6)  # one delivery at rate 0.2
    pos = np.array([A, B, C, D])
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    np.testing.assert_allclose(prox, np.clip(1 - d / 20.0, 0, 1) * LINKS, atol=1e-5)
    assert prox[0, 2] == pytest.approx(0.7, abs=1e-5)
    for block in (rec, quality, prox):
        assert (np.diag(block) == 0).all()
    # A second delivery raises the quality: 0.8 * 0.2 + 0.2.
    obs2, *_ = urban.run(s1, zeros_action(), params, key=1)
    np.testing.assert_allclose(
        np.asarray(obs2)[:, L + NUM_MSG + N : L + NUM_MSG + 2 * N], 0.36 * LINKS, atol=1e-6
    )
    # Out of range (range 5 m < the 6 m between A and C): nothing.
    _, s_far, *_ = urban.run(s, zeros_action(), urban.with_params(comm_range=5.0))
    assert not np.asarray(s_far.received).any()


def test_bytes_sent_and_received_per_robot_and_second(urban):
    s = urban.place([A, B, C, D])
    params = urban.with_params(comm_rounds=3, message_bytes=32.0, extra_round_bytes=256.0)
    for steps in (1, 2):
        *_, info = urban.run(s, zeros_action(), params, steps=steps)
        met = info["metrics"]
        size = 32.0 + 2 * 256.0
        assert float(met["comm_bytes_per_robot_s"]) == pytest.approx(size / 0.25)
        assert float(met["comm_recv_bytes_per_robot_s"]) == pytest.approx(
            LINKS.sum() * size / N / 0.25
        )


def test_total_loss_and_silence(urban):
    s = urban.place([A, B, C, D])
    _, s1, *_, info = urban.run(s, zeros_action(), urban.with_params(packet_loss=1.0))
    assert not np.asarray(s1.received).any()
    assert float(info["metrics"]["comm_recv_bytes_per_robot_s"]) == 0.0
    assert float(info["metrics"]["comm_bytes_per_robot_s"]) == pytest.approx(32.0 / 0.25)
    obs, s1, *_, info = urban.run(s, zeros_action(), urban.with_params(comm_rounds=0))
    assert not np.asarray(s1.received).any()
    assert float(info["metrics"]["comm_bytes_per_robot_s"]) == 0.0
    assert float(info["metrics"]["comm_recv_bytes_per_robot_s"]) == 0.0
    assert not np.asarray(obs)[:, urban.L + NUM_MSG :].any()  # empty graph block


def test_one_step_latency_delivers_the_previous_message(urban):
    s = urban.place([A, B, C, D], heading=[math.pi / 2] * N, speed=[1.0] * N)
    params = urban.with_params(latency_ms=250.0)  # one step of 0.25 s
    forward = jnp.tile(jnp.array([[1.0 / 1.5, 0.0]]), (N, 1))
    _, s1, *_ = urban.run(s, forward, params, key=0)
    assert not np.asarray(s1.received).any()  # nothing is a step old yet
    obs, s2, *_ = urban.run(s1, forward, params, key=1)
    np.testing.assert_array_equal(s2.received, LINKS)
    prev, now = np.asarray(urban.env._message(s1)), np.asarray(urban.env._message(s2))
    assert not np.allclose(prev, now)
    np.testing.assert_array_equal(s2.inbox, prev)
    np.testing.assert_array_equal(np.asarray(obs)[:, urban.L : urban.L + NUM_MSG], prev)


# --------------------------------------------------------------------------------- energy
def test_wheel_torques_and_energy_from_inverse_dynamics(urban):
    # 0: at rest, no command. 1: straight at a constant 1 m/s. 2: 1 m/s while turning at 1 rad/s.
    # 3: full forward from rest (accelerates to 0.5 m/s in the step).
    up = math.pi / 2
    s = urban.place(
        [A, B, C, D], heading=[up] * N, speed=[0.0, 1.0, 1.0, 0.0], turn=[0.0, 0.0, 1.0, 0.0]
    )
    k = 1.0 / 1.5
    act = jnp.array([[0.0, 0.0], [k, 0.0], [k, k], [1.0, 0.0]], jnp.float32)
    params = urban.with_params(**{**NO_REWARD, "w_energy": 1.0})
    p = params
    r_w, b, c_v, c_w, k_cu, dt = 0.05, 0.4, 2.0, 0.5, 2.0, 0.25

    def expected(v0, v1, w0, w1):
        force = 10.0 * (v1 - v0) / dt + c_v * v1
        moment = 0.5 * (w1 - w0) / dt + c_w * w1
        tau_r = r_w / 2 * (force + 2 * moment / b)
        tau_l = r_w / 2 * (force - 2 * moment / b)
        rim_l, rim_r = v1 - w1 * b / 2, v1 + w1 * b / 2
        power = abs(tau_l * rim_l / r_w) + abs(tau_r * rim_r / r_w) + k_cu * (tau_l**2 + tau_r**2)
        return power * dt, -(abs(tau_l) + abs(tau_r)) / float(p.t_max), (tau_l, tau_r)

    cases = [(0, 0, 0, 0), (1, 1, 0, 0), (1, 1, 1, 1), (0, 0.5, 0, 0)]
    want = [expected(*c) for c in cases]
    # Straight at constant speed: each wheel needs r_w / 2 * c_v * v.
    assert want[1][2] == pytest.approx((r_w / 2 * c_v, r_w / 2 * c_v))
    # Turning left: the right wheel pushes more, the left one brakes (signs differ).
    assert want[2][2][1] > 0 > want[2][2][0]
    _, s1, reward, *_, info = urban.run(s, act, params)
    np.testing.assert_allclose(s1.speed, [0.0, 1.0, 1.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(s1.turn, [0.0, 0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(s1.energy, [w[0] for w in want], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(reward, [w[1] for w in want], rtol=1e-4, atol=1e-7)
    assert float(s1.energy[0]) == 0.0 and float(reward[0]) == 0.0
    assert float(s1.energy[1]) == pytest.approx(2.01 * dt, rel=1e-4)  # 2 W + copper 0.01 W
    assert float(info["metrics"]["energy_per_robot"]) == pytest.approx(
        float(np.mean(np.asarray(s1.energy))), rel=1e-6
    )
    # A second step at the same constant speed draws the same again: energy is Σ power·dt.
    _, s2, *_ = urban.run(s1, act, params, key=1)
    assert float(s2.energy[1]) == pytest.approx(2 * want[1][0], rel=1e-4)
    assert float(s2.energy[0]) == 0.0


# -------------------------------------------------------------------------------- rewards
def test_safety_term_is_the_gaussian_of_the_clearance(urban):
    # Robot 0 0.4 m from building 0's east face; B 3 m from two faces; C, D on crossings.
    pos = [(12.75, 9.0), B, C, D]
    s = urban.place(pos)
    params = urban.with_params(**{**NO_REWARD, "w_safety": 1.0})
    _, _, reward, *_ = urban.run(s, zeros_action(), params)
    gaps = np.array([0.4, 2.65, math.sqrt(18.0) - 0.35, math.sqrt(18.0) - 0.35])
    np.testing.assert_allclose(reward, -np.exp(-(gaps**2) / (2 * 0.5**2)), rtol=1e-4, atol=1e-7)
    assert float(reward[0]) == pytest.approx(-math.exp(-0.32), rel=1e-4)
    # A wider sigma gives a larger penalty at the same gap.
    wide = urban.env.replace_params(params, safety_sigma=1.0)
    _, _, reward2, *_ = urban.run(s, zeros_action(), wide)
    assert float(reward2[0]) == pytest.approx(-math.exp(-0.08), rel=1e-4)


def test_coverage_term_counts_new_cells_over_the_swarm(urban):
    s = urban.place([A, B, C, D])
    params = urban.with_params(**{**NO_REWARD, "w_coverage": 1.0})
    _, s1, reward, *_, info = urban.run(s, zeros_action(), params)
    np.testing.assert_allclose(reward, 4 / N)  # four new cells, one per robot
    assert int(np.asarray(s1.covered).sum()) == 4
    free = float(urban.env.cov_free.sum())
    assert float(info["metrics"]["coverage"]) == pytest.approx(4 / free)
    _, _, reward2, *_ = urban.run(s1, zeros_action(), params, key=1)
    np.testing.assert_allclose(reward2, 0.0)  # nothing new while standing still
    # Two robots in one cell count once.
    s_same = urban.place([A, (15.5, 21.5), C, D])
    _, _, reward3, *_ = urban.run(s_same, zeros_action(), params)
    np.testing.assert_allclose(reward3, 3 / N)


def test_goal_term_pays_reach_reward_and_progress_along_the_geodesic(urban):
    wps = [[A, FAR], [FAR, FAR], [FAR, FAR], [FAR, FAR]]
    s = urban.place([A, B, C, D], waypoints=wps)
    params = urban.with_params(**{**NO_REWARD, "w_goal": 1.0})
    _, s1, reward, *_, info = urban.run(s, zeros_action(), params)
    np.testing.assert_allclose(reward, [5.0, 0.0, 0.0, 0.0], atol=1e-5)
    assert np.asarray(s1.reached).tolist() == [[True, False]] + [[False, False]] * 3
    assert float(info["metrics"]["waypoints_reached"]) == pytest.approx(1 / (N * M))
    # Already reached: no second payment.
    _, _, reward2, *_ = urban.run(s1, zeros_action(), params, key=1)
    assert float(reward2[0]) == pytest.approx(0.0, abs=1e-5)
    # Progress: robot 0 drives up the street towards its waypoints, robot 1 away from them.
    up, down = math.pi / 2, -math.pi / 2
    goal0, goal1 = (15.0, 30.0), (27.0, 30.0)
    wps = [[goal0, goal0], [goal1, goal1], [FAR, FAR], [FAR, FAR]]
    # (Both stay inside their navigation cell: the length is exact only to within a cell.)
    s = urban.place([(15.0, 10.0), (27.0, 12.7), C, D], heading=[up, down, up, up], waypoints=wps)
    act = jnp.array([[1.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]], jnp.float32)
    _, _, reward, *_ = urban.run(s, act, params)
    # 0.125 m in the step over v_max * dt = 0.375 m: about 1/3, either sign.
    assert 0.15 < float(reward[0]) < 0.5
    assert -0.5 < float(reward[1]) < -0.15
    np.testing.assert_allclose(reward[2:], 0.0, atol=1e-6)


# ----------------------------------------------------------------------- coarse options
def options_with(feats):
    opts = np.zeros((M + 4, 4), np.float32)
    for k, f in feats.items():
        opts[k] = f
    return jnp.asarray(opts)


def test_coarse_command_from_option_features():
    hold = M + 4
    ahead = options_with({0: (0.0, 1.0, 1.0, 0.5)})
    np.testing.assert_allclose(coarse_command(ahead, jnp.int32(0)), [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(coarse_command(ahead, jnp.int32(hold)), [0.0, 0.0])
    behind = options_with({0: (1e-3, -1.0, 1.0, 0.5)})
    v, w = np.asarray(coarse_command(behind, jnp.int32(0)))
    assert v == 0.0 and w == pytest.approx(1.0)
    right = options_with({1: (-1.0, 0.0, 1.0, 0.5)})
    np.testing.assert_allclose(coarse_command(right, jnp.int32(1)), [0.0, -1.0], atol=1e-6)
    # 30° off: turn at 2/3 rate, drive at cos 30°; 1 m away: half speed.
    s30, c30 = math.sin(math.pi / 6), math.cos(math.pi / 6)
    oblique = options_with({2: (s30, c30, 0.2, 0.1)})
    np.testing.assert_allclose(coarse_command(oblique, jnp.int32(2)), [c30 * 0.5, 2 / 3], atol=1e-5)
    # An option with no target (all zeros) stops.
    np.testing.assert_allclose(coarse_command(ahead, jnp.int32(1)), [0.0, 0.0])
    # Batched, and option_block reads the features at their place in the local block.
    local = np.zeros((3, local_features(M, 8).__len__()), np.float32)
    local[:, 8 : 8 + 4 * (M + 4)] = np.asarray(oblique).reshape(-1)
    block = option_block(jnp.asarray(local), M)
    assert block.shape == (3, M + 4, 4)
    np.testing.assert_array_equal(block[1], oblique)
    cmd = coarse_command(block, jnp.array([2, hold, 0]))
    np.testing.assert_allclose(cmd, [[c30 * 0.5, 2 / 3], [0, 0], [0, 0]], atol=1e-5)


def test_option_features_of_a_waypoint_ahead_and_behind(urban):
    # On a cell centre in the x = 15.75 column, the waypoint 21 m up the same street.
    goal = (15.75, 30.75)
    wps = [[goal, goal], [goal, goal], [FAR, FAR], [FAR, FAR]]
    s = urban.place(
        [(15.75, 9.75), (15.75, 14.25), C, D],
        heading=[math.pi / 2, -math.pi / 2, 0.0, 0.0],
        waypoints=wps,
    )
    features = fast_jit(urban.env.option_features)
    opt = np.asarray(features(s))
    assert opt.shape == (N, M + 4, 4)
    np.testing.assert_allclose(opt[0, 0], [0.0, 1.0, 1.0, 21.0 / 42.0], atol=1e-5)
    np.testing.assert_allclose(opt[0, 1], opt[0, 0])  # both waypoints are the same point
    np.testing.assert_allclose(coarse_command(jnp.asarray(opt[0]), jnp.int32(0)), [1, 0], atol=1e-5)
    assert opt[1, 0, 1] == pytest.approx(-1.0, abs=1e-5)  # behind
    v, w = np.asarray(coarse_command(jnp.asarray(opt[1]), jnp.int32(0)))
    assert v == 0.0 and abs(w) == pytest.approx(1.0)
    # Every waypoint reached: the waypoint options are empty, the regions stay.
    done = features(s.replace(reached=jnp.ones((N, M), bool)))
    assert not np.asarray(done)[:, :M].any() and np.asarray(done)[:, M:, 3].all()


def test_coarse_and_refine_modes_follow_the_observed_options(urban):
    obs, s = urban.reset(jax.random.PRNGKey(7), urban.params)
    local = np.asarray(obs)[:, : urban.L]
    block = option_block(jnp.asarray(local), M)
    coarse = stigmax.make("urban-v0", **SMALL, action_mode="coarse")
    command = fast_jit(coarse.command)
    for k in range(M + 5):
        acts = jnp.full((N,), k, jnp.int32)
        want = coarse_command(block, acts)
        np.testing.assert_allclose(command(s, acts, urban.params), want, atol=1e-6)
    np.testing.assert_array_equal(command(s, jnp.full((N,), M + 4), urban.params), 0.0)
    refine = stigmax.make("urban-v0", **SMALL, action_mode="refine")
    command = fast_jit(refine.command)
    suggested = local[:, -2:]
    assert np.abs(suggested).sum() > 0
    np.testing.assert_allclose(command(s, zeros_action(), urban.params), suggested, atol=1e-6)
    delta = jnp.array([[1.0, 0.0], [0.0, -1.0], [-1.0, 1.0], [0.4, 0.4]], jnp.float32)
    want = np.clip(suggested + 0.5 * np.asarray(delta), -1, 1)
    np.testing.assert_allclose(command(s, delta, urban.params), want, atol=1e-6)
    assert coarse.num_options == M + 5


# ------------------------------------------------------------------------- mission, contact
def test_mission_completes_when_every_robot_is_on_its_waypoints(urban):
    pos = [A, B, C, D]
    wps = [[p, p] for p in pos]
    s = urban.place(pos, waypoints=wps).replace(time=jnp.int32(7))
    _, s1, _, terminated, truncated, info = urban.run(s, zeros_action(), urban.still)
    assert np.asarray(terminated).all() and not np.asarray(truncated).any()
    met = info["metrics"]
    assert float(met["mission_complete"]) == 1.0 and float(met["waypoints_reached"]) == 1.0
    assert float(met["completion_time"]) == pytest.approx(8 * 0.25)
    # The completion time stays that of the completion.
    *_, info2 = urban.run(s1, zeros_action(), urban.still, key=1)
    assert float(info2["metrics"]["completion_time"]) == pytest.approx(2.0)
    # One robot off its waypoints: not complete; the time limit's clock runs instead.
    wps[3] = [FAR, FAR]
    s = urban.place(pos, waypoints=wps).replace(time=jnp.int32(7))
    _, _, _, terminated, _, info = urban.run(s, zeros_action(), urban.still)
    assert not np.asarray(terminated).any()
    assert float(info["metrics"]["mission_complete"]) == 0.0
    assert float(info["metrics"]["waypoints_reached"]) == pytest.approx(6 / 8)
    assert float(info["metrics"]["completion_time"]) == pytest.approx(2.0)


def test_a_push_into_a_building_is_one_collision_not_one_per_step(urban):
    # 0 drives east into the centre building (18..24), 1 east into building 0 (6..12); 2 and 3
    # drive into each other; all keep pushing for six steps.
    pos = [(17.5, 21.0), (5.5, 9.0), (14.5, 27.0), (15.5, 27.0)]
    s = urban.place(pos, heading=[0.0, 0.0, 0.0, math.pi])
    act = jnp.tile(jnp.array([[1.0, 0.0]]), (N, 1))
    params = urban.still
    counts = []
    for t in range(6):
        _, s, *_, info = urban.run(s, act, params, key=t)
        met = info["metrics"]
        counts.append((float(met["collisions_static"]), float(met["collisions_robot"])))
    assert counts[-1] == (2.0, 1.0), counts
    assert float(met["collisions"]) == 3.0
    assert float(met["collisions_vehicle"]) == float(met["collisions_pedestrian"]) == 0.0
    # Held against the walls, never inside them.
    assert float(s.pos[0, 0]) == pytest.approx(18.0 - 0.35, abs=1e-3)
    assert float(s.pos[1, 0]) == pytest.approx(6.0 - 0.35, abs=1e-3)
    assert np.asarray(s.contact)[:2, 0].all()
    # Backing off (0.65 m) and driving in again is a new collision; the others, stopped but
    # still touching, start none.
    s = s.replace(pos=s.pos.at[0].set(jnp.array([17.0, 21.0])), speed=jnp.zeros((N,)))
    again = jnp.zeros((N, 2)).at[0].set(jnp.array([1.0, 0.0]))
    static = []
    for t in range(3):
        _, s, *_, info = urban.run(s, again, params, key=10 + t)
        static.append(float(info["metrics"]["collisions_static"]))
    assert static == [2.0, 2.0, 3.0]
    assert float(info["metrics"]["collisions_robot"]) == 1.0


# ------------------------------------------------------------------------------ bad config
def test_bad_settings_name_the_field():
    with pytest.raises(ValueError, match=r"'latency_ms'.*max_latency_steps"):
        stigmax.make("urban-v0", **SMALL, latency_ms=600.0)  # 2.4 steps of 0.25 s > 2
    env = stigmax.make("urban-v0", **SMALL, latency_ms=500.0)  # exactly 2 steps
    with pytest.raises(ValueError, match="'latency_ms'"):
        env.replace_params(dt=0.1)  # now 5 steps
    assert stigmax.make("urban-v0", **SMALL, max_latency_steps=5, latency_ms=1000.0)
    with pytest.raises(ValueError, match="'num_agents'"):
        stigmax.make("urban-v0", num_agents=300)
    with pytest.raises(ValueError, match="'num_agents'"):
        stigmax.make("urban-v0", blocks=1, num_agents=200, num_pedestrians=0, num_vehicles=0)
    with pytest.raises(ValueError, match="'num_agents'"):
        stigmax.make("urban-v0", blocks=1, num_agents=129, waypoints_per_robot=1)
    with pytest.raises(ValueError, match="'action_mode'"):
        stigmax.make("urban-v0", action_mode="steer")
    with pytest.raises(ValueError, match="'packet_loss'"):
        stigmax.make("urban-v0", packet_loss=1.5)
    with pytest.raises(ValueError, match="'v_min'"):
        stigmax.make("urban-v0", v_min=0.5)


def test_lane_cost_keeps_routes_off_lanes():
    """With lane_cost > 1 a route along a street keeps to the sidewalk; crossing costs extra."""
    weighted = stigmax.make("urban-v0", **{**SMALL, "lane_cost": 4.0})
    plain = stigmax.make("urban-v0", **SMALL)
    nav_w, nav_p = weighted.nav, plain.nav
    # From the middle of the x = 15 lane to 21 m up the same lane: the plain route follows the
    # lane (21 m), the weighted one steps onto the sidewalk first, so it starts sideways.
    start, goal = jnp.array([[15.75, 9.75]]), jnp.array([[15.75, 30.75]])
    cells = navigation.cell_index(nav_w, goal)
    lw, dw = navigation.geodesic(nav_w, jnp.asarray(nav_w.dist), start, goal, cells)
    lp, dp = navigation.geodesic(nav_p, jnp.asarray(nav_p.dist), start, goal, cells)
    assert float(lp[0]) == pytest.approx(21.0, abs=0.1)
    assert abs(float(dp[0, 0])) < 1e-5 and float(dp[0, 1]) == pytest.approx(1.0)
    assert abs(float(dw[0, 0])) > 0.5  # leaves the lane
    assert 21.0 < float(lw[0]) < 4 * 21.0


def test_the_class_docstring_example_runs() -> None:
    """The spec's runnable example (the last part of UrbanEnv's docstring) runs as written."""
    code = inspect.getdoc(UrbanEnv).split("```python\n")[1].split("```")[0]
    exec(code, {})
