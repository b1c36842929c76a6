"""This machine's measured float32 matmul peak under JAX/XLA: the FLOP/s a trainer's update is held to.

Times ``a @ b`` for square float32 matrices of several sizes (jitted, after warm-up, median of
repeats; FLOPs = 2·n³) and reports the best as the peak. ``benchmarks/bench_train.py`` divides each
trainer's achieved FLOP/s (XLA ``cost_analysis`` FLOPs of a compiled chunk / its wall time) by it.
Prints one JSON line: ``{"peak_gflops": ..., "by_size": {n: gflops}, ...}``.

Run: ``python benchmarks/bench_matmul.py [--sizes 256 512 1024 2048] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time


def matmul_gflops(n: int, repeats: int = 5, min_s: float = 0.2) -> float:
    """Median GFLOP/s of an ``n × n`` float32 matmul, each repeat at least ``min_s`` long."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    f = jax.jit(lambda x, y: x @ y)
    jax.block_until_ready(f(a, b))
    rates = []
    for _ in range(repeats):
        calls, t0 = 0, time.perf_counter()
        while True:
            jax.block_until_ready(f(a, b))
            calls += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= min_s:
                break
        rates.append(2.0 * n**3 * calls / elapsed / 1e9)
    return statistics.median(rates)


def measure(sizes: tuple[int, ...] = (256, 512, 1024, 2048), repeats: int = 5) -> dict:
    """The per-size GFLOP/s and their best (the peak)."""
    import jax

    by_size = {n: matmul_gflops(n, repeats) for n in sizes}
    return {
        "peak_gflops": max(by_size.values()),
        "by_size": {str(n): v for n, v in by_size.items()},
        "dtype": "float32",
        "backend": jax.default_backend(),
        "repeats": repeats,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024, 2048])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(json.dumps(measure(tuple(args.sizes), args.repeats)))


if __name__ == "__main__":
    main()
