"""One pass on one machine: every scenario, the bare kernel, the peers and every training preset.

In order, each configuration in its own subprocess (peak memory apart, a timeout each):
1. ``stigmax bench sim --all``'s suite and the bare JAX kernel (``--kernel`` directory);
2. the peers (``benchmarks/peers/``: JaxMARL MPE ``simple_spread``, VMAS ``flocking``) at the same
   agents × envs, from the venvs ``benchmarks/peers/install.py`` made (``--peers-root``);
3. this machine's float32 matmul peak and every preset of ``configs/train/``
   (``benchmarks/bench_train.py``), plus our recurrent MAPPO on foraging at JaxMARL MAPPO-RNN's
   shape (3 agents × 16 envs × 128 steps, GRU 128, 4 epochs × 4 minibatches) beside JaxMARL's own
   MAPPO-RNN on MPE (``--jaxmarl-repo``, a checkout; its ``baselines/`` are not in the wheel).
Writes ``benchmarks/results/throughput.json`` and ``throughput.md`` (tables, headline ratios, the
machine named). ``--quick`` checks the pass end to end in minutes (few, small configurations, one
repeat: its numbers mean nothing). ``--envs-scale K`` multiplies every batch (a GPU: 64 → 4,096).

Run on a quiet machine: ``python benchmarks/throughput.py --jaxmarl-repo /path/to/JaxMARL``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE / "peers"))

import bench_peers  # noqa: E402  (benchmarks/peers/, on the path above)

import bench_train  # noqa: E402
from stigmax.evaluation import bench  # noqa: E402

# Our recurrent MAPPO at the shape of JaxMARL's mappo_homogenous_rnn_mpe.yaml (the closest
# comparison: stigmax has no MPE; foraging-v0 is its cheapest swarm scenario).
JAXMARL_SHAPE: dict[str, Any] = {
    "env_config.num_agents": 3,
    "algo.num_envs": 16,
    "algo.rollout_len": 128,
    "algo.chunk_len": 128,
    "algo.hidden": 128,
    "algo.epochs": 4,
    "algo.num_minibatches": 4,
}

# Training fractions the issue sets bars for: (preset, bar on the fraction of the simulator).
TRAIN_BARS: dict[str, float] = {"foraging": 1 / 3, "flocking_ppo": 1 / 2}


def headlines(
    rows: list[bench.Row], train: dict[str, Any], envs_scale: int = 1
) -> list[dict[str, Any]]:
    """Ratios of the sim table, search-track's env-steps/s and the training fractions."""
    out = bench.headline_ratios(rows, envs_scale)
    for agents in (4, 16):
        r = bench.find_row(rows, "stigmax", "search-track-v0", agents, 64 * envs_scale)
        if r is not None:
            out.append(
                {
                    "ratio": "search-track-v0 env-steps/s (32 × 32, SPF)",
                    "agents": agents,
                    "envs": r.num_envs,
                    "value": r.env_steps_per_s,
                }
            )
    for name, r in train.get("results", {}).items():
        if r.get("status") == "ok" and "fraction_of_sim" in r:
            item = {
                "ratio": f"training {name} / its simulator",
                "agents": r["num_agents"],
                "envs": r["num_envs"],
                "value": r["fraction_of_sim"],
            }
            if name in TRAIN_BARS:
                item["bar"] = TRAIN_BARS[name]
            out.append(item)
    return out


def headline_markdown(items: list[dict[str, Any]]) -> str:
    """The headline list (absolute figures unmarked, ratios with ×)."""
    lines = []
    for x in items:
        if "env-steps/s" in x["ratio"]:
            value = f"{x['value']:,.0f}"
        else:
            value = f"{x['value']:.2f}×"
        bar = f" (bar {x['bar']:.2f})" if "bar" in x else ""
        lines.append(f"- {x['ratio']} at {x['agents']} × {x['envs']}: **{value}**{bar}")
    return "\n".join(lines)


def mappo_markdown(ours: dict[str, Any], theirs: dict[str, Any]) -> str:
    """Our recurrent MAPPO at JaxMARL's shape beside JaxMARL's MAPPO-RNN on MPE."""
    lines = [
        "| trainer | env | agents × envs | env-steps/s | agent-steps/s | compile (s) |",
        "|---|---|---|---:|---:|---:|",
    ]
    for label, r in (("JaxMARL MAPPO-RNN", theirs), ("stigmax MAPPO (GRU)", ours)):
        if r.get("status") != "ok":
            lines.append(f"| {label} | – | – | {r.get('status')} | – | – |")
            continue
        env = r.get("scenario") or r.get("env_id")
        lines.append(
            f"| {label} | {env} | {r['num_agents']} × {r['num_envs']} | {r['env_steps_per_s']:,.0f} "
            f"| {r['agent_steps_per_s']:,.0f} | {r['compile_s']:.1f} |"
        )
    if ours.get("status") == "ok" and theirs.get("status") == "ok":
        lines.append("")
        lines.append(
            f"stigmax / JaxMARL MAPPO-RNN, env-steps/s: "
            f"**{ours['env_steps_per_s'] / theirs['env_steps_per_s']:.2f}×** (same rollout shape: "
            "16 envs × 128 steps, GRU 128, 4 epochs × 4 minibatches; different envs: foraging-v0 "
            "with 3 agents against MPE simple_spread with 3)"
        )
    return "\n".join(lines)


