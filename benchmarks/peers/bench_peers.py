"""Times the peers, each in its own venv (``install.py``) and in its own subprocess per configuration.

JaxMARL 0.2.0 MPE ``simple_spread`` (``jaxmarl_mpe.py``) and VMAS 1.5.2 ``flocking``
(``vmas_flocking.py``, torch threads = cores) at 8 and 32 agents × 64 and 1,024 envs, random
actions; JaxMARL's MAPPO-RNN training on MPE (``jaxmarl_mappo.py``, from a JaxMARL checkout given by
``--jaxmarl-repo``). Rows come back as :class:`stigmax.evaluation.bench.Row`, the same table as
``stigmax bench sim --all``; a peer whose venv is missing is a ``missing`` row, one that runs past
``--timeout`` a ``timeout`` row. ``benchmarks/throughput.py`` runs this beside stigmax's own.

Usage: ``python benchmarks/peers/bench_peers.py [--root DIR] [--jaxmarl-repo DIR] [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

from stigmax.evaluation.bench import ChildOutcome, Row, format_suite_row, run_child, suite_markdown

HERE = Path(__file__).resolve().parent
DEFAULT_ROOT = Path.home() / ".cache" / "stigmax-peers"
SIZES: tuple[tuple[int, int], ...] = ((8, 64), (32, 64), (8, 1024), (32, 1024))
QUICK_SIZES: tuple[tuple[int, int], ...] = ((8, 64), (32, 64))
PEERS: dict[str, tuple[str, str, str]] = {  # system -> (venv name, child script, scenario)
    "jaxmarl": ("jaxmarl", "jaxmarl_mpe.py", "simple_spread"),
    "vmas": ("vmas", "vmas_flocking.py", "flocking"),
}


def peer_python(root: Path, venv: str) -> Path:
    """The interpreter of one peer's venv (see ``install.py``)."""
    return root / venv / "bin" / "python"


def peer_row(system: str, agents: int, envs: int, outcome: ChildOutcome) -> Row:
    """A table row from one peer child's outcome."""
    row = Row(system, PEERS[system][2], agents, envs, outcome.status, detail=outcome.detail)
    if outcome.status == "ok":
        r = outcome.records[-1]
        row.agent_steps_per_s = float(r["agent_steps_per_s"])
        row.env_steps_per_s = float(r["env_steps_per_s"])
        row.compile_s = float(r["compile_s"])
        row.peak_rss_mib = float(r["peak_rss_mib"])
        if "torch_threads" in r:
            row.detail = f"torch {r['torch']}, {r['torch_threads']} threads"
        else:
            row.detail = f"{system} {r.get('version', '')}, jax {r.get('jax', '')}".strip()
    return row


def run_peers(
    root: Path,
    sizes: tuple[tuple[int, int], ...] = SIZES,
    repeats: int = 5,
    timeout_s: float = 600.0,
    envs_scale: int = 1,
    runner: Any = run_child,
    log: Any = print,
) -> list[Row]:
    """Every peer at every size, interleaved (JaxMARL then VMAS at each size)."""
    rows = []
    for agents, envs in sizes:
        envs *= envs_scale
        for system, (venv, script, scenario) in PEERS.items():
            py = peer_python(root, venv)
            if not py.exists():
                row = Row(system, scenario, agents, envs, "missing", detail=f"no venv {py.parent}")
            else:
                cmd = [str(py), str(HERE / script), "--agents", str(agents), "--envs", str(envs)]
                cmd += ["--repeats", str(repeats)]
                row = peer_row(system, agents, envs, runner(cmd, timeout_s, HERE))
            rows.append(row)
            log(format_suite_row(row))
    return rows


def run_jaxmarl_mappo(
    root: Path,
    repo: Path | None,
    updates: int = 10,
    repeats: int = 2,
    timeout_s: float = 900.0,
    runner: Any = run_child,
) -> dict[str, Any]:
    """JaxMARL's MAPPO-RNN on MPE: its record, or ``status`` and ``detail``."""
    py = peer_python(root, "jaxmarl")
    if repo is None or not (repo / "baselines" / "MAPPO" / "mappo_rnn_mpe.py").is_file():
        return {"status": "missing", "detail": f"no JaxMARL checkout with baselines/ at {repo}"}
    if not py.exists():
        return {"status": "missing", "detail": f"no venv {py.parent}"}
    cmd = [str(py), str(HERE / "jaxmarl_mappo.py"), "--repo", str(repo)]
    cmd += ["--updates", str(updates), "--repeats", str(repeats)]
    outcome = runner(cmd, timeout_s, HERE)
    if outcome.status != "ok":
        return {"status": outcome.status, "detail": outcome.detail}
    return {"status": "ok", **outcome.records[-1]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--root", type=Path, default=DEFAULT_ROOT, help="where install.py put venvs"
    )
    parser.add_argument("--jaxmarl-repo", type=Path, help="a JaxMARL checkout (for MAPPO-RNN)")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--timeout", type=float, default=600.0)
    parser.add_argument("--out", type=Path, default=HERE.parent / "results" / "peers.json")
    args = parser.parse_args()
    from stigmax.evaluation.bench import SUITE_HEADER, machine_info
    from stigmax.fileio import atomic_write_text

    root = args.root.expanduser()
    print(SUITE_HEADER, flush=True)
    rows = run_peers(
        root,
        QUICK_SIZES if args.quick else SIZES,
        1 if args.quick else args.repeats,
        args.timeout,
        log=lambda line: print(line, flush=True),
    )
    mappo = run_jaxmarl_mappo(
        root, args.jaxmarl_repo, updates=2 if args.quick else 10, repeats=1 if args.quick else 2
    )
    print(suite_markdown(rows))
    print("JaxMARL MAPPO-RNN:", json.dumps(mappo))
    payload = {
        "machine": {**machine_info(), "torch_threads": os.cpu_count()},
        "rows": [asdict(r) for r in rows],
        "jaxmarl_mappo_rnn": mappo,
    }
    atomic_write_text(args.out, json.dumps(payload, indent=2))
    print(f"results: {args.out}")


if __name__ == "__main__":
    main()
