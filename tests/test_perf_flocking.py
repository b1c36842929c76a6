"""flocking-v0's fast paths give exactly what the straightforward versions give (tiny sizes)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import stigmax
from stigmax.core.sensors import raycast_agents
from stigmax.scenarios.flocking.observation import _rays
from stigmax.scenarios.flocking.types import NUM_RAYS, RAY_ANGLES


def _states(num_agents: int, num_envs: int, steps: int, **overrides: object) -> tuple:
    """Batched mid-episode states of random-action rollouts (some followers dead or crashed)."""
    env = stigmax.make("flocking-v0", num_agents=num_agents, **overrides)
    params = env.default_params
    space = env.action_space()

    def step(states: object, key: jax.Array) -> tuple[object, None]:
        actions = jax.vmap(lambda k: space.sample(k, num_agents))(jax.random.split(key, num_envs))
        return env.step_batch(jax.random.split(key, num_envs), states, actions, params)[1], None

    _, states = env.reset_batch(jax.random.split(jax.random.key(0), num_envs), params)
    states, _ = jax.jit(
        lambda s: jax.lax.scan(step, s, jax.random.split(jax.random.key(1), steps))
    )(states)
    return env, params, states


def _drone_rays_reference(state: object, params: object) -> jax.Array:
    """The drone rays as first written: every drone a candidate of every follower, by gathers."""
    pos, n = state.pos, state.pos.shape[0]
    angles = jnp.broadcast_to(jnp.asarray(RAY_ANGLES)[None], (n, NUM_RAYS))
    nodes = jnp.concatenate([pos, state.leader_pos[None]], axis=0)
    node_alive = jnp.concatenate([state.alive, jnp.ones((1,), bool)])
    idx = jnp.broadcast_to(jnp.arange(n + 1, dtype=jnp.int32)[None], (n, n + 1))
    not_self = idx != jnp.arange(n, dtype=jnp.int32)[:, None]
    return raycast_agents(
        pos,
        angles,
        nodes,
        params.drone_radius,
        node_alive,
        params.r_sense,
        exclude_self=False,
        candidates=(idx, not_self),
    )


def test_drone_rays_match_the_candidate_list_raycast() -> None:
    env, params, states = _states(5, 6, 8, agent_loss=0.6)
    # Pull some followers close together and kill one, so that hits, misses, origins inside a disc
    # and dead (transparent) drones all occur.
    states = states.replace(
        pos=states.pos.at[:, 1].set(states.pos[:, 0] + jnp.array([0.3, 0.2])),
        alive=states.alive.at[:, 2].set(False),
    )
    size = env.config.arena_size

    def fast(s: object) -> jax.Array:
        node_alive = jnp.concatenate([s.alive, jnp.ones((1,), bool)])
        return _rays(s, node_alive, params, size)[2]

    got = np.asarray(jax.jit(jax.vmap(fast))(states))
    want = np.asarray(jax.jit(jax.vmap(lambda s: _drone_rays_reference(s, params)))(states))
    assert np.any(want < params.r_sense) and np.any(want == params.r_sense)
    np.testing.assert_array_equal(got, want)
