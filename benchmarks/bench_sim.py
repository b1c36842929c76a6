"""Simulation throughput of foraging-v0: agent-steps/s, compile time and peak memory.

Run on a quiet machine: ``python benchmarks/bench_sim.py [--quick]`` (the same as
``stigmax bench sim``). Writes ``benchmarks/results/sim.json`` and prints a table and its Markdown
form for the README. Targets on a 2-core CPU (issue 2): >= 1.5M agent-steps/s at 32 agents x 64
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
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "sim.json"))
    args = parser.parse_args()
    grid = bench.QUICK_GRID if args.quick else bench.DEFAULT_GRID
    bench.report("foraging-v0", grid, args.repeats, Path(args.out))


if __name__ == "__main__":
    main()
