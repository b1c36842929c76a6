"""Behaviour of search-track-v0: map decay, sensing and merging against a per-cell numpy reference,
communication range, loss and latency, eq. 1, relay chains, the SPF against a per-cell reference and its
three modes, target motion, moves, episode end, the observation and global-state layouts, jit + vmap.

Situations are built by editing a reset state. One jitted reset and one jitted step per env (params
traced, light XLA optimisation: compiles dominate on CPU) serve every test; the step is the raw
``_masked_step`` (no auto-reset), so what it returns belongs to the state built.
"""

from __future__ import annotations

import inspect
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from fast_jit import FAST
from stigmax.core import comms
from stigmax.policies.learned import observation_width_for
from stigmax.render.frames import render_frame
from stigmax.scenarios.search_track import env as S

N, G, T = 3, 10, 2
BASE = (G // 2, G // 2)
SMALL = {"num_agents": N, "grid_size": G, "num_targets": T, "max_latency": 2, "max_steps": 50}
ENV = stigmax.make("search-track-v0", **SMALL)
OBS_ENV = stigmax.make("search-track-v0", **SMALL, spf_mode="obs")
NONE_ENV = stigmax.make("search-track-v0", **SMALL, spf_mode="none")

RESET = jax.jit(ENV.reset, compiler_options=FAST)
STEP = jax.jit(ENV._masked_step, compiler_options=FAST)
OBS_STEP = jax.jit(OBS_ENV._masked_step, compiler_options=FAST)
NONE_RESET = jax.jit(NONE_ENV.reset, compiler_options=FAST)
SPF = jax.jit(lambda m, p: S.spf_field(m, p, ENV.config.spf_kernel_radius), compiler_options=FAST)

# A still world: targets do not move, so a step observes exactly what was built.
STILL = ENV.replace_params(target_move_prob=0.0)
STAY = jnp.zeros((N,), jnp.int32)
NEVER_ALIVE = jnp.iinfo(jnp.int32).max


@pytest.fixture(scope="module")
def base_state() -> S.SearchTrackState:
    return RESET(jax.random.key(0), STILL)[1]


def build(
    base: S.SearchTrackState,
    pos: list[tuple[int, int]],
    targets: list[tuple[int, int]],
    *,
    alive: list[bool] | None = None,
    maps: np.ndarray | None = None,
    stamps: np.ndarray | None = None,
    time: int = 0,
    fresh_lines: bool = False,
) -> S.SearchTrackState:
    """A state with the given drone and target cells, maps and stamps (default: empty)."""
    a = np.ones(N, bool) if alive is None else np.asarray(alive, bool)
    m = np.zeros((N + 1, 4, G, G), np.float32) if maps is None else maps.astype(np.float32)
    st = np.full((N + 1, T), S.NEVER, np.int32) if stamps is None else stamps.astype(np.int32)
    state = base.replace(
        time=jnp.asarray(time, jnp.int32),
        pos=jnp.asarray(pos, jnp.int32),
        targets=jnp.asarray(targets, jnp.int32),
        alive=jnp.asarray(a),
        active=jnp.asarray(a),
        fail_time=jnp.full((N,), NEVER_ALIVE, jnp.int32),
        maps=jnp.asarray(m),
        stamps=jnp.asarray(st),
        spf=jnp.zeros((N, G, G), jnp.float32),
        visited=jnp.zeros((G, G), bool),
    )
    # Episode counters start from zero, so metrics count only what the test's steps did.
    state = state.replace(**S.episode_counters(N))
    if fresh_lines:
        state = state.replace(
            line_maps=comms.delay_init(N + 1, (4, G, G), ENV.config.max_latency),
            line_stamps=comms.delay_init(N + 1, (T,), ENV.config.max_latency, jnp.int32),
        )
    return state


def step(state, params=STILL, actions=STAY, seed=1, fn=STEP):
    return fn(jax.random.key(seed), state, actions, params)


# ----------------------------------------------------------------------------- numpy references
def ref_links(pos, alive, radius) -> np.ndarray:
    """``(N + 1, N + 1)`` links among the drones and the base, pair by pair."""
    nodes = [tuple(p) for p in pos] + [BASE]
    ok = [*alive, True]
    adj = np.zeros((N + 1, N + 1), bool)
    for i in range(N + 1):
        for j in range(N + 1):
            d2 = (nodes[i][0] - nodes[j][0]) ** 2 + (nodes[i][1] - nodes[j][1]) ** 2
            adj[i, j] = i != j and ok[i] and ok[j] and d2 <= radius**2
    return adj


def ref_knowledge(maps, stamps, pos, alive, targets, time, p, received):
    """Decay, sensing and one max-merge round, one cell and one node at a time (latency 0)."""
    gamma = math.exp(-1.0 / p.map_decay_tau)
    m = maps.astype(np.float64) * gamma
    st = stamps.astype(np.int64).copy()
    for i in range(N):
        if not alive[i]:
            continue
        px, py = pos[i]
        for y in range(G):
            for x in range(G):
                d2 = (x - px) ** 2 + (y - py) ** 2
                if d2 <= p.target_sensor_radius**2:
                    m[i, S.SEARCHED_TARGETS, y, x] = 1.0
                if d2 <= p.ally_sensor_radius**2:
                    m[i, S.SEARCHED_ALLIES, y, x] = 1.0
        for k, (tx, ty) in enumerate(targets):
            if (tx - px) ** 2 + (ty - py) ** 2 <= p.target_sensor_radius**2:
                m[i, S.TARGETS, ty, tx] = 1.0
                st[i, k] = max(st[i, k], time * 256 + 255)
        for j in range(N):
            qx, qy = pos[j]
            if j != i and alive[j] and (qx - px) ** 2 + (qy - py) ** 2 <= p.ally_sensor_radius**2:
                m[i, S.ALLIES, qy, qx] = 1.0
    out, out_st = m.copy(), st.copy()
    for i in range(N + 1):
        for j in range(N + 1):
            if received[i, j]:
                out[i] = np.maximum(out[i], m[j])
                for k in range(T):
                    hops = 255 - st[j, k] % 256
                    out_st[i, k] = max(out_st[i, k], st[j, k] - 1 if hops < 255 else st[j, k])
    for i in range(N):
        out[i, S.ALLIES, pos[i][1], pos[i][0]] = 0.0
    return out, out_st


def ref_spf(maps: np.ndarray, p) -> np.ndarray:
    """Φ of each drone's maps, summing the kernels over every cell pair."""
    out = np.zeros((maps.shape[0], G, G))
    big_d, r_c = p.spf_overlap_radius, p.comm_radius
    mid, half = (big_d + r_c) / 2, (r_c - big_d) / 2
    for i in range(maps.shape[0]):
        for y in range(G):
            for x in range(G):
                phi = p.spf_searched_weight * maps[i, S.SEARCHED_TARGETS, y, x]
                for yy in range(G):
                    for xx in range(G):
                        d = math.hypot(xx - x, yy - y)
                        k_t = p.spf_target_weight * max(0.0, 1.0 - d / p.spf_target_radius)
                        if d < big_d:
                            k_a = p.spf_overlap_weight * (1.0 - d / big_d)
                        elif d <= r_c:
                            k_a = -p.spf_link_weight * max(0.0, 1.0 - abs(d - mid) / half)
                        else:
                            k_a = 0.0
                        phi += -k_t * maps[i, S.TARGETS, yy, xx] + k_a * maps[i, S.ALLIES, yy, xx]
                out[i, y, x] = math.tanh(phi)
    return out


def random_knowledge(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    maps = rng.uniform(0, 1, (N + 1, 4, G, G)) * (rng.uniform(0, 1, (N + 1, 4, G, G)) < 0.3)
    times = rng.integers(-1, 5, (N + 1, T))
    hops = rng.integers(0, 4, (N + 1, T))
    stamps = np.where(times >= 0, times * 256 + 255 - hops, S.NEVER)
    return maps.astype(np.float32), stamps.astype(np.int32)


# ----------------------------------------------------------------------------- registry, spaces
def test_registered_spaces_and_layouts() -> None:
    assert "search-track-v0" in stigmax.list_envs()
    default = stigmax.make("search-track-v0")
    assert default.config.grid_size == 32 and default.config.num_targets == 3
    p = default.default_params
    assert (p.target_sensor_radius, p.ally_sensor_radius, p.comm_radius) == (3.0, 5.0, 10.0)
    assert (p.message_loss, p.latency, p.reward_tau) == (0.0, 0, 50.0)
    assert default.obs_shape_chw == (6, 32, 32)
    for env, chans in ((ENV, 6), (OBS_ENV, 6), (NONE_ENV, 5)):
        assert env.obs_shape_chw == (chans, G, G)
        assert env.observation_space().shape == (chans * G * G,)
        assert env.channels == S.CHANNELS[:chans]
        assert env.state_shape_chw == (chans + 7, G, G)
    assert ENV.action_space().n == 5
    assert stigmax.make("search-track-v0", diagonal_moves=True).action_space().n == 9


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"spf_mode": "both"}, "spf_mode"),
        ({"grid_size": 2}, "grid_size"),
        ({"message_loss": 1.5}, "message_loss"),
        ({"latency": 1}, "max_latency"),
        ({"comm_radius": 12.0}, "spf_kernel_radius"),
        ({"target_min_distance": 30.0, "grid_size": 16}, "target_min_distance"),
        ({"num_active_agents": 9, "num_agents": 4}, "num_active_agents"),
        ({"comm_radus": 3.0}, "comm_radius"),
    ],
)
def test_bad_values_raise_clear_errors(overrides, match) -> None:
    with pytest.raises(ValueError, match=match):
        stigmax.make("search-track-v0", **overrides)


