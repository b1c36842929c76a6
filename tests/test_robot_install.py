"""The robot install (``packaging/stigmax-robot``): a wheel built from this checkout, installed
with pip in a fresh virtual environment, runs simulated robots without the simulator.

The wheel is built with this venv's setuptools; the fresh venv's pip resolves its dependencies
from the index (PyPI, or pip's cache of it), so the test fails if the robot install needs more
than its six light dependencies, or if any module it ships imports JAX & co. The simulated robots
run ``stigmax robot --simulated`` from that venv against a Mission Control of this venv, over
``wss://`` with a CA made at test time. Cheaper checks run in this venv: the module table and the
dependency specifiers of the two distributions agree, and the shipped modules import with the
heavy packages made unimportable.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest
import tomllib

from stigmax.mission.config import MissionConfig
from stigmax.robot.runtime import SimParams
from stigmax.robot.world import Layout
from test_mission_tls import Pki, server_thread

ROOT = Path(__file__).resolve().parent.parent
PACKAGING = ROOT / "packaging" / "stigmax-robot"
LIGHT_DEPS = {"numpy", "onnxruntime", "websockets", "msgspec", "pyserial", "pyyaml"}
HEAVY = (
    "jax", "jaxlib", "flax", "optax", "orbax", "ray", "matplotlib", "pandas", "statsmodels",
    "scipy", "gymnasium", "pettingzoo", "tensorboardX", "pygame", "imageio", "onnx", "rich",
)  # fmt: skip
"""The full install's heavy dependencies: none may be imported (nor installed) by the robot."""


def _robot_modules() -> list[str]:
    """Every module the wheel ships, from setup.py's table (the one list of them)."""
    spec = importlib.util.spec_from_file_location("robot_setup", PACKAGING / "setup.py")
    assert spec is not None and spec.loader is not None
    setup_py = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(setup_py)  # not as __main__: only the table, no build
    table: dict[str, frozenset[str] | None] = setup_py.ROBOT_MODULES
    names = []
    for package, keep in table.items():
        folder = ROOT / "src" / Path(*package.split("."))
        stems = sorted(p.stem for p in folder.glob("*.py"))
        for stem in stems if keep is None else sorted(keep):
            assert stem in stems, f"{package}.{stem} is in setup.py but not in src/"
            names.append(package if stem == "__init__" else f"{package}.{stem}")
    return names


def _dependency_names(specs: list[str]) -> dict[str, str]:
    out = {}
    for spec in specs:
        name = spec.split(">", 1)[0].split("=", 1)[0].split("<", 1)[0].split("[", 1)[0]
        out[name.strip().lower()] = spec
    return out


def test_the_robot_distribution_has_the_light_deps_with_the_full_ones_specifiers() -> None:
    full = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    robot = tomllib.loads((PACKAGING / "pyproject.toml").read_text())["project"]
    robot_deps = _dependency_names(robot["dependencies"])
    full_deps = _dependency_names(full["dependencies"])
    assert set(robot_deps) == LIGHT_DEPS
    for name, spec in robot_deps.items():
        assert full_deps[name] == spec, f"{name}: stigmax says {full_deps[name]}, robot {spec}"
    assert robot["scripts"]["stigmax"] == "stigmax.robot.cli:main_robot_install"


def test_the_shipped_modules_import_with_the_heavy_packages_unimportable() -> None:
    """Each module the wheel ships imports in a fresh interpreter where importing any heavy
    package raises (a finder in front of sys.meta_path), and none of them ends up loaded."""
    modules = _robot_modules()
    assert "stigmax.mission.client" in modules and "stigmax.mission.server" not in modules
    code = (
        "import importlib, sys\n"
        f"HEAVY = {HEAVY!r}\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in HEAVY:\n"
        "            raise ImportError(f'{name} is blocked: the robot install has no {name}')\n"
        "sys.meta_path.insert(0, Block())\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "loaded = sorted(m for m in sys.modules if m.split('.')[0] in HEAVY)\n"
        "assert not loaded, loaded\n"
        "outside = sorted(m for m in sys.modules if m.startswith('stigmax') and m not in "
        f"{modules!r})\n"
        "assert not outside, f'imports modules the wheel does not ship: {outside}'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]


def _pip_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


@pytest.mark.slow
def test_a_fresh_venv_with_the_robot_wheel_runs_simulated_robots(tmp_path: Path) -> None:
    # 1. The wheel, from this checkout (a build: pip needs no index for it).
    wheels = tmp_path / "wheels"
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-build-isolation", "--no-deps", "-q",
           str(PACKAGING), "-w", str(wheels)]  # fmt: skip
    build = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        timeout=300,
        env=_pip_env(),
    )
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = wheels.glob("stigmax_robot-*.whl")

    # 2. A fresh venv (no site packages of this one) and a plain `pip install` of the wheel:
    # pip resolves the dependencies itself.
    env_dir = tmp_path / "robot-venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py, stigmax_cmd = env_dir / "bin" / "python", env_dir / "bin" / "stigmax"
    install = subprocess.run(
        [str(py), "-m", "pip", "install", "-q", str(wheel)],
        capture_output=True,
        text=True,
        timeout=600,
        env=_pip_env(),
    )
    assert install.returncode == 0, install.stderr[-3000:]
    listed = subprocess.run(
        [str(py), "-m", "pip", "list", "--format=json"], capture_output=True, text=True, timeout=60
    )
    installed = {p["name"].lower() for p in json.loads(listed.stdout)}
    assert LIGHT_DEPS | {"stigmax-robot"} <= installed
    assert not installed & {h.lower() for h in HEAVY}, installed & {h.lower() for h in HEAVY}
    probe = subprocess.run(
        [str(py), "-c", "import onnxruntime, stigmax.robot.policies, stigmax.mission.client"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert probe.returncode == 0, probe.stderr[-2000:]
    other = subprocess.run([str(stigmax_cmd), "train"], capture_output=True, text=True, timeout=60)
    assert other.returncode == 2 and "pip install stigmax" in other.stderr

    # 3. Two simulated robots of that venv against Mission Control of this one, over wss://.
    pki = Pki(tmp_path / "pki")
    params = SimParams().scaled(0.1, dt=0.1)  # a 2 m table
    tokens = {"pi0": "secret-0", "pi1": "secret-1"}
    (tmp_path / "tokens.json").write_text(json.dumps(tokens))
    n = params.arena_size
    layout = Layout(
        arena_size=n, nest=(n / 2, n / 2), nest_radius=params.nest_radius, items=[[0.3, 0.3]]
    )
    (tmp_path / "layout.json").write_text(json.dumps(layout.to_dict()))
    cfg = MissionConfig(
        **params.mission_config(),
        data_dir=tmp_path / "mission",
        robot_tokens=tokens,
        tls_cert=pki.cert_file,
        tls_key=pki.key_file,
    )
    with server_thread(cfg) as mc:
        cmd = [str(stigmax_cmd), "robot", "--policy", "rules", "--arena-size", str(n),
               "--simulated", "2", "--server", mc.url, "--tls-ca", str(pki.ca_file),
               "--tokens", str(tmp_path / "tokens.json"),
               "--layout", str(tmp_path / "layout.json"), "--duration", "2"]  # fmt: skip
        robots = subprocess.run(
            cmd,
            capture_output=True,
            text=True,
            timeout=180,
        )
        connected = {e.robot_id for e in mc.store.events(kind="connect")}
    assert robots.returncode == 0, robots.stdout[-2000:] + robots.stderr[-3000:]
    assert "2 robots" in robots.stdout and "0 un-acked" in robots.stdout
    assert connected == set(tokens)
