"""Profile of the benchmark harness itself: does the chunk length bias the figures it reports?

``measure_one`` times jitted chunks of ``chunk`` steps (about 1e6 agent-steps, capped by a
configuration's ``max_chunk``: search-track and urban would otherwise spend minutes per chunk).
A short chunk pays the per-call dispatch and the host round-trip (``block_until_ready``) more often.
This times one configuration at several chunk lengths in ONE process, compiled up front, the
lengths interleaved (ABCABC...) over ``--rounds``, and prints agent-steps/s per length (median over
rounds) relative to the longest: where a short length stays within noise of it, its cap is free.

Run: ``python benchmarks/profile_bench.py --env-id urban-v0 --agents 20 --envs 64 --chunks 25 50 200``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="foraging-v0")
    parser.add_argument("--agents", type=int, default=32)
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--chunks", type=int, nargs="+", default=[10, 50, 250])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--min-s", type=float, default=0.3, help="seconds per timed repeat")
    parser.add_argument("--set", default="{}", help="scenario overrides as JSON")
    args = parser.parse_args()
    import jax

    from stigmax.core.registry import make
    from stigmax.evaluation.bench import chunk_runner

    env = make(args.env_id, num_agents=args.agents, **json.loads(args.set))
    params = env.default_params
    key = jax.random.key(0)
    obs, states = jax.jit(lambda k: env.reset_batch(jax.random.split(k, args.envs), params))(key)
    runners, compile_s = {}, {}
    for c in args.chunks:
        t0 = time.perf_counter()
        runners[c] = chunk_runner(env, params, args.envs, c)
        jax.block_until_ready(runners[c](key, obs, states))
        compile_s[c] = time.perf_counter() - t0
    rates: dict[int, list[float]] = {c: [] for c in args.chunks}
    for r in range(args.rounds):
        for c in args.chunks:  # interleaved: every length sees the same machine load
            steps, t0 = 0, time.perf_counter()
            while True:
                obs, states, total = runners[c](
                    jax.random.fold_in(key, r * 7919 + steps), obs, states
                )
                jax.block_until_ready(total)
                steps += c
                if time.perf_counter() - t0 >= args.min_s:
                    break
            rates[c].append(steps * args.envs * args.agents / (time.perf_counter() - t0))
    longest = max(args.chunks)
    ref = statistics.median(rates[longest])
    print(f"{args.env_id} {args.agents} x {args.envs}, {args.rounds} interleaved rounds")
    print(
        f"{'chunk':>6} {'agent-steps/s':>14} {'vs longest':>10} {'min..max':>22} {'compile s':>9}"
    )
    for c in args.chunks:
        med = statistics.median(rates[c])
        spread = f"{min(rates[c]):,.0f}..{max(rates[c]):,.0f}"
        print(f"{c:>6} {med:>14,.0f} {med / ref:>10.2f} {spread:>22} {compile_s[c]:>9.1f}")


if __name__ == "__main__":
    main()