def test_long_comm_radius_is_fine_without_spf() -> None:
    env = stigmax.make("search-track-v0", spf_mode="none", comm_radius=20.0)
    assert env.default_params.comm_radius == 20.0


# ----------------------------------------------------------------------------- maps
@pytest.mark.parametrize("loss", [0.0, 0.5, 1.0])
def test_decay_sensing_and_merge_match_the_reference(base_state, loss) -> None:
    """Random maps and stamps, one dead drone; merging follows exactly the messages that arrived."""
    maps, stamps = random_knowledge(3)
    pos = [(1, 1), (4, 6), (8, 2)]
    alive = [True, True, False]
    targets = [(2, 3), (7, 7)]
    state = build(base_state, pos, targets, alive=alive, maps=maps, stamps=stamps, time=4)
    params = ENV.replace_params(STILL, message_loss=loss, comm_radius=6.0)
    key = jax.random.key(7)
    out = STEP(key, state, STAY, params)
    new = out[1]
    adj = ref_links(pos, alive, 6.0)
    received = np.asarray(comms.drop_messages(jax.random.split(key, 3)[2], jnp.asarray(adj), loss))
    if loss == 0.0:
        np.testing.assert_array_equal(received, adj)
    elif loss == 1.0:
        assert not received.any()
    else:
        assert received.any() and (adj & ~received).any()  # some links carried, some dropped
    want_maps, want_stamps = ref_knowledge(maps, stamps, pos, alive, targets, 5, params, received)
    np.testing.assert_allclose(np.asarray(new.maps), want_maps, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(new.stamps), want_stamps)
    assert float(out[5]["metrics"]["messages"]) == received.sum()
    assert float(out[5]["metrics"]["bytes"]) == received.sum() * ENV.message_size_bytes


