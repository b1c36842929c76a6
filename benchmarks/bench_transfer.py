"""Sim-to-real gap: food delivered in the JAX simulator vs the same policy on the robot stack.

What it measures, and why this way
----------------------------------
A policy is trained in ``foraging-v0`` and deployed on robots through a different code path: the
:class:`~stigmax.robot.runtime.RobotRuntime` builds the 23 features from odometry, ToF rays, a food
camera and Mission Control's pheromone patches; wheels, encoders and gripper are a firmware
protocol over a serial line; the pheromone field is a separate server ticking in wall-clock time.
Every one of those can lose food. This benchmark plays the *same layouts* both ways and compares
the items delivered:

* **Simulator**: one ``foraging-v0`` episode per layout seed ``s`` (``num_agents = --robots``,
  ``max_steps = --steps``), reset with ``PRNGKey(s)``, the policy greedy (the learned actor's mode;
  the rules' random walk from keys derived from ``s``). Not ``stigmax run --seed s``: its evaluator
  derives each episode's reset key from ``s`` by splitting (``split(split(key(s))[0], n)[i]``), so
  its layout for ``s`` is *not* the one :meth:`~stigmax.robot.world.Layout.from_env` gives the
  robots. So the rollout here is its own small jitted scan of ``env.reset`` / ``env.step``, and
  the script checks that the episode's starting items and obstacles equal the robots' layout.
* **Robot stack**: per seed a fresh Mission Control subprocess (``stigmax mission-control``, a
  fresh data directory, config from :meth:`SimParams.mission_config`, port chosen by the server),
  then :func:`~stigmax.robot.swarm.run_simulated_swarm`: each robot a ``RobotRuntime`` +
  ``SerialLink`` over a pty to a ``SimulatedEsp32`` + ``MissionLink`` over a WebSocket, all on
  ``Layout.from_env(env, seed=s, scale=arena / 20 m)``. The policy comes from the same code the
  ``stigmax robot`` CLI uses (:func:`~stigmax.robot.cli.load_policy_factory`): the numpy rules, or
  an ONNX export (:func:`~stigmax.export.export_onnx`, written to a temp dir) of the trained run.
* **Equal steps, not equal seconds**: ``run_simulated_swarm`` stops by wall time, the robots start
  one after the other, and a loaded machine can make a robot's loop fall behind its ``dt``. So each
  robot's policy is wrapped in a counter that notes the world's delivered count (and the time) at
  the robot's ``--steps``-th action; the robot-stack number compared is the delivered count at the
  moment the *last* robot made its ``--steps``-th action (every robot acted at least as often as a
  simulated agent; the first robots started up to the start-up skew earlier, shown in the table).
  The run lasts ``steps * dt + --margin`` seconds so that point is reached; if a robot never
  reaches it (it fell behind real time), the final count is used and the row is flagged. The
  robots' achieved control rate is reported per run.
* **Statistics**: per side the mean and a t-based 95% CI over seeds; the difference (robot − sim)
  with Welch's CI and p (:func:`stigmax.experiments.stats.welch_t`); and, because both sides share
  each seed's layout, the paired analysis on the per-seed differences (paired t with its CI, and
  Wilcoxon, :func:`~stigmax.experiments.stats.wilcoxon_signed_rank`; with 4 seeds its smallest
  possible two-sided p is 0.125, so it can only ever say "not significant"). The verdict uses the
  paired CI.
* **Real time**: the robots run at ``dt``; everything heavy (JIT compiles, the simulator episodes,
  the ONNX export) is done before the first robot run, and nothing runs beside it. Load averages
  are recorded at the start and before each robot run: a busy machine makes robots late.

Known, deliberate differences between the two sides: robots start on a sunflower spiral inside the
nest (:func:`~stigmax.robot.swarm.start_poses`), agents on spawned discs around it; the robots'
odometry drifts (reset only in the nest); the pheromone field ticks in wall time; the rules' random
draws differ. Those are part of the gap being measured.

Run on an idle machine: ``python benchmarks/bench_transfer.py`` (defaults: rules and
``runs/experiments/stigmergic_foraging/train/mappo/seed0`` if present, 10 robots, 400 steps at
0.1 s, a 2 m arena, seeds 0-3; about 6-7 minutes). Quick check:
``--robots 3 --steps 50 --seeds 0 --out /tmp/transfer.json``. Writes
``benchmarks/results/transfer.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks/results/transfer.json"
DEFAULT_RUN = ROOT / "runs/experiments/stigmergic_foraging/train/mappo/seed0"
ENV_ID = "foraging-v0"
OPERATOR_TOKEN = "bench-transfer-operator"
URL_LINE = re.compile(r"robots connect to:\s*(ws://\S+)")


# =========================================================================== policies


@dataclasses.dataclass
class PolicySpec:
    """One policy as both sides run it.

    Attributes:
        label: its name in the table (``rules`` or the run directory).
        run_dir: the trained run (None for the rules).
        robot_spec: what :func:`~stigmax.robot.cli.load_policy_factory` takes: ``rules`` or the
            exported ``.onnx``.
    """

    label: str
    run_dir: Path | None
    robot_spec: str


def _label(run_dir: Path) -> str:
    with contextlib.suppress(ValueError):
        return str(run_dir.resolve().relative_to(ROOT))
    return str(run_dir)


def prepare_policies(names: Sequence[str], tmp: Path) -> list[PolicySpec]:
    """Resolves ``--policy`` values; a run directory is exported to ONNX in ``tmp`` first, as a
    deployment would (the robots must run the exported model, not the flax one)."""
    from stigmax.export import export_onnx
    from stigmax.training import is_run_dir

    out: list[PolicySpec] = []
    for i, name in enumerate(names):
        if name == "rules":
            out.append(PolicySpec("rules", None, "rules"))
            continue
        run_dir = Path(name)
        if not is_run_dir(run_dir):
            raise ValueError(f"--policy {name!r}: not 'rules' and not a run directory")
        onnx = tmp / f"policy{i}.onnx"
        report = export_onnx(run_dir, onnx)
        print(
            f"exported {_label(run_dir)} -> {onnx} ({onnx.stat().st_size:,} bytes, max |onnx - flax| {report.float_max_error:.2g})"
        )
        out.append(PolicySpec(_label(run_dir), run_dir, str(onnx)))
    return out


# =========================================================================== simulator side


def make_sim_rollout(env: Any, policy: Any, steps: int) -> Callable[[int], dict[str, Any]]:
    """``seed -> episode`` for one ``foraging-v0`` episode reset with ``PRNGKey(seed)``.

    A jitted scan of ``env.reset`` / ``env.step`` (one compile for all seeds). Returns the
    starting items and obstacles (to check against the robots' layout) and the metrics of the
    first episode: at its end (``max_steps``), or when every item was home, whichever came first
    (``env.step`` auto-resets, so later steps belong to another episode and are ignored).
    """
    import jax
    import jax.numpy as jnp

    params = env.default_params

    @jax.jit
    def run(key: jax.Array) -> dict[str, Any]:
        obs, state0 = env.reset(key, params)  # the state of env.reset_env(key): masks only obs
        carry = policy.init_carry(env.num_agents)

        def body(loop: tuple, k: jax.Array) -> tuple[tuple, None]:
            obs, state, carry, finished, record, length = loop
            k_act, k_env = jax.random.split(k)
            actions, carry = policy.act(k_act, obs, carry)
            obs, state, _, _, _, info = env.step(k_env, state, actions, params)
            m = info["metrics"]
            now = {"food_delivered": m["food_delivered"], "pickups": m["pickups"]}
            record = jax.tree_util.tree_map(lambda r, v: jnp.where(finished, r, v), record, now)
            length = length + (~finished).astype(jnp.int32)
            finished = finished | info["episode_done"]
            carry = policy.reset_carry(carry, info["episode_done"])
            return (obs, state, carry, finished, record, length), None

        zero = {"food_delivered": jnp.zeros(()), "pickups": jnp.zeros(())}
        init = (obs, state0, carry, jnp.zeros((), bool), zero, jnp.zeros((), jnp.int32))
        keys = jax.random.split(jax.random.fold_in(key, 1), steps)
        (_, _, _, _, record, length), _ = jax.lax.scan(body, init, keys)
        return {
            **record,
            "length": length,
            "items": state0.items,
            "item_status": state0.item_status,
            "circles": state0.obstacles.circles,
            "circle_active": state0.obstacles.circle_active,
            "rects": state0.obstacles.rects,
            "rect_active": state0.obstacles.rect_active,
        }

    def episode(seed: int) -> dict[str, Any]:
        return jax.device_get(run(jax.random.PRNGKey(seed)))

    return episode


def layout_matches(ep: dict[str, Any], layout: Any, scale: float) -> bool:
    """Whether the simulator episode started from ``layout`` (items on the ground, obstacles)."""
    from stigmax.scenarios.foraging.env import ON_GROUND

    status = np.asarray(ep["item_status"])
    items = np.asarray(ep["items"], np.float64)[status == ON_GROUND] * scale
    circles = np.asarray(ep["circles"], np.float64)[np.asarray(ep["circle_active"])] * scale
    rects = np.asarray(ep["rects"], np.float64)[np.asarray(ep["rect_active"])] * scale
    lay_c = np.asarray(layout.circles, np.float64).reshape(-1, 3)
    lay_r = np.asarray(layout.rects, np.float64).reshape(-1, 4)
    return (
        items.shape == layout.items.shape
        and bool(np.allclose(items, layout.items))
        and circles.shape == lay_c.shape
        and bool(np.allclose(circles, lay_c))
        and rects.shape == lay_r.shape
        and bool(np.allclose(rects, lay_r))
    )


def sim_policy(spec: PolicySpec, env: Any) -> Any:
    """The simulator's policy: the registered rules, or the run's actor acting greedily."""
    import stigmax
    from stigmax.policies import make_policy

    if spec.run_dir is None:
        return make_policy("rules", env)
    return stigmax.load_policy(spec.run_dir, env, deterministic=True)


def run_sim_side(
    specs: Sequence[PolicySpec], env: Any, seeds: Sequence[int], steps: int, arena: float
) -> dict[str, list[dict[str, Any]]]:
    """Every policy's simulator episode on every seed, with the layout check."""
    from stigmax.robot.world import Layout

    scale = arena / float(env.config.arena_size)
    out: dict[str, list[dict[str, Any]]] = {}
    for spec in specs:
        episode = make_sim_rollout(env, sim_policy(spec, env), steps)
        rows = []
        for s in seeds:
            t0 = time.perf_counter()
            ep = episode(s)
            layout = Layout.from_env(env, seed=s, scale=scale)
            match = layout_matches(ep, layout, scale)
            if not match:
                raise RuntimeError(
                    f"seed {s}: the simulator episode does not start from Layout.from_env's "
                    "layout; the comparison would be between different arenas"
                )
            rows.append(
                {
                    "seed": s,
                    "delivered": float(ep["food_delivered"]),
                    "pickups": float(ep["pickups"]),
                    "steps": int(ep["length"]),
                    "items": len(layout.items),
                    "layout_matches_robots": match,
                    "seconds": time.perf_counter() - t0,
                }
            )
            print(
                f"  sim    {spec.label:<40} seed {s}: delivered {rows[-1]['delivered']:4.0f}"
                f"/{len(layout.items)} in {rows[-1]['steps']} steps"
            )
        out[spec.label] = rows
    return out


# =========================================================================== robot-stack side


class MissionServer:
    """``stigmax mission-control`` in its own process, as on the operator's laptop.

    Port 0 (the server picks a free one and prints its URL), so there is no race for a port.
    Its output is drained on a thread so a full pipe never blocks it; the tail is kept for errors.
    """

    def __init__(self, config: Path) -> None:
        self.config = config
        self.proc: subprocess.Popen[str] | None = None
        self.url = ""
        self.lines: list[str] = []

    def start(self, timeout: float = 180.0) -> str:
        """Starts the server; returns the robots' URL once it listens."""
        cmd = [
            sys.executable, "-m", "stigmax.cli", "mission-control", "--config", str(self.config),
            "--port", "0", "--operator-token", OPERATOR_TOKEN,
        ]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT
        )
        assert self.proc.stdout is not None
        timer = threading.Timer(timeout, self.proc.kill)  # a hung start must not hang us
        timer.start()
        try:
            for line in self.proc.stdout:
                self.lines.append(line)
                m = URL_LINE.search(line)
                if m:
                    self.url = m.group(1)
                    threading.Thread(target=self._drain, daemon=True).start()
                    return self.url
        finally:
            timer.cancel()
        self.stop()
        raise RuntimeError("mission-control did not start:\n" + "".join(self.lines[-20:]))

    def _drain(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines = [*self.lines[-50:], line]

    def stop(self) -> int | None:
        """SIGTERM (its orderly shutdown), SIGKILL after 20 s; returns its exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode


class WorldRef:
    """Holds the swarm's :class:`~stigmax.robot.world.FoodWorld` once ``run_simulated_swarm``
    shows it (its ``progress`` callback, about every second), and the delivered count over time."""

    def __init__(self) -> None:
        self.world: Any = None
        self.series: list[tuple[float, int, int]] = []

    def progress(self, world: Any, seconds: float) -> None:
        """The ``progress`` callback: keeps the world and one ``(s, delivered, pickups)`` row."""
        self.world = world
        self.series.append((round(seconds, 2), int(world.delivered), int(world.pickups)))


class CountingPolicy:
    """A robot's policy, unchanged, plus a counter: at the ``target``-th action it notes the
    world's delivered count and the time, so the comparison can be made at equal policy steps
    although the swarm stops by wall time. Resets the wrapped policy first, as an episode start
    does (an ONNX policy object may have been used before)."""

    def __init__(self, inner: Any, target: int, ref: WorldRef) -> None:
        self.inner = inner
        self.inner.reset()
        self.target = target
        self.ref = ref
        self.acts = 0
        self.t_first: float | None = None
        self.t_target: float | None = None
        self.delivered_at_target: int | None = None
        self.pickups_at_target: int | None = None

    def reset(self) -> None:
        """Forwards to the wrapped policy."""
        self.inner.reset()

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The wrapped policy's action; counts it."""
        action = self.inner.act(obs)
        self.acts += 1
        now = time.monotonic()
        if self.acts == 1:
            self.t_first = now
        if self.acts == self.target:
            self.t_target = now
            world = self.ref.world
            if world is not None:
                self.delivered_at_target = int(world.delivered)
                self.pickups_at_target = int(world.pickups)
        return action


def run_robot_side_one(
    spec: PolicySpec,
    env: Any,
    seed: int,
    *,
    robots: int,
    steps: int,
    dt: float,
    arena: float,
    margin: float,
    tmp: Path,
) -> dict[str, Any]:
    """One seed on the full robot stack against a fresh Mission Control process."""
    from stigmax.robot.cli import load_policy_factory, robot_params
    from stigmax.robot.runtime import SimParams
    from stigmax.robot.swarm import run_simulated_swarm
    from stigmax.robot.world import Layout

    factory, base = load_policy_factory(spec.robot_spec)
    params = robot_params(base, arena, dt)
    trained = SimParams.from_env(env)
    if dataclasses.replace(base, dt=trained.dt) != trained:
        raise RuntimeError(
            f"{spec.label}: the robots' constants {base} differ from the simulator's {trained}"
        )
    layout = Layout.from_env(env, seed=seed, scale=arena / float(env.config.arena_size))
    work = tmp / f"{re.sub(r'[^A-Za-z0-9]+', '_', spec.label)}-seed{seed}"
    work.mkdir(parents=True)
    tokens = {f"r{i}": f"secret-{seed}-{i}" for i in range(robots)}
    (work / "tokens.json").write_text(json.dumps(tokens))
    config = {
        **params.mission_config(),
        "data_dir": str(work / "mission"),
        "tokens_file": str(work / "tokens.json"),
    }
    (work / "mission.json").write_text(json.dumps(config))

    ref = WorldRef()
    counters: list[CountingPolicy] = []

    def counted(i: int) -> CountingPolicy:
        c = CountingPolicy(factory(i), steps, ref)
        counters.append(c)
        return c

    server = MissionServer(work / "mission.json")
    load = os.getloadavg()
    url = server.start()
    try:
        t_wall = time.monotonic()
        result = run_simulated_swarm(
            url,
            tokens,
            counted,
            params,
            layout,
            duration_s=steps * dt + margin,
            seed=seed,
            progress=ref.progress,
        )
        wall = time.monotonic() - t_wall
    finally:
        server_rc = server.stop()

    reached = [c for c in counters if c.t_target is not None]
    all_reached = len(reached) == robots and all(c.delivered_at_target is not None for c in reached)
    at_steps = max(c.delivered_at_target for c in reached) if all_reached else None  # type: ignore[type-var]
    pick_at = max(c.pickups_at_target for c in reached) if all_reached else None  # type: ignore[type-var]
    # Achieved control rate: actions 1..target (or 1..last) over their time span.
    rates = []
    for c in counters:
        if c.t_first is not None and c.t_target is not None and c.target > 1:
            rates.append((c.target - 1) / (c.t_target - c.t_first))
    firsts = [c.t_first for c in counters if c.t_first is not None]
    skew = max(firsts) - min(firsts) if len(firsts) > 1 else 0.0
    step_counts = [r.steps for r in result.robots]
    acted = [r.acted for r in result.robots]
    crc = sum(r.serial.get("crc_errors", 0) for r in result.robots)
    failed = sum(r.serial.get("failed", 0) for r in result.robots)
    row = {
        "seed": seed,
        "delivered": float(at_steps if at_steps is not None else result.delivered),
        "delivered_at_steps": at_steps,
        "pickups_at_steps": pick_at,
        "delivered_final": result.delivered,
        "pickups_final": result.pickups,
        "items": result.items,
        "equal_steps": at_steps is not None,
        "robots_reached_steps": len(reached),
        "control_steps_per_robot": {
            "min": min(step_counts),
            "mean": float(np.mean(step_counts)),
            "max": max(step_counts),
        },
        "acted_per_robot": {"min": min(acted), "mean": float(np.mean(acted)), "max": max(acted)},
        "target_steps": steps,
        "control_hz": {
            "target": 1.0 / dt,
            "min": min(rates) if rates else None,
            "mean": float(np.mean(rates)) if rates else None,
        },
        "start_skew_s": skew,
        "duration_s": steps * dt + margin,
        "loop_seconds": result.seconds,
        "wall_seconds": wall,
        "deposits": result.deposits,
        "unacked": result.unacked,
        "failed_sends": sum(r.failed_sends for r in result.robots),
        "serial_crc_errors": crc,
        "serial_failed": failed,
        "errors": result.errors,
        "mission_control_exit": server_rc,
        "loadavg_before": list(load),
        "delivered_over_time": ref.series,
        "summary": result.summary(),
    }
    hz = row["control_hz"]["min"]
    late = "" if at_steps is not None else "  (NOT all robots reached the steps: final count)"
    print(
        f"  robots {spec.label:<40} seed {seed}: delivered {row['delivered']:4.0f}/{result.items}"
        f" at {steps} steps (final {result.delivered}), steps/robot "
        f"{min(step_counts)}-{max(step_counts)}, min rate "
        f"{'-' if hz is None else f'{hz:.2f}'} Hz, unacked {result.unacked}, "
        f"errors {len(result.errors)}{late}"
    )
    return row


# =========================================================================== statistics


def mean_ci(values: Sequence[float]) -> dict[str, float]:
    """Mean and t-based 95% CI (``stigmax.cli.summarize``; NaN bounds with one value)."""
    from stigmax.cli import summarize

    return summarize(np.asarray(values, np.float64))


def compare(sim: Sequence[float], robot: Sequence[float]) -> dict[str, Any]:
    """Robot − sim: Welch (independent samples) and paired-by-seed (t and Wilcoxon) analyses."""
    from scipy import stats as st

    from stigmax.experiments.stats import welch_t, wilcoxon_signed_rank

    a, b = np.asarray(robot, np.float64), np.asarray(sim, np.float64)
    n = a.size
    nan = float("nan")
    out: dict[str, Any] = {"sim": mean_ci(b), "robot": mean_ci(a)}
    ratio = float(a.mean() / b.mean()) if b.mean() > 0 else nan
    out["ratio_robot_to_sim"] = ratio
    # Welch: the two sides as independent samples.
    welch: dict[str, float] = {"mean_diff": float(a.mean() - b.mean()), "p": nan}
    welch.update(ci95_low=nan, ci95_high=nan, df=nan)
    if n > 1:
        va, vb = a.var(ddof=1) / n, b.var(ddof=1) / n
        se = math.sqrt(va + vb)
        if se > 0:
            w = welch_t(a, b)
            half = float(st.t.ppf(0.975, w["df"]) * se)
            welch.update(w)
            welch.update(ci95_low=w["mean_diff"] - half, ci95_high=w["mean_diff"] + half)
        else:  # both sides constant: the difference is exact
            welch.update(ci95_low=welch["mean_diff"], ci95_high=welch["mean_diff"])
            welch["p"] = 1.0 if welch["mean_diff"] == 0 else 0.0
    out["welch"] = welch
    # Paired: the same layout on both sides, so the per-seed difference removes the layout's share.
    d = a - b
    paired: dict[str, Any] = {"differences": d.tolist(), **mean_ci(d)}
    paired.update(t_p=nan, wilcoxon_p=nan)
    if n > 1:
        if np.ptp(d) > 0:
            paired["t_p"] = float(st.ttest_rel(a, b).pvalue)
        else:
            paired["t_p"] = 1.0 if d[0] == 0 else 0.0
            paired.update(ci95_low=float(d[0]), ci95_high=float(d[0]))
        if np.any(d != 0):
            paired["wilcoxon_p"] = wilcoxon_signed_rank(a, b)["p"]
        else:
            paired["wilcoxon_p"] = 1.0
    out["paired"] = paired
    out["verdict"] = verdict(paired, n)
    return out


def verdict(paired: dict[str, Any], n: int) -> str:
    """One line: the paired 95% CI of robot − sim excludes 0 (a gap) or not."""
    m, lo, hi = paired["mean"], paired["ci95_low"], paired["ci95_high"]
    if n < 2 or not (math.isfinite(lo) and math.isfinite(hi)):
        return f"difference {m:+.1f} items (robot - sim) from {n} seed(s): too few for a test"
    ci = f"paired 95% CI [{lo:+.1f}, {hi:+.1f}], p {paired['t_p']:.3g}, {n} seeds"
    if lo > 0 or hi < 0:
        side = "fewer" if m < 0 else "more"
        return f"gap of {abs(m):.1f} items ({side} on the robot stack; {ci})"
    return f"no significant gap (robot - sim {m:+.1f} items; {ci})"


# =========================================================================== report


def _ci(s: dict[str, float]) -> str:
    if not (math.isfinite(s["ci95_low"]) and math.isfinite(s["ci95_high"])):
        return f"{s['mean']:6.1f}  [   -  ,    -  ]"
    return f"{s['mean']:6.1f}  [{s['ci95_low']:6.1f}, {s['ci95_high']:6.1f}]"


def _p(v: float) -> str:
    return "   -" if not math.isfinite(v) else f"{v:.3g}"


def print_report(payload: dict[str, Any]) -> None:
    """Per-seed rows, then per policy the means, the difference and the verdict."""
    cfg = payload["config"]
    print()
    print(
        f"Sim-to-real transfer: {cfg['robots']} robots, {cfg['steps']} policy steps "
        f"(dt {cfg['dt']:g} s, {cfg['steps'] * cfg['dt']:g} s), {cfg['arena_size']:g} m arena, "
        f"seeds {cfg['seeds']}; load avg at start {payload['machine']['loadavg_start']}"
    )
    lw = max(8, *(len(k) + 2 for k in payload["policies"]))
    head = (
        f"{'policy':<{lw}}{'seed':>5}{'sim':>6}{'robot':>7}{'final':>7}{'items':>6}"
        f"{'steps/robot':>14}{'min Hz':>8}{'skew s':>8}{'unacked':>8}{'err':>5}"
    )
    print(head)
    print("-" * len(head))
    for label, pol in payload["policies"].items():
        for s, r in zip(pol["sim"], pol["robot"], strict=True):
            c = r["control_steps_per_robot"]
            hz = r["control_hz"]["min"]
            flag = "" if r["equal_steps"] else " *"
            span = f"{c['min']}-{c['max']}"
            rate = "-" if hz is None else f"{hz:.2f}"
            print(
                f"{label:<{lw}}{s['seed']:>5}{s['delivered']:>6.0f}{r['delivered']:>7.0f}"
                f"{r['delivered_final']:>7}{r['items']:>6}{span:>14}"
                f"{rate:>8}{r['start_skew_s']:>8.2f}"
                f"{r['unacked']:>8}{len(r['errors']):>5}{flag}"
            )
    print("(robot: delivered when every robot had made the policy steps; final: at the end of")
    print(" the wall-clock run; * = some robot never reached the steps, final count used)")
    print()
    head2 = (
        f"{'policy':<{lw}}{'sim mean [95% CI]':>24}{'robot mean [95% CI]':>24}"
        f"{'robot-sim (Welch CI)':>26}{'Welch p':>9}{'paired d [95% CI]':>26}"
        f"{'t p':>8}{'Wilc p':>8}"
    )
    print(head2)
    print("-" * len(head2))
    for label, pol in payload["policies"].items():
        st = pol["stats"]
        w, pr = st["welch"], st["paired"]
        wci = (
            f"{w['mean_diff']:+6.1f} [{w['ci95_low']:+6.1f}, {w['ci95_high']:+6.1f}]"
            if math.isfinite(w["ci95_low"])
            else f"{w['mean_diff']:+6.1f} [   -  ,    -  ]"
        )
        pci = (
            f"{pr['mean']:+6.1f} [{pr['ci95_low']:+6.1f}, {pr['ci95_high']:+6.1f}]"
            if math.isfinite(pr["ci95_low"])
            else f"{pr['mean']:+6.1f} [   -  ,    -  ]"
        )
        print(
            f"{label:<{lw}}{_ci(st['sim']):>24}{_ci(st['robot']):>24}{wci:>26}{_p(w['p']):>9}"
            f"{pci:>26}{_p(pr['t_p']):>8}{_p(pr['wilcoxon_p']):>8}"
        )
    print()
    for label, pol in payload["policies"].items():
        print(f"verdict {label}: {pol['stats']['verdict']}")
    for w in payload["warnings"]:
        print(f"warning: {w}")


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"platform": platform.platform()}
    for pkg in ("jaxlib", "onnxruntime", "numpy", "scipy", "websockets"):
        with contextlib.suppress(PackageNotFoundError):
            out[pkg] = version(pkg)
    return out


