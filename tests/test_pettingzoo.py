"""The PettingZoo adapter against PettingZoo's own API and seed tests, on every registered scenario and
on a tiny private env whose agents die on a schedule (so the shrinking ``agents`` list is exercised)."""

from __future__ import annotations

import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from pettingzoo.test import parallel_api_test, parallel_seed_test

import stigmax
from fast_jit import fast_jit
from stigmax.core.env import EnvState, MultiAgentEnv
from stigmax.core.spaces import Box, Discrete, Space
from stigmax.wrappers import pettingzoo as pz
from stigmax.wrappers.pettingzoo import PettingZooParallelEnv

# One worker runs the module: every env's adapter functions are compiled once and shared by its tests.
pytestmark = pytest.mark.xdist_group("pettingzoo")

# ---------------------------------------------------------------------------- a tiny env


@struct.dataclass
class TinyState(EnvState):
    pos: jax.Array  # (N,) float32 on a line, clipped to [-1, 1]


@struct.dataclass
class TinyParams:
    noise: float = 0.05
    step_size: float = 0.1


class TinyEnv(MultiAgentEnv):
    """Agents on a line; odd slots die on step ``2 + slot``; the episode is cut at ``max_steps``.

    ``action`` picks the action space: ``"discrete"`` (0 stays, 1 left, 2 right), ``"box"`` (a velocity
    in [-1, 1], zero included) or ``"box_nozero"`` (a speed in [0.5, 1], no zero action).
    """

    env_id = "tiny-v0"

    def __init__(self, n: int = 5, max_steps: int = 12, action: str = "discrete") -> None:
        self.n = n
        self.max_steps = max_steps
        self.action = action
        self.config = None
        self._default_params = TinyParams()
        lifetime = np.full(n, 10**6, np.int32)
        lifetime[1::2] = 2 + np.arange(n)[1::2]
        self.lifetime = jnp.asarray(lifetime)

    @property
    def num_agents(self) -> int:
        return self.n

    def _obs(self, state: TinyState) -> jax.Array:
        t = jnp.broadcast_to(state.time / self.max_steps, (self.n,)).astype(jnp.float32)
        return jnp.stack([state.pos, t], axis=-1)

    def reset_env(self, key: jax.Array, params: TinyParams) -> tuple[jax.Array, TinyState]:
        pos = jax.random.uniform(key, (self.n,), jnp.float32, -0.5, 0.5)
        state = TinyState(time=jnp.int32(0), alive=jnp.ones(self.n, bool), pos=pos)
        return self._obs(state), state

    def step_env(self, key: jax.Array, state: TinyState, actions: jax.Array, params: TinyParams):
        if self.action == "discrete":
            vel = jnp.asarray([0.0, -1.0, 1.0])[actions]
        else:
            vel = actions[:, 0]
        noise = params.noise * jax.random.normal(key, (self.n,))
        pos = jnp.clip(state.pos + params.step_size * vel + noise, -1.0, 1.0)
        time = state.time + 1
        alive = state.alive & (time < self.lifetime)
        new = TinyState(time=time, alive=alive, pos=pos)
        reward = -jnp.abs(pos)
        terminated = jnp.zeros(self.n, bool)
        truncated = jnp.broadcast_to(time >= self.max_steps, (self.n,))
        info = {"metrics": {"mean_abs_pos": jnp.mean(jnp.abs(pos)), "alive": jnp.sum(alive)}}
        return self._obs(new), new, reward, terminated, truncated, info

    def global_state(self, state: TinyState, params: Any = None) -> jax.Array:
        return jnp.broadcast_to(state.pos, (self.n, self.n))

    def observation_space(self, params: Any = None) -> Space:
        return Box(low=(-1.0, 0.0), high=(1.0, 1.0), shape=(2,))

    def action_space(self, params: Any = None) -> Space:
        if self.action == "discrete":
            return Discrete(3)
        if self.action == "box":
            return Box(low=-1.0, high=1.0, shape=(1,))
        return Box(low=0.5, high=1.0, shape=(1,))

    def render_scene(self, state: TinyState, params: Any = None) -> Any:
        from stigmax.core.scene import Scene

        pos = np.asarray(state.pos)
        xy = np.stack([pos + 1.0, np.full_like(pos, 0.5)], axis=-1)
        return Scene(
            width=2.0,
            height=1.0,
            agent_pos=xy,
            agent_heading=np.zeros(self.n),
            agent_radius=0.05,
            agent_alive=np.asarray(state.alive),
            agent_load=np.zeros(self.n, bool),
            title=f"tiny t={int(state.time)}",
        )


# ---------------------------------------------------------------------------- cases