def test_merge_only_within_the_comm_radius(base_state) -> None:
    # Drone 0 at distance 3 from the base, drone 1 at distance 3 from drone 0 and 6 from the base,
    # drone 2 at distance 3.16 from the base: with radius 3, links 0-base and 0-1 only.
    pos = [(5, 8), (2, 8), (8, 6)]
    maps = np.zeros((N + 1, 4, G, G), np.float32)
    for node in range(N + 1):
        maps[node, S.TARGETS, 0, node] = 0.5  # a mark unique to each node
    state = build(base_state, pos, [(9, 0), (9, 0)], maps=maps)
    params = ENV.replace_params(STILL, comm_radius=3.0)
    new = step(state, params)[1]
    got = np.asarray(new.maps)[:, S.TARGETS, 0, : N + 1] > 0.4  # [receiver, whose mark]
    want = np.eye(N + 1, dtype=bool)
    want[0, [1, 3]] = want[1, 0] = want[3, 0] = True  # 0 <-> 1 and 0 <-> base
    np.testing.assert_array_equal(got, want)


def test_decay_is_exponential_and_merging_keeps_the_freshest(base_state) -> None:
    maps = np.zeros((N + 1, 4, G, G), np.float32)
    maps[0, S.SEARCHED_ALLIES, 9, 9] = 1.0
    maps[1, S.SEARCHED_ALLIES, 9, 9] = 0.3
    state = build(base_state, [(0, 0), (1, 0), (0, 1)], [(9, 0), (9, 0)], maps=maps)
    params = ENV.replace_params(STILL, map_decay_tau=10.0)
    new = state
    for t in range(1, 4):
        new = step(new, params, seed=t)[1]
        cell = np.asarray(new.maps)[:, S.SEARCHED_ALLIES, 9, 9]
        np.testing.assert_allclose(cell, math.exp(-t / 10.0), rtol=1e-5)  # everyone has the max


