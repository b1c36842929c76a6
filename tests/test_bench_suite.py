"""The benchmark harness: the subprocess protocol, timeouts, the --all suite, tables, ratios, FLOPs.

No timing assertions: these check what the harness does with what its children print (fakes
injected where a real child would take minutes) and one real tiny child end to end.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import jax
import jax.numpy as jnp
import pytest

from stigmax.cli import main
from stigmax.evaluation import bench
from stigmax.evaluation.bench import ChildOutcome, Row, SuiteConfig

ROOT = Path(__file__).resolve().parents[1]


def load(relpath: str) -> ModuleType:
    """A benchmarks/ script as a module (they are scripts, not a package)."""
    path = ROOT / relpath
    spec = importlib.util.spec_from_file_location(path.stem + "_under_test", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


# ------------------------------------------------------------------ run_child: the protocol


def test_child_records_are_its_json_object_lines() -> None:
    code = "print('compiling...'); print('{\"a\": 1}'); print('[1, 2]'); print('{\"b\": 2}')"
    out = bench.run_child(py(code), timeout_s=60)
    assert out.status == "ok" and out.records == [{"a": 1}, {"b": 2}] and out.detail == ""


def test_child_failure_keeps_the_stderr_tail() -> None:
    out = bench.run_child(py("import sys; sys.stderr.write('boom at the end'); sys.exit(3)"), 60)
    assert out.status == "error" and "exit 3" in out.detail and "boom at the end" in out.detail


def test_child_without_a_record_is_an_error() -> None:
    out = bench.run_child(py("print('no json here')"), 60)
    assert out.status == "error" and "no JSON record" in out.detail


def test_child_past_its_timeout_is_killed_and_reported() -> None:
    code = "import time; print('{\"started\": 1}', flush=True); time.sleep(60)"
    out = bench.run_child(py(code), timeout_s=1.0)
    assert out.status == "timeout" and "timed out after 1 s" in out.detail
    assert out.records == [{"started": 1}]  # what it printed before the kill is kept
    assert out.wall_s < 30


def test_real_tiny_sim_child_speaks_the_protocol() -> None:
    cfg = SuiteConfig("foraging-v0", 2, 2, max_chunk=10)
    row = bench.sim_row(cfg, bench.run_child(bench.sim_command(cfg, repeats=1), 600))
    assert row.status == "ok", row.detail
    assert row.agent_steps_per_s and row.agent_steps_per_s > 0
    assert row.env_steps_per_s == pytest.approx(row.agent_steps_per_s / 2)
    assert row.compile_s is not None and row.peak_rss_mib and row.peak_rss_mib > 0


# ------------------------------------------------------------------ the suite with a fake runner


def fake_record(cmd: list[str]) -> dict[str, Any]:
    """What a child of ``cmd`` would print, with a rate that names the configuration."""
    if "kernel_jax.py" in " ".join(cmd):
        agents = int(cmd[cmd.index("--agents") + 1])
        envs = int(cmd[cmd.index("--envs") + 1])
        return {
            "agent_steps_s_median": 2000.0 * agents,
            "env_steps_s_median": 2000.0,
            "compile_s": 1.0,
            "foreign_cpu": 0.25,
            "envs": envs,
        }
    agents, envs = int(cmd[4]), int(cmd[5])
    return {
        "agent_steps_per_s": 1000.0 * agents,
        "env_steps_per_s": 1000.0,
        "compile_s": 2.0,
        "peak_rss_mib": 500.0,
        "envs": envs,
    }


class FakeRunner:
    """Records each command; answers a timeout for the configurations in ``slow``."""

    def __init__(self, slow: tuple[str, ...] = ()) -> None:
        self.calls: list[tuple[list[str], Path | None]] = []
        self.slow = slow

    def __call__(self, cmd: list[str], timeout_s: float, cwd: Path | None) -> ChildOutcome:
        self.calls.append((cmd, cwd))
        if any(s in cmd for s in self.slow):
            return ChildOutcome("timeout", [], f"timed out after {timeout_s:.0f} s", timeout_s)
        records = [fake_record(cmd)]
        if "kernel_jax.py" in " ".join(cmd):
            records.append({"peak_rss_mib": 300.0})
        return ChildOutcome("ok", records, "", 0.1)


SMALL = [
    SuiteConfig("foraging-v0", 32, 64),
    SuiteConfig("flocking-v0", 8, 64),
    SuiteConfig("search-track-v0", 16, 64, {"grid_size": 32}),
]


def test_kernel_runs_right_after_foraging_of_its_size(tmp_path: Path) -> None:
    (tmp_path / "kernel_jax.py").write_text("")
    runner = FakeRunner()
    rows = bench.run_suite(SMALL, repeats=1, kernel_dir=tmp_path, runner=runner, log=lambda _: None)
    systems = [(r.system, r.scenario) for r in rows]
    assert systems == [
        ("stigmax", "foraging-v0"),
        (bench.KERNEL, "full"),
        ("stigmax", "flocking-v0"),
        ("stigmax", "search-track-v0"),
    ]
    kernel_cmd, kernel_cwd = runner.calls[1]
    assert kernel_cwd == tmp_path and "--variant" in kernel_cmd and "full" in kernel_cmd
    kernel = rows[1]
    assert kernel.agent_steps_per_s == 64000.0 and kernel.peak_rss_mib == 300.0
    assert "foreign CPU 25%" in kernel.detail
    assert json.loads(runner.calls[3][0][6]) == {"grid_size": 32}  # overrides reach the child


def test_a_timed_out_configuration_is_a_row_not_a_hang(tmp_path: Path) -> None:
    runner = FakeRunner(slow=("search-track-v0",))
    rows = bench.run_suite(SMALL, repeats=1, kernel_dir=None, runner=runner, log=lambda _: None)
    st = next(r for r in rows if r.scenario == "search-track-v0")
    assert st.status == "timeout" and st.agent_steps_per_s is None
    kernel = next(r for r in rows if r.system == bench.KERNEL)
    assert kernel.status == "missing"  # no kernel directory given
    table = bench.suite_markdown(rows)
    assert "| stigmax | search-track-v0 | 16 | 64 | – | – | – | – | timeout |" in table
    assert "timeout: timed out after" in bench.format_suite_row(st)


def test_a_baseline_checkout_is_measured_right_after_each_configuration(tmp_path: Path) -> None:
    src = tmp_path / "src"
    (src / "stigmax").mkdir(parents=True)
    (src / "stigmax" / "__init__.py").write_text("")
    calls: list[tuple[list[str], dict[str, str] | None]] = []

    def runner(cmd: list[str], timeout_s: float, cwd: Path | None, env=None) -> ChildOutcome:
        calls.append((cmd, env))
        record = fake_record(cmd)
        if env is not None:  # the old code: half as fast
            record["agent_steps_per_s"] /= 2
        return ChildOutcome("ok", [record], "", 0.1)

    rows = bench.run_suite(SMALL[:2], baseline_src=src, runner=runner, log=lambda _: None)
    assert [(r.system, r.scenario) for r in rows] == [
        ("stigmax", "foraging-v0"),
        (bench.BASELINE, "foraging-v0"),
        (bench.KERNEL, "full"),  # "missing": no kernel directory given
        ("stigmax", "flocking-v0"),
        (bench.BASELINE, "flocking-v0"),
    ]
    base_cmd, base_env = calls[1]
    assert base_cmd[2].endswith("bench.py") and base_cmd[3:6] == ["foraging-v0", "32", "64"]
    assert base_env is not None and base_env["PYTHONPATH"] == str(src.resolve())
    assert calls[0][1] is None  # the current code runs in this environment
    before = [x for x in bench.headline_ratios(rows) if "before" in x["ratio"]]
    assert [(x["ratio"], x["value"]) for x in before] == [
        ("foraging-v0 / the same before", 2.0),
        ("flocking-v0 / the same before", 2.0),
    ]


def test_a_baseline_without_a_stigmax_package_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"has no stigmax/__init__\.py"):
        bench.baseline_env(tmp_path)


def test_rounds_interleave_and_keep_medians() -> None:
    rates = iter([100.0, 300.0, 200.0, 50.0])

    def runner(cmd: list[str], timeout_s: float, cwd: Path | None) -> ChildOutcome:
        record = fake_record(cmd) | {"agent_steps_per_s": next(rates)}
        return ChildOutcome("ok", [record], "", 0.1)

    suite = [SuiteConfig("flocking-v0", 8, 64), SuiteConfig("boxes-v0", 8, 64)]
    rows = bench.run_suite(suite, rounds=2, runner=runner, log=lambda _: None)
    # order of calls: flocking, boxes, flocking, boxes -> flocking {100, 200}, boxes {300, 50}
    assert [r.agent_steps_per_s for r in rows] == [150.0, 175.0]
    assert all(r.rounds == 2 for r in rows)


def test_envs_scale_multiplies_every_batch() -> None:
    runner = FakeRunner()
    rows = bench.run_suite(
        SMALL[:1], envs_scale=64, kernel_dir=None, runner=runner, log=lambda _: None
    )
    assert [r.num_envs for r in rows] == [4096, 4096]  # foraging and its (missing) kernel


def test_headline_ratios_pair_the_same_size() -> None:
    rows = [
        Row("stigmax", "foraging-v0", 32, 64, "ok", 800.0),
        Row(bench.KERNEL, "full", 32, 64, "ok", 1000.0),
        Row("stigmax", "foraging-v0", 8, 1024, "ok", 500.0),
        Row("jaxmarl", "simple_spread", 8, 1024, "ok", 250.0),
        Row("vmas", "flocking", 8, 1024, "timeout"),
        Row("stigmax", "flocking-v0", 8, 1024, "ok", 900.0),
    ]
    got = {(x["ratio"], x["agents"], x["envs"]): x["value"] for x in bench.headline_ratios(rows)}
    assert got == {
        ("foraging / bare kernel", 32, 64): pytest.approx(0.8),
        ("foraging / JaxMARL MPE", 8, 1024): pytest.approx(2.0),
    }  # VMAS timed out: no flocking ratio rather than a wrong one
    assert "**0.80×**" in bench.ratios_markdown(bench.headline_ratios(rows))


def test_every_registered_scenario_is_in_the_suite() -> None:
    from stigmax.core.registry import list_envs

    assert {c.env_id for c in bench.SUITE} >= set(list_envs())
    added = bench.suite_for(["foraging-v0", "boxes-v0"], (SuiteConfig("foraging-v0", 8, 64),))
    assert [(c.env_id, c.num_envs) for c in added] == [("foraging-v0", 64), ("boxes-v0", 64)]


def test_cli_bench_all_writes_the_table(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(bench, "run_child", FakeRunner(slow=("urban-v0",)))
    out = tmp_path / "all.json"
    argv = ["bench", "sim", "--all", "--quick", "--kernel", str(tmp_path), "--out", str(out)]
    assert main(argv) == 0
    payload = json.loads(out.read_text())
    scenarios = {r["scenario"]: r["status"] for r in payload["rows"]}
    assert scenarios["urban-v0"] == "timeout" and scenarios["foraging-v0"] == "ok"
    assert scenarios["full"] == "missing"  # tmp_path has no kernel_jax.py
    assert "| system | scenario |" in capsys.readouterr().out


def test_cli_bench_all_refuses_a_grid(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "sim", "--all", "--grid", "8x1"]) == 2
    assert "--grid" in capsys.readouterr().err


# ------------------------------------------------------------------ FLOPs with loops counted


def test_jaxpr_flops_counts_every_iteration_of_nested_loops() -> None:
    def f(x: jax.Array, n: int) -> jax.Array:
        def inner(c: jax.Array, _: None) -> tuple[jax.Array, None]:
            return jnp.tanh(c @ c), None

        def outer(c: jax.Array, _: None) -> tuple[jax.Array, None]:
            return jax.lax.scan(inner, c, None, length=3)[0], None

        return jax.lax.scan(outer, x, None, length=n)[0]

    x = jnp.ones((16, 16))
    got = bench.jaxpr_flops(f, x, 5, static_argnums=(1,))
    assert got == {"flops": 2.0 * 16**3 * 3 * 5, "unknown_trip_loops": 0.0}


def test_jaxpr_flops_of_a_convolution_and_its_gradient() -> None:
    def conv(x: jax.Array, w: jax.Array) -> jax.Array:
        dims = ("NHWC", "HWIO", "NHWC")
        return jax.lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=dims)

    x, w = jnp.ones((2, 8, 8, 3)), jnp.ones((3, 3, 3, 4))
    forward = 2.0 * (2 * 8 * 8 * 4) * (3 * 3 * 3)
    assert bench.jaxpr_flops(conv, x, w)["flops"] == forward
    grads = bench.jaxpr_flops(jax.grad(lambda x, w: conv(x, w).sum(), argnums=(0, 1)), x, w)
    assert grads["flops"] == pytest.approx(3 * forward)  # forward + input and kernel gradients


# ------------------------------------------------------------------ training and peers helpers


def test_every_train_preset_is_benchmarked() -> None:
    bench_train = load("benchmarks/bench_train.py")
    names = [p.stem for p in bench_train.preset_paths()]
    assert names == sorted(p.stem for p in (ROOT / "configs/train").glob("*.yaml"))
    assert set(bench_train.QUICK_PRESETS) <= set(names)
    with pytest.raises(SystemExit, match="unknown presets"):
        bench_train.preset_paths(["no_such_preset"])


def test_train_table_shows_failures_and_fractions() -> None:
    bench_train = load("benchmarks/bench_train.py")
    ok = {
        "status": "ok",
        "algorithm": "mappo",
        "num_agents": 16,
        "num_envs": 32,
        "env_steps_per_s": 1000.0,
        "agent_steps_per_s": 16000.0,
        "fraction_of_sim": 0.25,
        "gflops_per_s": 5.0,
        "compile_s": 12.0,
        "peak_rss_mib": 900.0,
    }
    results = {"foraging": ok, "flocking_sac": {"status": "timeout", "detail": "timed out"}}
    table = bench_train.markdown(results, peak_gflops=50.0)
    assert (
        "| foraging | mappo | 16 × 32 | 1,000 | 16,000 | 0.25 | 5.00 (10.0%) | 12.0 | 900 |"
        in table
    )
    assert "| flocking_sac | – | – | timeout |" in table
    assert "timeout: timed out" in bench_train.format_line(
        "flocking_sac", results["flocking_sac"], 1
    )


def test_peers_without_venvs_are_missing_rows(tmp_path: Path) -> None:
    peers = load("benchmarks/peers/bench_peers.py")
    rows = peers.run_peers(tmp_path, ((8, 64),), log=lambda _: None)
    assert [(r.system, r.status) for r in rows] == [("jaxmarl", "missing"), ("vmas", "missing")]
    assert peers.run_jaxmarl_mappo(tmp_path, None)["status"] == "missing"


def test_peer_rows_parse_their_childs_record(tmp_path: Path) -> None:
    peers = load("benchmarks/peers/bench_peers.py")
    venv_python = tmp_path / "vmas" / "bin" / "python"
    venv_python.parent.mkdir(parents=True)
    venv_python.write_text("")
    record = {
        "agent_steps_per_s": 8000.0,
        "env_steps_per_s": 1000.0,
        "compile_s": 0.5,
        "peak_rss_mib": 400.0,
        "torch": "2.13.0+cpu",
        "torch_threads": 2,
    }
    seen: list[list[str]] = []

    def runner(cmd: list[str], timeout_s: float, cwd: Path | None) -> ChildOutcome:
        seen.append(cmd)
        return ChildOutcome("ok", [record], "", 0.1)

    rows = peers.run_peers(tmp_path, ((8, 1024),), runner=runner, log=lambda _: None)
    vmas = next(r for r in rows if r.system == "vmas")
    assert vmas.status == "ok" and vmas.agent_steps_per_s == 8000.0
    assert vmas.detail == "torch 2.13.0+cpu, 2 threads"
    assert seen[0][0] == str(venv_python) and seen[0][1].endswith("vmas_flocking.py")


def test_peer_install_refuses_a_venv_inside_the_repository() -> None:
    install = load("benchmarks/peers/install.py")
    with pytest.raises(ValueError, match="outside the repository"):
        install.install(ROOT / "benchmarks", "vmas")
    assert install.requirements("vmas")[0] == "vmas==1.5.2"
    assert install.requirements("jaxmarl")[0] == "jaxmarl==0.2.0"


def test_throughput_headlines_add_search_track_and_training_fractions() -> None:
    throughput = load("benchmarks/throughput.py")
    rows = [Row("stigmax", "search-track-v0", 4, 64, "ok", 8000.0, 2000.0)]
    train = {"results": {"foraging": {"status": "ok", "num_agents": 16, "num_envs": 32,
                                      "fraction_of_sim": 0.4}}}  # fmt: skip
    items = throughput.headlines(rows, train)
    text = throughput.headline_markdown(items)
    assert "search-track-v0 env-steps/s (32 × 32, SPF) at 4 × 64: **2,000**" in text
    assert "training foraging / its simulator at 16 × 32: **0.40×** (bar 0.33)" in text
