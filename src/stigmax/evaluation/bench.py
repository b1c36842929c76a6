"""Simulation throughput benchmark (``stigmax bench sim``, ``benchmarks/bench_sim.py``).

Unit: agent-steps per second = environments × agents × steps / wall second, with random actions
sampled inside the jitted loop, auto-resets included (``step_batch``), compilation excluded and
reported separately. Each configuration runs in its own subprocess so its peak resident memory
(``ru_maxrss``) is its own. Timings are medians over repeats of ≥ 0.3 s chunks.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from stigmax.fileio import atomic_write_text

DEFAULT_GRID: tuple[tuple[int, int], ...] = (
    *tuple((agents, envs) for agents in (8, 32, 128) for envs in (1, 64, 1024)),
    (1024, 1),
)

# One environment of 1,024 agents uses a 64 m arena (about the agent density of 100 agents in the
# default 20 m arena): a thousand 0.2 m robots cannot spawn clear of each other in the default nest.
LARGE_SWARM_OVERRIDES = {"arena_size": 64.0}


@dataclass
class SimResult:
    """One benchmark configuration's measurements."""

    env_id: str
    num_agents: int
    num_envs: int
    agent_steps_per_s: float
    env_steps_per_s: float
    compile_s: float
    peak_rss_mib: float
    repeats: int
    steps_per_chunk: int
    overrides: dict[str, Any]


def measure_one(
    env_id: str, num_agents: int, num_envs: int, overrides: dict[str, Any], repeats: int = 5
) -> SimResult:
    """Measures one configuration in this process (call through :func:`run_grid` for memory)."""
    import jax
    import jax.numpy as jnp

    from stigmax.core.registry import make

    env = make(env_id, num_agents=num_agents, **overrides)
    params = env.default_params
    space = env.action_space()
    # Chunk length: about 1e6 agent-steps per chunk, between 10 and 2000 steps.
    chunk = int(min(2000, max(10, 1_000_000 // (num_agents * num_envs))))

    @jax.jit
    def run(key: jax.Array, obs: jax.Array, states: Any) -> tuple[jax.Array, Any, jax.Array]:
        def body(loop: tuple, k: jax.Array) -> tuple[tuple, None]:
            obs, states, total = loop
            k_act, k_env = jax.random.split(k)
            actions = jax.vmap(lambda kk: space.sample(kk, num_agents))(
                jax.random.split(k_act, num_envs)
            )
            obs, states, reward, *_ = env.step_batch(
                jax.random.split(k_env, num_envs), states, actions, params
            )
            return (obs, states, total + jnp.sum(reward)), None

        (obs, states, total), _ = jax.lax.scan(
            body, (obs, states, jnp.zeros(())), jax.random.split(key, chunk)
        )
        return obs, states, total

    key = jax.random.key(0)
    t0 = time.perf_counter()
    reset = jax.jit(lambda k: env.reset_batch(jax.random.split(k, num_envs), params))
    obs, states = reset(key)
    out = run(key, obs, states)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    obs, states, _ = out

    rates = []
    for i in range(repeats):
        steps, t_start = 0, time.perf_counter()
        while True:
            obs, states, total = run(jax.random.fold_in(key, i * 1000 + steps), obs, states)
            jax.block_until_ready(total)
            steps += chunk
            elapsed = time.perf_counter() - t_start
            if elapsed >= 0.3:
                break
        rates.append(steps * num_envs * num_agents / elapsed)
    rate = statistics.median(rates)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB -> MiB on Linux
    return SimResult(
        env_id=env_id,
        num_agents=num_agents,
        num_envs=num_envs,
        agent_steps_per_s=rate,
        env_steps_per_s=rate / num_agents,
        compile_s=compile_s,
        peak_rss_mib=peak,
        repeats=repeats,
        steps_per_chunk=chunk,
        overrides=overrides,
    )


def run_grid(
    env_id: str = "foraging-v0",
    grid: tuple[tuple[int, int], ...] = DEFAULT_GRID,
    repeats: int = 5,
    out: Path | None = None,
) -> list[SimResult]:
    """Runs every ``(agents, envs)`` configuration in a fresh subprocess and optionally writes JSON."""
    results = []
    for agents, envs in grid:
        overrides = LARGE_SWARM_OVERRIDES if agents >= 1024 else {}
        cmd = [
            sys.executable,
            "-m",
            "stigmax.evaluation.bench",
            env_id,
            str(agents),
            str(envs),
            json.dumps(overrides),
            str(repeats),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"benchmark {agents}x{envs} failed:\n{proc.stderr[-3000:]}")
        res = SimResult(**json.loads(proc.stdout.strip().splitlines()[-1]))
        results.append(res)
        print(format_row(res), flush=True)
    if out is not None:
        write_json(results, out)
    return results


def machine_info() -> dict[str, Any]:
    """Where the numbers came from."""
    import jax

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "date": time.strftime("%Y-%m-%d"),
    }


def write_json(results: list[SimResult], path: Path) -> None:
    """Writes results and machine facts atomically."""
    atomic_write_text(
        path,
        json.dumps({"machine": machine_info(), "results": [asdict(r) for r in results]}, indent=2),
    )


HEADER = f"{'agents':>7} {'envs':>6} {'agent-steps/s':>15} {'env-steps/s':>13} {'compile s':>10} {'peak MiB':>9}"


def format_row(r: SimResult) -> str:
    """One aligned table row."""
    return (
        f"{r.num_agents:>7} {r.num_envs:>6} {r.agent_steps_per_s:>15,.0f} {r.env_steps_per_s:>13,.0f} "
        f"{r.compile_s:>10.1f} {r.peak_rss_mib:>9.0f}"
    )


def markdown_table(results: list[SimResult]) -> str:
    """The README table."""
    lines = [
        "| agents | envs | agent-steps/s | env-steps/s | compile (s) | peak memory (MiB) |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        lines.append(
            f"| {r.num_agents} | {r.num_envs} | {r.agent_steps_per_s:,.0f} | {r.env_steps_per_s:,.0f} "
            f"| {r.compile_s:.1f} | {r.peak_rss_mib:.0f} |"
        )
    return "\n".join(lines)


QUICK_GRID: tuple[tuple[int, int], ...] = ((8, 1), (32, 64))


def parse_grid(text: str) -> tuple[tuple[int, int], ...]:
    """``"8x1,32x64"`` -> ``((8, 1), (32, 64))``; raises ``ValueError`` naming a bad entry."""
    out = []
    for item in text.split(","):
        parts = item.strip().split("x")
        if len(parts) != 2 or not all(x.isdigit() and int(x) > 0 for x in parts):
            raise ValueError(f"grid entry {item!r} must look like AGENTSxENVS, e.g. 32x64")
        out.append((int(parts[0]), int(parts[1])))
    return tuple(out)


def report(
    env_id: str, grid: tuple[tuple[int, int], ...], repeats: int, out: Path
) -> list[SimResult]:
    """Runs the grid, printing machine facts, one row per configuration and the Markdown table."""
    print(machine_info())
    print(HEADER)
    results = run_grid(env_id, grid, repeats=repeats, out=out)
    print()
    print(markdown_table(results))
    print(f"results: {out}")
    return results


if __name__ == "__main__":  # subprocess entry used by run_grid
    env_id, agents, envs, overrides, repeats = sys.argv[1:6]
    result = measure_one(env_id, int(agents), int(envs), json.loads(overrides), int(repeats))
    print(json.dumps(asdict(result)))
