"""API conformance of every registered scenario (stigmax.core.env) and the FrameStack wrapper.

Compiles dominate the run time on CPU, so every env is built once per session with small settings, its
functions are jitted once (with light XLA optimisation), params are always passed explicitly (they are
traced: changing ``max_steps`` or ``agent_loss`` reuses the compiled step) and random keys/actions are
numpy arrays indexed in Python (indexing a jax array by a Python int compiles once per index).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import stigmax
from fast_jit import fast_jit
from stigmax.core import params as P
from stigmax.core.env import EnvState, MultiAgentEnv
from stigmax.core.spaces import Box, Discrete
from stigmax.wrappers import FrameStack

ENV_IDS = stigmax.list_envs()

# Small settings, applied where the scenario has the key.
SMALL = {"num_agents": 4, "max_steps": 30}
EXTRA = {
    "foraging-v0": {
        "grid_size": 16,
        "coverage_cells": 8,
        "num_food_sources": 2,
        "num_active_sources": 2,
        "items_per_source": 4,
        "max_circle_obstacles": 2,
        "num_circle_obstacles": 2,
        "max_rect_obstacles": 1,
        "num_rect_obstacles": 1,
    },
    # Random actions crash or scatter drones within a few dozen steps; these tests need episodes
    # that end only by the time limit or agent loss.
    "flocking-v0": {
        "end_on_collision": False,
        "end_on_disintegration": False,
        "max_circle_obstacles": 2,
        "num_circle_obstacles": 2,
        "max_rect_obstacles": 1,
        "num_rect_obstacles": 1,
    },
    # A 12 x 12 grid keeps the maps, the SPF correlation and their compiles small.
    "search-track-v0": {"grid_size": 12},
}
B = 3  # batch size for vmap / step_batch
T_MAX = 320  # longest rollout

pytestmark = pytest.mark.xdist_group("env_api")  # share the compiled envs under --dist loadgroup


def keys(seed: int, num: int) -> np.ndarray:
    """``num`` raw uint32 PRNG keys as a numpy array."""
    return np.asarray(jax.random.split(jax.random.PRNGKey(seed), num))


class Compiled:
    """An env with small settings and its jitted functions, shared by all tests."""

    def __init__(self, env_id: str, wrap=None):
        base = stigmax.make(env_id)
        known = set(P.field_names(base.config)) | set(P.field_names(base.default_params))
        wanted = {**SMALL, **EXTRA.get(env_id, {})}
        self.overrides = {k: v for k, v in wanted.items() if k in known}
        self.env = stigmax.make(env_id, **self.overrides)
        # Float leaves of two different programs agree to this (search-track's SPF goes through an
        # FFT, whose float32 round-off, ~1e-6 of its unit range, depends on the batch shape).
        self.atol = FLOAT_ATOL.get(env_id, 1e-6)
        if wrap is not None:
            self.env = wrap(self.env)
        env = self.env
        self.params = env.default_params
        self.param_names = set(P.field_names(self.params))
        self.n = env.num_agents
        self.obs_space = env.observation_space(self.params)
        self.act_space = env.action_space(self.params)
        self.reset = fast_jit(env.reset)
        self.step = fast_jit(env.step)
        self.reset_batch = fast_jit(env.reset_batch)
        self.vstep = fast_jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
        self.step_batch = fast_jit(env.step_batch)
        self.global_state = fast_jit(env.global_state)
        space, n = self.act_space, self.n
        sample = fast_jit(jax.vmap(lambda k: space.sample(k, n)))
        actions = np.asarray(sample(keys(1, T_MAX * (B + 1))))
        self.actions = actions[:T_MAX]  # (T, N, *act)
        self.batch_actions = actions[T_MAX:].reshape(T_MAX, B, *actions.shape[1:])

    def with_params(self, optional: dict[str, Any] | None = None, **changes: Any):
        """Params with ``changes`` (skips the test if a key is missing) and the ``optional`` ones
        the scenario has."""
        missing = set(changes) - self.param_names
        if missing:
            pytest.skip(f"{self.env.env_id} has no params {sorted(missing)}")
        extra = {k: v for k, v in (optional or {}).items() if k in self.param_names}
        return self.env.replace_params(self.params, **changes, **extra)

    def rollout(self, seed: int, steps: int, params=None, actions=None):
        """Unbatched: ``((obs0, state0), [(obs, state, reward, terminated, truncated, info), ...])``."""
        params = self.params if params is None else params
        actions = self.actions if actions is None else actions
        ks = keys(seed, steps + 1)
        obs, state = self.reset(ks[0], params)
        first = (obs, state)
        out = []
        for t in range(steps):
            res = self.step(ks[t + 1], state, actions[t], params)
            out.append(res)
            state = res[1]
        return first, out


FLOAT_ATOL = {"search-track-v0": 1e-5}


@functools.cache
def compiled(env_id: str) -> Compiled:
    return Compiled(env_id)


@functools.cache
def stacked(env_id: str) -> Compiled:
    return Compiled(env_id, wrap=lambda env: FrameStack(env, num_frames=3))


# ----------------------------------------------------------------------------- tree helpers
def _np(x):
    if jnp.issubdtype(getattr(x, "dtype", np.float32), jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.asarray(x)


def assert_tree_equal(a, b, what="", exact=True, atol=1e-6):
    """Leaf-by-leaf equality. ``exact=False`` allows float leaves a few ulp apart (``atol``): two
    different compiled programs (batched and unbatched, say) may round a float op differently; the
    same program on the same input must agree bit for bit (``exact=True``)."""
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb, what
    for i, (x, y) in enumerate(zip(la, lb, strict=True)):
        x, y = _np(x), _np(y)
        assert x.shape == y.shape and x.dtype == y.dtype, (what, i)
        if exact or not jnp.issubdtype(x.dtype, jnp.floating):
            assert np.array_equal(x, y, equal_nan=True), (what, i, np.argwhere(x != y)[:5])
        else:
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=atol, err_msg=f"{what} leaf {i}")


def tree_equal(a, b) -> bool:
    try:
        assert_tree_equal(a, b)
    except AssertionError:
        return False
    return True


def tree_index(tree, i):
    # numpy indexing: a jax array indexed by a Python int compiles once per index.
    return jax.tree_util.tree_map(lambda x: _np(x)[i], tree)


def tree_stack(trees):
    return jax.tree_util.tree_map(lambda *xs: np.stack([_np(x) for x in xs]), *trees)


def finite_metrics(env, metrics: dict) -> dict:
    """The metrics that must always be finite: all but the env's ``nan_metrics`` (NaN until their
    event happens), which must never be infinite."""
    for name, value in metrics.items():
        if name.startswith(env.nan_metrics):
            assert not np.any(np.isinf(_np(value))), name
    return {k: v for k, v in metrics.items() if not k.startswith(env.nan_metrics)}


def tree_finite(tree) -> bool:
    return all(
        np.all(np.isfinite(_np(x)))
        for x in jax.tree_util.tree_leaves(tree)
        if jnp.issubdtype(_np(x).dtype, jnp.floating)
    )


def tree_signature(tree):
    return jax.tree_util.tree_map(lambda x: (jnp.shape(x), _np(x).dtype), tree)


def time_of(state):
    while not hasattr(state, "time"):
        state = state.inner  # wrappers
    return int(np.asarray(state.time))


# ----------------------------------------------------------------------------- basic API
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reset_shapes_dtypes_and_spaces(env_id):
    fx = compiled(env_id)
    obs, state = fx.reset(keys(0, 1)[0], fx.params)
    n = fx.n
    assert n == fx.env.num_agents == fx.overrides.get("num_agents", n)
    assert obs.shape == (n, *fx.obs_space.shape) and obs.dtype == jnp.float32
    assert len(fx.obs_space.shape) == 1  # (N, obs_dim)
    assert bool(fx.obs_space.contains(obs))
    alive = fx.env.alive_of(state)
    assert alive.shape == (n,) and alive.dtype == jnp.bool_
    assert time_of(state) == 0
    gs = fx.global_state(state, fx.params)
    assert gs.ndim == 2 and gs.shape[0] == n and gs.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(gs)))
    assert tree_finite(state)
    assert fx.actions.shape[1:] == (n, *fx.act_space.shape)
    assert bool(fx.act_space.contains(jnp.asarray(fx.actions)))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_step_shapes_dtypes_and_info(env_id):
    fx = compiled(env_id)
    (obs0, state0), out = fx.rollout(0, 3)
    n = fx.n
    for t, (obs, state, reward, terminated, truncated, info) in enumerate(out, start=1):
        assert obs.shape == obs0.shape and obs.dtype == jnp.float32
        assert bool(fx.obs_space.contains(obs))
        assert reward.shape == (n,) and reward.dtype == jnp.float32
        assert terminated.shape == (n,) and terminated.dtype == jnp.bool_
        assert truncated.shape == (n,) and truncated.dtype == jnp.bool_
        assert {"episode_done", "final_observation", "metrics"} <= set(info)
        assert info["episode_done"].shape == () and info["episode_done"].dtype == jnp.bool_
        assert info["final_observation"].shape == obs.shape
        assert info["final_observation"].dtype == jnp.float32
        assert isinstance(info["metrics"], dict) and info["metrics"]
        for name, value in info["metrics"].items():
            assert jnp.shape(value) == ()
            assert np.isfinite(float(value)) or (
                name.startswith(fx.env.nan_metrics) and np.isnan(float(value))
            ), name
        # The state keeps its structure, shapes and dtypes (a scan carry needs that).
        assert tree_signature(state) == tree_signature(state0)
        gs = fx.global_state(state, fx.params)
        assert gs.shape == fx.global_state(state0, fx.params).shape
        # No episode ended: the final observation is the observation.
        assert not bool(info["episode_done"])
        assert np.array_equal(np.asarray(info["final_observation"]), np.asarray(obs))
        # ... and the final global state is the global state of the state returned.
        np.testing.assert_array_equal(np.asarray(info["final_global_state"]), np.asarray(gs))
        assert time_of(state) == t


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_batched_reset_and_vmapped_step_agree_with_single_env(env_id):
    """``reset_batch`` (the ``vmap`` of reset) and ``jit(vmap(step))`` against one env at a time."""
    fx = compiled(env_id)
    ks = keys(3, 2 * B)
    obs_b, states_b = fx.reset_batch(ks[:B], fx.params)
    assert obs_b.shape == (B, fx.n, *fx.obs_space.shape)
    for i in range(B):
        obs, state = fx.reset(ks[i], fx.params)
        assert_tree_equal(
            (obs_b[i], tree_index(states_b, i)),
            (obs, state),
            f"reset {i}",
            exact=False,
            atol=fx.atol,
        )
    out_b = fx.vstep(ks[B:], states_b, fx.batch_actions[0], fx.params)
    assert out_b[2].shape == (B, fx.n) and out_b[3].shape == (B, fx.n)
    assert out_b[5]["episode_done"].shape == (B,)
    for i in range(B):
        out = fx.step(ks[B + i], tree_index(states_b, i), fx.batch_actions[0, i], fx.params)
        assert_tree_equal(tree_index(out_b, i), out, f"step {i}", exact=False, atol=fx.atol)
    # Different keys give different episodes.
    assert not np.array_equal(np.asarray(obs_b[0]), np.asarray(obs_b[1]))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_key_same_trajectory_different_key_different(env_id):
    fx = compiled(env_id)
    first_a, out_a = fx.rollout(5, 12)
    first_b, out_b = fx.rollout(5, 12)
    assert_tree_equal(first_a, first_b, "reset")
    assert_tree_equal(out_a, out_b, "trajectory")
    first_c, out_c = fx.rollout(6, 12)
    assert not tree_equal(first_a[1], first_c[1])
    assert not np.array_equal(np.asarray(first_a[0]), np.asarray(first_c[0]))
    assert not tree_equal([o[1] for o in out_a], [o[1] for o in out_c])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_long_random_rollout_stays_finite_and_resets(env_id):
    fx = compiled(env_id)
    params = fx.with_params(max_steps=100)
    (obs, state), out = fx.rollout(7, 300, params=params)
    assert np.all(np.isfinite(np.asarray(obs)))
    prev_time, dones = 0, 0
    for t, (obs, state, reward, _, _, info) in enumerate(out):
        assert np.all(np.isfinite(np.asarray(obs))), t
        assert np.all(np.isfinite(np.asarray(reward))), t
        assert np.all(np.isfinite(np.asarray(info["final_observation"]))), t
        assert tree_finite(finite_metrics(fx.env, info["metrics"])), t
        if t % 10 == 0 or bool(info["episode_done"]):
            assert tree_finite(state), t
            gs = np.asarray(fx.global_state(state, params))
            assert np.all(np.isfinite(gs)), t
            assert bool(fx.obs_space.contains(obs)), t
        now = time_of(state)
        if bool(info["episode_done"]):
            dones += 1
            assert now == 0
        else:
            assert now == prev_time + 1 and now < 100
        prev_time = now
    assert dones >= 3  # three truncations at least (steps 100, 200, 300)
    assert bool(out[-1][5]["episode_done"]) or dones > 3


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_auto_reset_exactly_at_max_steps(env_id):
    fx = compiled(env_id)
    params = fx.with_params(max_steps=30)
    steps = 30
    ks = keys(8, steps + 1)
    _, state = fx.reset(ks[0], params)
    for t in range(1, steps + 1):
        new_obs, new_state, _, _, truncated, info = fx.step(ks[t], state, fx.actions[t], params)
        done = bool(info["episode_done"])
        if t < steps:
            assert not done, t
            assert not np.any(np.asarray(truncated)), t
            assert time_of(new_state) == t
            assert np.array_equal(np.asarray(info["final_observation"]), np.asarray(new_obs))
        else:
            assert done
            assert np.all(np.asarray(truncated))
            assert time_of(new_state) == 0
            # The new episode is what reset gives with the step's reset key (up to float rounding
            # between the two programs) ...
            key_reset = jax.random.split(jnp.asarray(ks[t]))[1]
            obs_r, state_r = fx.reset(key_reset, params)
            assert_tree_equal(
                (new_obs, new_state), (obs_r, state_r), "auto-reset", exact=False, atol=fx.atol
            )
            # ... while the final observation still belongs to the old one.
            assert not np.array_equal(np.asarray(info["final_observation"]), np.asarray(new_obs))
        state = new_state


def _staggered_states(fx, params, seed, offsets):
    """A batch whose envs are ``offsets`` steps into their episodes."""
    ks = keys(seed, len(offsets) * (max(offsets) + 1))
    states = []
    for i, offset in enumerate(offsets):
        _, state = fx.reset(ks[i], params)
        for t in range(offset):
            _, state, *_ = fx.step(ks[len(offsets) + t], state, fx.actions[t], params)
        assert time_of(state) == offset
        states.append(state)
    return tree_stack(states)


def _compare_batch_paths(fx, params, states, seed, steps):
    """Steps both batch paths from the same states; returns the per-step ``episode_done`` patterns.

    Both paths start every step from the ``vmap(step)`` state: the two programs may round floats
    (the pheromone scatter-add, say) an ulp apart, and over many steps such ulps could flip a
    discrete event and make the trajectories part for no fault of either.
    """
    ks = keys(seed, steps * B).reshape(steps, B, -1)
    pattern = []
    for t in range(steps):
        out_v = fx.vstep(ks[t], states, fx.batch_actions[t], params)
        out_b = fx.step_batch(ks[t], states, fx.batch_actions[t], params)
        assert_tree_equal(out_b, out_v, f"step {t}", exact=False, atol=fx.atol)
        states = out_v[1]
        pattern.append(np.asarray(out_v[5]["episode_done"]))
    return np.array(pattern)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_step_batch_matches_vmap_step_with_staggered_resets(env_id):
    fx = compiled(env_id)
    params = fx.with_params(max_steps=30)
    states = _staggered_states(fx, params, 9, offsets=(0, 10, 20))
    pattern = _compare_batch_paths(fx, params, states, 10, steps=35)
    # Env 2 ends at step 10, env 1 at 20, env 0 at 30: each time alone, the others running on.
    np.testing.assert_array_equal(np.nonzero(pattern[:, 2])[0], [9])
    np.testing.assert_array_equal(np.nonzero(pattern[:, 1])[0], [19])
    np.testing.assert_array_equal(np.nonzero(pattern[:, 0])[0], [29])
    assert not pattern[:9].any()  # no env ended before step 10


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_step_batch_matches_vmap_step_with_early_terminations(env_id):
    fx = compiled(env_id)
    params = fx.with_params(max_steps=30, agent_loss=1.0)
    _, states = fx.reset_batch(keys(11, B), params)
    pattern = _compare_batch_paths(fx, params, states, 12, steps=40)
    # Losing every agent ends episodes at random steps before max_steps, so envs desynchronise.
    per_step = pattern.sum(1)
    assert np.any((per_step > 0) & (per_step < B))
    first_end = pattern.argmax(0)
    assert np.all(pattern.any(0)) and np.all(first_end < 29)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_batches_over_params_match_single_envs(env_id):
    """``params_batched``: each env of the batch runs with its own params (a sweep, one compile)."""
    fx = compiled(env_id)
    plist = [fx.with_params(max_steps=m) for m in (5, 30, 8)]
    batched = jax.tree_util.tree_map(lambda *xs: jnp.asarray(xs), *plist)
    reset = fast_jit(lambda k, p: fx.env.reset_batch(k, p, params_batched=True))
    step = fast_jit(lambda k, s, a, p: fx.env.step_batch(k, s, a, p, params_batched=True))
    obs, states = reset(keys(19, B), batched)
    for i in range(B):
        want = fx.reset(keys(19, B)[i], plist[i])
        assert_tree_equal(
            (obs[i], tree_index(states, i)), want, f"reset {i}", exact=False, atol=fx.atol
        )
    steps = 12
    ks = keys(20, steps * B).reshape(steps, B, -1)
    pattern = []
    for t in range(steps):
        out = step(ks[t], states, fx.batch_actions[t], batched)
        for i in range(B):
            want = fx.step(ks[t, i], tree_index(states, i), fx.batch_actions[t, i], plist[i])
            assert_tree_equal(
                tree_index(out, i), want, f"step {t} env {i}", exact=False, atol=fx.atol
            )
        states = out[1]
        pattern.append(np.asarray(out[5]["episode_done"]))
    np.testing.assert_array_equal(np.nonzero(np.array(pattern)[:, 0])[0], [4, 9])
    np.testing.assert_array_equal(np.nonzero(np.array(pattern)[:, 2])[0], [7])
    assert not np.array(pattern)[:, 1].any()


# ----------------------------------------------------------------------------- alive mask
# A team reward hands every slot a share of the team's reward (and a long reach makes pickups, then
# carrying progress, reward the team on most steps): only the base class's mask keeps the dead at zero.
TEAM = {"team_reward": 0.5, "pickup_radius": 10.0}


def _dead_actions(fx, actions, dead):
    """``actions`` with every dead row replaced by another valid action."""
    changed = actions.copy()
    for i in np.nonzero(dead)[0]:
        changed[i] = next(a for a in fx.actions[:, i] if not np.array_equal(a, actions[i]))
    return changed


def _check_alive_mask(fx, params, seed, steps):
    """Dead agents observe zeros, earn nothing, are terminated and their actions change nothing.

    Returns the number of alive agents after each step (before any auto-reset).
    """
    ks = keys(seed, steps + 1)
    obs, state = fx.reset(ks[0], params)
    alive = np.asarray(fx.env.alive_of(state))
    assert np.all(np.asarray(obs)[~alive] == 0.0)
    counts, checked_actions, rewarded = [], 0, 0
    for t in range(steps):
        action = fx.actions[t]
        out = fx.step(ks[t + 1], state, action, params)
        new_obs, new_state, reward, terminated, _, info = out
        done = bool(info["episode_done"])
        was_dead = ~alive
        assert np.all(np.asarray(reward)[was_dead] == 0.0), t
        rewarded += bool(was_dead.any() and np.any(np.asarray(reward)[~was_dead] != 0.0))
        final = np.asarray(info["final_observation"])
        if not done:
            now_alive = np.asarray(fx.env.alive_of(new_state))
            assert np.all(now_alive <= alive), t  # nobody comes back within an episode
            dead_now = ~now_alive
            assert np.all(np.asarray(new_obs)[dead_now] == 0.0), t
            counts.append(int(now_alive.sum()))
        else:
            # The state already belongs to the next episode; the step's flags describe the old one.
            dead_now = was_dead
            counts.append(int((~np.asarray(terminated)).sum()))
        assert np.all(final[dead_now] == 0.0), t
        assert np.all(np.asarray(terminated)[dead_now]), t
        if was_dead.any():
            changed = _dead_actions(fx, action, was_dead)
            assert not np.array_equal(changed, action)
            other = fx.step(ks[t + 1], state, changed, params)
            assert_tree_equal(other, out, f"dead agents' actions at step {t}")
            checked_actions += 1
        obs, state = new_obs, new_state
        alive = np.asarray(fx.env.alive_of(state))
    assert checked_actions > 0
    assert rewarded > 0  # the living earned something while others were dead
    return counts


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_inactive_slots_are_dead_from_the_start(env_id):
    fx = compiled(env_id)
    params = fx.with_params(TEAM, num_active_agents=2, max_steps=30)
    obs, state = fx.reset(keys(13, 1)[0], params)
    alive = np.asarray(fx.env.alive_of(state))
    np.testing.assert_array_equal(alive, [True, True, False, False])
    assert np.all(np.asarray(obs)[2:] == 0.0) and np.any(np.asarray(obs)[:2] != 0.0)
    counts = _check_alive_mask(fx, params, 13, steps=35)  # across the auto-reset at 30
    assert counts == [2] * 35


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_agent_loss_kills_every_agent_during_the_episode(env_id):
    fx = compiled(env_id)
    params = fx.with_params(TEAM, agent_loss=1.0, max_steps=30)
    counts = _check_alive_mask(fx, params, 14, steps=30)
    assert 0 in counts  # all lost before max_steps: the episode ended by termination
    assert any(0 < c < fx.n for c in counts)  # and some steps had a partly dead swarm


@struct.dataclass
class _TinyState(EnvState):
    pos: jax.Array  # (N,)


class _TinyEnv(MultiAgentEnv):
    """A raw step_env that rewards, observes and never terminates anyone, dead or alive: what the
    caller sees of dead agents is the base class's doing. Agent ``i`` is lost at step ``2 + i``."""

    env_id = "tiny-v0"
    n = 3

    def __init__(self):
        self.config = None
        self._default_params = {"max_steps": 6}

    @property
    def num_agents(self):
        return self.n

    def _obs(self, state):
        t = jnp.broadcast_to(state.time.astype(jnp.float32) + 1.0, (self.n,))
        return jnp.stack([state.pos, t], -1)

    def reset_env(self, key, params):
        pos = jax.random.uniform(key, (self.n,), minval=1.0, maxval=2.0)
        state = _TinyState(time=jnp.int32(0), alive=jnp.ones(self.n, bool), pos=pos)
        return self._obs(state), state

    def step_env(self, key, state, actions, params):
        time = state.time + 1
        alive = state.alive & (time < 2 + jnp.arange(self.n))
        new = _TinyState(time=time, alive=alive, pos=state.pos + actions.astype(jnp.float32))
        ones = jnp.ones(self.n, jnp.float32)
        trunc = jnp.broadcast_to(time >= params["max_steps"], (self.n,))
        return self._obs(new), new, ones, jnp.zeros(self.n, bool), trunc, {"metrics": {}}

    def global_state(self, state, params=None):
        return self._obs(state)

    def observation_space(self, params=None):
        return Box(-jnp.inf, jnp.inf, (2,))

    def action_space(self, params=None):
        return Discrete(3)


