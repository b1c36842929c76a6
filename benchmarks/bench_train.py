"""Training throughput of recurrent MAPPO on foraging-v0 (16 agents): rollout and update together.

For each variant, in a fresh subprocess (so compile caches and peak memory do not leak between them):
compile time of one jitted chunk of updates, steady-state agent-steps/s over ``--chunks`` further chunks
(environment steps x agents, rollout plus PPO epochs), and peak resident memory. The first variant is the
preset ``configs/train/foraging.yaml``; the others show what the preset's choices buy. Bar on a 2-core
CPU (issue 3): >= 50,000 agent-steps/s for the preset. Writes ``benchmarks/results/train.json``.

Run on a quiet machine: ``python benchmarks/bench_train.py [--chunks 5]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PRESET = ROOT / "configs/train/foraging.yaml"

VARIANTS: dict[str, dict[str, Any]] = {
    "preset (GRU 32, no LayerNorm, 4 epochs)": {},
    "IPPO (local critic)": {"algo.critic": "local"},
    "feed-forward": {"algo.recurrent": False},
    "GRU 64": {"algo.hidden": 64},
    "GRU 32 + LayerNorm": {"algo.layer_norm": True},
    "GRU 64 + LayerNorm, 5 epochs (reference)": {
        "algo.hidden": 64,
        "algo.layer_norm": True,
        "algo.epochs": 5,
    },
}

CHILD = """
import json, resource, sys, time
import jax
from stigmax.training import build, load_config
overrides, chunks = json.loads(sys.argv[1]), int(sys.argv[2])
setup = build(load_config({preset!r}, overrides))
tr = setup.trainer
n = setup.run.log_every
ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
run = jax.jit(tr.run, static_argnums=1)
t0 = time.perf_counter(); ts, _ = run(ts, n); jax.block_until_ready(ts)
compile_s = time.perf_counter() - t0
t0 = time.perf_counter()
for _ in range(chunks):
    ts, _ = run(ts, n)
jax.block_until_ready(ts)
dt = time.perf_counter() - t0
steps = chunks * n * tr.steps_per_update
print(json.dumps({{
    "compile_plus_first_chunk_s": compile_s,
    "agent_steps_per_s": steps * tr.num_agents / dt,
    "env_steps_per_s": steps / dt,
    "seconds_per_update": dt / (chunks * n),
    "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    "num_envs": tr.config.num_envs, "num_agents": tr.num_agents,
}}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chunks", type=int, default=5, help="timed chunks of log_every updates")
    parser.add_argument("--only-preset", action="store_true")
    parser.add_argument("--out", default=str(ROOT / "benchmarks/results/train.json"))
    args = parser.parse_args()
    from stigmax.cli import atomic_write_text
    from stigmax.evaluation.bench import machine_info

    variants = dict(list(VARIANTS.items())[:1]) if args.only_preset else VARIANTS
    results = {}
    for name, overrides in variants.items():
        out = subprocess.run(
            [
                sys.executable,
                "-c",
                CHILD.format(preset=str(PRESET)),
                json.dumps(overrides),
                str(args.chunks),
            ],
            capture_output=True,
            text=True,
            check=False,
        )
        if out.returncode != 0:
            raise SystemExit(f"{name} failed:\n{out.stderr[-3000:]}")
        results[name] = {"overrides": overrides, **json.loads(out.stdout.strip().splitlines()[-1])}
        r = results[name]
        print(
            f"{name:<44} {r['agent_steps_per_s']:>9,.0f} agent-steps/s  "
            f"compile {r['compile_plus_first_chunk_s']:5.1f} s  peak {r['peak_rss_mib']:6.0f} MiB",
            flush=True,
        )
    preset = next(iter(results.values()))
    met = preset["agent_steps_per_s"] >= 50_000
    print(f"bar (preset >= 50,000 agent-steps/s): {'MET' if met else 'MISSED'}")
    payload = {"machine": machine_info(), "bar_met": met, "results": results}
    atomic_write_text(Path(args.out), json.dumps(payload, indent=2))
    print(f"results: {args.out}")


if __name__ == "__main__":
    main()
