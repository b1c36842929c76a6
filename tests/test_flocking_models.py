"""The classical flocking models of ``flocking-v0``: their math, their reactions to hand-built
neighbourhoods, and their behaviour in the env against the random swarm."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from stigmax.core.policy import make_policy
from stigmax.scenarios.flocking import baselines as FM

K = 6
MODELS = ("boids", "vicsek", "couzin", "olfati_saber")


@pytest.fixture(scope="module")
def env() -> Any:
    # No termination: an episode that restarts at every crash keeps any swarm near the leader.
    return stigmax.make(
        "flocking-v0",
        num_agents=6,
        extended_obs=True,
        extended_neighbours=K,
        end_on_collision=False,
        end_on_disintegration=False,
    )


def obs_of(
    env: Any,
    vel: Sequence[float] = (0.0, 0.0),
    leader: Sequence[float] | None = None,
    neighbours: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
    obstacle_rays: Sequence[float] | None = None,
) -> jax.Array:
    """One drone's observation (a batch of 1) in the env's layout, from env units."""
    p = env.default_params
    rs, vmax = float(p.r_sense), float(p.max_speed)
    o = np.zeros(54 + 3 + 5 * K, np.float32)
    o[0:2] = np.asarray(vel) / vmax
    o[2:26] = 1.0 if obstacle_rays is None else np.asarray(obstacle_rays) / rs
    o[26:50] = 1.0
    if leader is not None:
        o[54:56] = np.asarray(leader) / rs
        o[56] = 1.0
    for i, (pos, v) in enumerate(neighbours):
        base = 57 + 5 * i
        o[base : base + 2] = np.asarray(pos) / rs
        o[base + 2 : base + 4] = np.asarray(v) / vmax
        o[base + 4] = 1.0
    return jnp.asarray(o)[None]


def act(policy: Any, obs: jax.Array) -> np.ndarray:
    actions, _ = policy.act(jax.random.key(0), obs, policy.init_carry(1))
    return np.asarray(actions)[0]


# ---------------------------------------------------------------------------- the math
def test_olfati_saber_action_function_has_its_lattice_shape() -> None:
    eps, d, r = 0.1, 5.0, 15.0
    r_a, d_a = FM.sigma_norm(jnp.array([r]), eps), FM.sigma_norm(jnp.array([d]), eps)
    z = FM.sigma_norm(jnp.linspace(0.1, 20.0, 400)[:, None], eps)
    phi = np.asarray(FM.phi_alpha(z, r_a, d_a, 5.0, 5.0, 0.2))
    dist = np.linspace(0.1, 20.0, 400)
    assert np.all(phi[dist < d - 0.2] < 0)  # repulsive inside the lattice distance
    assert np.all(phi[(dist > d + 0.2) & (dist < r - 1.0)] > 0)  # attractive beyond it
    assert np.all(phi[dist > r] == 0)  # nothing beyond the interaction range
    assert abs(float(FM.phi_alpha(d_a, r_a, d_a, 5.0, 5.0, 0.2))) < 1e-6
    np.testing.assert_allclose(FM.bump(jnp.array([0.0, 0.1, 1.0, 1.5]), 0.2), [1, 1, 0, 0])
    # the σ-norm is ‖z‖ for small ε and grows like sqrt(‖z‖²/ε) for large ‖z‖
    assert float(FM.sigma_norm(jnp.array([3.0, 4.0]), 1e-3)) == pytest.approx(12.5, rel=1e-2)


# ---------------------------------------------------------------------------- reactions
def test_every_model_needs_the_extended_block_and_names_bad_settings() -> None:
    plain = stigmax.make("flocking-v0", num_agents=4)
    for name in MODELS:
        with pytest.raises(ValueError, match="extended_obs"):
            make_policy(name, plain)
    ext = stigmax.make("flocking-v0", num_agents=4, extended_obs=True)
    with pytest.raises(ValueError, match="no setting 'speeed'"):
        make_policy("boids", ext, speeed=2.0)
    with pytest.raises(ValueError, match="eta"):
        make_policy("vicsek", ext, eta=7.0)
    with pytest.raises(ValueError, match="flocking-v0 only"):
        make_policy("boids", stigmax.make("foraging-v0", num_agents=2))


@pytest.mark.parametrize("name", MODELS)
def test_models_act_within_bounds_and_head_for_a_distant_leader(env: Any, name: str) -> None:
    policy = make_policy(name, env, **({"eta": 0.0} if name == "vicsek" else {}))
    a = act(policy, obs_of(env, leader=(12.0, 0.0)))  # alone, the leader 12 units east
    assert a.shape == (2,) and np.all(np.abs(a) <= 1.0)
    assert a[0] > 0.3 and abs(a[1]) < 0.1 * a[0]  # towards the leader


@pytest.mark.parametrize("name", MODELS)
def test_models_back_away_from_a_drone_too_close(env: Any, name: str) -> None:
    policy = make_policy(name, env, **({"eta": 0.0} if name == "vicsek" else {}))
    if name == "vicsek":  # pure alignment: no repulsion; it avoids obstacles instead
        rays = np.full(24, 15.0)
        rays[0] = 0.8  # a wall just east
        a = act(policy, obs_of(env, obstacle_rays=rays))
    else:
        a = act(policy, obs_of(env, neighbours=[((1.0, 0.0), (0.0, 0.0))]))
    assert a[0] < -0.2 and abs(a[1]) < 0.1 * abs(a[0])  # west, away


@pytest.mark.parametrize("name", MODELS)
def test_models_keep_off_the_leader_and_close_in_from_afar(env: Any, name: str) -> None:
    """The leader is a drone: every model backs off it when close and heads for it from afar
    (FlockView.leader_pull, the ring at r_in = 3 around it)."""
    policy = make_policy(name, env, **({"eta": 0.0} if name == "vicsek" else {}))
    near = act(policy, obs_of(env, leader=(1.2, 0.0)))
    far = act(policy, obs_of(env, leader=(12.0, 0.0)))
    assert near[0] < -0.05 and abs(near[1]) < 0.1 * abs(near[0]), near  # west, off the leader
    assert far[0] > 0.05, far


def test_vicsek_noise_spreads_the_heading_within_eta(env: Any) -> None:
    eta = 1.0
    policy = make_policy("vicsek", env, eta=eta, speed=1.0)  # 1 unit/s: actions stay unclipped
    obs = obs_of(env, leader=(12.0, 0.0))
    angles = []
    for seed in range(64):
        a, _ = policy.act(jax.random.key(seed), obs, ())
        dv = np.asarray(a)[0] * policy.max_force * policy.dt  # the commanded velocity change
        angles.append(np.arctan2(dv[1], dv[0]))
    angles = np.asarray(angles)
    assert np.all(np.abs(angles) <= eta / 2 + 1e-4)  # uniform noise of amplitude eta
    assert angles.std() > 0.2 * eta  # and it really spreads


def test_boids_and_couzin_align_and_vicsek_follows_the_neighbours_heading(env: Any) -> None:
    north = [((6.0, 0.0), (0.0, 4.0)), ((-6.0, 0.0), (0.0, 4.0))]  # both moving north
    for name, kw in (("vicsek", {"eta": 0.0}), ("couzin", {}), ("boids", {"w_cohesion": 0.0})):
        a = act(make_policy(name, env, **kw), obs_of(env, vel=(0.0, 0.1), neighbours=north))
        assert a[1] > 0.3 and abs(a[0]) < 0.2, (name, a)


def test_couzin_repulsion_zone_overrides_attraction(env: Any) -> None:
    policy = make_policy("couzin", env, max_turn=np.pi)
    crowd = [((1.2, 0.0), (0.0, 0.0)), ((-12.0, 0.0), (0.0, 0.0)), ((-12.0, 1.0), (0.0, 0.0))]
    a = act(policy, obs_of(env, neighbours=crowd))  # one too close east, two far west
    assert a[0] < -0.5  # away from the close one (which is also towards the far ones)
    crowd[0] = ((12.0, 0.0), (0.0, 0.0))  # nobody close: attraction to both sides cancels out
    b = act(policy, obs_of(env, neighbours=crowd))
    assert b[0] < 0.5 and a[0] < b[0] + 1e-6


def test_olfati_saber_keeps_the_lattice_distance(env: Any) -> None:
    policy = make_policy("olfati_saber", env, c2=0.0)
    far = act(policy, obs_of(env, neighbours=[((11.0, 0.0), (0.0, 0.0))]))
    near = act(policy, obs_of(env, neighbours=[((2.5, 0.0), (0.0, 0.0))]))
    at = act(policy, obs_of(env, neighbours=[((policy.d, 0.0), (0.0, 0.0))]))
    assert far[0] > 0.05 and near[0] < -0.05 and abs(at[0]) < 1e-3


# ---------------------------------------------------------------------------- in the env
@pytest.fixture(scope="module")
def leader_errors(env: Any) -> dict[str, float]:
    """Mean follower-to-leader distance over 300 steps, per policy (not the centroid's: followers
    on a ring around the leader have their centroid on it); one compiled rollout for all of them
    (``lax.switch`` over the policies' ``act``)."""
    names = (*MODELS, "random")
    policies = [make_policy(n, env) for n in names]
    params = env.default_params

    def body(c: Any, key: jax.Array, which: jax.Array) -> tuple[Any, jax.Array]:
        obs, state = c
        k_act, k_step = jax.random.split(key)
        branches = [lambda k, o, p=p: p.act(k, o, ())[0] for p in policies]
        actions = jax.lax.switch(which, branches, k_act, obs)
        obs, state, *_ = env.step(k_step, state, actions, params)
        w = state.active / jnp.maximum(state.active.sum(), 1)
        return (obs, state), jnp.sum(jnp.linalg.norm(state.pos - state.leader_pos, axis=1) * w)

    @jax.jit
    def run(key: jax.Array, which: jax.Array) -> jax.Array:
        k0, k1 = jax.random.split(key)
        init = env.reset(k0, params)
        _, err = jax.lax.scan(lambda c, k: body(c, k, which), init, jax.random.split(k1, 300))
        return jnp.mean(err)

    return {n: float(run(jax.random.key(0), jnp.int32(i))) for i, n in enumerate(names)}


@pytest.mark.parametrize("name", MODELS)
def test_classical_models_follow_the_leader_better_than_random(
    leader_errors: dict[str, float], name: str
) -> None:
    assert leader_errors[name] < 0.7 * leader_errors["random"], leader_errors
