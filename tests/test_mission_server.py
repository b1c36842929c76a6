"""Mission Control server and robot client over loopback: the protocol, refusals, flow control,
rate limits, the hello timeout, reconnects, crash recovery and the dashboard.

Every test runs its own server on a free port inside ``asyncio.run`` (no pytest plugins). All
servers share one grid size, so the field tick compiles once per process. Tests about time run
the server on a :class:`FakeClock`: no tick runs and no rate budget refills until the test
advances it, so they count instead of timing (the real-time limits only catch hangs).
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import os
import signal
import socket
import sqlite3
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, TypeVar, get_args

import jax.numpy as jnp
import numpy as np
import pytest
import websockets
from websockets.exceptions import ConnectionClosed, InvalidStatus

from stigmax.core import field as fieldops
from stigmax.mission.client import AuthenticationError, RobotClient
from stigmax.mission.field import patch_values
from stigmax.mission.messages import (
    Ack,
    Deposit,
    Error,
    Hello,
    RobotMessage,
    Telemetry,
    Welcome,
    decode_server_message,
    encode,
)
from stigmax.mission.robot_endpoint import HELLO_POLL_S
from stigmax.mission.server import (
    MissionConfig,
    MissionControl,
    dashboard_html,
    main_mission_control,
)

ROOT = Path(__file__).resolve().parent.parent
TOKENS = {"r1": "t1", "r2": "t2", "slow": "ts", "flood": "tf"}
OPERATOR = "op-secret"
ARENA = 8.0
GRID = 32  # one grid size for every server here: one compile of the field tick
T = TypeVar("T")
M = TypeVar("M")


class FakeClock:
    """A simulated clock for ``MissionControl(clock=...)``: it moves only when advanced."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


def run(coro: Awaitable[T], timeout: float = 45.0) -> T:
    """One test body in a fresh event loop, with a hard time limit (a hang fails, not blocks)."""

    async def bounded() -> T:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


def config(tmp_path: Path, **overrides: Any) -> MissionConfig:
    values: dict[str, Any] = {
        "data_dir": tmp_path / "mission",
        "arena_size": ARENA,
        "grid_size": GRID,
        "tick_hz": 20.0,
        "robot_tokens": TOKENS,
        "operator_token": OPERATOR,
        "dashboard_hz": 10.0,
    }
    values.update(overrides)
    return MissionConfig(**values)


def telemetry(x: float, y: float, seq: int = 1, **kw: Any) -> Telemetry:
    values = {"seq": seq, "t": 0.0, "x": x, "y": y, "heading": 0.0, "carrying": False}
    values.update({"v": 0.0, "omega": 0.0, **kw})
    return Telemetry(**values)


async def raw_robot(mc: MissionControl, robot_id: str, token: str, **kw: Any) -> Any:
    """A bare WebSocket past the hello, for sending frames the client would never send."""
    ws = await websockets.connect(mc.url, **kw)
    await ws.send(encode(Hello(robot_id=robot_id, token=token, protocol=1)), text=True)
    assert isinstance(decode_server_message(await ws.recv()), Welcome)
    return ws


async def recv_until(ws: Any, kind: type[M], timeout: float = 3.0) -> M:
    """The next server message of type ``kind``, skipping the others (patches, acks)."""

    async def loop() -> M:
        while True:
            msg = decode_server_message(await ws.recv())
            if isinstance(msg, kind):
                return msg

    return await asyncio.wait_for(loop(), timeout)


async def next_error(ws: Any, timeout: float = 3.0) -> Error:
    """The next Error frame, skipping patches and acks."""
    return await recv_until(ws, Error, timeout)


async def wait_until(pred: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.01)


class PatchWatcher:
    """A well-behaved robot in the background: telemetry at 20 Hz, records patch ticks."""

    def __init__(self, url: str, robot_id: str = "r2") -> None:
        self.client = RobotClient(url, robot_id, TOKENS[robot_id])
        self.ticks: list[int] = []
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> PatchWatcher:
        await self.client.connect()
        self._task = asyncio.create_task(self._loop())
        return self

    async def _loop(self) -> None:
        last = -1
        while True:
            await self.client.send_telemetry(2.0, 2.0, 0.0)
            patch = self.client.latest_patch
            if patch is not None and patch.tick != last:
                last = patch.tick
                self.ticks.append(patch.tick)
            await asyncio.sleep(0.05)

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await self._task
        await self.client.close()

    def received_since(self, n: int) -> int:
        return len(self.ticks) - n


