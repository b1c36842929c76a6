"""Frame rendering time: :func:`stigmax.render.frames.render_frame` on the busiest foraging scene.

The scene is the one ``tests/test_render.py::test_busy_frame_draws_every_layer_deterministically``
checks for content: the 20 m arena, a 64 × 64 field, 100 agents with headings, 36 items, the nest,
an obstacle and a text overlay. Each configuration (frame size, bilinear or nearest field) is
rendered ``--warmup`` times unmeasured, then ``--repeats`` times measured one by one with
``time.perf_counter``; the median, the 90th percentile and the minimum per frame are reported, with
the frames per second of the median. The bar: a 512-pixel frame well under 100 ms (a 500-frame
video then renders in under a minute); a few milliseconds is typical. Timings move with the
machine's load, which is why they live here and not in the tests.

Run: ``python benchmarks/bench_render.py [--repeats 50] [--out benchmarks/results/render.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from stigmax.core.scene import Scene
from stigmax.render.frames import render_frame

CONFIGS = [(256, True), (512, True), (512, False), (1024, True)]


def busy_scene(n_agents: int = 100, seed: int = 0) -> Scene:
    """The benchmark's scene (the same as the render test's)."""
    rng = np.random.default_rng(seed)
    return Scene(
        width=20.0,
        height=20.0,
        agent_pos=rng.random((n_agents, 2)) * 20,
        agent_heading=rng.random(n_agents),
        agent_radius=0.2,
        agent_alive=np.ones(n_agents, bool),
        agent_load=np.zeros(n_agents, bool),
        field=rng.random((1, 64, 64)).astype(np.float32),
        items=rng.random((36, 2)) * 20,
        nest=(10.0, 10.0, 1.5),
        circles=np.array([[5.0, 5.0, 1.0]]),
        title="busy",
        lines=["a", "b"],
    )


def time_config(scene: Scene, size: int, smooth: bool, warmup: int, repeats: int) -> dict:
    """Per-frame timings of one configuration, in milliseconds."""
    for _ in range(warmup):
        render_frame(scene, size, smooth_field=smooth)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        render_frame(scene, size, smooth_field=smooth)
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    median = statistics.median(times)
    return {
        "size": size,
        "smooth_field": smooth,
        "median_ms": round(median, 3),
        "p90_ms": round(times[int(0.9 * (len(times) - 1))], 3),
        "min_ms": round(times[0], 3),
        "fps_at_median": round(1e3 / median, 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "render.json"
    )
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.warmup < 0:
        parser.error("--repeats must be >= 1 and --warmup >= 0")
    scene = busy_scene()
    rows = [time_config(scene, s, sm, args.warmup, args.repeats) for s, sm in CONFIGS]
    for r in rows:
        field = "bilinear" if r["smooth_field"] else "nearest"
        print(
            f"{r['size']:5d} px {field:8s}  median {r['median_ms']:7.2f} ms  "
            f"p90 {r['p90_ms']:7.2f} ms  ({r['fps_at_median']:.0f} frames/s)"
        )
    result = {
        "benchmark": "render_frame",
        "repeats": args.repeats,
        "warmup": args.warmup,
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "loadavg_1m": round(os.getloadavg()[0], 2),
        },
        "results": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
