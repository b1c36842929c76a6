"""Why do foraging seeds collapse to standing still? Seeds as a batch, their diagnostics, the verdict.

Three steps, each a sub-command (issue 20, part 1; ``docs/results/foraging_seeds/``):

* ``train``: trains ``--seeds`` of a config in one vmapped program (``stigmax.training.train_seeds``)
  into ``--out`` (one ordinary run directory per seed), optionally for ``--max-updates`` only;
* ``summarize``: reads the per-seed ``metrics.jsonl`` of one or more batches and writes a per-seed
  table (CSV and JSON: evaluations, the collapse flag, the early diagnostics: entropy, the share of
  agent-steps with a moving action, collisions, explained variance, value loss, advantage scale) and a
  figure of the per-seed curves;
* ``evaluate``: evaluates every seed's final policy greedily against the rule-based swarm on the same
  episode keys (``stigmax.evaluation.compare``) and says which seeds beat it (Welch's t-test).

Usage::

    python benchmarks/bench_collapse.py train --config configs/train/foraging.yaml --seeds 0-9 \
        --out runs/collapse/base [--max-updates 160] [--set algo.ent_coef=0.03 ...]
    python benchmarks/bench_collapse.py summarize runs/collapse/base [more batches] \
        --out docs/results/foraging_seeds/base
    python benchmarks/bench_collapse.py evaluate runs/collapse/base --episodes 32 [--step 240] \
        --out docs/results/foraging_seeds/base_vs_rules.json
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

MOVES = ("action_share/0_0", "action_share/0_1", "action_share/0_2")  # forward, veer left / right
DIAGNOSTICS = (
    "episode/return",
    "episode/food_delivered",
    "episode/collisions",
    "entropy",
    "move_share",
    "explained_variance",
    "value_loss",
    "advantage_std",
    "grad_norm_actor",
    "grad_norm_critic",
    "alive_share",
)


def _records(run_dir: Path) -> list[dict[str, Any]]:
    recs = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for r in recs:
        if all(m in r for m in MOVES):
            r["move_share"] = sum(r[m] for m in MOVES)
    return recs


def _seed_dirs(batches: list[Path]) -> list[Path]:
    dirs = []
    for b in batches:
        found = sorted(b.glob("seed_*"), key=lambda p: int(p.name.split("_")[1]))
        dirs.extend(d for d in found if (d / "metrics.jsonl").is_file())
    return dirs


def summarize(batches: list[Path], out: Path, early: tuple[int, ...]) -> list[dict[str, Any]]:
    """Per-seed rows: evaluations, collapse flag, diagnostics at the ``early`` updates; CSV, JSON, PNG."""
    from stigmax.fileio import atomic_write_text
    from stigmax.training.seeds import collapsed

    rows, curves = [], {}
    for d in _seed_dirs(batches):
        recs = _records(d)
        seed = int(d.name.split("_")[1])
        label = f"{d.parent.name}/{seed}"
        evals = [
            (r["update"], r["eval/food_delivered"]) for r in recs if "eval/food_delivered" in r
        ]
        row: dict[str, Any] = {
            "batch": d.parent.name,
            "seed": seed,
            "updates": recs[-1]["update"],
            "env_steps": recs[-1]["env_steps"],
            "final_eval_food": evals[-1][1] if evals else float("nan"),
            "evals": ";".join(f"{u}:{v:.1f}" for u, v in evals),
            "collapsed": collapsed([v for _, v in evals]),
        }
        by_update = {r["update"]: r for r in recs}
        for u in early:
            r = by_update.get(u)
            for k in DIAGNOSTICS:
                v = r.get(k) if r is not None else None
                row[f"{k}@{u}"] = float(v) if v is not None else float("nan")  # JSON null = NaN
        rows.append(row)
        curves[label] = {
            k: [(r["update"], r[k] if r.get(k) is not None else float("nan")) for r in recs]
            for k in DIAGNOSTICS
        }
        curves[label]["eval/food_delivered"] = evals
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    atomic_write_text(out.with_suffix(".json"), json.dumps({"rows": rows, "curves": curves}))
    _figure(curves, out.with_suffix(".png"))
    n_col = sum(r["collapsed"] for r in rows)
    print(f"{n_col} of {len(rows)} seeds collapsed")
    for r in rows:
        print(f"  {r['batch']} seed {r['seed']:4d}  evals {r['evals']}  collapsed={r['collapsed']}")
    return rows


def _figure(curves: dict[str, dict[str, list]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (
        ("episode/food_delivered", "items delivered / episode (training)"),
        ("entropy", "policy entropy (nats)"),
        ("move_share", "share of agent-steps moving"),
        ("episode/collisions", "collisions / episode"),
        ("explained_variance", "explained variance"),
        ("advantage_std", "advantage std (raw)"),
    )
    batches = list(dict.fromkeys(label.split("/")[0] for label in curves))  # in order
    by_batch = len(batches) > 1  # several batches: one colour per batch, else one per seed
    colours = plt.get_cmap("tab10")
    fig, axes = plt.subplots(2, 3, figsize=(15, 8), constrained_layout=True)
    for ax, (key, title) in zip(axes.ravel(), panels, strict=True):
        seen: set[str] = set()
        for i, (label, c) in enumerate(curves.items()):
            pts = [(u, v) for u, v in c.get(key, []) if v is not None and np.isfinite(v)]
            if not pts:
                continue
            u, v = zip(*pts, strict=True)
            batch = label.split("/")[0]
            if by_batch:
                name = batch if batch not in seen else None
                seen.add(batch)
                ax.plot(u, v, lw=0.8, color=colours(batches.index(batch)), label=name)
            else:
                ax.plot(u, v, lw=1, color=colours(i % 10), label=label)
        ax.set_title(title)
        ax.set_xlabel("update (1,280 env steps each)")
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def evaluate(
    batches: list[Path], episodes: int, out: Path, step: int | None = None
) -> list[dict[str, Any]]:
    """Each seed's final policy, greedy and sampled, vs the rule-based swarm, same episode keys;
    Welch per seed.

    One compiled evaluator per learned mode (the parameters are an argument) and one for the rules; seed ``s`` plays the episodes of key ``PRNGKey(10_000 + s)`` with both.
    """
    import jax

    from stigmax.evaluation.bench import machine_info
    from stigmax.evaluation.rollout import make_evaluate
    from stigmax.experiments.stats import welch_t
    from stigmax.fileio import atomic_write_text
    from stigmax.policies import make_policy
    from stigmax.training import load_run, make_policy_evaluator

    rows: list[dict[str, Any]] = []
    learned_eval = sampled_eval = rules_eval = None
    for d in _seed_dirs(batches):
        setup, ts = load_run(d, step)
        if learned_eval is None:
            env = setup.env
            params = env.default_params
            learned_eval = make_policy_evaluator(setup, episodes, True)
            sampled_eval = make_policy_evaluator(setup, episodes, False)
            rules = make_policy("rules", env)
            rules_eval = jax.jit(
                lambda key, rules=rules, env=env, params=params: make_evaluate(
                    env, rules, episodes, int(params.max_steps)
                )(key, params)
            )
        seed = int(d.name.split("_")[1])
        key = jax.random.PRNGKey(10_000 + seed)
        a = np.asarray(jax.device_get(learned_eval(ts.actor_params, key))["food_delivered"])
        b = np.asarray(jax.device_get(rules_eval(key))["food_delivered"])
        c = np.asarray(jax.device_get(sampled_eval(ts.actor_params, key))["food_delivered"])
        t, ts_ = welch_t(a, b), welch_t(c, b)
        row = {
            "batch": d.parent.name,
            "seed": seed,
            "env_steps": int(ts.env_steps),
            "learned_food": float(a.mean()),
            "rules_food": float(b.mean()),
            "diff": float(t["mean_diff"]),
            "p": float(t["p"]),
            "beats_rules": bool(t["mean_diff"] > 0 and t["p"] < 0.05),
            "sampled_food": float(c.mean()),
            "sampled_p": float(ts_["p"]),
            "sampled_beats_rules": bool(ts_["mean_diff"] > 0 and ts_["p"] < 0.05),
        }
        rows.append(row)
        print(
            f"  {row['batch']} seed {seed:4d} ({row['env_steps']:,} env steps): learned "
            f"{row['learned_food']:6.1f}  rules {row['rules_food']:6.1f}  p = {row['p']:.2g}  "
            f"beats: {row['beats_rules']}; sampled {row['sampled_food']:6.1f} "
            f"p = {row['sampled_p']:.2g} beats: {row['sampled_beats_rules']}",
            flush=True,
        )
    payload = {"episodes": episodes, "machine": machine_info(), "rows": rows}
    atomic_write_text(out, json.dumps(payload, indent=2))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("train")
    p.add_argument("--config", default="configs/train/foraging.yaml")
    p.add_argument("--seeds", default="0-9")
    p.add_argument("--out", required=True)
    p.add_argument("--max-updates", type=int)
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE")
    p = sub.add_parser("summarize")
    p.add_argument("batches", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True, help="path stem of the .csv/.json/.png")
    p.add_argument("--early", default="40,80,160", help="updates whose diagnostics go in the table")
    p = sub.add_parser("evaluate")
    p.add_argument("batches", nargs="+", type=Path)
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--step", type=int, help="the checkpoint (update) to evaluate; default latest")
    p.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    if args.cmd in ("train", "evaluate"):
        from stigmax.jaxcache import enable_compilation_cache

        enable_compilation_cache()
    if args.cmd == "train":
        from stigmax.cli import parse_overrides
        from stigmax.training.seeds import train_seeds

        train_seeds(
            args.config,
            args.seeds,
            {"run.progress": False, **parse_overrides(args.set)},
            out=args.out,
            max_updates=args.max_updates,
        )
    elif args.cmd == "summarize":
        summarize(args.batches, args.out, tuple(int(u) for u in args.early.split(",")))
    else:
        evaluate(args.batches, args.episodes, args.out, args.step)


if __name__ == "__main__":
    main()
