"""Runs every shipped experiment file end to end with ``--quick`` on a tiny budget.

Not a benchmark of speed: the pre-release check that each file's trainings, cells, analyses, figures
and report go through on real data (the test suite only parses them, since this takes minutes per
file on a 2-core CPU: a compile per training and per static env configuration). Training is cut to
one or two updates and episodes to 30 steps, so the numbers in the reports mean nothing.

    .venv/bin/python benchmarks/check_experiment_files.py [FILE ...]   # default: configs/experiments/*
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

TINY = [
    "--set", "episodes=2",
    "--set", "env_config.max_steps=30",
    "--set", "train.algo.total_env_steps=2560",
    "--set", "train.run.eval_episodes=1",
    "--set", "train.run.log_every=1",
]  # fmt: skip


def check(path: Path) -> float:
    """Runs one file; raises AssertionError naming what is missing. Returns the seconds taken."""
    from stigmax.cli import main
    from stigmax.experiments import load

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        assert main(["experiment", str(path), "--quick", "--out", out, *TINY]) == 0, path
        exp = load(path, quick=True)
        report = (Path(out) / "report.md").read_text()
        assert report.count("**Verdict:") == len(exp.studies), f"{path}: a study has no verdict"
        figures = len(list((Path(out) / "figures").glob("*.png")))
        want = sum(len(s.figures) for s in exp.studies)
        assert figures == want, f"{path}: {figures} figures written, {want} declared"
        assert "failed:" not in report, f"{path}: a figure failed (see its report.md)"
        for name in exp.training:
            assert (Path(out) / "train" / name / "seed0" / "checkpoints").is_dir(), name
    return time.perf_counter() - t0


def main(argv: list[str]) -> int:
    files = [Path(a) for a in argv] or sorted((ROOT / "configs/experiments").glob("*.yaml"))
    for path in files:
        print(f"{path.name}: ok in {check(path):.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