# ----------------------------------------------------------------------------- config


def test_config_validation_names_field_value_and_allowed(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"diffusion = 0\.3 .*allowed: .*0\.25"):
        MissionConfig(diffusion=0.3)
    with pytest.raises(ValueError, match=r"port = 70000 .*\[0, 65535\]"):
        MissionConfig(port=70000)
    with pytest.raises(ValueError, match=r"robot_tokens"):
        MissionConfig(robot_tokens={"bad id!": "x"})
    with pytest.raises(ValueError, match=r"unknown key 'tick_rate'"):
        MissionConfig.from_mapping({"tick_rate": 5})
    secret = MissionConfig(robot_tokens={"r1": "hunter2"}, operator_token="op")
    assert "hunter2" not in repr(secret) and "op" not in repr(secret).replace("operator", "")
    tokens = tmp_path / "tokens.yaml"
    tokens.write_text("r1: abc\nr2: def\n")
    cfg_file = tmp_path / "mission.yaml"
    cfg_file.write_text(f"grid_size: 16\ntick_hz: 5\ntokens_file: {tokens}\n")
    cfg = MissionConfig.from_file(cfg_file)
    assert (cfg.grid_size, cfg.tick_hz, dict(cfg.robot_tokens)) == (
        16,
        5,
        {"r1": "abc", "r2": "def"},
    )
    assert main_mission_control(["--config", str(cfg_file), "--port", "99999"]) == 2


def test_patches_match_the_core_sample_patch() -> None:
    """The server cuts patches in numpy (no recompiles per robot count): same cells as JAX."""
    rng = np.random.default_rng(0)
    host = rng.random((GRID, GRID), dtype=np.float32)
    cell = ARENA / GRID
    points = np.array([[0.0, 0.0], [ARENA, ARENA], [3.3, 0.1], [7.99, 4.0], [4.0, 4.0]])
    want = fieldops.sample_patch(jnp.asarray(host)[None], jnp.asarray(points, jnp.float32), cell, 7)
    for k, (x, y) in enumerate(points):
        col = min(max(int(np.floor(np.float32(x) / np.float32(cell))), 0), GRID - 1)
        row = min(max(int(np.floor(np.float32(y) / np.float32(cell))), 0), GRID - 1)
        np.testing.assert_array_equal(patch_values(host, row, col, 3), np.asarray(want[k, 0]))


# ----------------------------------------------------------------------------- the protocol