# =========================================================================== CLI


def build_parser() -> argparse.ArgumentParser:
    """The benchmark's arguments."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--policy",
        action="append",
        help="'rules' or a trained run directory; repeatable (default: rules and "
        f"{_label(DEFAULT_RUN)} if it exists)",
    )
    p.add_argument("--robots", type=int, default=10, help="swarm size on both sides (default 10)")
    p.add_argument("--steps", type=int, default=400, help="policy steps per run (default 400)")
    p.add_argument("--dt", type=float, default=0.1, help="robots' control period, s (default 0.1)")
    p.add_argument("--arena-size", type=float, default=2.0, help="robots' arena, m (default 2)")
    p.add_argument(
        "--seeds", default="0,1,2,3", help="comma-separated layout seeds (default 0,1,2,3)"
    )
    p.add_argument(
        "--margin",
        type=float,
        default=3.0,
        help="seconds beyond steps*dt each robot run lasts, for the start-up skew and late "
        "loops (default 3)",
    )
    p.add_argument("--out", default=str(DEFAULT_OUT), help="results JSON")
    return p


def check_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> list[int]:
    """Refuses settings that make no meaningful run; returns the seeds."""
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        p.error(f"--seeds {args.seeds!r}: allowed is a comma-separated list of integers")
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        p.error(f"--seeds {args.seeds!r}: give distinct integers >= 0")
    if not 1 <= args.robots <= 64:
        p.error(f"--robots {args.robots}: allowed 1..64 (each robot is threads and a pty)")
    if not 20 <= args.steps <= 100_000:
        p.error(f"--steps {args.steps}: allowed 20..100000 (the count needs ~1 s of run first)")
    if not (math.isfinite(args.dt) and 0.01 <= args.dt <= 2.0):
        p.error(f"--dt {args.dt}: allowed 0.01..2 s")
    if not (math.isfinite(args.arena_size) and args.arena_size > 0):
        p.error(f"--arena-size {args.arena_size}: must be > 0 m")
    if not (math.isfinite(args.margin) and 0 <= args.margin <= 600):
        p.error(f"--margin {args.margin}: allowed 0..600 s")
    if args.policy is None:
        args.policy = ["rules"] + ([str(DEFAULT_RUN)] if DEFAULT_RUN.is_dir() else [])
    if len(set(args.policy)) != len(args.policy):
        p.error("--policy: each policy once")
    return seeds


def main(argv: Sequence[str] | None = None) -> int:
    """Simulator side for all policies and seeds first (JAX work), then the real-time robot runs."""
    parser = build_parser()
    args = parser.parse_args(argv)
    seeds = check_args(parser, args)
    load_start = os.getloadavg()
    import stigmax
    from stigmax.evaluation.bench import machine_info
    from stigmax.fileio import atomic_write_text

    warnings: list[str] = []
    if load_start[0] > 0.5:
        warnings.append(
            f"1-min load average {load_start[0]:.2f} > 0.5 at the start: not an idle machine"
        )
    env = stigmax.make(ENV_ID, num_agents=args.robots, max_steps=args.steps)
    with tempfile.TemporaryDirectory(prefix="bench-transfer-") as tmp_s:
        tmp = Path(tmp_s)
        try:
            specs = prepare_policies(args.policy, tmp)
            print("simulator side:")
            sim = run_sim_side(specs, env, seeds, args.steps, args.arena_size)
            print("robot-stack side:")
            robot: dict[str, list[dict[str, Any]]] = {}
            for spec in specs:
                robot[spec.label] = [
                    run_robot_side_one(
                        spec, env, s, robots=args.robots, steps=args.steps, dt=args.dt,
                        arena=args.arena_size, margin=args.margin, tmp=tmp,
                    )
                    for s in seeds
                ]  # fmt: skip
        except KeyboardInterrupt:
            print("bench_transfer: interrupted", file=sys.stderr)
            return 130
        except (RuntimeError, ValueError, OSError) as e:
            print(f"bench_transfer: error: {e}", file=sys.stderr)
            return 1
    policies: dict[str, Any] = {}
    for spec in specs:
        rs, ss = robot[spec.label], sim[spec.label]
        for r in rs:
            if not r["equal_steps"]:
                warnings.append(
                    f"{spec.label} seed {r['seed']}: only {r['robots_reached_steps']}/"
                    f"{args.robots} robots made {args.steps} policy steps in "
                    f"{r['duration_s']:g} s (behind real time); its final count is compared"
                )
            hz = r["control_hz"]["min"]
            if hz is not None and hz < 0.95 / args.dt:
                warnings.append(
                    f"{spec.label} seed {r['seed']}: slowest robot ran at {hz:.2f} Hz, "
                    f"target {1 / args.dt:g} Hz (more than 5% behind real time)"
                )
            if r["errors"] or r["unacked"]:
                warnings.append(
                    f"{spec.label} seed {r['seed']}: {len(r['errors'])} robot errors, "
                    f"{r['unacked']} unacked deposits"
                )
        policies[spec.label] = {
            "robot_policy": "rules" if spec.run_dir is None else "onnx export of the run",
            "sim": ss,
            "robot": rs,
            "stats": compare([x["delivered"] for x in ss], [x["delivered"] for x in rs]),
        }
    payload = {
        "machine": {
            **machine_info(),
            **_versions(),
            "loadavg_start": [round(v, 2) for v in load_start],
        },
        "config": {
            "env": ENV_ID,
            "policies": [s.label for s in specs],
            "robots": args.robots,
            "steps": args.steps,
            "dt": args.dt,
            "arena_size": args.arena_size,
            "seeds": seeds,
            "margin_s": args.margin,
            "layouts": "simulator reset with PRNGKey(seed), checked equal to "
            "Layout.from_env(env, seed, scale) used by the robots",
        },
        "policies": policies,
        "warnings": warnings,
    }
    print_report(payload)
    atomic_write_text(Path(args.out), json.dumps(payload, indent=2))
    print(f"results: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
