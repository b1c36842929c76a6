"""``mpe-simple-spread-v0``: shapes, determinism, the physics, observation and reward formulas on
hand-built states, and the episode limit. The equivalence with JaxMARL's ``MPE_simple_spread_v3``
is checked step by step outside the suite (``benchmarks/peers/mpe_equivalence.py``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from stigmax.core.policy import make_policy
from stigmax.core.spaces import Box, Discrete
from stigmax.scenarios.mpe import physics
from stigmax.scenarios.mpe.observation import others_index
from stigmax.scenarios.mpe.types import MPEState

ENV = stigmax.make("mpe-simple-spread-v0")
P = ENV.default_params
RESET = jax.jit(ENV.reset)
STEP = jax.jit(ENV.step)
STEP_ENV = jax.jit(ENV.step_env)


def state_of(pos, landmarks, vel=None, time: int = 0) -> MPEState:
    pos = jnp.asarray(pos, jnp.float32)
    n = pos.shape[0]
    return MPEState(
        time=jnp.asarray(time, jnp.int32),
        alive=jnp.ones((n,), bool),
        pos=pos,
        vel=jnp.zeros((n, 2), jnp.float32) if vel is None else jnp.asarray(vel, jnp.float32),
        landmarks=jnp.asarray(landmarks, jnp.float32),
        collisions=jnp.zeros((), jnp.int32),
    )


def test_registered_with_jaxmarl_defaults() -> None:
    assert "mpe-simple-spread-v0" in stigmax.list_envs()
    assert ENV.num_agents == 3 and ENV.config.num_landmarks == 3
    assert ENV.action_space() == Discrete(5)
    assert ENV.observation_space().shape == (18,)
    assert (P.max_steps, P.local_ratio, P.damping, P.dt) == (26, 0.5, 0.25, 0.1)
    assert (P.agent_size, P.landmark_size, P.accel, P.contact_force) == (0.15, 0.05, 5.0, 100.0)
    cont = stigmax.make("mpe-simple-spread-v0", action_type="continuous")
    assert cont.action_space() == Box(low=0.0, high=1.0, shape=(5,))


def test_bad_settings_name_the_field() -> None:
    with pytest.raises(ValueError, match="local_ratio"):
        stigmax.make("mpe-simple-spread-v0", local_ratio=1.5)
    with pytest.raises(ValueError, match="action_type"):
        stigmax.make("mpe-simple-spread-v0", action_type="multidiscrete")


def test_shapes_and_determinism() -> None:
    obs, state = RESET(jax.random.PRNGKey(3))
    assert obs.shape == (3, 18) and obs.dtype == jnp.float32
    assert ENV.global_state(state).shape == (3, 54)
    assert state.pos.shape == (3, 2) and state.landmarks.shape == (3, 2)
    assert np.all(np.abs(np.asarray(state.pos)) <= 1.0)
    np.testing.assert_array_equal(np.asarray(state.vel), 0.0)
    obs2, state2 = RESET(jax.random.PRNGKey(3))
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(obs2))
    obs3, _ = RESET(jax.random.PRNGKey(4))
    assert not np.allclose(np.asarray(obs), np.asarray(obs3))
    a = jnp.array([1, 2, 4], jnp.int32)
    out1 = STEP(jax.random.PRNGKey(5), state, a)
    out2 = STEP(jax.random.PRNGKey(9), state2, a)  # the dynamics draw nothing
    for x, y in zip(
        jax.tree_util.tree_leaves(out1[:5]), jax.tree_util.tree_leaves(out2[:5]), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    obs, _, reward, terminated, truncated, _ = out1
    assert obs.shape == (3, 18) and reward.shape == (3,)
    assert terminated.shape == truncated.shape == (3,)


def test_reset_draws_like_jaxmarl() -> None:
    """Agents from the first half of ``split(key)``, landmarks from the second, uniform in
    [-1, 1]^2: the draws of JaxMARL's reset for the same key."""
    key = jax.random.PRNGKey(11)
    _, state = RESET(key)
    k_a, k_l = jax.random.split(key)
    np.testing.assert_array_equal(
        np.asarray(state.pos), np.asarray(jax.random.uniform(k_a, (3, 2), minval=-1.0, maxval=1.0))
    )
    np.testing.assert_array_equal(
        np.asarray(state.landmarks),
        np.asarray(jax.random.uniform(k_l, (3, 2), minval=-1.0, maxval=1.0)),
    )


