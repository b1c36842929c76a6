"""Scripted baselines of search-track-v0 (``search_greedy``, ``search_sweep``; ``random`` floor).

Hand-built observations check the greedy rules (least recently searched cell, distance ties,
tracking, ally claims and the Voronoi partition, the move choice), a short env rollout checks the
sweep's lawnmower order, and one short evaluation per policy checks that both scripted policies
cover more and score a higher base reward than random. Each policy's ``act`` is jitted once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from fast_jit import fast_jit
from stigmax.evaluation.rollout import evaluate, rollout_states
from stigmax.policies import list_policies, make_policy
from stigmax.scenarios.search_track import env as S
from stigmax.scenarios.search_track.baselines import (
    GreedySearchPolicy,
    own_cells,
    ping_pong,
    sweep_waypoints,
)

N, G = 2, 12
ENV = stigmax.make("search-track-v0", grid_size=G, num_agents=N, num_targets=2, max_steps=60)
DIAG_ENV = stigmax.make(
    "search-track-v0", grid_size=G, num_agents=N, num_targets=2, max_steps=60, diagonal_moves=True
)
BASE = (G // 2, G // 2)
C = ENV.obs_shape_chw[0]

GREEDY = make_policy("search_greedy", ENV)
GREEDY_ACT = fast_jit(GREEDY.act)
DIAG_ACT = fast_jit(make_policy("search_greedy", DIAG_ENV).act)
NO_PARTITION_ACT = fast_jit(GreedySearchPolicy(ENV, partition=False).act)
SWEEP = make_policy("search_sweep", ENV)
SWEEP_ACT = fast_jit(SWEEP.act)
KEY = jax.random.key(0)

STAY, EAST, WEST, NORTH, SOUTH, NORTH_EAST = 0, 1, 2, 3, 4, 5


def observation(
    cells: list[tuple[int, int]],
    searched: float = 1.0,
    unsearched: dict[tuple[int, int], float] | None = None,
    targets: dict[tuple[int, int], float] | None = None,
    allies: dict[tuple[int, int], float] | None = None,
) -> jnp.ndarray:
    """``(N, C·H·W)``: every drone sees the same maps (cell → value, ``(x, y)``) and its own cell."""
    m = np.zeros((N, C, G, G), np.float32)
    m[:, S.SEARCHED_TARGETS] = searched
    for layer, values in (
        (S.SEARCHED_TARGETS, unsearched),
        (S.TARGETS, targets),
        (S.ALLIES, allies),
    ):
        for (x, y), v in (values or {}).items():
            m[:, layer, y, x] = v
    for i, (x, y) in enumerate(cells):
        m[i, S.SELF_BASE, y, x] = 1.0
        m[i, S.SELF_BASE, BASE[1], BASE[0]] = 1.0
    return jnp.asarray(m.reshape(N, -1))


def greedy(obs: jnp.ndarray, act=GREEDY_ACT) -> list[int]:
    return [int(a) for a in act(KEY, obs, ())[0]]


# --------------------------------------------------------------------------- registry and decoding
def test_registered_without_clashes_and_random_works() -> None:
    names = list_policies()
    assert {"search_greedy", "search_sweep", "random", "rules", "boids"} <= set(names)
    policy = make_policy("random", ENV)
    actions, _ = jax.jit(policy.act)(KEY, jnp.zeros((N, ENV.obs_dim)), ())
    assert actions.shape == (N,) and bool(jnp.all((actions >= 0) & (actions < 5)))


@pytest.mark.parametrize("name", ["search_greedy", "search_sweep"])
def test_refuses_other_envs(name: str) -> None:
    with pytest.raises(ValueError, match="supports search-track-v0 only"):
        make_policy(name, stigmax.make("foraging-v0"))


def test_own_cell_is_the_one_that_is_not_the_base() -> None:
    m = np.zeros((3, G, G), np.float32)
    m[:, BASE[1], BASE[0]] = 1.0
    m[0, 2, 9] = 1.0  # drone 0 at (9, 2); drone 1 on the base; drone 2 dead (zeros)
    m[2] = 0.0
    cells = np.asarray(own_cells(jnp.asarray(m), BASE))
    np.testing.assert_array_equal(cells, [[9, 2], BASE, BASE])


# --------------------------------------------------------------------------- greedy
def test_greedy_heads_for_the_least_recently_searched_cell() -> None:
    # (9, 2) was never searched, (2, 10) long ago: drone 0 at (2, 2) goes east; drone 1 on the
    # base (6, 6) moves along the larger difference, |dy| = 4 > |dx| = 3: south.
    obs = observation([(2, 2), BASE], unsearched={(9, 2): 0.0, (2, 10): 0.3})
    assert greedy(obs) == [EAST, SOUTH]
    # Only (6, 1) unsearched: drone 0 along x (dx 4, dy -1), drone 1 straight south.
    obs = observation([(2, 2), BASE], unsearched={(6, 1): 0.0})
    assert greedy(obs) == [EAST, SOUTH]
    obs = observation([(5, 9), BASE], unsearched={(6, 1): 0.0})
    assert greedy(obs)[0] == SOUTH  # |dy| = 8 > |dx| = 1


def test_greedy_breaks_ties_by_distance() -> None:
    obs = observation([(2, 2), (9, 9)], unsearched={(0, 2): 0.0, (8, 2): 0.0})
    assert greedy(obs) == [WEST, SOUTH]  # (0, 2) is nearer to drone 0, (8, 2) to drone 1
    # All unsearched: the own cell is the nearest least recently searched one.
    assert greedy(observation([(2, 2), BASE], searched=0.0)) == [STAY, STAY]


def test_greedy_tracks_a_fresh_nearby_target_unless_an_ally_is_nearer() -> None:
    unsearched = {(0, 2): 0.0}
    obs = observation([(2, 2), BASE], unsearched=unsearched, targets={(4, 2): 1.0})
    assert greedy(obs)[0] == EAST  # track the target, not the unsearched cell to the west
    stale = observation([(2, 2), BASE], unsearched=unsearched, targets={(4, 2): 0.5})
    assert greedy(stale)[0] == WEST  # too old to track: explore
    far = observation([(2, 2), BASE], unsearched=unsearched, targets={(11, 11): 1.0})
    assert greedy(far)[0] == WEST  # beyond track_radius: explore
    claimed = observation(
        [(2, 2), BASE], unsearched=unsearched, targets={(4, 2): 1.0}, allies={(5, 2): 1.0}
    )
    assert greedy(claimed)[0] == WEST  # an ally is nearer to the target: leave it to them


def test_greedy_explores_its_own_voronoi_region() -> None:
    # (0, 2) is nearer to the freshly seen ally at (1, 2): drone 0 takes (8, 2) instead.
    obs = observation([(3, 2), BASE], unsearched={(0, 2): 0.0, (8, 2): 0.0}, allies={(1, 2): 1.0})
    assert greedy(obs)[0] == EAST
    assert greedy(obs, NO_PARTITION_ACT)[0] == WEST
    stale_ally = observation(
        [(3, 2), BASE], unsearched={(0, 2): 0.0, (8, 2): 0.0}, allies={(1, 2): 0.5}
    )
    assert greedy(stale_ally)[0] == WEST  # an ally seen long ago does not claim cells


def test_greedy_with_diagonal_moves() -> None:
    obs = observation([(2, 2), BASE], unsearched={(5, 5): 0.0})
    assert greedy(obs, DIAG_ACT)[0] == NORTH_EAST


def test_greedy_actions_in_range_on_random_maps() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        m = rng.uniform(0.0, 1.0, (N, C, G, G)).astype(np.float32)
        m[:, S.SELF_BASE] = 0.0
        m[:, S.SELF_BASE, BASE[1], BASE[0]] = 1.0
        for i in range(N):
            m[i, S.SELF_BASE, rng.integers(G), rng.integers(G)] = 1.0
        actions, carry = GREEDY_ACT(KEY, jnp.asarray(m.reshape(N, -1)), ())
        assert actions.shape == (N,) and actions.dtype == jnp.int32 and carry == ()
        assert bool(jnp.all((actions >= 0) & (actions < ENV.num_moves)))


# --------------------------------------------------------------------------- sweep
def test_sweep_waypoints_and_ping_pong() -> None:
    assert (SWEEP.margin, SWEEP.spacing) == (2, 5)  # r = 3: corner reach 2, rows 5 apart
    wps, counts = sweep_waypoints(G, N, SWEEP.spacing, SWEEP.margin)
    # Rows y = 2, 7, 9; strip 0 = columns 0-5 (ends 2, 3), strip 1 = columns 6-11 (ends 8, 9).
    np.testing.assert_array_equal(wps[0], [[2, 2], [3, 2], [3, 7], [2, 7], [2, 9], [3, 9]])
    np.testing.assert_array_equal(wps[1], [[8, 2], [9, 2], [9, 7], [8, 7], [8, 9], [9, 9]])
    assert list(counts) == [6, 6]
    idx = np.asarray(ping_pong(jnp.arange(12), 6))
    np.testing.assert_array_equal(idx, [0, 1, 2, 3, 4, 5, 4, 3, 2, 1, 0, 1])
    carry = SWEEP.init_carry(N)
    assert carry.shape == (N,) and not bool(jnp.any(carry))


def test_sweep_advances_its_carry_at_a_waypoint() -> None:
    obs = observation([(2, 2), (5, 2)])
    actions, carry = SWEEP_ACT(KEY, obs, SWEEP.init_carry(N))
    # Drone 0 stands on its first waypoint: next is (3, 2), east. Drone 1 heads for (8, 2), east.
    assert [int(a) for a in actions] == [EAST, EAST]
    assert [int(c) for c in carry] == [1, 0]
    _, carry = SWEEP_ACT(KEY, observation([(3, 7), (5, 2)]), jnp.array([2, 0], jnp.int32))
    assert [int(c) for c in carry] == [3, 0]


def test_sweep_visits_its_strip_in_lawnmower_order() -> None:
    states = rollout_states(ENV, SWEEP, jax.random.key(3), 40)
    pos = np.stack([np.asarray(s.pos) for s in states])  # (T + 1, N, 2)
    wps = SWEEP.waypoints
    for i in range(N):
        # Each waypoint is reached after the previous one, then the first ones again in reverse.
        order = [*range(len(wps[i])), len(wps[i]) - 2]
        t, times = 0, []
        for k in order:
            at = np.flatnonzero(np.all(pos[t:, i] == wps[i][k], axis=1))
            assert len(at), f"drone {i} missed waypoint {k} after step {t}"
            t = t + int(at[0])
            times.append(t)
        # From its first waypoint on, the drone stays in its own strip.
        x0, x1 = (i * G) // N, ((i + 1) * G) // N - 1
        xs = pos[times[0] :, i, 0]
        assert xs.min() >= x0 and xs.max() <= x1
    assert float(np.mean(states[-1].visited)) == 1.0


# --------------------------------------------------------------------------- evaluation
@pytest.fixture(scope="module")
def results() -> dict[str, dict[str, np.ndarray]]:
    return {
        name: evaluate(ENV, make_policy(name, ENV), jax.random.key(0), 8)
        for name in ("random", "search_greedy", "search_sweep")
    }


@pytest.mark.parametrize("name", ["search_greedy", "search_sweep"])
def test_scripted_beat_random(name: str, results: dict[str, dict[str, np.ndarray]]) -> None:
    # Measured (8 episodes, key 0): random coverage 0.74, base_reward 0.59; greedy 0.91 / 0.88;
    # sweep 1.00 / 0.85.
    rnd, ours = results["random"], results[name]
    assert ours["coverage"].mean() > rnd["coverage"].mean() + 0.05
    assert ours["base_reward"].mean() > rnd["base_reward"].mean() + 0.1
    assert np.all(ours["length"] == 60)