_SMALL_OVERRIDES = ({"num_agents": 4, "max_steps": 40}, {"num_agents": 4}, {"max_steps": 40}, {})
# Per-env extras that keep compiles small (a grid env's maps scale with the grid).
_SMALL_EXTRA: dict[str, dict[str, Any]] = {"search-track-v0": {"grid_size": 12}}


def _registered_ids() -> list[Any]:
    try:
        return stigmax.list_envs()
    except ModuleNotFoundError as err:  # a scenario module the registry lists is not written yet
        skip = pytest.mark.skip(reason=f"registry incomplete: {err}")
        return [pytest.param("registry", marks=skip)]


_ENVS: dict[str, MultiAgentEnv] = {}


def _small_overrides(case: str) -> dict[str, Any]:
    """The first of :data:`_SMALL_OVERRIDES` (with the env's extras) that ``case`` accepts."""
    for overrides in _SMALL_OVERRIDES:
        overrides = {**overrides, **_SMALL_EXTRA.get(case, {})}
        try:
            stigmax.make(case, **overrides)
        except ValueError:
            continue
        return overrides
    raise AssertionError(f"{case} accepts none of {_SMALL_OVERRIDES}")


def _env(case: str) -> MultiAgentEnv:
    """One env object per case for the whole module, so adapters share their compiled functions.
    A registered scenario is built by the adapter from its id (``PettingZooParallelEnv(env_id,
    **overrides)``), so every test on it goes through that path too."""
    if case not in _ENVS:
        if case.startswith("tiny-"):
            _ENVS[case] = TinyEnv(action=case.removeprefix("tiny-"))
        else:
            _ENVS[case] = PettingZooParallelEnv(case, **_small_overrides(case)).env
    return _ENVS[case]


REGISTERED = _registered_ids()
CASES = ["tiny-discrete", "tiny-box", *REGISTERED]

_API_WARNINGS = ("Live agent was not given", "was dead last turn", "No agents present")


@pytest.mark.parametrize("case", CASES)
def test_parallel_api(case: str) -> None:
    env = PettingZooParallelEnv(_env(case))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=50)
    bad = [str(w.message) for w in caught if any(s in str(w.message) for s in _API_WARNINGS)]
    assert not bad, bad


def _equal_with_nan(a: Any, b: Any, exact: bool = False) -> bool:
    """gymnasium's ``data_equivalence``, but NaN equals NaN: a metric that is NaN until its event
    happens (``MultiAgentEnv.nan_metrics``, e.g. boxes-v0's ``time_item_kk``) is NaN in both of two
    identically seeded envs, and ``np.allclose`` without ``equal_nan`` calls them different."""
    from gymnasium.utils.env_checker import data_equivalence

    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_equal_with_nan(a[k], b[k], exact) for k in a)
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype.kind == "f":
        same = a.shape == b.shape and a.dtype == b.dtype
        return same and bool(np.allclose(a, b, rtol=1e-5, atol=1e-5, equal_nan=True))
    return data_equivalence(a, b, exact)