def test_latency_delays_messages_and_ages_them(base_state) -> None:
    maps = np.zeros((N + 1, 4, G, G), np.float32)
    maps[2, S.TARGETS, 0, 9] = 1.0
    state = build(
        base_state, [(5, 5), (5, 6), (6, 5)], [(9, 9), (9, 9)], maps=maps, fresh_lines=True
    )
    params = ENV.replace_params(STILL, latency=1)
    gamma = math.exp(-1.0 / params.map_decay_tau)
    out1 = step(state, params, seed=1)
    m1 = np.asarray(out1[1].maps)[:, S.TARGETS, 0, 9]
    np.testing.assert_allclose(m1, [0.0, 0.0, gamma, 0.0], rtol=1e-6)  # nothing arrived yet
    assert float(out1[5]["metrics"]["messages"]) == 0.0
    out2 = step(out1[1], params, seed=2)
    m2 = np.asarray(out2[1].maps)[:, S.TARGETS, 0, 9]
    # Sent after one decay, aged one more step on arrival: the same value as the sender's now.
    np.testing.assert_allclose(m2, [gamma**2] * 4, rtol=1e-5)
    assert float(out2[5]["metrics"]["messages"]) == 12.0  # all four nodes in range of each other


def test_sensing_radii(base_state) -> None:
    pos = [(3, 3), (6, 7), (3, 9)]  # ally 1 at distance 5 from drone 0, ally 2 at 6
    targets = [(6, 3), (6, 4)]  # at 3 and 3.16 from drone 0
    state = build(base_state, pos, targets)
    new = step(state, ENV.replace_params(STILL, message_loss=1.0))[1]
    m = np.asarray(new.maps)[0]
    ys, xs = np.mgrid[0:G, 0:G]
    d2 = (xs - 3) ** 2 + (ys - 3) ** 2
    np.testing.assert_array_equal(m[S.SEARCHED_TARGETS] == 1.0, d2 <= 9)
    np.testing.assert_array_equal(m[S.SEARCHED_ALLIES] == 1.0, d2 <= 25)
    assert m[S.TARGETS, 3, 6] == 1.0 and m[S.TARGETS, 4, 6] == 0.0
    assert m[S.ALLIES, 7, 6] == 1.0 and m[S.ALLIES, 9, 3] == 0.0
    times = np.asarray(S.stamp_time(new.stamps))
    np.testing.assert_array_equal(times[0], [1, -1])
    np.testing.assert_array_equal(np.asarray(S.stamp_hops(new.stamps))[0, 0], 0)
    assert np.all(np.asarray(new.maps)[N] == 0.0)  # the base has no sensors and heard nothing


# ----------------------------------------------------------------------------- reward, relays
def test_reward_is_eq1_at_the_base_plus_the_drones_own(base_state) -> None:
    stamps = np.full((N + 1, T), S.NEVER, np.int64)
    stamps[N] = [5 * 256 + 254, S.NEVER]  # base: target 0 seen at t = 5 (1 hop), target 1 never
    stamps[0] = [8 * 256 + 255, 2 * 256 + 253]
    stamps[1] = [S.NEVER, 9 * 256 + 255]
    state = build(base_state, [(0, 0), (9, 9), (0, 9)], [(5, 0), (5, 0)], stamps=stamps, time=10)
    params = ENV.replace_params(
        STILL,
        message_loss=1.0,
        target_sensor_radius=0.0,
        base_reward_weight=2.0,
        drone_reward_weight=0.5,
        spf_reward_weight=0.0,
    )
    _, new, reward, *_, info = step(state, params)
    t = 11  # the step's time
    base = (math.exp(-(t - 5) / 50) + 0.0) / 2
    own = [
        (math.exp(-(t - 8) / 50) + math.exp(-(t - 2) / 50)) / 2,
        (0.0 + math.exp(-(t - 9) / 50)) / 2,
        0.0,
    ]
    np.testing.assert_allclose(np.asarray(info["reward_terms"]["base"]), [base] * N, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(info["reward_terms"]["drone"]), own, rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(reward), 2.0 * base + 0.5 * np.array(own), rtol=1e-6, atol=1e-7
    )
    np.testing.assert_allclose(float(info["metrics"]["base_reward"]), base / t, rtol=1e-6)
    np.testing.assert_allclose(float(S.eq1_reward(new.stamps[N], t, 50.0)), base, rtol=1e-6)