def test_robot_deposits_and_reads_its_patch_which_evaporates(tmp_path: Path) -> None:
    cfg = config(tmp_path, evaporation=0.1, diffusion=0.0, patch_radius=2)

    async def body() -> None:
        async with MissionControl(cfg) as mc, RobotClient(mc.url, "r1", "t1") as robot:
            assert robot.welcome is not None and robot.welcome.grid_size == GRID
            assert await robot.send_telemetry(4.1, 4.1, 0.3)
            before = await robot.wait_patch()
            assert before.size == 5 and sum(before.values) == 0.0
            col = int(4.1 // (ARENA / GRID))
            assert (before.x0, before.y0) == (col - 2, col - 2)
            seqs = [await robot.deposit(4.1, 4.1, 0.5), await robot.deposit(4.1, 4.1, 0.25)]
            assert len(set(seqs)) == 2 and set(robot.unacked) == set(seqs)
            await robot.wait_acked()
            assert robot.unacked == {}
            first = await robot.wait_patch(
                newer_than=mc.tick
            )  # acked = durable; the next tick applies it
            assert first.values[len(first.values) // 2] > 0.05  # under the robot (bilinear)
            assert 0.5 < sum(first.values) <= 0.75 + 1e-6
            later = await robot.wait_patch(newer_than=first.tick + 4)
            ratio = sum(later.values) / sum(first.values)  # no diffusion: pure evaporation
            assert ratio == pytest.approx(0.9 ** (later.tick - first.tick), rel=1e-5)
            assert await robot.request_patch()
            stats = mc.stats
            assert stats["deposits_logged"] == 2 and stats["acks"] == 2
            assert stats.get("exceptions", 0) == 0

    run(body())


def test_every_robot_message_type_has_one_handler(tmp_path: Path) -> None:
    """The robot endpoint dispatches on the message type: one handler for each robot message."""
    handlers = MissionControl(config(tmp_path))._robots.handlers
    assert set(handlers) == set(get_args(RobotMessage))
    assert len(set(handlers.values())) == len(handlers)


def test_patches_carry_the_neighbours_from_the_other_robots_telemetry(tmp_path: Path) -> None:
    """The neighbour features come from Mission Control: count within ``neighbour_radius`` of the
    robot's reported position (itself and robots beyond the radius excluded), and the nearest."""
    cfg = config(tmp_path, neighbour_radius=1.0)

    async def body() -> None:
        async with (
            MissionControl(cfg) as mc,
            RobotClient(mc.url, "r1", "t1") as a,
            RobotClient(mc.url, "r2", "t2") as b,
            RobotClient(mc.url, "slow", "ts") as c,
        ):
            assert a.welcome is not None and a.welcome.neighbour_radius == 1.0
            assert await a.send_telemetry(4.0, 4.0, 0.0)
            alone = await a.wait_patch()
            assert (alone.neighbours, alone.nearest) == (0, None)
            assert await b.send_telemetry(4.6, 4.0, 0.0)  # 0.6 m from a
            assert await c.send_telemetry(4.0, 5.5, 0.0)  # 1.5 m from a, 1.62 m from b
            await wait_until(lambda: mc.session_stats("slow") is not None)
            tick = mc.tick
            for robot in (a, b, c):  # the next tick's patches see all three poses
                await robot.send_telemetry(
                    *{a: (4.0, 4.0), b: (4.6, 4.0), c: (4.0, 5.5)}[robot], 0.0
                )
            pa = await a.wait_patch(newer_than=tick + 1)
            pb = await b.wait_patch(newer_than=tick + 1)
            pc = await c.wait_patch(newer_than=tick + 1)
            assert pa.neighbours == 1 and pa.nearest == pytest.approx(0.6, abs=1e-9)
            assert pb.neighbours == 1 and pb.nearest == pytest.approx(0.6, abs=1e-9)
            assert (pc.neighbours, pc.nearest) == (0, None)
            await b.close()  # a closed robot is nobody's neighbour
            await wait_until(lambda: len(mc._registry.located()) == 2)
            later = await a.wait_patch(newer_than=mc.tick)
            assert (later.neighbours, later.nearest) == (0, None)

    run(body())


TELE = {"type": "telemetry", "seq": 1, "t": 0, "x": 1, "y": 1, "heading": 0}
TELE.update({"carrying": False, "v": 0, "omega": 0})
DEP = {"type": "deposit", "seq": 1, "x": 1, "y": 1, "amount": 0.1}
HELLO = {"type": "hello", "robot_id": "r1", "token": "t1", "protocol": 1}

BAD_FRAMES: list[tuple[str, str, Any]] = [
    ("not json", "bad_json", "{not json"),
    ("NaN literal", "bad_json", '{"type":"deposit","seq":1,"x":NaN,"y":1,"amount":0.1}'),
    ("array", "bad_type", [1, 2]),
    ("string seq", "bad_type", {"type": "patch_request", "seq": "1"}),
    ("float seq", "bad_type", {**DEP, "seq": 1.5}),
    ("string bool", "bad_type", {**TELE, "carrying": "yes"}),
    ("string number", "bad_type", {**DEP, "x": "1"}),
    ("unknown type", "unknown_type", {"type": "teleport", "x": 1}),
    ("unknown field", "unknown_field", {**DEP, "colour": "red"}),
    ("missing amount", "missing_field", {k: v for k, v in DEP.items() if k != "amount"}),
    ("missing type", "missing_field", {"seq": 1}),
    ("infinite x", "not_finite", '{"type":"deposit","seq":1,"x":1e999,"y":1,"amount":0.1}'),
    ("too much", "out_of_range", {**DEP, "amount": 5.0}),
    ("zero amount", "out_of_range", {**DEP, "amount": 0}),
    ("outside", "out_of_range", {**DEP, "x": -0.1}),
    ("beyond arena", "out_of_range", {**DEP, "y": 9}),
    ("negative seq", "out_of_range", {"type": "patch_request", "seq": -1}),
    ("too fast", "out_of_range", {**TELE, "v": 99.0}),
    ("oversized", "too_large", {"type": "patch_request", "seq": 1, "pad": "x" * 5000}),
    ("long id", "too_long", {**HELLO, "robot_id": "r" * 100}),
    ("bad id", "bad_value", {**HELLO, "robot_id": "no spaces"}),
    ("other robot", "bad_value", {**HELLO, "robot_id": "r2", "token": "t2"}),
    ("old protocol", "unsupported_protocol", {**HELLO, "protocol": 0}),
]
"""(case, expected error code, frame) sent on an authenticated connection."""


def _frame(payload: Any) -> str:
    return payload if isinstance(payload, str) else json.dumps(payload)


def test_bad_input_is_answered_and_the_others_keep_working(tmp_path: Path) -> None:
    cfg = config(tmp_path, rate_burst=1000, rate_hz=1000.0)

    async def body() -> None:
        async with MissionControl(cfg) as mc, PatchWatcher(mc.url) as watcher:
            await wait_until(lambda: len(watcher.ticks) >= 2)
            seen = len(watcher.ticks)
            ws = await raw_robot(mc, "r1", "t1")
            for name, code, payload in BAD_FRAMES:
                await ws.send(_frame(payload))
                err = await next_error(ws)
                assert err.code == code, f"{name}: got {err.code} ({err.message})"
                assert err.message
            # The connection is still usable after all that: a good deposit is acked.
            await ws.send(encode(telemetry(1.0, 1.0)), text=True)
            await ws.send('{"type":"deposit","seq":7,"x":1,"y":1,"amount":0.1}')
            assert (await recv_until(ws, Ack)).seq == 7
            await ws.close()

            # Strangers and protocol breakers before the hello: refused, then closed.
            async def refused(frames: list[Any], codes: list[str]) -> None:
                conn = await websockets.connect(mc.url)
                got = []
                for f in frames:
                    await conn.send(_frame(f))
                with pytest.raises(ConnectionClosed):
                    while True:
                        got.append(decode_server_message(await conn.recv()).code)
                assert got == codes, (frames, got)

            tele, hello = TELE, HELLO
            await refused([tele], ["unauthenticated"])
            await refused([{**hello, "token": "wrong"}], ["unauthenticated"])
            await refused([{**hello, "robot_id": "nobody"}], ["unauthenticated"])
            await refused([{**hello, "protocol": 2}], ["unsupported_protocol"])  # then closed
            await refused(["{", "{", "{"], ["bad_json"] * 3 + ["unauthenticated"])
            with pytest.raises(InvalidStatus):
                await websockets.connect(f"ws://127.0.0.1:{mc.port}/nowhere")
            with pytest.raises(AuthenticationError):
                await RobotClient(mc.url, "r1", "wrong").connect()

            await wait_until(lambda: watcher.received_since(seen) >= 5)
            stats = mc.stats
            assert stats.get("exceptions", 0) == 0
            assert stats["auth_failures"] == 6  # the five refused sockets and the wrong client
            # Nothing of the abuse reached the well-behaved robot: no error, and its patches
            # kept coming, newest first (counts, not timing: a slow machine gets fewer ticks).
            well = mc.session_stats("r2")
            assert well is not None and well["errors"] == {}
            assert well["patches_sent"] >= len(watcher.ticks)
            assert all(np.diff(watcher.ticks) > 0)

    run(body())


def test_flood_is_rate_limited_without_harm(tmp_path: Path) -> None:
    """On a clock that stands still exactly ``rate_burst`` frames of a flood pass and every
    other one is answered ``rate_limited``; the tick and the other robots are not harmed, and
    once the clock has moved the flooder is served again."""
    clock = FakeClock()
    cfg = config(tmp_path, rate_hz=20.0, rate_burst=10)
    period = 1.0 / cfg.tick_hz

    async def body() -> None:
        async with MissionControl(cfg, clock=clock) as mc, RobotClient(mc.url, "r2", "t2") as good:
            assert await good.send_telemetry(2.0, 2.0, 0.0)
            ws = await raw_robot(mc, "flood", "tf")
            frame = encode(telemetry(3.0, 3.0))
            await asyncio.gather(*(ws.send(frame, text=True) for _ in range(200)))
            for _ in range(190):
                assert (await next_error(ws)).code == "rate_limited"
            assert mc.stats["error.rate_limited"] == 190  # no token came back meanwhile
            await ws.send(encode(Deposit(seq=98, x=1.0, y=1.0, amount=0.1)), text=True)
            assert (await next_error(ws)).code == "rate_limited"  # the bucket is still empty
            for _ in range(3):  # the tick goes on, and so do the other robot's patches
                tick = mc.tick
                clock.advance(period)
                assert (await good.wait_patch(newer_than=tick)).tick == tick + 1
            clock.advance(0.3)  # the bucket refills: the flooder is served again
            await ws.send(encode(Deposit(seq=99, x=1.0, y=1.0, amount=0.1)), text=True)
            assert (await recv_until(ws, Ack)).seq == 99
            assert mc.stats["error.rate_limited"] == 191
            well = mc.session_stats("r2")
            assert well is not None and well["errors"] == {}
            assert not good.errors and mc.stats.get("exceptions", 0) == 0
            await ws.close()

    run(body())


def test_rate_limits_are_kept_across_reconnects(tmp_path: Path) -> None:
    """The token bucket belongs to the robot id: reconnecting does not refill it."""
    clock = FakeClock()
    cfg = config(tmp_path, rate_hz=1.0, rate_burst=5)

    def deposit(seq: int) -> str:
        return encode(Deposit(seq=seq, x=1.0, y=1.0, amount=0.1)).decode()

    async def body() -> None:
        async with MissionControl(cfg, clock=clock) as mc:
            ws = await raw_robot(mc, "flood", "tf")
            for seq in range(5):
                await ws.send(deposit(seq))
                assert (await recv_until(ws, Ack)).seq == seq
            await ws.send(deposit(5))
            assert (await next_error(ws)).code == "rate_limited"
            await ws.close()
            await wait_until(lambda: mc.session_stats("flood") is None)

            ws = await raw_robot(mc, "flood", "tf")  # the hello itself is not rate-limited
            await ws.send(deposit(6))
            err = await next_error(ws)
            assert err.code == "rate_limited" and "flood exceeds rate_hz=1.0" in err.message
            clock.advance(1.0)  # one token at rate_hz=1
            await ws.send(deposit(7))
            assert (await recv_until(ws, Ack)).seq == 7
            await ws.send(deposit(8))
            assert (await next_error(ws)).code == "rate_limited"
            assert mc.stats["connections"] == 2 and mc.stats["error.rate_limited"] == 3
            assert sorted(d.seq for d in mc.store.deposits_after(0)) == [0, 1, 2, 3, 4, 7]
            await ws.close()

    run(body())


def test_a_socket_that_never_says_hello_is_closed_at_the_hello_timeout(tmp_path: Path) -> None:
    """The hello deadline runs on the server's clock: short of it the socket stays open,
    past it the server answers ``unauthenticated`` and closes (1008)."""
    clock = FakeClock()
    cfg = config(tmp_path, hello_timeout_s=5.0)

    async def body() -> None:
        async with MissionControl(cfg, clock=clock) as mc:
            silent = await websockets.connect(mc.url)
            talker = await websockets.connect(mc.url)
            await talker.send("{")  # a malformed frame does not restart the deadline
            refusal = decode_server_message(await talker.recv())
            assert isinstance(refusal, Error) and refusal.code == "bad_json"
            clock.advance(4.9)
            with pytest.raises(asyncio.TimeoutError):  # the server looked at its clock meanwhile
                await asyncio.wait_for(silent.recv(), 3 * HELLO_POLL_S)
            assert mc.stats.get("auth_failures", 0) == 0
            clock.advance(0.2)
            for conn in (silent, talker):
                err = decode_server_message(await asyncio.wait_for(conn.recv(), 10.0))
                assert isinstance(err, Error) and err.code == "unauthenticated"
                assert "hello_timeout_s=5.0" in err.message
                with pytest.raises(ConnectionClosed):
                    await asyncio.wait_for(conn.recv(), 10.0)
                assert conn.close_code == 1008
            assert mc.stats["auth_failures"] == 2 and mc.stats.get("connections", 0) == 0

    run(body())


def test_more_deposits_in_one_tick_than_one_batch_are_each_applied_once(tmp_path: Path) -> None:
    """600 deposits acked while the clock stands still (no tick) are applied by the next tick,
    in three compiled batches of ``deposit_batch=256``: each stored once, acked once and in
    the field once, where the core deposit puts it."""
    clock = FakeClock()
    cfg = config(tmp_path, evaporation=0.0, diffusion=0.0, rate_burst=1000, max_outbox=64)
    n = 600
    assert n > 2 * cfg.deposit_batch

    async def body() -> None:
        async with MissionControl(cfg, clock=clock) as mc, RobotClient(mc.url, "r1", "t1") as robot:
            rng = np.random.default_rng(3)
            points = rng.uniform(0.0, ARENA, (n, 2))
            amounts = rng.uniform(0.01, 1.0, n)
            seqs = [
                await robot.deposit(float(x), float(y), float(a))
                for (x, y), a in zip(points, amounts, strict=True)
            ]
            await robot.wait_acked(timeout=30.0)
            tick = mc.tick
            assert mc.stats["acks"] == n and mc.stats.get("deposits_applied", 0) == 0
            clock.advance(1.0 / cfg.tick_hz)
            await mc.wait_ticks(1)
            assert mc.tick == tick + 1 and mc.stats["deposits_applied"] == n
            stored = mc.store.deposits_after(0)
            assert sorted(d.seq for d in stored) == sorted(seqs)  # once each
            assert mc.stats["deposits_logged"] == n and "deposits_duplicate" not in mc.stats
            assert mc.total_mass() == pytest.approx(float(amounts.sum()), rel=1e-5)
            want = fieldops.deposit(
                jnp.zeros((1, GRID, GRID), jnp.float32),
                jnp.asarray(points, jnp.float32),
                jnp.asarray(amounts, jnp.float32),
                ARENA / GRID,
            )
            np.testing.assert_allclose(mc.field(), np.asarray(want)[0], rtol=1e-5, atol=1e-6)

    run(body())


def test_a_client_that_never_reads_costs_one_patch(tmp_path: Path) -> None:
    cfg = config(tmp_path, tick_hz=50.0, patch_radius=16, socket_send_buffer=8192)

    async def body() -> None:
        async with MissionControl(cfg) as mc, PatchWatcher(mc.url) as watcher:
            async with RobotClient(mc.url, "r1", "t1") as painter:  # long floats: big patches
                for i in range(8):
                    for j in range(8):
                        await painter.deposit(0.5 + i, 0.5 + j, 0.37)
                await painter.wait_acked()
            sock = socket.create_connection(("127.0.0.1", mc.port))
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            ws = await raw_robot(mc, "slow", "ts", sock=sock, max_queue=1)
            await ws.send(encode(telemetry(4.0, 4.0)), text=True)
            seen = len(watcher.ticks)
            worst = {"pending_patches": 0, "write_buffer": 0}

            def twenty_dropped() -> bool:
                s = mc.session_stats("slow")
                assert s is not None
                for key in worst:
                    worst[key] = max(worst[key], s[key])
                return s["patches_dropped"] >= 20

            await wait_until(twenty_dropped, timeout=20.0)
            assert worst["pending_patches"] <= 1
            assert worst["write_buffer"] <= 2**15 + 64 * 1024  # write limit + one patch frame
            assert mc.stats["latest_dropped"] >= 20
            # The others are not held up: the reading robot keeps getting its patches.
            await wait_until(lambda: watcher.received_since(seen) >= 5)
            ws.transport.abort()

    run(body())


def test_reconnect_resends_unacked_deposits_which_land_once(tmp_path: Path) -> None:
    cfg = config(tmp_path, tick_hz=4.0, evaporation=0.0, diffusion=0.0)

    async def body() -> None:
        async with MissionControl(cfg) as mc, RobotClient(mc.url, "r1", "t1") as robot:
            deliver = robot._on_message
            lost: list[int] = []

            def lose_first_ack(raw: str | bytes) -> None:  # the link eats the first ack
                msg = decode_server_message(raw)
                if isinstance(msg, Ack) and not lost:
                    lost.append(msg.seq)
                    return
                deliver(raw)

            robot._on_message = lose_first_ack  # type: ignore[method-assign]
            a = await robot.deposit(2.0, 2.0, 0.5)
            await wait_until(lambda: lost == [a])
            assert mc.stats.get("deposits_logged", 0) == 1
            assert a in robot.unacked  # logged and acked, but the ack never arrived
            conn = robot.connection
            assert conn is not None
            conn.transport.abort()  # the link dies before the ack
            b = await robot.deposit(6.0, 6.0, 0.25)  # sent into the dead link, or queued
            await wait_until(lambda: robot.connections == 2)
            await robot.wait_acked(timeout=5.0)
            assert robot.unacked == {}
            await mc.wait_ticks(1)
            assert mc.stats["deposits_duplicate"] >= 1  # `a` came again and was not re-applied
            assert mc.total_mass() == pytest.approx(0.75, abs=1e-6)
            logged = mc.store.deposits_after(0)
            assert sorted((d.seq, d.amount) for d in logged) == [(a, 0.5), (b, 0.25)]

    run(body())


def test_a_failing_store_costs_one_connection_not_the_server(tmp_path: Path) -> None:
    cfg = config(tmp_path, evaporation=0.0, diffusion=0.0)

    async def body() -> None:
        async with MissionControl(cfg) as mc, RobotClient(mc.url, "r1", "t1") as robot:
            store = mc.store
            real = store.log_batch
            calls: list[list[Any]] = []

            def flaky(telemetry: Any = (), deposits: Any = (), events: Any = ()) -> list[bool]:
                if deposits:
                    calls.append(list(deposits))
                    if len(calls) == 1:
                        raise sqlite3.OperationalError("disk I/O error")
                return real(telemetry, deposits, events)

            store.log_batch = flaky  # type: ignore[method-assign]
            seq = await robot.deposit(1.0, 1.0, 0.5)
            await robot.wait_acked()  # closed with 1011, reconnected, resent, acked
            assert robot.connections == 2 and len(calls) == 2
            assert [d[1] for d in calls[1]] == [seq]
            assert mc.stats["exceptions"] == 1
            assert [e.kind for e in store.events(kind="exception")] == ["exception"]
            await mc.wait_ticks(1)
            assert mc.total_mass() == pytest.approx(0.5, abs=1e-6)

            # A second live connection with the same id takes over; the first stands down.
            async with RobotClient(mc.url, "r1", "t1") as twin:
                await wait_until(lambda: robot.failure is not None)
                assert not robot.connected and twin.connected
                assert mc.stats["replaced"] == 1
                await twin.send_telemetry(1.0, 1.0, 0.0)
                await twin.wait_patch()

    run(body())


def test_acked_deposits_survive_kill_9(tmp_path: Path) -> None:
    data = tmp_path / "mission"
    tokens = tmp_path / "tokens.json"
    tokens.write_text(json.dumps({"r1": "t1"}))
    cfg_file = tmp_path / "mission.yaml"
    cfg_file.write_text(
        f"arena_size: {ARENA}\ngrid_size: {GRID}\ntick_hz: 20\nsnapshot_every: 20\n"
        "evaporation: 0.0\ndiffusion: 0.0\n"
    )

    async def body() -> None:
        env = {**os.environ, "STIGMAX_CACHE": str(ROOT / ".jax_cache")}
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-c",
            "import sys; from stigmax.mission.server import main_mission_control; "
            "sys.exit(main_mission_control(sys.argv[1:]))",
            "--config", str(cfg_file), "--port", "0", "--data-dir", str(data),
            "--tokens", str(tokens),
            stdout=asyncio.subprocess.PIPE,
            env=env,
        )  # fmt: skip
        try:
            url = None
            assert proc.stdout is not None
            while url is None:
                line = (await asyncio.wait_for(proc.stdout.readline(), 30)).decode()
                assert line, "the server exited before printing its URL"
                if line.startswith("robots connect to: "):
                    url = line.split(": ", 1)[1].strip()
            acked: dict[int, float] = {}
            async with RobotClient(url, "r1", "t1", reconnect=False) as robot:
                rng = np.random.default_rng(1)
                for phase in range(2):
                    seqs = {}
                    for _ in range(15):
                        x, y = rng.uniform(0, ARENA, 2)
                        amount = float(rng.uniform(0.01, 1.0))
                        seqs[await robot.deposit(float(x), float(y), amount)] = amount
                    await robot.wait_acked()
                    acked.update(seqs)
                    if phase == 0:  # a snapshot holding phase 0; phase 1 is replayed after it
                        await wait_until(lambda: snapshot_covers(data, 15), timeout=10.0)
                proc.send_signal(signal.SIGKILL)  # no flush, no final snapshot
                await proc.wait()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
        assert proc.returncode == -signal.SIGKILL
        restarted = config(tmp_path, data_dir=data, evaporation=0.0, diffusion=0.0)
        async with MissionControl(restarted) as mc:
            assert len(mc.store.deposits_after(0)) == 30
            start = mc.store.events(kind="start")[-1]
            assert start.detail["replayed"] == 15  # the snapshot held phase 0, the log phase 1
            assert mc.total_mass() == pytest.approx(sum(acked.values()), abs=1e-5)

    run(body())


# ----------------------------------------------------------------------------- dashboard


def snapshot_covers(data: Path, deposits: int) -> bool:
    """Whether a running server's store logged a snapshot holding the first ``deposits``."""
    db = data / "mission.sqlite"
    if not db.exists():
        return False
    conn = sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True)
    try:
        rows = conn.execute("SELECT detail FROM events WHERE kind = 'snapshot'").fetchall()
    finally:
        conn.close()
    return any(json.loads(r[0])["last_deposit_id"] >= deposits for r in rows)


