"""Reconnect storms and the fleet-scale paths of Mission Control: the robot client's jittered
exponential backoff (its schedule checked on an injected RNG and sleep, without sleeping), the
server's bounded handshake admission (on a simulated clock), events joining the group commit,
and the vectorised patches of a tick against the one-robot patch they replace.
"""

from __future__ import annotations

import asyncio
import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets
from websockets.exceptions import InvalidStatus

from stigmax.mission.client import Backoff, RobotClient
from stigmax.mission.config import MissionConfig
from stigmax.mission.field import MissionField, neighbour_summaries, neighbour_summary
from stigmax.mission.messages import Welcome, encode
from stigmax.mission.server import MissionControl

TOKENS = {f"r{i}": f"t{i}" for i in range(8)}
ARENA = 8.0
GRID = 32  # as tests/test_mission_server.py: the field tick compiles once per process


class FakeClock:
    """A simulated clock for ``MissionControl(clock=...)``: it moves only when advanced."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


def run(coro: Any, timeout: float = 45.0) -> Any:
    async def bounded() -> Any:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


def config(tmp_path: Path, **overrides: Any) -> MissionConfig:
    values: dict[str, Any] = {
        "data_dir": tmp_path / "mission",
        "arena_size": ARENA,
        "grid_size": GRID,
        "tick_hz": 20.0,
        "robot_tokens": TOKENS,
    }
    values.update(overrides)
    return MissionConfig(**values)


# ---------------------------------------------------------------------------- the backoff


def test_backoff_doubles_to_its_ceiling_with_jitter_drawn_from_its_rng() -> None:
    backoff = Backoff(0.1, 1.0, jitter=0.5, rng=random.Random(7))
    twin = random.Random(7)
    delays = [backoff.next_delay() for _ in range(7)]
    ceilings = [0.1, 0.2, 0.4, 0.8, 1.0, 1.0, 1.0]
    assert [backoff.ceiling(k) for k in range(7)] == ceilings
    assert delays == [d * (1 - 0.5 * twin.random()) for d in ceilings]
    assert all(0.5 * d <= w <= d for w, d in zip(delays, ceilings, strict=True))
    assert backoff.attempt == 7
    backoff.reset()
    assert backoff.attempt == 0 and backoff.next_delay() <= 0.1

    plain = Backoff(0.05, 0.3, jitter=0.0)
    assert [plain.next_delay() for _ in range(5)] == [0.05, 0.1, 0.2, 0.3, 0.3]


def test_backoff_spreads_a_fleet_that_dropped_at_once() -> None:
    """500 robots at their ceiling of 2 s: full jitter spreads their retries over [0, 2) s."""
    waits = []
    for i in range(500):
        b = Backoff(0.05, 2.0, jitter=1.0, rng=random.Random(i))
        b.attempt = 10
        waits.append(b.next_delay())
    counts, _ = np.histogram(waits, bins=4, range=(0.0, 2.0))
    assert all(80 <= c <= 170 for c in counts), counts  # about 125 per half second


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"min_s": 0.0}, "min_backoff_s = 0.0"),
        ({"max_s": float("inf")}, "max_backoff_s = inf"),
        ({"min_s": 1.0, "max_s": 0.5}, "max_backoff_s = 0.5 is below min_backoff_s = 1.0"),
        ({"jitter": 1.5}, "backoff_jitter = 1.5"),
    ],
)
def test_backoff_refuses_bad_settings_naming_them(kwargs: dict[str, Any], needle: str) -> None:
    with pytest.raises(ValueError, match="allowed") as e:
        Backoff(**kwargs)
    assert needle in str(e.value)


def test_client_waits_the_jittered_schedule_before_every_reconnect(tmp_path: Path) -> None:
    """The server goes away: every reconnect attempt (the first included) follows one wait of
    the client's schedule, recorded by an injected sleep, so nothing here really sleeps."""
    waits: list[float] = []
    attempts_seen: list[int] = []
    enough = asyncio.Event()

    async def body() -> None:
        async def fake_sleep(seconds: float) -> None:
            waits.append(seconds)
            attempts_seen.append(robot.backoff.attempt)
            if len(waits) >= 6:
                enough.set()
                await asyncio.Event().wait()  # parked here until close() cancels the task
            await asyncio.sleep(0)

        mc = MissionControl(config(tmp_path))
        await mc.start()
        robot = RobotClient(
            mc.url,
            "r1",
            "t1",
            min_backoff_s=0.1,
            max_backoff_s=0.5,
            backoff_jitter=0.5,
            rng=random.Random(11),
            sleep=fake_sleep,
            open_timeout_s=2.0,
        )
        await robot.connect()
        await mc.stop()  # the port closes: every attempt is refused at once
        await asyncio.wait_for(enough.wait(), 20.0)
        await robot.close()

    run(body())
    twin = random.Random(11)
    expected = [d * (1 - 0.5 * twin.random()) for d in (0.1, 0.2, 0.4, 0.5, 0.5, 0.5)]
    assert waits == expected
    assert attempts_seen == [1, 2, 3, 4, 5, 6]