def test_base_class_masks_dead_agents_and_resets_when_all_are_lost():
    env = _TinyEnv()
    step, p = jax.jit(env.step), env.default_params
    obs, state = jax.jit(env.reset)(keys(21, 1)[0], p)
    acts = jnp.ones(3, jnp.int32)
    want_alive = [[1, 1, 1], [0, 1, 1], [0, 0, 1], [0, 0, 0]]
    for t, alive in enumerate(want_alive, start=1):
        was = np.asarray(state.alive)
        obs, state, reward, term, trunc, info = step(keys(22, 5)[t], state, acts, p)
        alive = np.array(alive, bool)
        final = np.asarray(info["final_observation"])
        assert np.all(final[~alive] == 0.0) and np.all(final[alive] != 0.0), t
        # Paid while alive, including on the step an agent is lost; nothing once dead.
        np.testing.assert_array_equal(np.asarray(reward), was.astype(np.float32))
        np.testing.assert_array_equal(np.asarray(term), ~alive)
        assert not np.any(np.asarray(trunc))
        assert bool(info["episode_done"]) == (t == 4)
        if t < 4:
            np.testing.assert_array_equal(np.asarray(state.alive), alive)
            np.testing.assert_array_equal(np.asarray(obs), final)
    # Everyone lost at step 4: a fresh episode, all alive and observed again.
    assert int(state.time) == 0 and np.all(np.asarray(state.alive))
    assert np.all(np.asarray(obs)[:, 1] == 1.0)
    # step_batch: the same masking, one env of the batch resetting alone.
    states = tree_stack([jax.jit(env.reset)(k, p)[1] for k in keys(23, 2)])
    states = states.replace(
        time=np.array([0, 3], np.int32), alive=np.array([[1, 1, 1], [0, 0, 1]], bool)
    )
    obs, new, reward, term, trunc, info = jax.jit(env.step_batch)(
        keys(24, 2), states, jnp.ones((2, 3), jnp.int32), p
    )
    np.testing.assert_array_equal(np.asarray(info["episode_done"]), [False, True])
    np.testing.assert_array_equal(np.asarray(reward), [[1, 1, 1], [0, 0, 1]])
    np.testing.assert_array_equal(np.asarray(term), [[False, False, False], [True, True, True]])
    np.testing.assert_array_equal(np.asarray(new.time), [1, 0])
    assert np.all(np.asarray(info["final_observation"])[1] == 0.0)
    assert np.all(np.asarray(obs) != 0.0)


