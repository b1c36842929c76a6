"""Controllers of boxes-v0: the modular FSM, its scripted and PSO modules, and the registry.

Hand-built observations check the FSM's phase rules (with stub modules that return recognisable
constant actions and count their own steps), PSO's shared global best, its decay and its turning
sign, and the scripted modules' steering signs. One short forage episode checks that the scripted
swarm delivers boxes where random does not. Each policy's ``act`` is jitted once.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from fast_jit import fast_jit
from stigmax.evaluation.rollout import make_evaluate
from stigmax.policies import Policy, list_policies, make_policy
from stigmax.scenarios.boxes import baselines as B
from stigmax.scenarios.boxes.env import NUM_OBS, OBS

N = 8
ENV = stigmax.make(
    "boxes-v0", num_agents=N, max_boxes=3, num_boxes=3, num_big_boxes=0, max_steps=1500
)
KEY = jax.random.key(0)
ARENA = float(ENV.config.arena_size)
RELEASE_STEPS = 3


class Stub(Policy):
    """A module that always answers ``(value, value)`` and counts the steps it was asked."""

    def __init__(self, env: Any, value: float) -> None:
        super().__init__(env)
        self.value = value

    def init_carry(self, num_agents: int) -> jax.Array:
        return jnp.zeros((num_agents,), jnp.int32)

    def act(self, key: jax.Array, obs: jax.Array, carry: jax.Array) -> tuple[jax.Array, Any]:
        return jnp.full((obs.shape[0], 2), self.value, jnp.float32), carry + 1


SEARCH_VALUE, TRANSPORT_VALUE = 0.25, -0.75
FSM = B.BoxesFSM(
    ENV, Stub(ENV, SEARCH_VALUE), Stub(ENV, TRANSPORT_VALUE), release_steps=RELEASE_STEPS
)
FSM_ACT = fast_jit(FSM.act)
PSO = B.PSOSearch(ENV)
PSO_ACT = fast_jit(PSO.act)
TRANSPORT_ACT = fast_jit(B.ScriptedTransport(ENV).act)
SEARCH = B.ScriptedSearch(ENV)
SEARCH_ACT = fast_jit(SEARCH.act)


def blank() -> np.ndarray:
    """``(N, 31)``: every robot far from the nest (which is straight ahead), dark, free, facing +x."""
    o = np.zeros((N, NUM_OBS), np.float32)
    o[:, OBS["nest_distance"]] = 0.5
    o[:, OBS["nest_cos"]] = 1.0
    o[:, OBS["heading_cos"]] = 1.0
    o[:, OBS["pos_x"]] = o[:, OBS["pos_y"]] = 0.5
    return o


def put(o: np.ndarray, i: int, **features: float) -> np.ndarray:
    for name, value in features.items():
        o[i, OBS[name]] = value
    return o


def turn_of(actions: jax.Array) -> np.ndarray:
    """``right − left`` per robot: positive turns left."""
    a = np.asarray(actions)
    return a[:, 1] - a[:, 0]


# --------------------------------------------------------------------------- registry and checks
def test_registered_names_and_factory() -> None:
    names = set(list_policies())
    assert {
        "boxes_scripted",
        "boxes_pso",
        "boxes_fsm",
        "boxes_search_scripted",
        "boxes_search_pso",
        "boxes_transport_scripted",
    } <= names
    pso = make_policy("boxes_pso", ENV)
    assert isinstance(pso.search, B.PSOSearch) and isinstance(pso.transport, B.ScriptedTransport)
    custom = make_policy(
        "boxes_fsm", ENV, search=Stub(ENV, 0.0), transport="boxes_transport_scripted"
    )
    assert isinstance(custom.search, Stub) and isinstance(custom.transport, B.ScriptedTransport)
    by_name = make_policy("boxes_fsm", ENV, search="boxes_search_pso", release_steps=4)
    assert isinstance(by_name.search, B.PSOSearch) and by_name.release_steps == 4


def test_wrong_module_or_env_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match=r"search = 'boxes_transport_scripted'.*boxes_search_pso"):
        make_policy("boxes_fsm", ENV, search="boxes_transport_scripted")
    with pytest.raises(ValueError, match=r"transport = 'nope'.*boxes_transport_scripted"):
        make_policy("boxes_fsm", ENV, transport="nope")
    other = stigmax.make("foraging-v0", num_agents=2)
    for name in ("boxes_scripted", "boxes_fsm", "boxes_search_pso", "boxes_transport_scripted"):
        with pytest.raises(ValueError, match=r"supports boxes-v0 only.*foraging-v0"):
            make_policy(name, other)


# ----------------------------------------------------------------------------------------- FSM
def test_fsm_phases_pick_the_right_action() -> None:
    o = blank()
    put(o, 0, attached=1.0)  # small box: transport
    put(o, 1, attached=1.0, big=1.0)  # big box, alone: wait
    put(o, 2, attached=1.0, big=1.0, partner=1.0)  # big box with a partner: transport
    put(o, 3, light_0=0.80, light_7=0.95)  # box right in front, a bit left: grip
    put(o, 4, light_0=0.5, light_7=0.5)  # light, but below FindThreshold 0.85: search
    carry = FSM.init_carry(N)
    actions, carry = FSM_ACT(KEY, jnp.asarray(o), carry)
    a = np.asarray(actions)
    phase = np.asarray(B.phase_of(carry))
    assert list(phase[:5]) == [B.TRANSPORTING, B.WAITING, B.TRANSPORTING, B.GRIPPING, B.SEARCHING]
    np.testing.assert_allclose(a[[0, 2]], TRANSPORT_VALUE)
    np.testing.assert_array_equal(a[1], [0.0, 0.0])
    np.testing.assert_allclose(a[4:], SEARCH_VALUE)
    # Gripping steers toward the brighter front sensor (7, left) while driving forward.
    assert a[3, 1] > a[3, 0] and a[3].mean() > 0.2
    # Both modules were stepped for every robot, whatever its phase.
    np.testing.assert_array_equal(carry.search, 1)
    np.testing.assert_array_equal(carry.transport, 1)


def test_fsm_grip_rotates_toward_a_side_light() -> None:
    o = blank()
    put(o, 0, light_0=0.86, light_7=0.86, light_5=1.0)  # brightest on the left side
    put(o, 1, light_0=0.86, light_7=0.86, light_2=1.0)  # brightest on the right side
    a, carry = FSM_ACT(KEY, jnp.asarray(o), FSM.init_carry(N))
    assert list(np.asarray(carry.phase[:2])) == [B.GRIPPING, B.GRIPPING]
    t = turn_of(a)
    assert t[0] > 0.1 > -0.1 > t[1]
    np.testing.assert_allclose(np.asarray(a[:2]).sum(axis=1), 0.0, atol=1e-6)  # in place


def test_fsm_releases_for_exactly_release_steps_then_searches() -> None:
    carrying = blank()
    put(carrying, 0, attached=1.0, nest_distance=0.02)  # robot 0 carries, inside the nest
    put(carrying, 1, attached=1.0, nest_distance=0.5)  # robot 1 carries, far from the nest
    carry = FSM.init_carry(N)
    _, carry = FSM_ACT(KEY, jnp.asarray(carrying), carry)
    assert list(np.asarray(carry.phase[:2])) == [B.TRANSPORTING, B.TRANSPORTING]

    freed = blank()
    put(freed, 0, nest_distance=0.02)  # delivered: the nest is straight ahead (nest_cos = 1)
    put(freed, 1, nest_distance=0.5)  # lost its box far from the nest: no release
    phases, actions = [], []
    for _ in range(RELEASE_STEPS + 2):
        a, carry = FSM_ACT(KEY, jnp.asarray(freed), carry)
        phases.append(np.asarray(carry.phase[:2]))
        actions.append(np.asarray(a[0]))
    assert [p[0] for p in phases] == [B.RELEASING] * RELEASE_STEPS + [B.SEARCHING] * 2
    assert all(p[1] == B.SEARCHING for p in phases)
    # Releasing with the nest ahead turns in place (away from it), not forward into it.
    a0 = actions[0]
    assert abs(a0[1] - a0[0]) > 0.3 and a0.sum() == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(actions[RELEASE_STEPS], SEARCH_VALUE)


def test_fsm_release_drives_away_when_the_nest_is_behind() -> None:
    o = blank()
    put(o, 0, nest_distance=0.02, nest_cos=-1.0)
    carry = FSM.init_carry(N)._replace(phase=jnp.full((N,), B.TRANSPORTING, jnp.int32))
    a, carry = FSM_ACT(KEY, jnp.asarray(o), carry)
    assert int(carry.phase[0]) == B.RELEASING
    assert a[0, 0] == pytest.approx(a[0, 1]) and float(a[0, 0]) > 0.9


def test_fsm_reset_carry_restores_the_initial_carry() -> None:
    o = blank()
    put(o, 0, attached=1.0)
    _, carry = FSM_ACT(KEY, jnp.asarray(o), FSM.init_carry(N))
    fresh = FSM.reset_carry(carry, jnp.asarray(True))
    kept = FSM.reset_carry(carry, jnp.asarray(False))
    for got, want in zip(
        jax.tree_util.tree_leaves(fresh), jax.tree_util.tree_leaves(FSM.init_carry(N)), strict=True
    ):
        np.testing.assert_array_equal(got, want)
    for got, want in zip(
        jax.tree_util.tree_leaves(kept), jax.tree_util.tree_leaves(carry), strict=True
    ):
        np.testing.assert_array_equal(got, want)


# ----------------------------------------------------------------------------------------- PSO
def pso_obs(
    lights: list[float], xy: list[tuple[float, float]], headings: list[float]
) -> np.ndarray:
    o = blank()
    for i, (f, (x, y), h) in enumerate(zip(lights, xy, headings, strict=True)):
        o[i, :8] = f
        put(o, i, pos_x=x / ARENA, pos_y=y / ARENA, heading_sin=np.sin(h), heading_cos=np.cos(h))
    return o


XY = [
    (1.0, 1.0),
    (2.0, 1.0),
    (1.5, 2.0),
    (0.5, 0.5),
    (2.5, 2.5),
    (0.5, 2.5),
    (2.5, 0.5),
    (1.5, 1.5),
]
LIGHTS = [0.1, 0.2, 0.6, 0.3, 0.1, 0.1, 0.2, 0.95]  # robot 7 is attached: it must not count
BEST = 2


def test_pso_global_best_is_the_brightest_searching_robot() -> None:
    o = pso_obs(LIGHTS, XY, [0.0] * N)
    put(o, 7, attached=1.0)
    a, carry = PSO_ACT(KEY, jnp.asarray(o), PSO.init_carry(N))
    np.testing.assert_allclose(carry.gbest_pos, np.broadcast_to(XY[BEST], (N, 2)), atol=1e-5)
    np.testing.assert_allclose(carry.gbest_fit, LIGHTS[BEST], atol=1e-6)
    np.testing.assert_allclose(carry.pbest_pos[:7], np.asarray(XY[:7]), atol=1e-5)
    np.testing.assert_allclose(carry.pbest_fit[:7], LIGHTS[:7], atol=1e-6)
    assert float(carry.pbest_fit[7]) < 0.0  # the attached robot kept its initial best
    assert np.all(np.abs(np.asarray(a)) <= 1.0)


def test_pso_turns_toward_the_best_behind_it() -> None:
    # Robots 0 and 1 face +x; the best (robot 2) is behind-left of robot 0 and behind-right of 1.
    xy = list(XY)
    xy[0], xy[1], xy[BEST] = (2.0, 1.0), (2.0, 2.6), (1.0, 1.8)
    o = pso_obs([*LIGHTS[:7], 0.1], xy, [0.0] * N)
    a, _ = PSO_ACT(KEY, jnp.asarray(o), PSO.init_carry(N))
    t = turn_of(a)
    assert t[0] > 0.1 and t[1] < -0.1
    # Facing away from the goal, eq. 8–9's linear term is zero: the wheels turn in place.
    assert abs(float(a[0].sum())) < 1e-5 and abs(float(a[1].sum())) < 1e-5


def test_pso_bests_decay_and_are_replaced_when_stale() -> None:
    o = pso_obs([*LIGHTS[:7], 0.1], XY, [0.0] * N)
    _, carry = PSO_ACT(KEY, jnp.asarray(o), PSO.init_carry(N))
    dark = o.copy()
    dark[:, :8] = 0.0
    steps = 5
    for _ in range(steps):
        _, carry = PSO_ACT(KEY, jnp.asarray(dark), carry)
    decay = PSO.best_decay**steps
    np.testing.assert_allclose(carry.pbest_fit[:7], np.asarray(LIGHTS[:7]) * decay, rtol=1e-5)
    np.testing.assert_allclose(carry.gbest_fit, LIGHTS[BEST] * decay, rtol=1e-5)
    np.testing.assert_allclose(carry.pbest_pos[BEST], XY[BEST], atol=1e-5)  # remembered
    # A robot elsewhere now reads just above the decayed global best: it takes over.
    moved = dark.copy()
    moved[4, :8] = LIGHTS[BEST] * decay * PSO.best_decay + 0.01
    _, carry = PSO_ACT(KEY, jnp.asarray(moved), carry)
    np.testing.assert_allclose(carry.gbest_pos[0], XY[4], atol=1e-5)


# ------------------------------------------------------------------------------------ transport
def test_transport_turns_toward_the_nest_and_drives_when_facing_it() -> None:
    o = blank()
    o[:, OBS["attached"]] = 1.0
    b = [1.0, -1.0, 0.0, 2.5]  # nest bearing: left, right, ahead, far behind-left
    for i, angle in enumerate(b):
        put(o, i, nest_sin=np.sin(angle), nest_cos=np.cos(angle))
    a, _ = TRANSPORT_ACT(KEY, jnp.asarray(o), ())
    a, t = np.asarray(a), turn_of(a)
    assert t[0] > 0.1 and t[1] < -0.1 and t[3] > 0.1
    assert a[2, 0] == pytest.approx(a[2, 1]) and a[2, 0] > 0.5
    assert a[2].mean() > a[0].mean() > a[3].mean()  # slower the more it must turn


def test_transport_pair_waits_for_a_lagging_partner_and_catches_up() -> None:
    o = blank()
    o[:, OBS["attached"]] = 1.0
    gap = 0.1 / float(ENV.default_params.carry_max_gap)  # at the top of the pair range
    put(o, 1, big=1.0, partner=1.0, partner_gap=gap, partner_sin=0.0, partner_cos=-1.0)
    put(o, 2, big=1.0, partner=1.0, partner_gap=gap, partner_sin=0.0, partner_cos=1.0)
    put(o, 3, big=1.0, partner=1.0, partner_gap=0.0, partner_sin=0.0, partner_cos=-1.0)
    a, _ = TRANSPORT_ACT(KEY, jnp.asarray(o), ())
    speed = np.asarray(a).mean(axis=1)
    assert speed[1] < 0.1 * speed[0]  # partner far behind: wait
    assert speed[2] > speed[0]  # partner far ahead: catch up
    assert speed[3] == pytest.approx(speed[0])  # close together: normal speed


# --------------------------------------------------------------------------------------- search
def test_scripted_search_phototaxis_wander_and_avoidance() -> None:
    o = blank()
    put(o, 0, light_5=0.4, light_6=0.5, light_7=0.3)  # light on the left
    put(o, 1, light_0=0.3, light_1=0.5, light_2=0.4)  # light on the right
    put(o, 2, prox_0=0.8, prox_1=0.5)  # dark, obstacle front-right
    put(o, 3, prox_7=0.8, prox_6=0.5)  # dark, obstacle front-left
    carry = SEARCH.init_carry(N)
    a, carry = SEARCH_ACT(KEY, jnp.asarray(o), carry)
    t = turn_of(a)
    assert t[0] > 0.1 and t[1] < -0.1
    assert t[2] > 0.1 and t[3] < -0.1
    # Wandering in the dark: the turn rate is redrawn now and then and kept in between.
    dark = blank()
    rates = [np.asarray(carry)]
    for k in range(60):
        _, carry = SEARCH_ACT(jax.random.fold_in(KEY, k), jnp.asarray(dark), carry)
        rates.append(np.asarray(carry))
    rates = np.stack(rates)
    changed = np.mean(rates[1:] != rates[:-1])
    assert 0.0 < changed < 0.2
    assert np.all(np.abs(rates) <= SEARCH.wander_turn)


# ----------------------------------------------------------------------------------- forage env
@pytest.fixture(scope="module")
def delivered() -> dict[str, float]:
    """Boxes delivered in one 1500-step episode (48 s) of 8 robots and 3 small boxes."""
    out = {}
    for name in ("boxes_scripted", "random"):
        run = make_evaluate(ENV, make_policy(name, ENV), num_episodes=1)
        out[name] = float(jax.device_get(run(KEY)["items_delivered"])[0])
    return out


def test_scripted_swarm_delivers_and_random_does_not(delivered: dict[str, float]) -> None:
    assert delivered["boxes_scripted"] >= 1.0
    assert delivered["random"] < delivered["boxes_scripted"]
