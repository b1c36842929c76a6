"""Simulation throughput of foraging-v0 (or, with ``--all``, every scenario beside the bare kernel).

Run on a quiet machine: ``python benchmarks/bench_sim.py [--quick]`` (the same as
``stigmax bench sim``). Writes ``benchmarks/results/sim.json`` and prints a table and its Markdown
form for the README. ``--all`` is ``stigmax bench sim --all`` (``benchmarks/results/sim_all.json``):
every registered scenario at its issue-19 configurations and ``kernel_jax.py`` from ``--kernel``. Targets on a 2-core CPU (issue 2): >= 1.5M agent-steps/s at 32 agents x 64
envs, >= 300k for one 1,024-agent env, peak memory < 2 GiB everywhere.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stigmax.evaluation import bench


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", help="JSON (default results/sim.json, --all results/sim_all.json)")
    parser.add_argument("--all", action="store_true", help="every scenario and the bare kernel")
    parser.add_argument("--kernel", type=Path, default=Path("../shared/bench"))
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds per configuration")
    parser.add_argument("--rounds", type=int, default=1, help="interleaved passes (medians)")
    parser.add_argument("--envs-scale", type=int, default=1, help="multiply every batch (GPU)")
    args = parser.parse_args()
    results = Path(__file__).parent / "results"
    if args.all:
        out = Path(args.out) if args.out else results / "sim_all.json"
        kernel = args.kernel if args.kernel.is_dir() else None
        bench.report_all(
            args.repeats, out, kernel, args.timeout, args.rounds, args.envs_scale, args.quick
        )
        return
    args.out = args.out or str(results / "sim.json")
    grid = bench.QUICK_GRID if args.quick else bench.DEFAULT_GRID
    bench.report("foraging-v0", grid, args.repeats, Path(args.out))


if __name__ == "__main__":
    main()