@pytest.mark.parametrize("case", CASES)
def test_parallel_seed(case: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib

    # The module, not the function of the same name that pettingzoo.test re-exports.
    seed_module = importlib.import_module("pettingzoo.test.seed_test")
    monkeypatch.setattr(seed_module, "data_equivalence", _equal_with_nan)
    env = _env(case)
    parallel_seed_test(lambda: PettingZooParallelEnv(env), num_cycles=10)


@pytest.mark.parametrize("case", CASES)
def test_observations_in_space_and_episode_ends(case: str) -> None:
    env = PettingZooParallelEnv(_env(case))
    obs, infos = env.reset(seed=3)
    assert set(obs) == set(infos) == set(env.agents)
    for _ in range(10_000):
        for agent, o in obs.items():
            assert env.observation_space(agent).contains(o), (agent, o)
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
        if not env.agents:
            break
    assert not env.agents, "the episode never ended"


@pytest.mark.parametrize("case", ["tiny-discrete", "tiny-box", "foraging-v0"])
def test_observations_and_rewards_are_the_raw_envs_agent_by_agent(
    case: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A whole episode through the adapter against the scenario's own ``reset_env``/``step_env`` fed
    the keys and actions the adapter used: each agent's observation, reward, termination and
    truncation on every step, the last one included (tiny-v0's agents die on a schedule).

    The raw env is unmasked; the adapter follows the JAX API's masking, so an agent that dies on a
    step observes zeros there, and it is reported terminated."""
    keys: list[Any] = []
    sent: list[np.ndarray] = []
    reset, step = pz._reset, pz._step

    def spy_reset(static: Any, key: Any, params: Any) -> Any:
        keys.append(key)
        return reset(static, key, params)

    def spy_step(static: Any, key: Any, state: Any, actions: Any, params: Any) -> Any:
        keys.append(key)
        sent.append(np.asarray(actions))
        return step(static, key, state, actions, params)

    monkeypatch.setattr(pz, "_reset", spy_reset)
    monkeypatch.setattr(pz, "_step", spy_step)
    adapter = PettingZooParallelEnv(_env(case))
    env, params = adapter.env, adapter.params
    raw_reset, raw_step = fast_jit(env.reset_env), fast_jit(env.step_env)
    slot = {a: i for i, a in enumerate(adapter.possible_agents)}
    tol = {"rtol": 1e-5, "atol": 1e-5}  # two compiled programs may round a float op differently

    obs, _ = adapter.reset(seed=7)
    raw_obs, state = raw_reset(keys[-1], params)
    alive = np.asarray(env.alive_of(state))
    assert adapter.agents == [a for a in adapter.possible_agents if alive[slot[a]]]
    for agent in adapter.agents:
        np.testing.assert_allclose(obs[agent], np.asarray(raw_obs)[slot[agent]], **tol)
    steps, died = 0, 0
    while adapter.agents:
        live = list(adapter.agents)
        actions = {a: adapter.action_space(a).sample() for a in live}
        obs, rew, term, trunc, _ = adapter.step(actions)
        steps += 1
        act = sent[-1]
        for a in live:  # what the env got is what the agents chose
            np.testing.assert_array_equal(act[slot[a]], np.asarray(actions[a], act.dtype))
        raw_obs, state, raw_rew, raw_term, raw_trunc, _ = raw_step(keys[-1], state, act, params)
        raw_obs, raw_rew = np.asarray(raw_obs), np.asarray(raw_rew)
        raw_term, raw_trunc = np.asarray(raw_term), np.asarray(raw_trunc)
        alive = np.asarray(env.alive_of(state))
        assert set(obs) == set(rew) == set(term) == set(trunc) == set(live)
        for a in live:
            i = slot[a]
            want = raw_obs[i] if alive[i] else np.zeros_like(raw_obs[i])
            np.testing.assert_allclose(obs[a], want, **tol, err_msg=f"{a}, step {steps}")
            np.testing.assert_allclose(rew[a], raw_rew[i], **tol, err_msg=f"{a}, step {steps}")
            assert term[a] == bool(raw_term[i] or not alive[i]), (a, steps)
            assert trunc[a] == bool(raw_trunc[i]), (a, steps)
            died += int(not alive[i])
        ended = bool(np.all(raw_term | raw_trunc | ~alive))
        assert ended == (not adapter.agents), steps  # the adapter ends the episode with the env
    horizon = int(getattr(params, "max_steps", 0) or env.max_steps)
    assert 1 < steps <= horizon
    if case.startswith("tiny-"):
        assert steps == horizon and died == 2  # agent_1 dies on step 3, agent_3 on step 5


def test_an_env_id_builds_the_scenario_and_bad_arguments_are_named() -> None:
    adapter = PettingZooParallelEnv("foraging-v0", num_agents=4)
    want = stigmax.make("foraging-v0", num_agents=4)
    assert type(adapter.env) is type(want) and adapter.env.config == want.config
    assert adapter.possible_agents == [f"agent_{i}" for i in range(4)]
    assert adapter.metadata["name"] == "foraging-v0"
    # Every registered case of this module is built this way (_env) and passes the API and seed
    # tests above.
    with pytest.raises(
        ValueError, match=r"unknown env id 'foraging-v9'; registered: .*foraging-v0"
    ):
        PettingZooParallelEnv("foraging-v9")
    with pytest.raises(ValueError, match=r"unknown key 'num_agent'.*num_agents"):
        PettingZooParallelEnv("foraging-v0", num_agent=4)
    with pytest.raises(
        TypeError,
        match=r"'env' must be a stigmax MultiAgentEnv or a registered env id .*got dict",
    ):
        PettingZooParallelEnv({"env": "foraging-v0"})  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"got PettingZooParallelEnv"):
        PettingZooParallelEnv(adapter)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"overrides \['num_agents'\] are for an env id"):
        PettingZooParallelEnv(_env("tiny-discrete"), num_agents=4)


# ---------------------------------------------------------------------------- adapter semantics


def _noop(env: PettingZooParallelEnv) -> dict[str, int]:
    return dict.fromkeys(env.agents, 0)


def test_agents_shrink_as_agents_die_and_episode_truncates() -> None:
    env = PettingZooParallelEnv(_env("tiny-discrete"))
    assert env.possible_agents == [f"agent_{i}" for i in range(5)]
    env.reset(seed=0)
    assert env.agents == env.possible_agents
    seen_agents = []
    for t in range(1, 13):
        live = list(env.agents)
        obs, rew, term, trunc, infos = env.step(_noop(env))
        assert set(obs) == set(rew) == set(term) == set(trunc) == set(infos) == set(live)
        seen_agents.append(list(env.agents))
        for agent, finished in term.items():
            slot = int(agent.split("_")[1])
            assert finished == (slot % 2 == 1 and t == 2 + slot), (t, agent)
        if t < 12:
            assert not any(trunc.values())
    # seen_agents[t - 1] is the list after step t
    assert seen_agents[1] == env.possible_agents  # nobody dies before step 3
    assert seen_agents[2] == ["agent_0", "agent_2", "agent_3", "agent_4"]  # agent_1 on step 3
    assert seen_agents[4] == ["agent_0", "agent_2", "agent_4"]  # agent_3 on step 5
    assert all(trunc.values()) and set(trunc) == {"agent_0", "agent_2", "agent_4"}
    assert env.agents == []
    assert set(infos["agent_0"]["metrics"]) == {"mean_abs_pos", "alive"}
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    assert env.agents == env.possible_agents


def test_missing_actions_take_the_zero_action() -> None:
    a, b = (PettingZooParallelEnv(_env("tiny-discrete")) for _ in range(2))
    a.reset(seed=5)
    b.reset(seed=5)
    for _ in range(6):
        out_a = a.step(_noop(a))
        out_b = b.step({"agent_0": 0})
        np.testing.assert_array_equal(out_a[0]["agent_2"], out_b[0]["agent_2"])
        assert out_a[1] == out_b[1]


def test_missing_actions_without_a_zero_action_raise() -> None:
    env = PettingZooParallelEnv(_env("tiny-box_nozero"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no action for live agents"):
        env.step({"agent_0": np.array([0.7], np.float32)})
    env.step({a: np.array([0.7]) for a in env.agents})  # float64 is accepted and cast


def test_actions_for_finished_agents_are_ignored_and_bad_actions_rejected() -> None:
    env = PettingZooParallelEnv(_env("tiny-discrete"))
    env.reset(seed=0)
    for _ in range(3):
        env.step(_noop(env))
    assert "agent_1" not in env.agents
    env.step({**_noop(env), "agent_1": 2})  # dead: ignored
    with pytest.raises(ValueError, match="outside"):
        env.step({**_noop(env), "agent_0": 7})
    with pytest.raises(ValueError, match="integer"):
        env.step({**_noop(env), "agent_0": 1.5})
    with pytest.raises(KeyError, match="unknown agent"):
        env.step({"agent_99": 0})
    with pytest.raises(KeyError):
        env.action_space("nobody")


def test_seeding_is_reproducible() -> None:
    def rollout(seed: int | None, env: PettingZooParallelEnv) -> list[float]:
        env.reset(seed=seed)
        out = []
        while env.agents:
            _, rew, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
            out.extend(rew.values())
        return out

    x, y = (PettingZooParallelEnv(_env("tiny-discrete")) for _ in range(2))
    assert rollout(12, x) != rollout(11, x)
    assert rollout(11, x) == rollout(11, y)
    # An unseeded reset continues the seeded stream, so sequences of episodes are reproducible too.
    assert rollout(None, x) == rollout(None, y)
    with pytest.raises(ValueError, match="seed"):
        x.reset(seed=-1)


def test_spaces_are_cached_gymnasium_spaces() -> None:
    env = PettingZooParallelEnv(_env("tiny-box"))
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
    assert env.action_space("agent_0") is not env.action_space("agent_1")
    assert env.metadata == {"render_modes": ["rgb_array"], "name": "tiny-v0"}


def test_render_state_and_errors() -> None:
    env = PettingZooParallelEnv(_env("tiny-discrete"), render_mode="rgb_array")
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=1)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (256, 512, 3)
    state = env.state()
    assert state.shape == (5, 5) and env.state_space.contains(state)
    with pytest.warns(UserWarning, match="render_mode"):
        assert PettingZooParallelEnv(_env("tiny-discrete")).render() is None
    with pytest.raises(ValueError, match="render_mode"):
        PettingZooParallelEnv(_env("tiny-discrete"), render_mode="human")


@pytest.mark.parametrize("case", REGISTERED)
def test_render_registered(case: str) -> None:
    env = PettingZooParallelEnv(_env(case), render_mode="rgb_array")
    env.reset(seed=0)
    env.step({a: env.action_space(a).sample() for a in env.agents})
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and max(frame.shape[:2]) == 512