def write_markdown(payload: dict[str, Any], path: Path) -> None:
    """``throughput.md``: the machine, the sim table, the headlines, training and MAPPO tables."""
    from stigmax.fileio import atomic_write_text

    m = payload["machine"]
    matmul = payload["train"].get("matmul") or {}
    peak = matmul.get("peak_gflops")
    rows = [bench.Row(**r) for r in payload["sim_rows"]]
    parts = [
        "# Throughput, one pass on one machine",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['backend']}, JAX {m['jax']}, "
        f"Python {m['python']}, {m['date']}."
        + (
            " **Quick mode: correctness only, the numbers mean nothing.**"
            if payload["quick"]
            else ""
        ),
        f"Float32 matmul peak: {peak:.1f} GFLOP/s."
        if peak
        else "Float32 matmul peak: not measured.",
        "",
        "## Simulation (random actions, auto-resets, compile apart)",
        "",
        bench.suite_markdown(rows),
        "",
        "## Headline ratios (this run)",
        "",
        headline_markdown(payload["headlines"]),
        "",
        "## Training (rollout + update; fraction of the simulator alone at the same size)",
        "",
        bench_train.markdown(payload["train"].get("results", {}), peak),
        "",
        "## Recurrent MAPPO beside JaxMARL's MAPPO-RNN",
        "",
        mappo_markdown(payload["mappo_ours"], payload["jaxmarl_mappo_rnn"]),
        "",
    ]
    atomic_write_text(path, "\n".join(parts))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="end-to-end check, tiny configs")
    parser.add_argument("--kernel", type=Path, default=Path("../shared/bench"))
    parser.add_argument("--peers-root", type=Path, default=bench_peers.DEFAULT_ROOT)
    parser.add_argument("--jaxmarl-repo", type=Path, help="a JaxMARL checkout (MAPPO-RNN)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=1, help="interleaved sim passes (medians)")
    parser.add_argument("--chunks", type=int, default=5, help="timed training chunks per preset")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per configuration")
    parser.add_argument("--envs-scale", type=int, default=1, help="multiply every batch (GPU)")
    parser.add_argument("--skip", nargs="*", default=[], choices=["sim", "peers", "train"])
    parser.add_argument(
        "--baseline-src",
        type=Path,
        help="another checkout's src/ (e.g. before a speed-up): its sim rows too, as 'before'",
    )
    parser.add_argument("--presets", help="comma-separated training presets (default: all)")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "throughput.json")
    args = parser.parse_args()
    from stigmax.core.registry import list_envs
    from stigmax.fileio import atomic_write_text

    def log(line: str) -> None:
        print(line, flush=True)

    quick, scale = args.quick, args.envs_scale
    repeats = 1 if quick else args.repeats
    log(str(bench.machine_info()))
    rows: list[bench.Row] = []
    if "sim" not in args.skip:
        log(bench.SUITE_HEADER)
        suite = bench.suite_for(list_envs(), bench.QUICK_SUITE if quick else bench.SUITE)
        kernel = args.kernel if args.kernel.is_dir() else None
        rows += bench.run_suite(
            suite,
            repeats,
            args.timeout,
            kernel,
            args.rounds,
            scale,
            log=log,
            baseline_src=args.baseline_src,
        )
    if "peers" not in args.skip:
        sizes = bench_peers.QUICK_SIZES if quick else bench_peers.SIZES
        root = args.peers_root.expanduser()
        rows += bench_peers.run_peers(root, sizes, repeats, args.timeout, scale, log=log)
    train: dict[str, Any] = {}
    mappo_ours: dict[str, Any] = {"status": "skipped"}
    mappo_theirs: dict[str, Any] = {"status": "skipped"}
    if "train" not in args.skip:
        chunks = 1 if quick else args.chunks
        presets = args.presets.split(",") if args.presets else None
        train = bench_train.run(
            presets=presets,
            chunks=chunks,
            timeout_s=args.timeout,
            quick=quick,
            envs_scale=scale,
            log=log,
        )
        shape = {**JAXMARL_SHAPE, **({"run.log_every": 2} if quick else {})}
        mappo_ours = bench_train.run_one(bench_train.PRESET, shape, chunks, False, args.timeout)
        log(bench_train.format_line("foraging @ JaxMARL shape", mappo_ours, None))
        mappo_theirs = bench_peers.run_jaxmarl_mappo(
            args.peers_root.expanduser(),
            args.jaxmarl_repo,
            updates=2 if quick else 10,
            repeats=1 if quick else 2,
            timeout_s=args.timeout,
        )
        log(f"JaxMARL MAPPO-RNN: {json.dumps(mappo_theirs)[:300]}")
    payload = {
        "machine": bench.machine_info(),
        "quick": quick,
        "envs_scale": scale,
        "repeats": repeats,
        "rounds": args.rounds,
        "baseline_src": str(args.baseline_src) if args.baseline_src else None,
        "sim_rows": [asdict(r) for r in rows],
        "headlines": headlines(rows, train, scale),
        "train": train,
        "mappo_ours": mappo_ours,
        "jaxmarl_mappo_rnn": mappo_theirs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(payload, indent=2))
    write_markdown(payload, args.out.with_suffix(".md"))
    log(f"results: {args.out} and {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