def test_relay_chain_counts_detections_arriving_over_two_hops(base_state) -> None:
    # Target seen by drone 0 only; 0 reaches the base only through drone 1 (radius 2).
    pos = [(5, 9), (5, 7), (0, 0)]
    state = build(base_state, pos, [(8, 9), (8, 9)])
    params = ENV.replace_params(STILL, comm_radius=2.0)
    out1 = step(state, params, seed=1)
    stamps1 = out1[1].stamps
    np.testing.assert_array_equal(np.asarray(S.stamp_hops(stamps1))[:2, 0], [0, 1])
    assert int(S.stamp_time(stamps1)[N, 0]) == -1  # not at the base yet
    assert float(out1[5]["metrics"]["relay_chains"]) == 0.0
    out2 = step(out1[1], params, seed=2)
    stamps2 = out2[1].stamps
    assert int(S.stamp_time(stamps2)[N, 0]) == 1 and int(S.stamp_hops(stamps2)[N, 0]) == 2
    m2 = out2[5]["metrics"]
    # Both stamps are target 0 and 1 at the same cell: two updates, both relayed.
    assert float(m2["base_updates"]) == 2.0 and float(m2["relay_chains"]) == 2.0
    assert float(m2["relay_fraction"]) == 1.0 and float(m2["base_known_targets"]) == 1.0
    # A drone at the base delivers directly: one hop, an update but no relay chain.
    direct = build(base_state, [BASE, (0, 0), (0, 9)], [(BASE[0] + 1, BASE[1])] * 2)
    out = step(direct, params)
    assert int(S.stamp_hops(out[1].stamps)[N, 0]) == 1
    assert float(out[5]["metrics"]["base_updates"]) == 2.0
    assert float(out[5]["metrics"]["relay_chains"]) == 0.0


# ----------------------------------------------------------------------------- SPF
def test_spf_matches_the_reference_and_has_the_documented_signs() -> None:
    maps = random_knowledge(5)[0][:N]
    p = ENV.replace_params(spf_overlap_radius=4.0, comm_radius=8.0)
    np.testing.assert_allclose(np.asarray(SPF(jnp.asarray(maps), p)), ref_spf(maps, p), atol=1e-5)
    one = np.zeros((1, 4, G, G), np.float32)
    one[0, S.TARGETS, 5, 5] = 1.0
    one[0, S.ALLIES, 0, 0] = 1.0
    one[0, S.SEARCHED_TARGETS, 9, 9] = 1.0
    phi = np.asarray(SPF(jnp.asarray(np.repeat(one, N, 0)), p))[0]
    assert phi[5, 5] < phi[5, 7] < 0.0  # a target attracts, most at its cell
    assert phi[0, 0] > phi[0, 2] > 0.0  # an ally repels where sensors would overlap
    assert phi[0, 6] < 0.0  # ... and attracts within communication range
    # Searched cells need nobody; empty ones are 0 (up to the FFT's float32 round-off).
    assert phi[9, 9] > 0.0 and abs(phi[9, 0]) < 1e-6


