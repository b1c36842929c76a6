"""Where a ``flocking-v0`` batched step spends its time: a per-part ablation.

Each part of ``step_batch`` (world motion, follower motion and contacts, observation, swarm graph,
reward, statistics, auto-reset) is jitted alone over a batch of mid-episode states and timed in one
process, parts interleaved round by round, medians reported. Also prints how often a batch step
needs a reset and XLA's flop/byte estimate of the whole step. Run on a quiet machine; on a shared
one read the shares, not the absolute figures::

    python benchmarks/profile_flocking.py --agents 8 --envs 1024
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from stigmax.core.registry import make
from stigmax.scenarios.flocking import dynamics
from stigmax.scenarios.flocking.geometry import swarm_sizes
from stigmax.scenarios.flocking.metrics import episode_metrics, step_stats
from stigmax.scenarios.flocking.observation import observe
from stigmax.scenarios.flocking.reward import reward_terms


def _parts(env: Any, params: Any) -> dict[str, Callable[[jax.Array, Any, jax.Array], Any]]:
    """One function per part of ``step_env``, each ``(key, state, actions) -> arrays`` for one env."""
    c = env.config
    size = c.arena_size

    def obstacles(key: jax.Array, s: Any, a: jax.Array) -> Any:
        return dynamics.move_obstacles(
            s.obstacles, s.circle_dir, s.rect_dir, params.obstacle_speed * params.dt, size
        )

    def leader(key: jax.Array, s: Any, a: jax.Array) -> Any:
        return dynamics.move_leader(key, s, s.obstacles, params, size)

    def followers(key: jax.Array, s: Any, a: jax.Array) -> Any:
        return dynamics.move_followers(s, a, s.leader_pos, s.obstacles, params, size)

    def observation(key: jax.Array, s: Any, a: jax.Array) -> Any:
        return observe(s, s.sensed, params, c)

    def noise(key: jax.Array, s: Any, a: jax.Array) -> Any:
        return env._add_noise(key, s.last_obs, params)

    def graph(key: jax.Array, s: Any, a: jax.Array) -> Any:
        seen = observe(s, s.sensed, params, c)[1]
        return swarm_sizes(seen.dist, seen.node_alive, params.r_out)

    def reward(key: jax.Array, s: Any, a: jax.Array) -> Any:
        moved = dynamics.move_followers(s, a, s.leader_pos, s.obstacles, params, size)
        seen = observe(s, s.sensed, params, c)[1]
        sizes = swarm_sizes(seen.dist, seen.node_alive, params.r_out)
        return reward_terms(moved, s.vel, seen, s.sensed, sizes, s.alive, params)

    def stats(key: jax.Array, s: Any, a: jax.Array) -> Any:
        seen = observe(s, s.sensed, params, c)[1]
        sizes = swarm_sizes(seen.dist, seen.node_alive, params.r_out)
        return step_stats(s.pos, s.vel, s.leader_pos, s.alive, seen.node_alive, sizes), (
            episode_metrics(s)
        )

    def step_env(key: jax.Array, s: Any, a: jax.Array) -> Any:
        return env._masked_step(key, s, a, params)[:5]

    def reset(key: jax.Array, s: Any, a: jax.Array) -> Any:
        return env._masked_reset(key, params)

    return {
        "move_obstacles": obstacles,
        "move_leader": leader,
        "move_followers": followers,
        "observe": observation,
        "sensor_noise": noise,
        "observe+graph": graph,
        "followers+observe+graph+reward": reward,
        "observe+graph+stats+metrics": stats,
        "step_env (no reset)": step_env,
        "reset (every env)": reset,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=8)
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--warm-steps", type=int, default=30)
    args = parser.parse_args()
    n, e = args.agents, args.envs
    env = make("flocking-v0", num_agents=n)
    params = env.default_params
    space = env.action_space()

    def actions_for(key: jax.Array) -> jax.Array:
        return jax.vmap(lambda k: space.sample(k, n))(jax.random.split(key, e))

    @jax.jit
    def run(key: jax.Array, states: Any, steps: int = 1) -> tuple[Any, jax.Array]:
        def body(s: Any, k: jax.Array) -> tuple[Any, jax.Array]:
            ka, ke = jax.random.split(k)
            out = env.step_batch(jax.random.split(ke, e), s, actions_for(ka), params)
            return out[1], jnp.any(out[5]["episode_done"])

        return jax.lax.scan(body, states, jax.random.split(key, steps))

    key = jax.random.key(0)
    _, states = jax.jit(lambda k: env.reset_batch(jax.random.split(k, e), params))(key)
    # Mid-episode states, and the share of batch steps on which some env resets.
    states, any_done = jax.jit(
        lambda k, s: jax.lax.scan(
            lambda s, kk: (
                (o := env.step_batch(jax.random.split(kk, e), s, actions_for(kk), params))[1],
                jnp.any(o[5]["episode_done"]),
            ),
            s,
            jax.random.split(k, args.warm_steps),
        )
    )(key, states)
    reset_share = float(jnp.mean(any_done))
    keys = jax.random.split(jax.random.key(1), e)
    acts = actions_for(jax.random.key(2))

    timed: dict[str, Callable[[], Any]] = {}
    for name, fn in _parts(env, params).items():
        batched = jax.jit(jax.vmap(fn))
        timed[name] = lambda batched=batched: batched(keys, states, acts)

    def full() -> Any:
        return env_step(keys, states, acts)

    env_step = jax.jit(lambda k, s, a: env.step_batch(k, s, a, params)[:5])
    timed["step_batch (as bench)"] = full
    for f in timed.values():
        jax.block_until_ready(f())
    samples: dict[str, list[float]] = {name: [] for name in timed}
    for _ in range(args.rounds):
        for name, f in timed.items():
            t0 = time.perf_counter()
            for _ in range(3):
                out = f()
            jax.block_until_ready(out)
            samples[name].append((time.perf_counter() - t0) / 3)
    total = statistics.median(samples["step_batch (as bench)"])
    cost = env_step.lower(keys, states, acts).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    print(f"flocking-v0, {n} agents x {e} envs; {args.rounds} interleaved rounds, medians")
    print(f"batch steps with >= 1 reset (random actions): {reset_share:.0%}")
    print(
        f"XLA estimate per batch step: {cost.get('flops', 0.0) / 1e6:.1f} MFLOP, "
        f"{cost.get('bytes accessed', 0.0) / 1e6:.1f} MB"
    )
    print(f"{'part':34s} {'ms/step':>9s} {'share':>7s}")
    for name, ts in samples.items():
        t = statistics.median(ts)
        print(f"{name:34s} {t * 1e3:9.3f} {t / total:7.0%}")
    print(f"{'agent-steps/s (step_batch)':34s} {n * e / total:9.0f}")


if __name__ == "__main__":
    main()
