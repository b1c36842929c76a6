"""Mission Control over TLS: ``wss://`` and ``https://`` with a throwaway CA made at test time.

``trustme`` makes a CA and a server certificate for ``127.0.0.1``/``localhost`` in memory (files
in ``tmp_path``). A robot that verifies against that CA connects, deposits and reads patches; the
dashboard page and stream are served over the same TLS port; a whole simulated robot (serial
link, runtime, MissionLink) runs over ``wss://``. A robot that verifies against another CA, or
reaches the server under a name its certificate does not carry, refuses to connect with
:class:`TLSVerificationError`. Bad certificate files are refused with errors naming the field.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import ssl
import subprocess
import sys
import threading
import urllib.request
from collections.abc import Awaitable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
import trustme
import websockets

from stigmax.mission.client import RobotClient, TLSVerificationError, client_tls_context
from stigmax.mission.server import MissionConfig, MissionControl
from stigmax.robot.runtime import RulesPolicy, SimParams
from stigmax.robot.swarm import run_simulated_swarm
from stigmax.robot.world import Layout

T = TypeVar("T")
TOKENS = {"r1": "t1", "r2": "t2"}
GRID = 32  # the grid of tests/test_mission_server.py: one compile of the field tick per process


def run(coro: Awaitable[T], timeout: float = 45.0) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


class Pki:
    """A CA, a server certificate for 127.0.0.1/localhost signed by it, and a stranger CA."""

    def __init__(self, root: Path, names: tuple[str, ...] = ("127.0.0.1", "localhost")) -> None:
        root.mkdir(parents=True, exist_ok=True)
        self.ca = trustme.CA()
        cert = self.ca.issue_cert(*names)
        self.ca_file = root / "ca.pem"
        self.cert_file = root / "server.pem"
        self.key_file = root / "server.key"
        self.other_ca_file = root / "other-ca.pem"
        self.ca.cert_pem.write_to_path(str(self.ca_file))
        cert.private_key_pem.write_to_path(str(self.key_file))
        cert.cert_chain_pems[0].write_to_path(str(self.cert_file))
        for extra in cert.cert_chain_pems[1:]:
            extra.write_to_path(str(self.cert_file), append=True)
        trustme.CA().cert_pem.write_to_path(str(self.other_ca_file))


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return Pki(tmp_path_factory.mktemp("pki"))


def tls_config(tmp_path: Path, pki: Pki, **overrides: Any) -> MissionConfig:
    values: dict[str, Any] = {
        "data_dir": tmp_path / "mission",
        "arena_size": 8.0,
        "grid_size": GRID,
        "tick_hz": 20.0,
        "robot_tokens": TOKENS,
        "operator_token": "op",
        "tls_cert": pki.cert_file,
        "tls_key": pki.key_file,
    }
    values.update(overrides)
    return MissionConfig(**values)


def test_a_robot_over_wss_deposits_and_reads_patches_and_the_dashboard_is_https(
    tmp_path: Path, pki: Pki
) -> None:
    async def body() -> None:
        async with MissionControl(tls_config(tmp_path, pki)) as mc:
            assert mc.url.startswith("wss://127.0.0.1:") and mc.url.endswith("/robot")
            assert mc.dashboard_url.startswith("https://")
            assert mc.dashboard_ws_url.startswith("wss://")
            async with RobotClient(mc.url, "r1", "t1", tls_ca=pki.ca_file) as robot:
                await robot.send_telemetry(2.0, 2.0, 0.0)
                seq = await robot.deposit(2.0, 2.0, 0.5)
                await robot.wait_acked()
                assert seq not in robot.unacked
                patch = await robot.wait_patch()
                await mc.wait_ticks(2)
                patch = await robot.wait_patch(newer_than=patch.tick)
                assert max(patch.values) > 0  # the deposit is in the field it reads back
            assert len(mc.store.deposits_after(0)) == 1
            # The page over https, verified against the same CA.
            ctx = ssl.create_default_context(cafile=str(pki.ca_file))
            page = await asyncio.to_thread(
                lambda: urllib.request.urlopen(mc.dashboard_url, context=ctx, timeout=10).read()
            )
            assert b"<canvas" in page
            # A plain-HTTP request to the TLS port gets no page.
            plain = mc.dashboard_url.replace("https://", "http://")
            with pytest.raises(OSError):
                await asyncio.to_thread(lambda: urllib.request.urlopen(plain, timeout=10).read())
            # The dashboard stream over wss://, and the operator's control over it.
            async with websockets.connect(mc.dashboard_ws_url, ssl=ctx) as dash:
                frame = json.loads(await dash.recv())
                assert frame["type"] == "frame" and frame["grid_size"] == GRID
                await dash.send(json.dumps({"type": "control", "action": "stop", "token": "op"}))
                while (msg := json.loads(await dash.recv()))["type"] == "frame":
                    pass
                assert (msg["type"], msg["running"]) == ("control_ok", False)

    run(body())


def test_a_robot_refuses_a_server_whose_certificate_does_not_verify(
    tmp_path: Path, pki: Pki
) -> None:
    async def body() -> None:
        async with MissionControl(tls_config(tmp_path, pki)) as mc:
            with pytest.raises(TLSVerificationError) as other:  # signed by another CA
                await RobotClient(mc.url, "r1", "t1", tls_ca=pki.other_ca_file).connect()
            assert str(pki.other_ca_file) in str(other.value) and "certificate" in str(other.value)
            with pytest.raises(TLSVerificationError):  # no CA file: the system CAs don't know it
                await RobotClient(mc.url, "r1", "t1").connect()
            assert mc.stats.get("connections", 0) == 0  # no hello reached the server

        # The right CA, but a certificate for another host name.
        elsewhere = Pki(tmp_path / "elsewhere", names=("mission.example.org",))
        cfg = tls_config(tmp_path, pki, tls_cert=elsewhere.cert_file, tls_key=elsewhere.key_file)
        async with MissionControl(cfg) as mc:
            with pytest.raises(TLSVerificationError) as wrong_name:
                await RobotClient(mc.url, "r1", "t1", tls_ca=elsewhere.ca_file).connect()
            assert "host name" in str(wrong_name.value) or "hostname" in str(wrong_name.value)
            # A plain ws:// client cannot talk to the TLS port either.
            plain = mc.url.replace("wss://", "ws://")
            with pytest.raises((OSError, websockets.exceptions.InvalidHandshake, EOFError)):
                await RobotClient(plain, "r1", "t1", open_timeout_s=3.0).connect()

    run(body())


def test_bad_certificate_files_are_refused_naming_the_field(tmp_path: Path, pki: Pki) -> None:
    with pytest.raises(ValueError, match=r"tls_cert is set but tls_key is not"):
        tls_config(tmp_path, pki, tls_key=None)
    with pytest.raises(ValueError, match=r"tls_key is set but tls_cert is not"):
        tls_config(tmp_path, pki, tls_cert=None)
    missing = tmp_path / "nope.pem"
    with pytest.raises(ValueError, match=r"tls_cert: .*nope\.pem does not exist"):
        tls_config(tmp_path, pki, tls_cert=missing).tls_context()
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not a certificate\n")
    with pytest.raises(ValueError, match=r"expected a PEM certificate"):
        tls_config(tmp_path, pki, tls_cert=garbage).tls_context()
    other = Pki(tmp_path / "other")
    with pytest.raises(ValueError, match=r"the key does not belong to the certificate"):
        tls_config(tmp_path, pki, tls_key=other.key_file).tls_context()
    with pytest.raises(ValueError, match=r"TLS CA file .*nope\.pem.* does not exist"):
        client_tls_context("wss://127.0.0.1:1/robot", missing)
    with pytest.raises(ValueError, match=r"not wss://"):
        client_tls_context("ws://127.0.0.1:1/robot", pki.ca_file)
    with pytest.raises(ValueError, match=r"not a readable PEM certificate"):
        client_tls_context("wss://127.0.0.1:1/robot", garbage)


def test_the_cli_refuses_a_certificate_without_its_key(tmp_path: Path, pki: Pki) -> None:
    code = "import sys; from stigmax.mission.cli import main_mission_control as m; sys.exit(m())"
    done = subprocess.run(
        [sys.executable, "-c", code, "--tls-cert", str(pki.cert_file), "--data-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert "tls_cert is set but tls_key is not" in done.stderr
    assert "Traceback" not in done.stderr


def test_the_cli_serves_tls_and_prints_wss_and_https_urls(tmp_path: Path, pki: Pki) -> None:
    code = "import sys; from stigmax.mission.cli import main_mission_control as m; sys.exit(m())"
    cmd = [sys.executable, "-c", code, "--tls-cert", str(pki.cert_file),
           "--tls-key", str(pki.key_file), "--data-dir", str(tmp_path / "mission"),
           "--host", "0.0.0.0", "--port", "0"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline() for _ in range(2)]
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    assert lines[0].startswith("Mission Control dashboard: https://127.0.0.1:"), lines
    assert lines[1].startswith("robots connect to: wss://127.0.0.1:"), lines
    assert "without TLS" not in err  # the clear-text warning is for ws:// beyond loopback only
    assert proc.returncode == 0, err[-2000:]


@contextlib.contextmanager
def server_thread(cfg: MissionConfig) -> Iterator[MissionControl]:
    """Mission Control on its own event loop in a thread, for code that blocks (the robot)."""
    started, stop = threading.Event(), threading.Event()
    box: dict[str, Any] = {}

    async def serve() -> None:
        async with MissionControl(cfg) as mc:
            box["mc"] = mc
            started.set()
            while not stop.is_set():
                await asyncio.sleep(0.05)

    def main() -> None:
        try:
            asyncio.run(serve())
        except BaseException as e:
            box["error"] = e
            started.set()

    thread = threading.Thread(target=main, daemon=True)
    thread.start()
    assert started.wait(60), "Mission Control did not start"
    if "error" in box:
        raise box["error"]
    try:
        yield box["mc"]
    finally:
        stop.set()
        thread.join(30)


def test_simulated_robots_run_the_whole_stack_over_wss(tmp_path: Path, pki: Pki) -> None:
    """Serial link over a pty, runtime, MissionLink over wss://: the patches reach the policy
    (the neighbour feature is only non-zero if they do) and the server logs every robot."""
    params = SimParams().scaled(0.1, dt=0.1)  # a 2 m table
    cfg = MissionConfig(
        **params.mission_config(),
        data_dir=tmp_path / "mission",
        robot_tokens=TOKENS,
        tls_cert=pki.cert_file,
        tls_key=pki.key_file,
    )
    n = params.arena_size
    layout = Layout(
        arena_size=n,
        nest=(n / 2, n / 2),
        nest_radius=params.nest_radius,
        items=np.array([[0.3 * n, 0.3 * n], [0.7 * n, 0.6 * n]]),
    )
    with server_thread(cfg) as mc:
        result = run_simulated_swarm(
            mc.url,
            TOKENS,
            lambda i: RulesPolicy(antenna_angle=params.antenna_angle, seed=i),
            params,
            layout,
            duration_s=3.0,  # wall seconds: ~30 server ticks, each one a patch per robot
            tls_ca=pki.ca_file,
        )
        connected = {e.robot_id for e in mc.store.events(kind="connect")}
    assert result.errors == [] and result.unacked == 0
    assert connected == set(TOKENS)
    assert all(r.steps >= 1 for r in result.robots)
    assert all(r.max_neighbours > 0 for r in result.robots)  # the patches came over wss://