def test_spf_modes_change_obs_width_and_only_obs_reward_shapes(base_state) -> None:
    key = jax.random.key(3)
    obs, state = RESET(key, STILL)
    obs_none, state_none = NONE_RESET(key, STILL)
    chw = np.asarray(obs).reshape(N, *ENV.obs_shape_chw)
    np.testing.assert_array_equal(np.asarray(obs_none).reshape(N, 5, G, G), chw[:, :5])
    # ... so the no-SPF width is a declared prefix: its policies play in an env with the SPF on.
    none_width = int(np.asarray(obs_none).shape[-1])
    assert ENV.observation_prefixes() == (ENV.obs_dim, none_width)
    assert observation_width_for(ENV, none_width, "p") == none_width
    none_env = stigmax.make("search-track-v0", **{**SMALL, "spf_mode": "none"})
    assert none_env.observation_prefixes() == (none_width,)
    np.testing.assert_array_equal(chw[:, S.SPF], np.asarray(state.spf))
    assert np.all(np.asarray(state_none.spf) == 0.0) and np.any(np.asarray(state.spf) != 0.0)

    # A known field the drones observed; each moves one cell: shaping = Φ(old) − Φ(new).
    pos = [(2, 2), (7, 7), (4, 1)]
    built = build(base_state, pos, [(9, 0), (9, 0)])
    phi = np.random.default_rng(0).uniform(-1, 1, (N, G, G)).astype(np.float32)
    built = built.replace(spf=jnp.asarray(phi))
    acts = jnp.asarray([1, 3, 2], jnp.int32)  # east, north, west
    new_pos = [(3, 2), (7, 8), (3, 1)]
    want = [phi[i, pos[i][1], pos[i][0]] - phi[i, new_pos[i][1], new_pos[i][0]] for i in range(N)]
    params = ENV.replace_params(STILL, spf_reward_weight=0.7)
    _, new, reward, *_, info = step(built, params, acts)
    np.testing.assert_array_equal(np.asarray(new.pos), new_pos)
    terms = info["reward_terms"]
    np.testing.assert_allclose(np.asarray(terms["spf"]), want, rtol=1e-6)
    plain = np.asarray(terms["base"]) + np.asarray(terms["drone"])
    np.testing.assert_allclose(np.asarray(reward), plain + 0.7 * np.array(want), rtol=1e-5)
    _, _, reward_obs, *_, info_obs = step(built, params, acts, fn=OBS_STEP)
    np.testing.assert_allclose(np.asarray(reward_obs), plain, rtol=1e-6)
    assert np.all(np.asarray(info_obs["reward_terms"]["spf"]) == 0.0)


# ----------------------------------------------------------------------------- dynamics
def test_moves_clip_at_the_edges_and_dead_drones_stay(base_state) -> None:
    state = build(base_state, [(9, 4), (3, 0), (5, 5)], [(0, 9), (0, 9)], alive=[1, 1, 0])
    new = step(state, STILL, jnp.asarray([1, 4, 3], jnp.int32))[1]
    np.testing.assert_array_equal(np.asarray(new.pos), [(9, 4), (3, 0), (5, 5)])
    new = step(state, STILL, jnp.asarray([2, 3, 3], jnp.int32))[1]
    np.testing.assert_array_equal(np.asarray(new.pos), [(8, 4), (3, 1), (5, 5)])


def test_targets_random_walk(base_state) -> None:
    state = build(base_state, [(0, 0)] * N, [(5, 5), (0, 9)])
    moving = ENV.replace_params(STILL, target_move_prob=1.0)
    seen = set()
    for seed in range(20):
        new = step(state, moving, seed=seed)[1]
        delta = np.asarray(new.targets) - np.asarray(state.targets)
        assert np.all(np.abs(delta).sum(1) <= 1)  # one 4-neighbour step, or clipped at an edge
        assert np.abs(delta[0]).sum() == 1  # the central target always moves
        seen.add(tuple(delta[0]))
        assert np.all((np.asarray(new.targets) >= 0) & (np.asarray(new.targets) < G))
    assert len(seen) >= 3  # several directions
    still = step(state, STILL)[1]
    np.testing.assert_array_equal(np.asarray(still.targets), np.asarray(state.targets))


def test_episode_ends_at_max_steps() -> None:
    params = ENV.replace_params(max_steps=4)
    _, state = RESET(jax.random.key(1), params)
    for t in range(1, 5):
        _, state, _, terminated, truncated, info = step(state, params, seed=t)
        assert not np.any(np.asarray(terminated))
        assert np.all(np.asarray(truncated)) == (t == 4) and bool(info["episode_done"]) == (t == 4)
        assert float(info["metrics"]["episode_length"]) == t