def _get(url: str | urllib.request.Request) -> tuple[int, str, str]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, r.headers.get("Content-Type", ""), r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.headers.get("Content-Type", ""), ""


def test_dashboard_page_stream_and_controls(tmp_path: Path) -> None:
    cfg = config(tmp_path, evaporation=0.0, diffusion=0.0)

    async def body() -> None:
        async with MissionControl(cfg) as mc, RobotClient(mc.url, "r1", "t1") as robot:
            status, ctype, html = await asyncio.to_thread(_get, mc.dashboard_url)
            assert status == 200 and ctype.startswith("text/html")
            assert html == dashboard_html()
            for element in ("field", "robots-count", "btn-start", "btn-stop", "btn-reset"):
                assert f'id="{element}"' in html
            assert 'id="token"' in html and 'id="status"' in html
            assert "<script src" not in html and "<link" not in html  # self-contained
            assert (await asyncio.to_thread(_get, mc.dashboard_url + "nowhere"))[0] == 404
            localhost = mc.dashboard_url.replace("127.0.0.1", "localhost")
            assert (await asyncio.to_thread(_get, localhost))[0] == 200
            rebound = urllib.request.Request(mc.dashboard_url, headers={"Host": "evil.example"})
            assert (await asyncio.to_thread(_get, rebound))[0] == 421  # DNS rebinding

            await robot.send_telemetry(3.0, 5.0, 1.0, carrying=True)
            await robot.deposit(3.0, 5.0, 1.0)
            await robot.wait_acked()
            await mc.wait_ticks(1)  # acked once durable; the next tick applies it
            dash = await websockets.connect(mc.dashboard_ws_url)

            async def next_json(pred: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
                async def loop() -> dict[str, Any]:
                    while True:
                        m = json.loads(await dash.recv())
                        if pred(m):
                            return m

                return await asyncio.wait_for(loop(), 5)

            async def frame(pred: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
                return await next_json(lambda m: m["type"] == "frame" and pred(m))

            async def reply() -> dict[str, Any]:
                return await next_json(lambda m: m["type"] != "frame")

            f = await frame(lambda m: bool(m["robots"]))
            (r1,) = f["robots"]
            assert (r1["id"], r1["connected"], r1["carrying"]) == ("r1", True, True)
            assert (r1["x"], r1["y"], r1["heading"]) == (3.0, 5.0, 1.0)
            assert f["connected"] == 1 and f["running"] is True
            pixels = base64.b64decode(f["field"]["data"])
            assert len(pixels) == f["field"]["width"] * f["field"]["height"] == GRID * GRID
            assert max(pixels) == 255 and f["field"]["max"] > 0

            control = {"type": "control", "action": "stop"}
            await dash.send(json.dumps({**control, "token": "guess"}))
            assert (await reply())["code"] == "unauthenticated"
            await dash.send(json.dumps(control))  # no token: the operator's authority is missing
            assert (await reply())["code"] == "unauthenticated"
            assert mc.running

            await dash.send(json.dumps({**control, "token": OPERATOR}))
            ok = await reply()
            assert (ok["type"], ok["action"], ok["running"]) == ("control_ok", "stop", False)
            frozen = mc.tick
            await mc.wait_ticks(3)
            assert mc.tick == frozen and not mc.running
            await dash.send(json.dumps({"type": "control", "action": "start", "token": OPERATOR}))
            assert (await reply())["action"] == "start"
            await mc.wait_ticks(3)
            assert mc.tick > frozen
            assert mc.total_mass() == pytest.approx(1.0, abs=1e-6)
            await dash.send(json.dumps({"type": "control", "action": "reset", "token": OPERATOR}))
            assert (await reply())["action"] == "reset"
            assert mc.total_mass() == 0.0
            f = await frame(lambda m: m["field"]["max"] == 0.0)
            assert max(base64.b64decode(f["field"]["data"])) == 0
            snap = mc.store.load_latest()
            assert snap is not None and float(np.sum(snap.field)) == 0.0  # reset is durable

            await robot.close()
            await frame(lambda m: m["connected"] == 0 and not m["robots"][0]["connected"])
            await dash.close()
            with pytest.raises(InvalidStatus):  # another site may not read the stream
                await websockets.connect(mc.dashboard_ws_url, origin="http://evil.example")
            kinds = {e.kind for e in mc.store.events()}
            assert {"start", "connect", "control", "control_refused", "snapshot"} <= kinds
            assert math.isfinite(mc.total_mass())

    run(body())