# ---------------------------------------------------------------------------- admission


def test_handshakes_are_admitted_at_the_configured_rate(tmp_path: Path) -> None:
    """On a clock that stands still, ``hello_burst`` handshakes pass, the next is answered
    HTTP 503 (and a robot already connected keeps its acks); a second later one more passes."""
    clock = FakeClock()
    cfg = config(tmp_path, hello_rate_hz=1.0, hello_burst=2)

    async def body() -> None:
        async with MissionControl(cfg, clock=clock) as mc:
            first = RobotClient(mc.url, "r1", "t1", reconnect=False)
            second = RobotClient(mc.url, "r2", "t2", reconnect=False)
            await first.connect()
            await second.connect()
            third = RobotClient(mc.url, "r3", "t3", reconnect=False)
            with pytest.raises(InvalidStatus) as e:
                await third.connect()
            assert e.value.response.status_code == 503
            assert e.value.response.headers["Retry-After"] == "1"
            assert b"hello_rate_hz=1" in e.value.response.body
            assert mc.stats["hellos_refused_busy"] == 1
            await first.deposit(1.0, 1.0, 0.5)
            await first.wait_acked()  # connected robots pass no admission check

            clock.advance(1.0)  # one token at hello_rate_hz=1
            third = RobotClient(mc.url, "r3", "t3", reconnect=False)
            await third.connect()
            assert mc.stats["connections"] == 3
            for robot in (first, second, third):
                await robot.close()

    run(body())


def test_handshakes_in_flight_are_bounded(tmp_path: Path) -> None:
    """With ``max_pending_hellos=1`` a socket that has not said hello yet holds the only slot:
    a second upgrade is answered 503 until the first one's hello is done."""
    cfg = config(tmp_path, max_pending_hellos=1)

    async def body() -> None:
        async with MissionControl(cfg) as mc:
            silent = await websockets.connect(mc.url)
            for _ in range(100):  # the server's handler has started once it counts the hello
                if mc._robots.pending_hellos == 1:
                    break
                await asyncio.sleep(0.01)
            assert mc._robots.pending_hellos == 1
            with pytest.raises(InvalidStatus) as e:
                await RobotClient(mc.url, "r2", "t2", reconnect=False).connect()
            assert e.value.response.status_code == 503
            assert b"max_pending_hellos=1" in e.value.response.body
            await silent.close()
            for _ in range(100):
                if mc._robots.pending_hellos == 0:
                    break
                await asyncio.sleep(0.01)
            robot = RobotClient(mc.url, "r2", "t2", reconnect=False)
            await robot.connect()
            await robot.close()

    run(body())


@pytest.mark.parametrize(
    ("field", "value", "allowed"),
    [
        ("hello_rate_hz", 0.0, "a finite number in (0.0"),
        ("hello_rate_hz", float("nan"), "a finite number"),
        ("hello_burst", 0, "an integer in [1"),
        ("max_pending_hellos", "64", "an integer in [1"),
    ],
)
def test_admission_settings_are_validated(field: str, value: Any, allowed: str) -> None:
    with pytest.raises(ValueError) as e:
        MissionConfig(**{field: value})
    assert f"MissionConfig.{field} = {value!r}" in str(e.value)
    assert allowed in str(e.value)


# ---------------------------------------------------------------------------- group commit


def test_events_queued_during_a_commit_share_the_next_one(tmp_path: Path) -> None:
    """Three connects logged while a commit is in flight are written in one batch (one fsync),
    and each ``await`` returns only once its event is durable."""

    async def body() -> None:
        async with MissionControl(config(tmp_path)) as mc:
            store = mc.store
            real = store.log_batch
            batches: list[int] = []

            def counting(telemetry: Any = (), deposits: Any = (), events: Any = ()) -> Any:
                if events:
                    batches.append(len(events))
                return real(telemetry, deposits, events)

            store.log_batch = counting  # type: ignore[method-assign]
            journal = mc._journal
            async with journal.lock:  # as while a commit runs
                tasks = [
                    asyncio.create_task(mc._events("connect", f"r{i}", detail={"i": i}))
                    for i in range(3)
                ]
                await asyncio.sleep(0.05)
                assert not any(t.done() for t in tasks)  # not durable yet: not returned
            await asyncio.gather(*tasks)
            assert batches == [3]
            logged = [e for e in store.events(kind="connect") if e.robot_id in {"r0", "r1", "r2"}]
            assert sorted(e.detail["i"] for e in logged) == [0, 1, 2]

    run(body())


