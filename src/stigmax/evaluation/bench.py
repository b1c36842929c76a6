"""Simulation throughput benchmark (``stigmax bench sim``, ``benchmarks/bench_sim.py``).

Unit: agent-steps per second = environments × agents × steps / wall second, with random actions
sampled inside the jitted loop, auto-resets included (``step_batch``), compilation excluded and
reported separately. Each configuration runs in its own subprocess so its peak resident memory
(``ru_maxrss``) is its own. Timings are medians over repeats of ≥ 0.3 s chunks.

``stigmax bench sim --all`` runs :data:`SUITE` (every registered scenario at its issue-19
configurations) plus the bare JAX kernel (``kernel_jax.py``, from a directory given on the command
line) right after the foraging configuration of the same size, each in its own subprocess with a
per-configuration timeout: a configuration that runs past it is reported as ``timeout`` instead of
hanging the run. ``--rounds N`` repeats the whole interleaved pass and keeps medians, so a ratio
compares numbers taken minutes apart at most.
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
from dataclasses import asdict, dataclass, field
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
    env_id: str,
    num_agents: int,
    num_envs: int,
    overrides: dict[str, Any],
    repeats: int = 5,
    max_chunk: int = 2000,
) -> SimResult:
    """Measures one configuration in this process (call through :func:`run_grid` for memory).

    ``max_chunk`` caps the steps of one jitted chunk: a slow scenario (search-track, urban) would
    otherwise spend minutes per ~1e6 agent-step chunk; its ≥ 0.3 s repeats need far fewer steps.
    """
    from stigmax.core.registry import make

    env = make(env_id, num_agents=num_agents, **overrides)
    return measure_env(env, env.default_params, num_envs, repeats, max_chunk, env_id, overrides)


def chunk_runner(env: Any, params: Any, num_envs: int, chunk: int) -> Any:
    """The jitted ``run(key, obs, states) -> (obs, states, reward_sum)`` of ``chunk`` random-action
    steps of ``num_envs`` envs (what :func:`measure_env` times; ``profile_bench.py`` varies it)."""
    import jax
    import jax.numpy as jnp

    num_agents = env.num_agents
    space = env.action_space()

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

    return run


def measure_env(
    env: Any,
    params: Any,
    num_envs: int,
    repeats: int = 5,
    max_chunk: int = 2000,
    env_id: str = "",
    overrides: dict[str, Any] | None = None,
) -> SimResult:
    """:func:`measure_one` for an env object already built (a trainer's, in ``bench_train.py``).

    ``peak_rss_mib`` is this process's peak so far: measure in a fresh subprocess for the sim's own.
    """
    import jax

    num_agents = env.num_agents
    # Chunk length: about 1e6 agent-steps per chunk, between 10 and 2000 steps.
    chunk = int(min(max_chunk, max(10, 1_000_000 // (num_agents * num_envs))))
    run = chunk_runner(env, params, num_envs, chunk)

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
        env_id=env_id or getattr(env, "env_id", type(env).__name__),
        num_agents=num_agents,
        num_envs=num_envs,
        agent_steps_per_s=rate,
        env_steps_per_s=rate / num_agents,
        compile_s=compile_s,
        peak_rss_mib=peak,
        repeats=repeats,
        steps_per_chunk=chunk,
        overrides=dict(overrides or {}),
    )


def jaxpr_flops(fn: Any, *args: Any, static_argnums: tuple[int, ...] = ()) -> dict[str, float]:
    """The matmul and convolution FLOPs of ``fn(*args)``, loops counted as many times as they run.

    XLA's ``cost_analysis`` of a compiled program counts a ``while`` body once whatever its trip
    count (a 100-step scan of a matmul reports one matmul's FLOPs), so a training chunk, a scan of
    scans, is undercounted by orders of magnitude. This walks the jaxpr instead: ``dot_general``
    (2 · output size · contracted size) and ``conv_general_dilated`` (2 · output size · kernel
    size per output feature), times each enclosing ``scan``'s length; a ``cond`` counts its
    costliest branch (an upper bound when that branch is skipped at run time); a ``while`` with an unknown trip count counts its body once and is reported in
    ``unknown_trip_loops``. Elementwise work is left out: this is the network's arithmetic floor.
    """
    import math

    import jax
    from jax.extend import core as jax_core

    closed = jax.make_jaxpr(fn, static_argnums=static_argnums)(*args)
    unknown = 0

    def walk(jaxpr: Any) -> float:
        nonlocal unknown
        total = 0.0
        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            if name == "dot_general":
                (lhs_contract, _), _ = eqn.params["dimension_numbers"]
                lhs = eqn.invars[0].aval.shape
                k = math.prod(lhs[d] for d in lhs_contract)
                total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * k
            elif name == "conv_general_dilated":
                rhs = eqn.invars[1].aval.shape
                out_feature = eqn.params["dimension_numbers"].rhs_spec[0]
                per_output = math.prod(rhs) / rhs[out_feature]
                total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * per_output
            elif name == "scan":
                total += eqn.params["length"] * walk(eqn.params["jaxpr"].jaxpr)
            elif name == "cond":
                total += max(walk(b.jaxpr) for b in eqn.params["branches"])
            elif name == "while":
                unknown += 1
                total += walk(eqn.params["body_jaxpr"].jaxpr)
            else:
                for sub in jax_core.jaxprs_in_params(eqn.params):
                    total += walk(sub)
        return total

    flops = walk(closed.jaxpr)
    return {"flops": flops, "unknown_trip_loops": float(unknown)}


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


# ---------------------------------------------------------------- the whole suite (--all)


@dataclass
class SuiteConfig:
    """One configuration of :data:`SUITE`: a scenario at ``num_agents`` × ``num_envs``."""

    env_id: str
    num_agents: int
    num_envs: int
    overrides: dict[str, Any] = field(default_factory=dict)
    max_chunk: int = 2000  # steps per jitted chunk at most (see :func:`measure_one`)


SEARCH_TRACK_DOC = {"grid_size": 32, "spf_mode": "obs_reward"}  # the document's 32 × 32, SPF on

SUITE: tuple[SuiteConfig, ...] = (
    SuiteConfig("foraging-v0", 32, 64),
    SuiteConfig("foraging-v0", 8, 1024),
    SuiteConfig("foraging-v0", 128, 64),
    SuiteConfig("foraging-v0", 1024, 1, dict(LARGE_SWARM_OVERRIDES)),
    SuiteConfig("flocking-v0", 8, 64),
    SuiteConfig("flocking-v0", 32, 64),
    SuiteConfig("flocking-v0", 8, 1024),
    SuiteConfig("flocking-v0", 32, 1024),
    SuiteConfig("boxes-v0", 8, 64),
    SuiteConfig("boxes-v0", 8, 1024),
    SuiteConfig("urban-v0", 20, 64, max_chunk=200),
    SuiteConfig("search-track-v0", 4, 64, dict(SEARCH_TRACK_DOC), max_chunk=32),
    SuiteConfig("search-track-v0", 16, 64, dict(SEARCH_TRACK_DOC), max_chunk=16),
    SuiteConfig("mpe-simple-spread-v0", 3, 64),
    SuiteConfig("mpe-simple-spread-v0", 3, 1024),
)

# --quick: one small configuration per scenario, to check the pass end to end.
QUICK_SUITE: tuple[SuiteConfig, ...] = (
    SuiteConfig("foraging-v0", 32, 64, max_chunk=100),
    SuiteConfig("flocking-v0", 8, 64, max_chunk=100),
    SuiteConfig("boxes-v0", 8, 64, max_chunk=100),
    SuiteConfig("urban-v0", 20, 8, max_chunk=50),
    SuiteConfig("search-track-v0", 4, 8, dict(SEARCH_TRACK_DOC), max_chunk=8),
    SuiteConfig("mpe-simple-spread-v0", 3, 64, max_chunk=100),
)

# The bare kernel runs beside foraging-v0 at these sizes (its ``--variant full``).
KERNEL_SIZES: tuple[tuple[int, int], ...] = ((32, 64), (8, 1024), (128, 64))
KERNEL = "kernel-jax"


@dataclass
class Row:
    """One line of the suite's table: a system (stigmax or a peer) at one size, or why not."""

    system: str  # "stigmax", "kernel-jax", "jaxmarl", "vmas", ...
    scenario: str
    num_agents: int
    num_envs: int
    status: str  # "ok", "timeout", "error" or "missing"
    agent_steps_per_s: float | None = None
    env_steps_per_s: float | None = None
    compile_s: float | None = None
    peak_rss_mib: float | None = None
    detail: str = ""  # the error's tail, the timeout, or a note (threads, overrides)
    rounds: int = 1


@dataclass
class ChildOutcome:
    """What one benchmark subprocess gave back: its JSON lines, or why it gave none."""

    status: str  # "ok", "timeout" or "error"
    records: list[dict[str, Any]]
    detail: str
    wall_s: float


def run_child(
    cmd: list[str], timeout_s: float, cwd: Path | None = None, env: dict[str, str] | None = None
) -> ChildOutcome:
    """Runs ``cmd`` in its own session; every stdout line that parses as a JSON object is a record.

    Past ``timeout_s`` the whole process group is killed and the outcome is ``timeout`` (what it
    printed so far is kept), so one slow configuration cannot hang the run.
    """
    import signal

    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd,
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout_s)
        status = "ok" if proc.returncode == 0 else "error"
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        status = "timeout"
    records = []
    for line in (out or "").splitlines():
        line = line.strip()
        if line.startswith("{"):
            try:
                value = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(value, dict):
                records.append(value)
    if status == "ok" and not records:
        status = "error"
        err = (err or "") + "\nno JSON record on stdout"
    if status == "timeout":
        detail = f"timed out after {timeout_s:.0f} s"
    elif status == "error":
        detail = f"exit {proc.returncode}: " + (err or "").strip()[-600:]
    else:
        detail = ""
    return ChildOutcome(status, records, detail, time.perf_counter() - t0)


def sim_command(cfg: SuiteConfig, repeats: int, as_script: bool = False) -> list[str]:
    """The subprocess that measures one stigmax configuration (this module's ``__main__``).

    ``as_script`` runs this file by path instead of as ``stigmax.evaluation.bench``, so that with
    another checkout's ``src`` on ``PYTHONPATH`` (see :func:`baseline_env`) the same measuring code
    times that checkout's scenarios.
    """
    return [
        sys.executable,
        *(("-u", __file__) if as_script else ("-m", "stigmax.evaluation.bench")),
        cfg.env_id,
        str(cfg.num_agents),
        str(cfg.num_envs),
        json.dumps(cfg.overrides),
        str(repeats),
        str(cfg.max_chunk),
    ]


# Runs kernel_jax.py as __main__ with the arguments after "--", then prints this child's peak memory.
KERNEL_WRAPPER = (
    "import json, resource, runpy, sys\n"
    "sys.argv = ['kernel_jax.py', *sys.argv[1:]]\n"
    "runpy.run_path('kernel_jax.py', run_name='__main__')\n"
    "print(json.dumps({'peak_rss_mib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))\n"
)


def kernel_command(num_agents: int, num_envs: int, repeats: int) -> list[str]:
    """The subprocess that times the bare kernel (run with ``cwd`` = its directory)."""
    return [
        sys.executable,
        "-c",
        KERNEL_WRAPPER,
        "--variant",
        "full",
        "--agents",
        str(num_agents),
        "--envs",
        str(num_envs),
        "--repeats",
        str(repeats),
    ]


BASELINE = "before"  # the system name of rows measured on a baseline checkout


def baseline_env(src: Path) -> dict[str, str]:
    """The environment of a child that imports ``stigmax`` from the checkout source folder ``src``."""
    if not (src / "stigmax" / "__init__.py").is_file():
        raise ValueError(
            f"baseline source {str(src)!r} has no stigmax/__init__.py; pass its src/ folder"
        )
    return {**os.environ, "PYTHONPATH": str(src.resolve())}


def sim_row(cfg: SuiteConfig, outcome: ChildOutcome, system: str = "stigmax") -> Row:
    """A stigmax row from a :func:`sim_command` outcome."""
    row = Row(system, cfg.env_id, cfg.num_agents, cfg.num_envs, outcome.status)
    row.detail = outcome.detail or (json.dumps(cfg.overrides) if cfg.overrides else "")
    if outcome.status == "ok":
        r = outcome.records[-1]
        row.agent_steps_per_s = float(r["agent_steps_per_s"])
        row.env_steps_per_s = float(r["env_steps_per_s"])
        row.compile_s = float(r["compile_s"])
        row.peak_rss_mib = float(r["peak_rss_mib"])
    return row


def kernel_row(num_agents: int, num_envs: int, outcome: ChildOutcome) -> Row:
    """A kernel row from a :func:`kernel_command` outcome (its timing line, then its memory line)."""
    row = Row(KERNEL, "full", num_agents, num_envs, outcome.status, detail=outcome.detail)
    timing = [r for r in outcome.records if "agent_steps_s_median" in r]
    memory = [r for r in outcome.records if "peak_rss_mib" in r]
    if outcome.status == "ok" and not timing:
        row.status, row.detail = "error", "kernel printed no timing line"
    if row.status == "ok":
        t = timing[-1]
        row.agent_steps_per_s = float(t["agent_steps_s_median"])
        row.env_steps_per_s = float(t["env_steps_s_median"])
        row.compile_s = float(t["compile_s"])
        row.peak_rss_mib = float(memory[-1]["peak_rss_mib"]) if memory else None
        if "foreign_cpu" in t:
            row.detail = f"foreign CPU {t['foreign_cpu']:.0%}"
    return row


def suite_for(registered: list[str], suite: tuple[SuiteConfig, ...]) -> list[SuiteConfig]:
    """``suite`` plus one default configuration (its default agents × 64 envs) per registered
    scenario the suite does not name, so a new scenario shows up in ``--all`` without an edit."""
    named = {c.env_id for c in suite}
    extra = []
    for env_id in registered:
        if env_id not in named:
            from stigmax.core.registry import make

            extra.append(SuiteConfig(env_id, make(env_id).num_agents, 64, max_chunk=200))
    return [*suite, *extra]


def scaled(cfg: SuiteConfig, envs_scale: int) -> SuiteConfig:
    """``cfg`` with ``envs_scale`` times its environments (GPU-sized batches, e.g. 64 × 64 = 4,096)."""
    return SuiteConfig(
        cfg.env_id, cfg.num_agents, cfg.num_envs * envs_scale, dict(cfg.overrides), cfg.max_chunk
    )


def median_row(rows: list[Row]) -> Row:
    """One row for the same configuration measured in several rounds: medians of the ok ones."""
    ok = [r for r in rows if r.status == "ok"]
    if not ok:
        return rows[-1]

    def med(name: str) -> float | None:
        values = [getattr(r, name) for r in ok if getattr(r, name) is not None]
        return statistics.median(values) if values else None

    first = ok[0]
    return Row(
        first.system,
        first.scenario,
        first.num_agents,
        first.num_envs,
        "ok",
        med("agent_steps_per_s"),
        med("env_steps_per_s"),
        med("compile_s"),
        med("peak_rss_mib"),
        first.detail,
        rounds=len(ok),
    )


def run_suite(
    suite: list[SuiteConfig],
    repeats: int = 5,
    timeout_s: float = 600.0,
    kernel_dir: Path | None = None,
    rounds: int = 1,
    envs_scale: int = 1,
    kernel_sizes: tuple[tuple[int, int], ...] = KERNEL_SIZES,
    runner: Any = None,
    log: Any = print,
    baseline_src: Path | None = None,
) -> list[Row]:
    """Runs every configuration (and the kernel right after foraging at its sizes) in subprocesses.

    ``runner(cmd, timeout_s, cwd, env)`` defaults to :func:`run_child` (a test injects a fake). With
    ``rounds`` > 1 the interleaved pass repeats and each row is the median over rounds. With
    ``baseline_src`` (another checkout's ``src/``, e.g. the commit before a speed-up) every stigmax
    configuration is also measured on that code, right after, as system ``"before"``.
    """
    runner = runner or run_child
    base_env = baseline_env(baseline_src) if baseline_src is not None else None
    jobs: list[tuple[str, SuiteConfig]] = []
    for cfg in (scaled(c, envs_scale) for c in suite):
        jobs.append(("stigmax", cfg))
        if base_env is not None:
            jobs.append((BASELINE, cfg))
        if cfg.env_id == "foraging-v0" and (cfg.num_agents, cfg.num_envs // envs_scale) in (
            kernel_sizes
        ):
            jobs.append((KERNEL, cfg))
    measured: dict[tuple[str, str, int, int], list[Row]] = {}
    for _ in range(rounds):
        for system, cfg in jobs:
            if system == KERNEL:
                if kernel_dir is None or not (kernel_dir / "kernel_jax.py").is_file():
                    row = Row(KERNEL, "full", cfg.num_agents, cfg.num_envs, "missing")
                    row.detail = f"no kernel_jax.py in {kernel_dir}"
                else:
                    cmd = kernel_command(cfg.num_agents, cfg.num_envs, repeats)
                    row = kernel_row(
                        cfg.num_agents, cfg.num_envs, runner(cmd, timeout_s, kernel_dir)
                    )
            elif system == BASELINE:
                cmd = sim_command(cfg, repeats, as_script=True)
                row = sim_row(cfg, runner(cmd, timeout_s, None, base_env), BASELINE)
            else:
                row = sim_row(cfg, runner(sim_command(cfg, repeats), timeout_s, None))
            key = (row.system, row.scenario, row.num_agents, row.num_envs)
            measured.setdefault(key, []).append(row)
            log(format_suite_row(row))
    return [median_row(rows) for rows in measured.values()]


def find_row(rows: list[Row], system: str, scenario: str, agents: int, envs: int) -> Row | None:
    """The ok row of ``system``'s ``scenario`` at ``agents`` × ``envs``, if measured."""
    for r in rows:
        if (r.system, r.scenario, r.num_agents, r.num_envs) == (system, scenario, agents, envs):
            return r if r.status == "ok" else None
    return None


def ratio(
    rows: list[Row], num: tuple[str, str], den: tuple[str, str], agents: int, envs: int
) -> float | None:
    """agent-steps/s of ``num`` over ``den`` (each ``(system, scenario)``) at one size, or None."""
    a = find_row(rows, *num, agents, envs)
    b = find_row(rows, *den, agents, envs)
    if a is None or b is None or not a.agent_steps_per_s or not b.agent_steps_per_s:
        return None
    return a.agent_steps_per_s / b.agent_steps_per_s


# (label, numerator, denominator, agents, envs): the headline ratios, where both sides were measured.
HEADLINES: tuple[tuple[str, tuple[str, str], tuple[str, str], int, int], ...] = (
    ("foraging / bare kernel", ("stigmax", "foraging-v0"), (KERNEL, "full"), 32, 64),
    ("foraging / bare kernel", ("stigmax", "foraging-v0"), (KERNEL, "full"), 8, 1024),
    ("foraging / bare kernel", ("stigmax", "foraging-v0"), (KERNEL, "full"), 128, 64),
    ("foraging / JaxMARL MPE", ("stigmax", "foraging-v0"), ("jaxmarl", "simple_spread"), 32, 64),
    ("foraging / JaxMARL MPE", ("stigmax", "foraging-v0"), ("jaxmarl", "simple_spread"), 8, 1024),
    ("flocking / VMAS flocking", ("stigmax", "flocking-v0"), ("vmas", "flocking"), 8, 1024),
    ("flocking / VMAS flocking", ("stigmax", "flocking-v0"), ("vmas", "flocking"), 32, 64),
)


def headline_ratios(rows: list[Row], envs_scale: int = 1) -> list[dict[str, Any]]:
    """The :data:`HEADLINES` that both sides of were measured in ``rows``."""
    out = []
    for label, num, den, agents, envs in HEADLINES:
        value = ratio(rows, num, den, agents, envs * envs_scale)
        if value is not None:
            out.append(
                {"ratio": label, "agents": agents, "envs": envs * envs_scale, "value": value}
            )
    for r in rows:
        if r.system == BASELINE:
            value = ratio(
                rows, ("stigmax", r.scenario), (BASELINE, r.scenario), r.num_agents, r.num_envs
            )
            if value is not None:
                label = f"{r.scenario} / the same before"
                out.append(
                    {"ratio": label, "agents": r.num_agents, "envs": r.num_envs, "value": value}
                )
    return out


SUITE_HEADER = (
    f"{'system':<10} {'scenario':<16} {'agents':>6} {'envs':>6} {'agent-steps/s':>14} "
    f"{'env-steps/s':>12} {'compile s':>9} {'peak MiB':>8}  status"
)


def _num(value: float | None, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def format_suite_row(r: Row) -> str:
    """One aligned row of the suite table."""
    status = r.status if r.status == "ok" else f"{r.status}: {r.detail.splitlines()[-1][:80]}"
    if r.status != "ok" and not r.detail:
        status = r.status
    return (
        f"{r.system:<10} {r.scenario:<16} {r.num_agents:>6} {r.num_envs:>6} "
        f"{_num(r.agent_steps_per_s, ',.0f'):>14} {_num(r.env_steps_per_s, ',.0f'):>12} "
        f"{_num(r.compile_s, '.1f'):>9} {_num(r.peak_rss_mib, '.0f'):>8}  {status}"
    )


def suite_markdown(rows: list[Row]) -> str:
    """The suite as a Markdown table (a failed configuration shows its status, not a number)."""
    lines = [
        "| system | scenario | agents | envs | agent-steps/s | env-steps/s | compile (s) "
        "| peak memory (MiB) | status |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.system} | {r.scenario} | {r.num_agents} | {r.num_envs} "
            f"| {_num(r.agent_steps_per_s, ',.0f')} | {_num(r.env_steps_per_s, ',.0f')} "
            f"| {_num(r.compile_s, '.1f')} | {_num(r.peak_rss_mib, '.0f')} | {r.status} |"
        )
    return "\n".join(lines)


def ratios_markdown(ratios: list[dict[str, Any]]) -> str:
    """The headline ratios as a Markdown list."""
    return "\n".join(
        f"- {x['ratio']} at {x['agents']} × {x['envs']}: **{x['value']:.2f}×**" for x in ratios
    )


def report_all(
    repeats: int,
    out: Path,
    kernel_dir: Path | None,
    timeout_s: float = 600.0,
    rounds: int = 1,
    envs_scale: int = 1,
    quick: bool = False,
) -> list[Row]:
    """``stigmax bench sim --all``: the suite and the kernel, one table, ratios, JSON at ``out``."""
    from stigmax.core.registry import list_envs

    suite = suite_for(list_envs(), QUICK_SUITE if quick else SUITE)
    print(machine_info())
    print(SUITE_HEADER, flush=True)
    rows = run_suite(
        suite,
        repeats=repeats,
        timeout_s=timeout_s,
        kernel_dir=kernel_dir,
        rounds=rounds,
        envs_scale=envs_scale,
        log=lambda line: print(line, flush=True),
    )
    ratios = headline_ratios(rows, envs_scale)
    print()
    print(suite_markdown(rows))
    if ratios:
        print()
        print(ratios_markdown(ratios))
    payload = {
        "machine": machine_info(),
        "repeats": repeats,
        "rounds": rounds,
        "envs_scale": envs_scale,
        "rows": [asdict(r) for r in rows],
        "ratios": ratios,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(payload, indent=2))
    print(f"results: {out}")
    return rows


if __name__ == "__main__":  # subprocess entry used by run_grid and run_suite
    env_id, agents, envs, overrides, repeats = sys.argv[1:6]
    max_chunk = int(sys.argv[6]) if len(sys.argv) > 6 else 2000
    result = measure_one(
        env_id, int(agents), int(envs), json.loads(overrides), int(repeats), max_chunk
    )
    print(json.dumps(asdict(result)))
