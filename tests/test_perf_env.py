"""``step_batch`` resets only the environments that ended: the same result as resetting all."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.core.env import _reset_done, reset_group_size


def _reset(key: jax.Array, params: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    obs = jax.random.uniform(key, (2, 3)) + params
    return obs, {"t": jnp.zeros((), jnp.int32), "x": jax.random.normal(key, (4,))}


def _full_reset(done, keys, params, batched, obs, states):  # the old way: reset all, then select
    obs_r, states_r = jax.vmap(_reset, in_axes=(0, 0 if batched else None))(keys, params)

    def sel(a: jax.Array, b: jax.Array) -> jax.Array:
        return jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)

    return sel(obs_r, obs), jax.tree_util.tree_map(sel, states_r, states)


@pytest.mark.parametrize("num_envs", [20, 1])
@pytest.mark.parametrize("batched", [False, True])
@pytest.mark.parametrize(
    "ended",
    [[], [3], [0, 19], list(range(20)), [1, 2, 4, 7, 8, 11, 12, 15, 16, 18]],
    ids=["none", "one", "ends", "all", "more-than-a-group"],
)
def test_reset_done_matches_resetting_every_env_and_selecting(
    num_envs: int, batched: bool, ended: list[int]
) -> None:
    ended = [i for i in ended if i < num_envs]  # one env: the whole-batch path
    if num_envs == 20:
        assert reset_group_size(num_envs) == 3  # so "more-than-a-group" loops four times
    done = jnp.zeros((num_envs,), bool).at[jnp.array(ended, jnp.int32)].set(True)
    keys = jax.random.split(jax.random.key(0), num_envs)
    params = jnp.arange(num_envs, dtype=jnp.float32) if batched else jnp.float32(5.0)
    obs = jnp.full((num_envs, 2, 3), -1.0)
    states = {"t": jnp.full((num_envs,), 7, jnp.int32), "x": jnp.full((num_envs, 4), -2.0)}
    got = jax.jit(_reset_done, static_argnums=(0, 4))(
        _reset, done, keys, params, batched, obs, states
    )
    want = _full_reset(done, keys, params, batched, obs, states)
    for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    untouched = np.setdiff1d(np.arange(num_envs), ended)
    np.testing.assert_array_equal(np.asarray(got[1]["t"])[untouched], 7)


@pytest.mark.parametrize("num_envs, group", [(1, 1), (8, 1), (9, 2), (64, 8), (1024, 128)])
def test_reset_group_is_an_eighth_of_the_batch_rounded_up(num_envs: int, group: int) -> None:
    assert reset_group_size(num_envs) == group


def test_step_batch_equals_vmapped_step_across_resets(reach_env: str) -> None:
    """Episodes of different lengths end on different steps; every env must match ``vmap(step)``."""
    from stigmax.core.registry import make

    env = make(reach_env, num_agents=2)
    params = env.default_params.replace(max_steps=3)
    num_envs, space = 10, env.action_space()

    def rollout(step_fn):
        @jax.jit
        def run(key: jax.Array):
            obs, states = env.reset_batch(jax.random.split(key, num_envs), params)

            def body(carry, k):
                obs, states = carry
                k_act, k_env = jax.random.split(k)
                acts = jax.vmap(lambda kk: space.sample(kk, 2))(jax.random.split(k_act, num_envs))
                obs, states, reward, _, _, info = step_fn(
                    jax.random.split(k_env, num_envs), states, acts
                )
                return (obs, states), (obs, reward, info["episode_done"])

            return jax.lax.scan(body, (obs, states), jax.random.split(key, 12))

        return jax.device_get(run(jax.random.key(1)))

    batched = rollout(lambda k, s, a: env.step_batch(k, s, a, params))
    vmapped = rollout(lambda k, s, a: jax.vmap(env.step, in_axes=(0, 0, 0, None))(k, s, a, params))
    assert batched[1][2].sum() > 0  # episodes did end
    for b, v in zip(
        jax.tree_util.tree_leaves(batched), jax.tree_util.tree_leaves(vmapped), strict=True
    ):
        np.testing.assert_allclose(np.asarray(b), np.asarray(v), rtol=0, atol=1e-6)