# ---------------------------------------------------------------------------- patches


def test_vectorised_patches_equal_the_one_robot_patch() -> None:
    """The tick's patches, cut in one gather, are byte for byte the per-robot :meth:`patch`
    (walls, corners and robots on the same spot included)."""
    cfg = MissionConfig(arena_size=20.0, grid_size=64, patch_radius=3, neighbour_radius=2.0)
    field = MissionField(cfg)
    rng = np.random.default_rng(0)
    field.load(rng.random((1, 64, 64)).astype(np.float32), 12, [])
    edges = [[0.0, 0.0], [20.0, 20.0], [0.0, 20.0], [19.99999, 1e-4], [10.0, 10.0], [10.0, 10.0]]
    xy = np.concatenate([rng.uniform(0.0, 20.0, (300, 2)), edges])
    dist = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    np.fill_diagonal(dist, np.inf)
    counts, nearest = neighbour_summaries(dist, cfg.neighbour_radius)
    fast = [encode(p) for p in field.patches(xy, counts, nearest)]
    slow = [
        encode(field.patch(x, y, *neighbour_summary(row, cfg.neighbour_radius)))
        for (x, y), row in zip(xy, dist, strict=True)
    ]
    assert fast == slow
    assert field.patches(np.zeros((0, 2)), np.zeros(0, int), []) == []


# ---------------------------------------------------------------------------- resends


def test_a_backlog_is_resent_at_the_clients_pace_not_past_the_servers_rate_limit(
    tmp_path: Path,
) -> None:
    """20 deposits made while the link is down, a server that allows 8 frames at once and a
    clock that stands still: after the reconnect the client resends ``resend_burst`` (5), then
    5 more per second of its clock, so none is refused ``rate_limited`` and all are acked.
    (Resending all 20 at once, as before, got 12 of them refused.)"""
    clock = FakeClock()
    cfg = config(tmp_path, rate_burst=8)
    gate = asyncio.Event()

    async def body() -> None:
        async def held_sleep(seconds: float) -> None:
            await gate.wait()  # the reconnect waits until the backlog is built

        async with MissionControl(cfg, clock=clock) as mc:
            robot = RobotClient(
                mc.url,
                "r1",
                "t1",
                sleep=held_sleep,
                clock=clock,
                resend_rate_hz=5.0,
                resend_burst=5,
            )
            await robot.connect()
            ws = robot.connection
            assert ws is not None and ws.transport is not None
            ws.transport.abort()  # the link dies
            for _ in range(100):
                if not robot.connected:
                    break
                await asyncio.sleep(0.01)
            assert not robot.connected
            seqs = [await robot.deposit(1.0, 1.0, 0.1) for _ in range(20)]
            gate.set()
            await robot.wait_connected()

            def logged() -> int:
                return mc.stats.get("deposits_logged", 0)

            await _until(lambda: logged() == 5 and len(robot.unacked) == 15)
            await robot.send_telemetry(1.0, 1.0, 0.0)  # a message sent, but no budget left
            await asyncio.sleep(0.2)
            assert logged() == 5
            for k in range(3):
                clock.advance(1.0)  # 5 more tokens for the client, a full bucket for the server
                await robot.send_telemetry(1.0, 1.0, 0.0)  # the next message spends them
                await _until(lambda k=k: logged() == 10 + 5 * k)
            await robot.wait_acked()
            assert mc.stats.get("error.rate_limited", 0) == 0
            assert sorted(r.seq for r in mc.store.deposits_after(0)) == seqs
            await robot.close()

    run(body())