def test_observation_and_global_state_layout(base_state) -> None:
    state = build(base_state, [(1, 2), (6, 3), (4, 4)], [(9, 9), (8, 0)], alive=[1, 1, 0], time=5)
    obs, new, *_, info = step(state, STILL)
    chw = np.asarray(obs).reshape(N, *ENV.obs_shape_chw)
    assert np.all(chw[2] == 0.0)  # dead drone
    for i in range(2):
        want = np.zeros((G, G))
        want[new.pos[i, 1], new.pos[i, 0]] = want[BASE[1], BASE[0]] = 1.0
        np.testing.assert_array_equal(chw[i, S.SELF_BASE], want)
        np.testing.assert_array_equal(chw[i, :4], np.asarray(new.maps)[i])
    assert bool(ENV.observation_space().contains(obs))
    gs = np.asarray(info["final_global_state"])
    assert gs.shape == (N, ENV.state_dim)
    gs = gs.reshape(N, *ENV.state_shape_chw)
    c = ENV.num_channels
    np.testing.assert_array_equal(gs[:2, :c], chw[:2])
    np.testing.assert_array_equal(gs[0, c : c + 4], np.asarray(new.maps)[N])
    drones = np.zeros((G, G))
    drones[2, 1] = drones[3, 6] = 1.0  # alive drones only
    np.testing.assert_array_equal(gs[1, c + 4], drones)
    tg = np.zeros((G, G))
    tg[9, 9] = tg[0, 8] = 1.0
    np.testing.assert_array_equal(gs[0, c + 5], tg)
    np.testing.assert_allclose(gs[0, c + 6], 6 / 50)
    assert np.all(gs[2] == 0.0)


# ----------------------------------------------------------------------------- jit, vmap, render
def test_jit_vmap_reset_and_step_match_single_envs() -> None:
    ks = jax.random.split(jax.random.key(11), 3)
    vreset = jax.jit(jax.vmap(ENV.reset, in_axes=(0, None)), compiler_options=FAST)
    vstep = jax.jit(jax.vmap(ENV.step, in_axes=(0, 0, 0, None)), compiler_options=FAST)
    obs_b, states = vreset(ks, STILL)
    acts = jax.random.randint(jax.random.key(2), (3, N), 0, 5)
    out_b = vstep(jax.random.split(jax.random.key(12), 3), states, acts, STILL)
    assert out_b[0].shape == (3, N, ENV.obs_dim) and out_b[2].shape == (3, N)
    for i in range(3):
        obs, state = RESET(ks[i], STILL)
        np.testing.assert_allclose(np.asarray(obs_b[i]), np.asarray(obs), atol=1e-6)
        want = STEP(
            jax.random.split(jax.random.split(jax.random.key(12), 3)[i])[0], state, acts[i], STILL
        )
        np.testing.assert_allclose(np.asarray(out_b[0][i]), np.asarray(want[0]), atol=1e-6)
        np.testing.assert_allclose(np.asarray(out_b[2][i]), np.asarray(want[2]), atol=1e-6)
    assert not np.array_equal(np.asarray(obs_b[0]), np.asarray(obs_b[1]))


def test_render_scene(base_state) -> None:
    scene = ENV.render_scene(base_state)
    assert scene.width == scene.height == G
    assert scene.agent_pos.shape == (N, 2) and scene.items.shape == (T, 2)
    assert scene.field.shape == (2, G, G) and scene.nest[:2] == (BASE[0] + 0.5, BASE[1] + 0.5)
    frame = render_frame(scene, size=64)
    assert frame.dtype == np.uint8 and frame.ndim == 3


def test_render_scene_draws_the_radio_links_of_a_relay_chain(base_state) -> None:
    """A chain base - drone 0 - drone 1 with comm radius 3: exactly those two links (drone 2 is
    out of range of everyone, and a dead drone has no links), and the frame shows link pixels."""
    from stigmax.render.frames import LINK_COLOUR

    params = ENV.replace_params(comm_radius=3.0)
    b = BASE
    chain = build(base_state, [(b[0] + 3, b[1]), (b[0] + 6, b[1]), (0, 0)], [(9, 9), (9, 9)])
    scene = ENV.render_scene(chain, params)
    got = {tuple(row) for row in np.asarray(scene.links).tolist()}
    c = lambda x, y: (x + 0.5, y + 0.5)  # noqa: E731 - cell centres
    assert got == {(*c(b[0] + 3, b[1]), *c(b[0] + 6, b[1])), (*c(b[0] + 3, b[1]), *c(*b))}
    frame = render_frame(scene, size=200, show_text=False)
    assert np.any(np.all(frame == np.array(LINK_COLOUR, np.uint8), axis=-1))
    dead = build(
        base_state,
        [(b[0] + 3, b[1]), (b[0] + 6, b[1]), (0, 0)],
        [(9, 9), (9, 9)],
        alive=[False, True, True],
    )
    assert len(ENV.render_scene(dead, params).links) == 0


def test_the_class_docstring_example_runs() -> None:
    """The spec's runnable example (the last part of SearchTrackEnv's docstring) runs as written."""
    code = inspect.getdoc(S.SearchTrackEnv).split("```python\n")[1].split("```")[0]
    exec(code, {})
