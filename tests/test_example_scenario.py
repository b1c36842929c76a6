"""The example scenario package of the docs (``docs/examples/stigmax-example-scenario``), installed
with pip into a temporary directory and driven through the ``stigmax`` command: ``list`` shows its
env and baseline (found through the ``stigmax.scenarios`` entry point, nothing else), ``run``
evaluates the baseline and random (with a video), ``train`` runs a few MAPPO updates on it.

pip builds the package with the venv's own setuptools (``--no-build-isolation``, ``--no-index``: no
network). A setuptools older than 70.1 builds wheels only with the ``wheel`` package; where neither
is there, the test builds the wheel itself from the metadata setuptools writes (``egg_info``: the
same ``pyproject.toml`` tables, entry points included) and pip installs that wheel.
"""

from __future__ import annotations

import base64
import hashlib
import importlib.metadata
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "docs" / "examples" / "stigmax-example-scenario"
STIGMAX = Path(sys.executable).parent / "stigmax"


def _setuptools_builds_wheels() -> bool:
    """Whether the venv's setuptools has ``bdist_wheel``: its own from 70.1, else ``wheel``'s."""
    import setuptools

    major, minor = (int(p) for p in setuptools.__version__.split(".")[:2])
    return (major, minor) >= (70, 1) or importlib.util.find_spec("wheel") is not None


def _record_line(path: str, data: bytes) -> str:
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    return f"{path},sha256={digest},{len(data)}"


def _wheel_from_egg_info(project: Path, out: Path) -> Path:
    """A pure-Python wheel of ``project`` from the metadata setuptools' ``egg_info`` writes."""
    egg_base = out / "egg"
    egg_base.mkdir()
    subprocess.run(
        [sys.executable, "-c", "import setuptools; setuptools.setup()", "egg_info",
         "--egg-base", str(egg_base)],
        cwd=project, check=True, capture_output=True, text=True,
    )  # fmt: skip
    (egg_info,) = egg_base.glob("*.egg-info")
    meta = (egg_info / "PKG-INFO").read_text()
    fields = dict(line.split(": ", 1) for line in meta.splitlines() if ": " in line)
    name, version = fields["Name"].replace("-", "_"), fields["Version"]
    dist_info = f"{name}-{version}.dist-info"
    files: dict[str, bytes] = {}
    for src in (egg_info / "SOURCES.txt").read_text().split():
        if src.startswith("src/") and src.endswith(".py"):
            files[src.removeprefix("src/")] = (project / src).read_bytes()
    files[f"{dist_info}/METADATA"] = meta.encode()
    files[f"{dist_info}/entry_points.txt"] = (egg_info / "entry_points.txt").read_bytes()
    files[f"{dist_info}/top_level.txt"] = (egg_info / "top_level.txt").read_bytes()
    files[f"{dist_info}/WHEEL"] = (
        b"Wheel-Version: 1.0\nGenerator: stigmax-tests\nRoot-Is-Purelib: true\nTag: py3-none-any\n"
    )
    record = [_record_line(p, d) for p, d in files.items()] + [f"{dist_info}/RECORD,,"]
    wheel = out / f"{name}-{version}-py3-none-any.whl"
    with zipfile.ZipFile(wheel, "w") as zf:
        for path, data in files.items():
            zf.writestr(path, data)
        zf.writestr(f"{dist_info}/RECORD", "\n".join(record) + "\n")
    return wheel


@pytest.fixture(scope="module")
def site_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The example installed with pip into its own directory (a copy is built, so the docs tree
    gets no build/ or egg-info folders)."""
    work = tmp_path_factory.mktemp("example")
    project = work / "project"
    shutil.copytree(EXAMPLE, project)
    target = work / "site-packages"
    pip = [sys.executable, "-m", "pip", "install", "--no-deps", "--no-index"]
    pip += ["--target", str(target)]
    if _setuptools_builds_wheels():
        what = ["--no-build-isolation", str(project)]
    else:
        what = [str(_wheel_from_egg_info(project, work))]
    proc = subprocess.run([*pip, *what], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return target


def _stigmax(site: Path, *args: str) -> str:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(site), env.get("PYTHONPATH")]))
    env.setdefault("STIGMAX_CACHE", str(ROOT / ".jax_cache"))  # the tests' compilation cache
    proc = subprocess.run([str(STIGMAX), *args], capture_output=True, text=True, env=env, cwd=site)
    assert proc.returncode == 0, f"stigmax {' '.join(args)}:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def test_installed_distribution_declares_the_scenario_entry_point(site_dir: Path) -> None:
    (dist,) = [
        d
        for d in importlib.metadata.distributions(path=[str(site_dir)])
        if d.metadata["Name"] == "stigmax-example-scenario"
    ]
    points = [(e.group, e.name, e.value) for e in dist.entry_points]
    assert ("stigmax.scenarios", "line", "stigmax_line") in points
    assert (site_dir / "stigmax_line" / "env.py").is_file()


def test_cli_lists_runs_and_trains_the_installed_scenario(site_dir: Path, tmp_path: Path) -> None:
    listing = _stigmax(site_dir, "list")
    assert "line-v0" in listing and "Agents on a line walk to a goal" in listing
    assert "line_greedy" in listing.split("policies:")[1]

    def run(policy: str, out: Path, *extra: str) -> dict:
        _stigmax(site_dir, "run", "line-v0", "--policy", policy, "--episodes", "3",
                 "--out", str(out), *extra)  # fmt: skip
        return json.loads((out / "metrics.json").read_text())[policy]

    greedy = run("line_greedy", tmp_path / "greedy")
    assert greedy["episodes"]["arrived"] == [1.0, 1.0, 1.0]  # straight to the goal, every agent
    video = tmp_path / "line.gif"
    random = run("random", tmp_path / "random", "--video", str(video), "--video-steps", "4")
    assert random["summary"]["arrived"]["mean"] < 1.0
    assert max(random["episodes"]["length"]) > max(greedy["episodes"]["length"])
    assert video.stat().st_size > 0  # render_scene works through the renderer

    run_dir = tmp_path / "mappo"
    _stigmax(
        site_dir, "train", str(EXAMPLE / "train.yaml"), "--out", str(run_dir),
        "--set", "algo.num_envs=2", "--set", "algo.rollout_len=10",
        "--set", "algo.total_env_steps=60", "--set", "algo.hidden=8", "--set", "algo.epochs=1",
        "--set", "run.log_every=1", "--set", "run.eval_every=0", "--set", "run.eval_episodes=2",
        "--set", "run.progress=false",
    )  # fmt: skip
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert config["env"] == "line-v0" and config["algorithm"] == "mappo"
    last = json.loads((run_dir / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["update"] == 3  # 60 env steps / (2 envs x 10 steps)
    assert 0.0 <= last["eval/arrived"] <= 1.0  # the trained actor was evaluated on line-v0
    assert (run_dir / "checkpoints" / "3").is_dir()