def test_foraging_dead_agents_global_state_is_zero():
    fx = compiled("foraging-v0")
    params = fx.with_params(num_active_agents=3)
    _, state = fx.reset(keys(15, 1)[0], params)
    gs = np.asarray(fx.global_state(state, params))
    assert np.all(gs[3] == 0.0) and np.any(gs[:3] != 0.0)


# ----------------------------------------------------------------------------- FrameStack
FLAT_IDS = [i for i in ENV_IDS if len(stigmax.make(i).observation_space().shape) == 1]


def test_frame_stack_rejects_bad_num_frames():
    with pytest.raises(ValueError, match="num_frames"):
        FrameStack(stigmax.make("foraging-v0", num_agents=2), num_frames=0)


def test_frame_stack_foraging_has_69_features():
    fs = stacked("foraging-v0")
    assert fs.obs_space.shape == (69,)
    obs, _ = fs.reset(keys(16, 1)[0], fs.params)
    assert obs.shape == (SMALL["num_agents"], 3 * 23)


@pytest.mark.parametrize("env_id", FLAT_IDS)
def test_frame_stack_newest_last_and_refilled_on_reset(env_id):
    fs, inner = stacked(env_id), compiled(env_id)
    assert fs.params == inner.params
    d = inner.obs_space.shape[0]
    params = fs.with_params(max_steps=12)
    steps = 16
    ks = keys(17, steps + 1)
    obs, state = fs.reset(ks[0], params)
    obs_i, state_i = inner.reset(ks[0], params)
    assert obs.shape == (fs.n, 3 * d)
    stack = np.asarray(obs).reshape(fs.n, 3, d)
    for k in range(3):  # three copies of the first observation
        np.testing.assert_array_equal(stack[:, k], stack[:, -1])
    np.testing.assert_allclose(stack[:, -1], np.asarray(obs_i), rtol=1e-6, atol=1e-6)
    assert_tree_equal(state.inner, state_i, "reset", exact=False)
    resets = 0
    for t in range(1, steps + 1):
        prev = stack
        # The wrapped env from the same inner state with the same key (see _compare_batch_paths).
        out_i = inner.step(ks[t], state.inner, fs.actions[t], params)
        obs, state, reward, term, trunc, info = fs.step(ks[t], state, fs.actions[t], params)
        obs_i, state_i, _, _, _, info_i = out_i
        assert_tree_equal((state.inner, reward, term, trunc), out_i[1:5], f"step {t}", exact=False)
        stack = np.asarray(obs).reshape(fs.n, 3, d)
        final = np.asarray(info["final_observation"]).reshape(fs.n, 3, d)
        np.testing.assert_allclose(stack[:, -1], np.asarray(obs_i), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(
            final[:, -1], np.asarray(info_i["final_observation"]), rtol=1e-6, atol=1e-6
        )
        # The old episode's frames shift by one, oldest first, newest last.
        np.testing.assert_array_equal(final[:, :2], prev[:, 1:])
        if bool(info["episode_done"]):
            resets += 1
            # A fresh episode: three copies of its first observation.
            for k in range(3):
                np.testing.assert_array_equal(stack[:, k], stack[:, -1])
            assert not np.array_equal(stack[:, 0], final[:, -1])
        else:
            np.testing.assert_array_equal(stack, final)
    assert resets == 1
    assert time_of(state) == steps - 12


@pytest.mark.parametrize("env_id", FLAT_IDS)
def test_frame_stack_keeps_the_alive_mask(env_id):
    fs = stacked(env_id)
    params = fs.with_params(num_active_agents=2)
    obs, state = fs.reset(keys(18, 1)[0], params)
    assert np.all(np.asarray(obs)[2:] == 0.0)
    out = fs.step(keys(18, 2)[1], state, fs.actions[0], params)
    assert np.all(np.asarray(out[0])[2:] == 0.0) and np.all(np.asarray(out[2])[2:] == 0.0)
    assert np.all(np.asarray(out[3])[2:])
    np.testing.assert_allclose(
        np.asarray(fs.global_state(out[1], params)),
        np.asarray(compiled(env_id).global_state(out[1].inner, params)),
        rtol=1e-6,
        atol=1e-6,
    )
