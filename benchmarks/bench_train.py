"""Training throughput of every preset in ``configs/train/``: rollout and update together.

Each preset runs in a fresh subprocess (compile caches and peak memory do not leak between them) and
reports: compile time of one jitted chunk (``run.log_every`` updates; lower + compile, apart from
running), steady-state env-steps/s and agent-steps/s over ``--chunks`` further chunks and the peak
resident memory of the training (an off-policy preset is first run past its ``learning_starts``
random-action steps, which take no gradient steps, so its figure is the steady state), then, in the
same process after the training, the simulator's own speed on the trainer's env at the same
agents × envs (:func:`stigmax.evaluation.bench.measure_env`, random actions) and the training's
fraction of it. A curriculum preset is measured on its last phase (the target env and its trainer).

FLOP/s: the chunk's matmul + convolution FLOPs (:func:`stigmax.evaluation.bench.jaxpr_flops`:
rollout forward passes and the update, each loop counted as many times as it runs; XLA's own
``cost_analysis`` counts a loop body once, so its figure is recorded but not used) over the chunk's
wall time, against this machine's float32 matmul peak (``benchmarks/bench_matmul.py``, measured in
the same run). That fraction says how far the trainer is from its arithmetic floor.

``--variants`` instead runs the recurrent-MAPPO foraging variants (what the preset's choices buy).
Run on a quiet machine: ``python benchmarks/bench_train.py [--chunks 5] [--presets a,b]``.
Writes ``benchmarks/results/train.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PRESETS_DIR = ROOT / "configs/train"
PRESET = PRESETS_DIR / "foraging.yaml"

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

# --quick: three presets, one of each kind of trainer (recurrent MAPPO, off-policy, GCN).
QUICK_PRESETS = ("foraging", "flocking_sac", "urban_coarse_gcn")
OFF_POLICY = ("sac", "ddpg")  # replay trainers: timed past ``learning_starts`` (no updates before)

CHILD = """
import json, resource, sys, time
import jax
from stigmax.evaluation.bench import jaxpr_flops, measure_env
from stigmax.training import build, load_config
preset, overrides, chunks, sim = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
setup = build(load_config(preset, overrides))
tr = setup.trainer
n = setup.run.log_every
ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
jax.block_until_ready(ts)
t0 = time.perf_counter()
compiled = jax.jit(tr.run, static_argnums=1).lower(ts, n).compile()
compile_s = time.perf_counter() - t0
t0 = time.perf_counter(); ts, _ = compiled(ts); jax.block_until_ready(ts)
first_chunk_s = time.perf_counter() - t0
# Off-policy: time the steady state, past the random-action warm-up without gradient steps.
learning_starts = int(getattr(tr.config, "learning_starts", 0))
warm_chunks = 0
while int(ts.env_steps) < learning_starts and warm_chunks < 100:
    ts, _ = compiled(ts); warm_chunks += 1
jax.block_until_ready(ts)
t0 = time.perf_counter()
for _ in range(chunks):
    ts, _ = compiled(ts)
jax.block_until_ready(ts)
dt = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
fl = jaxpr_flops(tr.run, ts, n, static_argnums=(1,))
xla = compiled.cost_analysis()
xla = xla[0] if isinstance(xla, (list, tuple)) else xla
steps = chunks * n * tr.steps_per_update
num_envs = tr.config.num_envs
out = {
    "env_id": setup.config["env"], "algorithm": setup.config.get("algorithm", "mappo"),
    "num_envs": num_envs, "num_agents": tr.num_agents, "updates_per_chunk": n,
    "env_steps_per_update": tr.steps_per_update, "phases": len(setup.phases),
    "compile_s": compile_s, "first_chunk_s": first_chunk_s, "warm_chunks": warm_chunks,
    "learning_starts": learning_starts,
    "env_steps_per_s": steps / dt, "agent_steps_per_s": steps * tr.num_agents / dt,
    "seconds_per_update": dt / (chunks * n), "peak_rss_mib": peak,
    "flops_per_chunk": fl["flops"], "unknown_trip_loops": fl["unknown_trip_loops"],
    "gflops_per_s": fl["flops"] / (dt / chunks) / 1e9,
    "xla_cost_analysis_flops": float((xla or {}).get("flops", float("nan"))),
}
if sim == "1":
    env = setup.env
    s = measure_env(env, env.default_params, num_envs, repeats=3, max_chunk=500)
    out["sim_env_steps_per_s"] = s.env_steps_per_s
    out["sim_compile_s"] = s.compile_s
    out["fraction_of_sim"] = out["env_steps_per_s"] / s.env_steps_per_s
