"""Inference time per robot of the exported urban-v0 policies, float32 and int8, on this CPU.

The urban document (seeds/004, sections 3.5 and 6.1) quantizes its policy to int8 for a 50 ms
budget on an Intel NUC and reports "below 20 ms" per robot at 100 robots. This script exports
the modules the urban experiment trained (``configs/experiments/urban.yaml``; seed 0 of each) with
``stigmax export`` (the float model checked against the flax actor, the int8 one accepted only
within the exporter's measured bound over a rollout), then times one step per robot on one
thread with onnxruntime:

* ``coarse_gcn``: MAPPO's actor with the 3-round graph encoder. Its ONNX model takes a whole
  swarm's rows (each robot's row reads only what was delivered to it); the time is the swarm's
  divided by N, so it is measured at N = 20, 50 and 100 (the same weights: the encoder reads N
  from the row width).
* ``refine_ddpg``, ``coarse_mlp``, ``single_ddpg``: per-robot MLPs, timed on one robot's row.
* The hierarchical policy's time per robot is ``coarse_gcn + refine_ddpg``.

Usage: ``python benchmarks/urban_inference.py [--train runs/experiments/urban/train]
[--out benchmarks/results/urban_inference.json] [--sizes 20,50,100]``. Run it alone (timings).
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path
from typing import Any

MODULES = ("coarse_gcn", "coarse_mlp", "refine_ddpg", "single_ddpg")


def _graph_times(run: Path, sizes: list[int], tmp: Path) -> dict[str, dict[str, float]]:
    """Float and int8 µs per robot of a graph-encoder actor at each swarm size."""
    import onnx

    from stigmax.export import (
        actor_spec,
        build_onnx_model,
        float_nodes,
        quantize,
        session,
        time_per_robot,
        to_numpy,
    )
    from stigmax.training import load_run

    setup, ts = load_run(run)
    env = setup.env
    local_dim, msg_dim, _ = env.graph_layout
    params = to_numpy(ts.actor_params)
    out: dict[str, dict[str, float]] = {}
    for n in sizes:
        width = local_dim + msg_dim + 3 * n
        spec = actor_spec(setup.trainer.actor, width, env.action_space())
        model = build_onnx_model(spec, params)
        src, dst = tmp / f"gcn{n}.onnx", tmp / f"gcn{n}_int8.onnx"
        onnx.save(model, str(src))
        quantize(src, dst, float_nodes(spec))
        out[str(n)] = {
            "float_us": 1e6 * time_per_robot(session(str(src)), width, spec.state_size),
            "int8_us": 1e6 * time_per_robot(session(str(dst)), width, spec.state_size),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train", default="runs/experiments/urban/train")
    parser.add_argument("--out", default="benchmarks/results/urban_inference.json")
    parser.add_argument("--sizes", default="20,50,100")
    parser.add_argument("--seed", type=int, default=0, help="training seed of each module")
    args = parser.parse_args(argv)
    from stigmax.export import ExportError, export_onnx
    from stigmax.fileio import atomic_write_text

    sizes = [int(s) for s in args.sizes.split(",")]
    result: dict[str, Any] = {
        "machine": f"{platform.processor() or platform.machine()}, {platform.system()}",
        "threads": 1,
        "modules": {},
    }
    with tempfile.TemporaryDirectory(prefix="urban-onnx-") as tmp_name:
        tmp = Path(tmp_name)
        for name in MODULES:
            run = Path(args.train) / name / f"seed{args.seed}"
            if not run.is_dir():
                raise SystemExit(f"no run {run}: run configs/experiments/urban.yaml first")
            entry: dict[str, Any] = {"run": str(run)}
            report = export_onnx(run, tmp / f"{name}.onnx")
            entry["float_us"] = report.float_us
            entry["float_bytes"] = report.float_bytes
            entry["float_max_error"] = report.float_max_error
            try:
                q = export_onnx(run, tmp / f"{name}_int8.onnx", int8=True)
                entry.update(
                    int8_us=q.int8_us,
                    int8_bytes=q.int8_bytes,
                    int8_accepted=True,
                    int8_disagreement=q.action_disagreement,
                    int8_relative_action_error=q.relative_action_error,
                )
            except ExportError as err:
                entry.update(int8_accepted=False, int8_refused=str(err))
            if name == "coarse_gcn":
                entry["per_swarm_size"] = _graph_times(run, sizes, tmp)
            result["modules"][name] = entry
            print(name, json.dumps({k: v for k, v in entry.items() if k != "run"}, default=str))
    gcn, ddpg = result["modules"]["coarse_gcn"], result["modules"]["refine_ddpg"]
    result["hierarchical_us"] = {
        n: {
            "float": t["float_us"] + ddpg["float_us"],
            "int8": t["int8_us"] + ddpg.get("int8_us", ddpg["float_us"]),
        }
        for n, t in gcn["per_swarm_size"].items()
    }
    print("hierarchical (coarse_gcn + refine_ddpg), µs per robot:", result["hierarchical_us"])
    atomic_write_text(Path(args.out), json.dumps(result, indent=2, default=str) + "\n")
    print("wrote", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