def test_observation_layout() -> None:
    pos = [[0.1, 0.2], [-0.5, 0.4], [0.9, -0.3]]
    lms = [[1.0, 1.0], [0.0, -1.0], [-1.0, 0.5]]
    vel = [[0.3, -0.1], [0.0, 0.2], [-0.4, 0.0]]
    state = state_of(pos, lms, vel)
    obs = np.asarray(
        jax.jit(lambda s: ENV.step_env(jax.random.PRNGKey(0), s, jnp.zeros(3, jnp.int32), P)[0])(
            state
        )
    )
    # After a no-op step: pos += vel dt, vel *= 0.75 (no contact: agents far apart).
    new_pos = np.asarray(pos) + 0.1 * np.asarray(vel)
    new_vel = 0.75 * np.asarray(vel)
    for i in range(3):
        others = [j for j in range(3) if j != i]
        want = np.concatenate(
            [
                new_vel[i],
                new_pos[i],
                (np.asarray(lms) - new_pos[i]).ravel(),
                (new_pos[others] - new_pos[i]).ravel(),
                np.zeros(4),
            ]
        )
        np.testing.assert_allclose(obs[i], want, atol=1e-6)
    assert others_index(4).tolist() == [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]


def test_global_state_is_every_obs_own_first() -> None:
    obs, state = RESET(jax.random.PRNGKey(2))
    gs = np.asarray(ENV.global_state(state))
    o = np.asarray(obs)
    for i in range(3):
        np.testing.assert_array_equal(gs[i], np.concatenate([o[(i + k) % 3] for k in range(3)]))


@pytest.mark.parametrize(
    ("action", "force"),
    [(0, (0.0, 0.0)), (1, (-5.0, 0.0)), (2, (5.0, 0.0)), (3, (0.0, -5.0)), (4, (0.0, 5.0))],
)
def test_discrete_moves(action: int, force: tuple[float, float]) -> None:
    u = physics.action_force(jnp.array([action]), P, discrete=True)
    np.testing.assert_allclose(np.asarray(u), [force])


def test_continuous_force() -> None:
    a = jnp.array([[0.0, 0.2, 0.9, 0.5, 0.1]])
    np.testing.assert_allclose(
        np.asarray(physics.action_force(a, P, discrete=False)), [[3.5, -2.0]], rtol=1e-6
    )


def test_integration_order_and_damping() -> None:
    """pos moves with the old velocity; the new one is damped, then pushed by force · dt / m."""
    state = state_of(
        [[0.0, 0.0], [5.0, 5.0], [-5.0, 5.0]], [[0, 0]] * 3, [[1.0, 0.0], [0, 0], [0, 0]]
    )
    _, new, *_ = STEP_ENV(jax.random.PRNGKey(0), state, jnp.array([4, 0, 0]), P)
    np.testing.assert_allclose(np.asarray(new.pos[0]), [0.1, 0.0], atol=1e-7)
    np.testing.assert_allclose(np.asarray(new.vel[0]), [0.75, 0.5], atol=1e-7)


def test_contact_force_formula() -> None:
    """Two overlapping agents push apart with contact_force · k · softplus(-(d - 2r) / k)."""
    d = 0.2
    pos = jnp.array([[0.0, 0.0], [d, 0.0], [5.0, 5.0]])
    f = np.asarray(physics.contact_force(pos, P))
    k = P.contact_margin
    mag = P.contact_force * k * np.logaddexp(0.0, -(d - 2 * P.agent_size) / k)
    np.testing.assert_allclose(f[0], [-mag, 0.0], rtol=1e-5)
    np.testing.assert_allclose(f[1], [mag, 0.0], rtol=1e-5)
    assert abs(f[2]).max() < 1e-12  # far away: softplus underflows to 0
    same = np.asarray(physics.contact_force(jnp.array([[0.0, 0.0], [0.0, 0.0]]), P))
    assert np.isfinite(same).all()


