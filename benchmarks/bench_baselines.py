"""What the scripted swarms deliver on foraging-v0 (defaults), over many episodes.

Rule-based with and without pheromone, and random, on the same episode keys. Prints food delivered
per episode (team total) with t-based 95% confidence intervals and Welch's t-tests, and writes
``benchmarks/results/baselines.json``. Usage: ``python benchmarks/bench_baselines.py [--episodes 200]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from stigmax.cli import atomic_write_text, evaluate_policies
from stigmax.evaluation.bench import machine_info
from stigmax.experiments.stats import welch_t
from stigmax.jaxcache import enable_compilation_cache


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "baselines.json"))
    args = parser.parse_args()
    enable_compilation_cache()
    conditions = {
        "pheromone": {"pheromone_enabled": True},
        "no-pheromone": {"pheromone_enabled": False},
    }
    results = evaluate_policies(
        "foraging-v0", ["rules", "random"], args.episodes, args.seed, {}, conditions
    )
    food = {k: np.asarray(v["episodes"]["food_delivered"]) for k, v in results.items()}
    tests = {}
    for a, b in [
        ("rules/pheromone", "rules/no-pheromone"),
        ("rules/pheromone", "random/pheromone"),
        ("rules/no-pheromone", "random/no-pheromone"),
    ]:
        tests[f"{a} vs {b}"] = welch_t(food[a], food[b])
    print("\n| swarm | food delivered per episode (mean, 95% CI) | pickups | coverage |")
    print("|---|---:|---:|---:|")
    for k, v in results.items():
        s = v["summary"]
        f = s["food_delivered"]
        print(
            f"| {k} | {f['mean']:.2f} [{f['ci95_low']:.2f}, {f['ci95_high']:.2f}] | {s['pickups']['mean']:.1f} | {s['coverage']['mean']:.2f} |"
        )
    print("\nWelch's t-tests on food delivered:")
    for k, v in tests.items():
        print(f"  {k}: diff {v['mean_diff']:+.2f}, t = {v['t']:.2f}, p = {v['p']:.2e}")
    summary = {k: v["summary"] for k, v in results.items()}
    payload = {
        "machine": machine_info(),
        "episodes": args.episodes,
        "summary": summary,
        "welch": tests,
    }
    atomic_write_text(Path(args.out), json.dumps(payload, indent=2))


if __name__ == "__main__":
    main()