def test_a_drain_resends_a_backlog_the_robot_no_longer_sends_past(tmp_path: Path) -> None:
    """A robot that has stopped sending and drains (``wait_acked`` before it closes, as
    ``MissionLink.close`` does) still gets a backlog larger than ``resend_burst`` acked: the drain
    spends the refilled resend budget itself. (Before, the deposits past the first burst waited
    for an ack or a message that never came, and stayed un-acked.)"""
    clock = FakeClock()
    cfg = config(tmp_path, rate_burst=8)
    gate = asyncio.Event()

    async def body() -> None:
        async def held_sleep(seconds: float) -> None:
            await gate.wait()

        async with MissionControl(cfg, clock=clock) as mc:
            robot = RobotClient(
                mc.url, "r1", "t1", sleep=held_sleep, clock=clock, resend_rate_hz=5.0,
                resend_burst=5,
            )  # fmt: skip
            await robot.connect()
            ws = robot.connection
            assert ws is not None and ws.transport is not None
            ws.transport.abort()
            await _until(lambda: not robot.connected)
            seqs = [await robot.deposit(1.0, 1.0, 0.1) for _ in range(20)]
            gate.set()
            await robot.wait_connected()
            await _until(lambda: len(robot.unacked) == 15)  # the first burst, acked

            async def time_passes() -> None:  # the clock moves on; the robot sends nothing
                for _ in range(20):
                    await asyncio.sleep(0.05)
                    clock.advance(1.0)

            ticker = asyncio.create_task(time_passes())
            await robot.wait_acked(timeout=10.0)
            await ticker
            assert not robot.unacked and mc.stats.get("error.rate_limited", 0) == 0
            assert sorted(r.seq for r in mc.store.deposits_after(0)) == seqs
            await robot.close()

    run(body())


async def _until(cond: Any, timeout: float = 5.0) -> None:
    async def loop() -> None:
        while not cond():
            await asyncio.sleep(0.01)

    await asyncio.wait_for(loop(), timeout)


def test_resend_settings_are_validated() -> None:
    for kwargs, needle in (
        ({"resend_rate_hz": 0.0}, "resend_rate_hz = 0.0"),
        ({"ack_timeout_s": float("nan")}, "ack_timeout_s = nan"),
        ({"resend_burst": 0}, "resend_burst = 0"),
    ):
        with pytest.raises(ValueError, match="allowed") as e:
            RobotClient("ws://127.0.0.1:1/robot", "r1", "t1", **kwargs)
        assert needle in str(e.value)


def test_an_on_demand_patch_counts_the_others_at_the_last_tick_not_itself(tmp_path: Path) -> None:
    """Between ticks (a clock standing still) a patch_request is answered from the last tick's
    positions: the other robot 0.6 m away is its neighbour, its own row is not."""
    clock = FakeClock()
    cfg = config(tmp_path, neighbour_radius=1.0)

    async def body() -> None:
        async with MissionControl(cfg, clock=clock) as mc:
            a = RobotClient(mc.url, "r1", "t1")
            b = RobotClient(mc.url, "r2", "t2")
            await a.connect()
            await b.connect()
            assert await a.send_telemetry(4.0, 4.0, 0.0)
            assert await b.send_telemetry(4.6, 4.0, 0.0)
            await _until(lambda: len(mc._registry.located()) == 2)
            clock.advance(1.0 / cfg.tick_hz)
            await mc.wait_ticks(1)  # this tick's positions: both robots
            a.latest_patch = None
            assert await a.request_patch()
            patch = await a.wait_patch()
            assert patch.neighbours == 1 and patch.nearest == pytest.approx(0.6, abs=1e-9)
            await a.close()
            await b.close()

    run(body())


def test_an_unacked_deposit_is_resent_with_a_doubling_timeout() -> None:
    """Against a server that welcomes and never acks, on a clock the test moves: the deposit is
    sent at t=0, then again at 1, 3 and 7 s (``ack_timeout_s`` 1, doubling), each time the robot
    next sends something; never a copy per message, whatever the rate."""
    clock = FakeClock()
    received: list[float] = []

    async def body() -> None:
        async def handler(ws: Any) -> None:
            await ws.recv()  # the hello
            welcome = Welcome(
                robot_id="r1",
                arena_size=ARENA,
                grid_size=GRID,
                patch_radius=1,
                tick_hz=10.0,
            )
            await ws.send(encode(welcome), text=True)
            async for raw in ws:
                if json.loads(raw)["type"] == "deposit":
                    received.append(clock.now - 1000.0)

        async with websockets.serve(handler, "127.0.0.1", 0) as server:
            port = next(iter(server.sockets)).getsockname()[1]
            robot = RobotClient(
                f"ws://127.0.0.1:{port}/robot", "r1", "t1", clock=clock, ack_timeout_s=1.0
            )
            await robot.connect()
            await robot.deposit(1.0, 1.0, 0.5)
            await _until(lambda: len(received) == 1)
            for _ in range(16):  # 8 s in half seconds, a telemetry each (the trigger)
                clock.advance(0.5)
                await robot.send_telemetry(1.0, 1.0, 0.0)
                await asyncio.sleep(0.05)  # the server reads what was sent before time moves
            await _until(lambda: len(received) >= 4)
            await asyncio.sleep(0.05)
            await robot.close()

    run(body())
    assert received == [0.0, 1.0, 3.0, 7.0]
