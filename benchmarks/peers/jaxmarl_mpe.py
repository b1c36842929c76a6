"""Child (JaxMARL venv): JaxMARL's MPE ``simple_spread`` at one agents × envs, random actions.

Idiomatic JaxMARL use: the env is written for one instance and ``jax.vmap``'ed over the batch,
``lax.scan`` runs a chunk of steps inside one ``jax.jit``; actions are sampled from each agent's
action space inside the loop; ``env.step`` auto-resets finished episodes. ``simple_spread`` is given
as many landmarks as agents (its default ratio). The same timing protocol as stigmax's
``measure_one``: chunks of about 1e6 agent-steps (10-2000 steps), repeats of at least 0.3 s, median.
Prints one JSON line. Imports nothing from stigmax (it runs in the peer's own venv).

Usage: ``python jaxmarl_mpe.py --agents 8 --envs 1024 [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time


def measure(num_agents: int, num_envs: int, repeats: int) -> dict:
    """agent-steps/s, env-steps/s, compile time and peak memory of one configuration."""
    import jax
    import jax.numpy as jnp
    import jaxmarl

    env = jaxmarl.make("MPE_simple_spread_v3", num_agents=num_agents, num_landmarks=num_agents)
    agents = env.agents
    chunk = int(min(2000, max(10, 1_000_000 // (num_agents * num_envs))))

    def sample(key: jax.Array) -> dict:
        keys = jax.random.split(key, len(agents))
        return {a: env.action_space(a).sample(k) for a, k in zip(agents, keys, strict=True)}

    def step_one(key: jax.Array, state, actions):
        _, state, reward, _, _ = env.step(key, state, actions)
        return state, sum(reward[a] for a in agents)

    @jax.jit
    def run(key: jax.Array, states):
        def body(loop, k):
            states, total = loop
            k_act, k_env = jax.random.split(k)
            actions = jax.vmap(sample)(jax.random.split(k_act, num_envs))
            states, reward = jax.vmap(step_one)(jax.random.split(k_env, num_envs), states, actions)
            return (states, total + jnp.sum(reward)), None

        (states, total), _ = jax.lax.scan(
            body, (states, jnp.zeros(())), jax.random.split(key, chunk)
        )
        return states, total

    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    _, states = jax.jit(jax.vmap(env.reset))(jax.random.split(key, num_envs))
    states, total = run(key, states)
    jax.block_until_ready(total)
    compile_s = time.perf_counter() - t0
    rates = []
    for i in range(repeats):
        steps, t_start = 0, time.perf_counter()
        while True:
            states, total = run(jax.random.fold_in(key, i * 1000 + steps), states)
            jax.block_until_ready(total)
            steps += chunk
            elapsed = time.perf_counter() - t_start
            if elapsed >= 0.3:
                break
        rates.append(steps * num_envs * num_agents / elapsed)
    rate = statistics.median(rates)
    return {
        "system": "jaxmarl",
        "scenario": "simple_spread",
        "version": getattr(jaxmarl, "__version__", ""),
        "jax": jax.__version__,
        "num_agents": num_agents,
        "num_envs": num_envs,
        "agent_steps_per_s": rate,
        "env_steps_per_s": rate / num_agents,
        "compile_s": compile_s,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "steps_per_chunk": chunk,
        "repeats": repeats,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, required=True)
    parser.add_argument("--envs", type=int, required=True)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(json.dumps(measure(args.agents, args.envs, args.repeats)))


if __name__ == "__main__":
    main()
