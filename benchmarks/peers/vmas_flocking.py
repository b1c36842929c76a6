"""Child (VMAS venv): VMAS's PyTorch ``flocking`` at one agents × envs, random actions, CPU.

VMAS is batched PyTorch (eager): one ``env.step`` advances every environment. Actions are VMAS's
own ``env.get_random_action(agent)`` per agent, under ``torch.no_grad()``; ``torch`` uses
``--threads`` intra-op threads (default: all cores, stated in the output). Finished environments are
reset with ``env.reset_at`` as VMAS's own training loops do (flocking sets no episode length here,
so this rarely fires). Repeats of at least 0.3 s, median, after ``--warmup`` steps (PyTorch has
no compile step: the warm-up time is reported as ``compile_s``). Prints one JSON line; imports
nothing from stigmax.

Usage: ``python vmas_flocking.py --agents 8 --envs 1024 [--threads N] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import time


def measure(num_agents: int, num_envs: int, repeats: int, threads: int, warmup: int) -> dict:
    """agent-steps/s, env-steps/s and peak memory of one configuration."""
    import torch
    import vmas

    torch.set_num_threads(threads)
    env = vmas.make_env(
        "flocking",
        num_envs=num_envs,
        device="cpu",
        continuous_actions=True,
        seed=0,
        n_agents=num_agents,
    )
    env.reset()

    def steps(n: int) -> None:
        for _ in range(n):
            actions = [env.get_random_action(agent) for agent in env.agents]
            _, _, dones, _ = env.step(actions)
            done = dones.nonzero().flatten().tolist()
            for index in done:
                env.reset_at(index)

    with torch.no_grad():
        t0 = time.perf_counter()
        steps(warmup)
        warmup_s = time.perf_counter() - t0
        rates = []
        for _ in range(repeats):
            n, t_start = 0, time.perf_counter()
            while True:
                steps(10)
                n += 10
                elapsed = time.perf_counter() - t_start
                if elapsed >= 0.3:
                    break
            rates.append(n * num_envs * num_agents / elapsed)
    rate = statistics.median(rates)
    return {
        "system": "vmas",
        "scenario": "flocking",
        "version": vmas.__version__,
        "torch": torch.__version__,
        "torch_threads": threads,
        "num_agents": num_agents,
        "num_envs": num_envs,
        "agent_steps_per_s": rate,
        "env_steps_per_s": rate / num_agents,
        "compile_s": warmup_s,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "repeats": repeats,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, required=True)
    parser.add_argument("--envs", type=int, required=True)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--warmup", type=int, default=10)
    args = parser.parse_args()
    print(json.dumps(measure(args.agents, args.envs, args.repeats, args.threads, args.warmup)))


if __name__ == "__main__":
    main()