def test_reward_formula() -> None:
    """Agents 0 and 1 overlap (one collision each); the landmark distances are known."""
    pos = [[0.0, 0.0], [0.2, 0.0], [2.0, 0.0]]
    lms = [[0.0, 1.0], [2.0, 0.5], [-3.0, 0.0]]
    state = state_of(pos, lms)
    # A no-op step moves nothing except by the contact force, which shows in vel only (pos uses
    # the old, zero velocity).
    _, new, reward, *_ = STEP_ENV(jax.random.PRNGKey(0), state, jnp.zeros(3, jnp.int32), P)
    np.testing.assert_array_equal(np.asarray(new.pos), np.asarray(pos, np.float32))
    shared = -(1.0 + 0.5 + 3.0)
    want = 0.5 * np.array([-1.0, -1.0, 0.0]) + 0.5 * shared
    np.testing.assert_allclose(np.asarray(reward), want, rtol=1e-6)
    local = stigmax.make("mpe-simple-spread-v0", local_ratio=1.0)
    r_local = jax.jit(local.step_env)(
        jax.random.PRNGKey(0), state, jnp.zeros(3, jnp.int32), local.default_params
    )[2]
    np.testing.assert_allclose(np.asarray(r_local), [-1.0, -1.0, 0.0])


def test_episode_limit_and_auto_reset() -> None:
    _, state = RESET(jax.random.PRNGKey(0))
    a = jnp.zeros(3, jnp.int32)
    for t in range(1, 27):
        _obs, state, _reward, terminated, truncated, info = STEP(jax.random.PRNGKey(t), state, a)
        assert not bool(terminated.any())
        assert bool(truncated.all()) == (t == 26) == bool(info["episode_done"])
    assert int(state.time) == 0  # auto-reset after the 26th step
    short = stigmax.make("mpe-simple-spread-v0", max_steps=25)
    _, s = short.reset(jax.random.PRNGKey(0))
    step = jax.jit(short.step_env)
    for t in range(1, 26):
        _, s, _, _, truncated, _ = step(jax.random.PRNGKey(t), s, a, short.default_params)
    assert bool(truncated.all()) and int(s.time) == 25


def test_more_agents_and_metrics() -> None:
    env = stigmax.make("mpe-simple-spread-v0", num_agents=5, num_landmarks=4)
    obs, state = env.reset(jax.random.PRNGKey(1))
    assert obs.shape == (5, 4 + 8 + 16) and env.global_state(state).shape == (5, 5 * 28)
    state = state_of(
        [[0, 0], [0.1, 0], [0.2, 0], [3, 3], [-3, 3]], [[0, 0.05], [3, 3], [9, 9], [-3, 3]]
    )
    _, _new, _, _, _, info = jax.jit(env.step_env)(
        jax.random.PRNGKey(0), state, jnp.zeros(5, jnp.int32), env.default_params
    )
    # Pairs (0, 1), (1, 2) and (0, 2) overlap (distances 0.1, 0.1, 0.2 < 0.3).
    assert float(info["metrics"]["collisions"]) == 3.0
    assert float(info["metrics"]["occupied_landmarks"]) == pytest.approx(3 / 4)


def test_assigned_baseline_beats_random() -> None:
    """The scripted baseline covers its landmarks: a much better return than random moves."""

    def episode_return(policy_name: str, seed: int) -> float:
        policy = make_policy(policy_name, ENV)
        obs, state = RESET(jax.random.PRNGKey(seed))
        total = 0.0
        for t in range(26):
            a, _ = policy.act(jax.random.PRNGKey(100 + t), obs, policy.init_carry(3))
            obs, state, r, *_ = STEP(jax.random.PRNGKey(t), state, a)
            total += float(jnp.sum(r))
        return total

    scripted = np.mean([episode_return("mpe_assigned", s) for s in range(3)])
    random_ = np.mean([episode_return("random", s) for s in range(3)])
    assert scripted > random_ + 10.0
