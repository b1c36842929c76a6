"""End to end on loopback: Mission Control and a swarm of simulated robots forage.

Mission Control runs as its own process (``stigmax mission-control``), as it would on the
operator's laptop. Each of the 12 robots runs the real stack: :class:`RobotRuntime`, a
:class:`SerialLink` over a real pseudo-terminal to its own simulated ESP32, and a
:class:`MissionLink` over a real WebSocket. Ten run the scripted ant rules and must bring food
home; two run an ONNX export of a (random-weight) recurrent actor, so the exported-policy path
drives a robot in the same swarm. The swarm runs in lockstep simulated time (every robot steps
once per 0.1 s of simulated physics, however loaded the machine is); after 6 simulated seconds
Mission Control is killed with SIGKILL, the robots carry on without it for 2 simulated seconds, and
it is restarted on the same port and data directory: the robots reconnect, and at the end every
deposit a robot sent is in the server's log exactly once (nothing acknowledged, or sent, is lost).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import stigmax
from stigmax.robot.runtime import FEATURES, OnnxPolicy, RobotPolicy, RulesPolicy, SimParams
from stigmax.robot.swarm import run_simulated_swarm
from stigmax.robot.world import Layout

N_RULES, N_ONNX = 10, 2
DT = 0.1
ARENA = 2.0  # a 2 m table: the 20 m training arena scaled by 0.1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``stigmax mission-control`` in a subprocess, restartable on the same port and data."""

    def __init__(self, config: Path, port: int) -> None:
        self.config, self.port = config, port
        self.proc: subprocess.Popen[str] | None = None

    def start(self, timeout: float = 120.0) -> None:
        cmd = [
            sys.executable, "-m", "stigmax.cli", "mission-control",
            "--config", str(self.config), "--port", str(self.port), "--operator-token", "op",
        ]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        deadline = time.monotonic() + timeout
        assert self.proc.stdout is not None
        lines: list[str] = []
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "robots connect to:" in line:
                # Keep draining its output so the pipe never fills and blocks the server.
                threading.Thread(target=self.proc.stdout.read, daemon=True).start()
                return
        self.proc.kill()
        raise AssertionError("mission-control did not start:\n" + "".join(lines))

    def kill9(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


@pytest.fixture()
def mission(tmp_path: Path) -> Iterator[tuple[Server, Path, dict[str, str], SimParams]]:
    params = SimParams().scaled(ARENA / SimParams().arena_size, dt=DT)
    tokens = {f"ant{i}": f"secret-{i}" for i in range(N_RULES)}
    tokens |= {f"net{i}": f"secret-net-{i}" for i in range(N_ONNX)}
    (tmp_path / "tokens.json").write_text(json.dumps(tokens))
    data = tmp_path / "mission"
    config = {
        **params.mission_config(),
        "data_dir": str(data),
        "tokens_file": str(tmp_path / "tokens.json"),
    }
    (tmp_path / "mission.json").write_text(json.dumps(config))
    server = Server(tmp_path / "mission.json", _free_port())
    server.start()
    try:
        yield server, data, tokens, params
    finally:
        server.stop()


def _random_actor_onnx(path: Path) -> Path:
    """An ONNX export of an untrained recurrent actor (the export's own builder)."""
    import jax
    import jax.numpy as jnp

    from stigmax.export import actor_spec, build_onnx_model
    from stigmax.nets import Actor

    actor = Actor(num_actions=(5, 2), hidden=16, recurrent=True)
    dim = len(FEATURES)
    params = actor.init(
        jax.random.key(0),
        actor.initialize_carry(1),
        jnp.zeros((1, dim)),
        jnp.zeros((1,), bool),
        method="step",
    )
    params_np = jax.tree_util.tree_map(np.asarray, params)
    meta = {"sim_params": json.dumps(SimParams().to_dict())}
    path.write_bytes(build_onnx_model(actor_spec(actor, dim), params_np, meta).SerializeToString())
    return path


def test_simulated_swarm_forages_through_mission_control_and_survives_its_crash(
    mission: tuple[Server, Path, dict[str, str], SimParams], tmp_path: Path
) -> None:
    server, data, tokens, params = mission
    onnx = _random_actor_onnx(tmp_path / "net.onnx")
    assert OnnxPolicy(onnx).sim_params == SimParams()  # the export's constants are read back

    def policy(i: int) -> RobotPolicy:
        if i < N_RULES:
            return RulesPolicy(antenna_angle=params.antenna_angle, seed=i)
        return OnnxPolicy(onnx)

    layout = Layout.from_env(stigmax.make("foraging-v0"), seed=0, scale=ARENA / 20.0)
    crash: dict[str, float] = {}

    def progress(world: object, seconds: float) -> None:
        # Simulated seconds: kill -9 at 6 s, restart on the same port and data directory at 8 s.
        if "killed" not in crash and seconds >= 6.0:
            server.kill9()
            crash["killed"] = seconds
        elif "killed" in crash and "restarted" not in crash and seconds >= 8.0:
            server.start()
            crash["restarted"] = seconds

    result = run_simulated_swarm(
        f"ws://127.0.0.1:{server.port}/robot",
        tokens,
        policy,
        params,
        layout,
        duration_s=90.0,
        until_delivered=4,
        seed=0,
        progress=progress,
        realtime=False,
    )
    print(result.summary(), crash)
    assert not result.errors, result.errors
    assert "restarted" in crash, f"the run ended before the restart: {result.summary()}"
    assert result.delivered >= 4, result.summary()
    steps = round(result.sim_seconds / DT)
    assert steps > 80  # past the restart at 8 s
    for r in result.robots:
        # Lockstep: every robot stepped once per 0.1 simulated s, each time on fresh telemetry
        # (10 physics ticks at 100 Hz), whatever the machine's load.
        assert r.steps == r.acted == steps and r.stale_steps == 0, (r.robot_id, r)
        assert r.mcu["ticks"] == 10 * steps, r.mcu
        assert r.serial["crc_errors"] == 0 and r.serial["failed"] == 0, r.serial
    ants = [r for r in result.robots if r.robot_id.startswith("ant")]
    assert sum(r.deposits for r in ants) > 0  # the rules lay trails while carrying
    assert max(r.max_pheromone for r in result.robots) > 0.0  # patches carried the field back
    assert max(r.max_neighbours for r in result.robots) > 0.0  # and the neighbour counts
    assert result.unacked == 0, "deposits left un-acknowledged after the restart"

    server.stop()
    db = sqlite3.connect(f"file:{data / 'mission.sqlite'}?mode=ro", uri=True)
    try:
        logged = dict(db.execute("SELECT robot_id, COUNT(*) FROM deposits GROUP BY robot_id"))
        dupes = db.execute(
            "SELECT COUNT(*) FROM (SELECT robot_id, seq FROM deposits GROUP BY robot_id, seq "
            "HAVING COUNT(*) > 1)"
        ).fetchone()[0]
    finally:
        db.close()
    sent = {r.robot_id: r.deposits for r in result.robots if r.deposits}
    assert logged == sent  # every deposit sent, across the crash, logged once
    assert dupes == 0
    assert os.path.getsize(data / "mission.sqlite") > 0


ROBOT_MODULES = [
    "stigmax",
    *(
        f"stigmax.robot.{m}"
        for m in (
            "framing", "mcu_protocol", "serial_link", "esp32_sim", "sim_params", "observation",
            "motion", "policies", "runtime", "mission_link", "world", "swarm", "cli",
        )
    ),
    "stigmax.mission.client",
]  # fmt: skip


def _first_import_of_jax(modules: list[str]) -> None:
    """Imports ``modules`` in order in a fresh interpreter; fails naming the first that pulls in
    JAX (or flax, optax)."""
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "    heavy = sorted(m for m in ('jax', 'flax', 'optax') if m in sys.modules)\n"
        "    assert not heavy, f'importing {name} imported {heavy}'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr.strip().splitlines()[-1]


def test_the_robot_stack_imports_without_jax() -> None:
    """A robot's Raspberry Pi runs the runtime, the links and the simulators without JAX."""
    _first_import_of_jax(ROBOT_MODULES)


def test_the_cli_entry_point_imports_without_jax() -> None:
    """``stigmax robot`` starts through ``stigmax.cli``, so it must not import JAX either."""
    _first_import_of_jax([*ROBOT_MODULES, "stigmax.cli"])


def test_policy_factories_give_every_robot_its_own_memory(tmp_path: Path) -> None:
    """Each robot (and each run) needs its own policy object: a shared GRU state or random walk
    would couple robots that must be independent."""
    from stigmax.robot.cli import load_policy_factory

    onnx = _random_actor_onnx(tmp_path / "net.onnx")
    factory, base = load_policy_factory(str(onnx))
    assert base == SimParams()
    policies = [factory(0), factory(1), factory(0)]
    assert len({id(p) for p in policies}) == 3
    obs = np.linspace(0.0, 1.0, len(FEATURES), dtype=np.float32)
    policies[0].act(obs)
    assert isinstance(policies[0], OnnxPolicy) and isinstance(policies[2], OnnxPolicy)
    assert np.abs(policies[0].h).max() > 0 and not np.abs(policies[2].h).any()

    def walk(seed: int, i: int) -> list[int]:
        rules, _ = load_policy_factory("rules", seed)
        p = rules(i)
        return [int(p.act(np.zeros(len(FEATURES), np.float32))[0]) for _ in range(40)]

    assert walk(0, 0) == walk(0, 0)  # reproducible
    assert walk(0, 0) != walk(1, 0) and walk(0, 0) != walk(0, 1)  # per run and per robot
