"""Does recurrent MAPPO learn foraging-v0 well enough to beat the scripted swarms? Measured.

Trains the preset (default ``configs/train/foraging.yaml``) for several seeds at once (``vmap``: one
compile), within a wall-clock budget (default 30 minutes on a 2-core CPU), then evaluates the learned
swarm of every seed, the rule-based swarm with and without pheromone and the random swarm on the same
episode keys: for training seed ``s``, episode keys ``fold_in(key, s)``, ``--episodes`` of them, so each
scripted swarm plays exactly the episodes each learned swarm plays. Prints food delivered per episode
(team total, default scenario) with 95% confidence intervals and Welch's t-tests, and writes
``benchmarks/results/learning.json``. The bar: the learned swarm beats both scripted swarms, p < 0.01.

The learned policy is evaluated both greedily (the mode of each action) and sampling its actions, as it
trained; both are reported, each against the same bar.

Usage: ``python benchmarks/bench_learning.py [--config PATH] [--seeds 3] [--episodes 50]
[--budget-minutes 30] [--set section.key=value ...]``
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from stigmax.cli import atomic_write_text, parse_overrides, summarize
from stigmax.evaluation.bench import machine_info
from stigmax.evaluation.compare import evaluate_entries
from stigmax.experiments.stats import welch_t
from stigmax.jaxcache import enable_compilation_cache
from stigmax.policies import make_policy
from stigmax.policies.learned import LearnedPolicy
from stigmax.training import build, load_config

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs/train/foraging.yaml"))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=50, help="evaluation episodes per seed")
    parser.add_argument("--budget-minutes", type=float, default=30.0)
    parser.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE")
    parser.add_argument("--out", default=str(ROOT / "benchmarks/results/learning.json"))
    args = parser.parse_args()
    enable_compilation_cache()

    setup = build(load_config(args.config, parse_overrides(args.set)))
    if len(setup.phases) > 1:
        raise SystemExit(
            "bench_learning.py vmaps one compiled trainer over seeds, so it takes single-phase "
            "presets; train a multi-phase curriculum with `stigmax train` and evaluate the run"
        )
    trainer, env = setup.trainer, setup.env
    chunk = setup.run.log_every
    keys = jax.random.split(jax.random.PRNGKey(setup.run.seed), args.seeds)
    t_start = time.perf_counter()
    init = jax.jit(jax.vmap(trainer.init))
    run = jax.jit(jax.vmap(lambda s: trainer.run(s, chunk)))
    ts = init(keys)
    t_compile = time.perf_counter()
    ts, _ = run(ts)
    jax.block_until_ready(ts)
    compile_s = time.perf_counter() - t_compile
    history = []
    budget = args.budget_minutes * 60
    stopped_by_budget = False
    while int(ts.update[0]) < trainer.num_updates:
        if time.perf_counter() - t_start > budget:
            stopped_by_budget = True
            break
        t0 = time.perf_counter()
        ts, m = run(ts)
        m = jax.device_get(m)
        dt = time.perf_counter() - t0
        food = np.nanmean(m["episode/food_delivered"], axis=1)  # per seed
        rate = args.seeds * chunk * trainer.steps_per_update * trainer.num_agents / dt
        history.append(
            {
                "update": int(ts.update[0]),
                "seconds": time.perf_counter() - t_start,
                "food_per_seed": food.tolist(),
                "agent_steps_per_s": rate,
            }
        )
        print(
            f"{history[-1]['seconds']:7.0f}s update {history[-1]['update']:5d} "
            f"food/episode {np.round(food, 1)}  {rate:,.0f} agent-steps/s",
            flush=True,
        )
    train_s = time.perf_counter() - t_start

    # ---------------------------------------------------------------- evaluation
    base = env.default_params
    no_pher = env.replace_params(pheromone_enabled=False)
    rules, random = make_policy("rules", env), make_policy("random", env)
    eval_key = jax.random.PRNGKey(10_000 + setup.run.seed)
    pooled: dict[str, list[np.ndarray]] = {}
    for s in range(args.seeds):
        actor_params = jax.tree_util.tree_map(lambda x, s=s: x[s], ts.actor_params)
        entries = {
            "learned (greedy)": (LearnedPolicy(env, trainer.actor, actor_params, True), base),
            "learned (sampled)": (LearnedPolicy(env, trainer.actor, actor_params, False), base),
            "rules + pheromone": (rules, base),
            "rules, no pheromone": (rules, no_pher),
            "random": (random, base),
        }
        results = evaluate_entries(env, entries, jax.random.fold_in(eval_key, s), args.episodes)
        for label, metrics in results.items():
            pooled.setdefault(label, []).append(metrics["food_delivered"])
            print(f"  seed {s} {label:<20} {metrics['food_delivered'].mean():6.2f}", flush=True)
    food = {k: np.concatenate(v) for k, v in pooled.items()}
    per_seed = {k: [float(x.mean()) for x in v] for k, v in pooled.items()}
    summary = {k: summarize(v) for k, v in food.items()}
    tests = {
        f"{a} vs {b}": welch_t(food[a], food[b])
        for a in ("learned (greedy)", "learned (sampled)")
        for b in ("rules + pheromone", "rules, no pheromone", "random")
    }
    bar = {
        a: all(
            tests[f"{a} vs {b}"]["mean_diff"] > 0 and tests[f"{a} vs {b}"]["p"] < 0.01
            for b in ("rules + pheromone", "rules, no pheromone")
        )
        for a in ("learned (greedy)", "learned (sampled)")
    }

    n = args.seeds * args.episodes
    print(f"\nfood delivered per episode, {args.seeds} seeds x {args.episodes} episodes (n = {n})")
    print("| swarm | mean [95% CI] | per training seed |")
    print("|---|---:|---|")
    for k, s in summary.items():
        seeds = ", ".join(f"{x:.1f}" for x in per_seed[k])
        print(f"| {k} | {s['mean']:.2f} [{s['ci95_low']:.2f}, {s['ci95_high']:.2f}] | {seeds} |")
    print("\nWelch's t-tests:")
    for k, v in tests.items():
        print(f"  {k}: diff {v['mean_diff']:+.2f}, t = {v['t']:.2f}, p = {v['p']:.2e}")
    for a, ok in bar.items():
        print(f"bar (beats both scripted swarms, p < 0.01), {a}: {'MET' if ok else 'MISSED'}")
    print(
        f"training: {int(ts.update[0])} updates x {args.seeds} seeds in {train_s / 60:.1f} min "
        f"(compile {compile_s:.0f} s){'; stopped by the budget' if stopped_by_budget else ''}"
    )
    payload = {
        "machine": machine_info(),
        "config": setup.config,
        "seeds": args.seeds,
        "episodes_per_seed": args.episodes,
        "updates": int(ts.update[0]),
        "env_steps_per_seed": int(ts.env_steps[0]),
        "train_minutes": train_s / 60,
        "compile_seconds": compile_s,
        "stopped_by_budget": stopped_by_budget,
        "summary": summary,
        "per_seed_means": per_seed,
        "welch": tests,
        "bar_met": bar,
        "history": history,
    }
    atomic_write_text(Path(args.out), json.dumps(payload, indent=2))
    print(f"results: {args.out}")


if __name__ == "__main__":
    main()