print(json.dumps(out))
"""


def preset_paths(names: list[str] | None = None) -> list[Path]:
    """Every ``configs/train/*.yaml`` (or the named ones), sorted; an unknown name is an error."""
    every = sorted(PRESETS_DIR.glob("*.yaml"))
    if not names:
        return every
    by_name = {p.stem: p for p in every}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise SystemExit(f"unknown presets {missing}; known: {sorted(by_name)}")
    return [by_name[n] for n in names]


def run_one(
    preset: Path, overrides: dict[str, Any], chunks: int, sim: bool, timeout_s: float
) -> dict[str, Any]:
    """One preset (with overrides) in a subprocess: its record, or ``status`` and ``detail``."""
    from stigmax.evaluation.bench import run_child

    cmd = [sys.executable, "-c", CHILD, str(preset), json.dumps(overrides), str(chunks)]
    outcome = run_child([*cmd, "1" if sim else "0"], timeout_s)
    if outcome.status != "ok":
        return {"status": outcome.status, "detail": outcome.detail, "overrides": overrides}
    return {"status": "ok", "overrides": overrides, **outcome.records[-1]}


def format_line(name: str, r: dict[str, Any], peak_gflops: float | None) -> str:
    """One printed row."""
    if r["status"] != "ok":
        return f"{name:<28} {r['status']}: {r['detail'].splitlines()[-1][:100]}"
    frac = f"{r['fraction_of_sim']:.2f}" if "fraction_of_sim" in r else "–"
    peak = f"{r['gflops_per_s'] / peak_gflops:.1%}" if peak_gflops else "–"
    return (
        f"{name:<28} {r['num_agents']:>4}x{r['num_envs']:<4} {r['env_steps_per_s']:>9,.0f} env-st/s "
        f"{r['agent_steps_per_s']:>10,.0f} ag-st/s  sim frac {frac:>5}  "
        f"{r['gflops_per_s']:7.2f} GFLOP/s ({peak} of peak)  compile {r['compile_s']:5.1f} s  "
        f"peak {r['peak_rss_mib']:6.0f} MiB"
    )


def markdown(results: dict[str, dict[str, Any]], peak_gflops: float | None) -> str:
    """The presets as a Markdown table."""
    lines = [
        "| preset | algorithm | agents × envs | env-steps/s | agent-steps/s | fraction of sim "
        "| GFLOP/s (of matmul peak) | compile (s) | peak memory (MiB) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in results.items():
        if r["status"] != "ok":
            lines.append(f"| {name} | – | – | {r['status']} | – | – | – | – | – |")
            continue
        frac = f"{r['fraction_of_sim']:.2f}" if "fraction_of_sim" in r else "–"
        of_peak = f" ({r['gflops_per_s'] / peak_gflops:.1%})" if peak_gflops else ""
        lines.append(
            f"| {name} | {r['algorithm']} | {r['num_agents']} × {r['num_envs']} "
            f"| {r['env_steps_per_s']:,.0f} | {r['agent_steps_per_s']:,.0f} | {frac} "
            f"| {r['gflops_per_s']:.2f}{of_peak} | {r['compile_s']:.1f} | {r['peak_rss_mib']:.0f} |"
        )
    return "\n".join(lines)


def matmul_peak(timeout_s: float = 300.0, quick: bool = False) -> dict[str, Any] | None:
    """``bench_matmul.py`` in a subprocess (its record), or None if it failed."""
    from stigmax.evaluation.bench import run_child

    cmd = [sys.executable, str(Path(__file__).parent / "bench_matmul.py")]
    if quick:
        cmd += ["--sizes", "256", "512", "--repeats", "2"]
    outcome = run_child(cmd, timeout_s)
    return outcome.records[-1] if outcome.status == "ok" else None


def run(
    presets: list[str] | None = None,
    chunks: int = 5,
    variants: bool = False,
    sim: bool = True,
    timeout_s: float = 900.0,
    quick: bool = False,
    envs_scale: int = 1,
    log: Any = print,
) -> dict[str, Any]:
    """The whole benchmark: matmul peak, then every preset (or the foraging variants)."""
    from stigmax.evaluation.bench import machine_info

    matmul = matmul_peak(quick=quick)
    peak = matmul["peak_gflops"] if matmul else None
    log(f"float32 matmul peak: {peak:.1f} GFLOP/s" if peak else "matmul peak: failed")
    if variants:
        jobs = [(name, PRESET, dict(o)) for name, o in VARIANTS.items()]
    else:
        names = list(QUICK_PRESETS) if quick and not presets else presets
        jobs = [(p.stem, p, {}) for p in preset_paths(names)]
    results: dict[str, dict[str, Any]] = {}
    for name, path, overrides in jobs:
        if quick:
            overrides = {**overrides, "run.log_every": 2}
            if _preset(path).get("algorithm") in OFF_POLICY:  # learn from the first chunk on
                overrides["algo.learning_starts"] = 0
        if envs_scale > 1:
            overrides = {**overrides, "algo.num_envs": _num_envs(path) * envs_scale}
        results[name] = run_one(path, overrides, chunks, sim, timeout_s)
        log(format_line(name, results[name], peak))
    return {"machine": machine_info(), "matmul": matmul, "chunks": chunks, "results": results}


def _preset(path: Path) -> dict[str, Any]:
    """The preset file's raw mapping."""
    import yaml

    return yaml.safe_load(path.read_text()) or {}


def _num_envs(path: Path) -> int:
    """The preset's ``algo.num_envs`` (for ``--envs-scale``)."""
    return int((_preset(path).get("algo") or {}).get("num_envs", 16))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chunks", type=int, default=5, help="timed chunks of log_every updates")
    parser.add_argument("--presets", help="comma-separated preset names (default: all)")
    parser.add_argument("--variants", action="store_true", help="the foraging MAPPO variants")
    parser.add_argument("--only-preset", action="store_true", help="the foraging preset only")
    parser.add_argument("--no-sim", action="store_true", help="skip the simulator-alone measure")
    parser.add_argument("--quick", action="store_true", help="three presets, tiny chunks")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per preset")
    parser.add_argument("--envs-scale", type=int, default=1, help="multiply every num_envs (GPU)")
    parser.add_argument("--out", default=str(ROOT / "benchmarks/results/train.json"))
    args = parser.parse_args()
    from stigmax.fileio import atomic_write_text

    presets = args.presets.split(",") if args.presets else None
    if args.only_preset:
        presets = ["foraging"]
    payload = run(
        presets,
        chunks=1 if args.quick else args.chunks,
        variants=args.variants,
        sim=not args.no_sim,
        timeout_s=args.timeout,
        quick=args.quick,
        envs_scale=args.envs_scale,
        log=lambda line: print(line, flush=True),
    )
    peak = payload["matmul"]["peak_gflops"] if payload["matmul"] else None
    print()
    print(markdown(payload["results"], peak))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(args.out), json.dumps(payload, indent=2))
    print(f"results: {args.out}")


if __name__ == "__main__":
    main()
