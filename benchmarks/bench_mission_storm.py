"""Reconnect-storm benchmark of Mission Control: a fleet that loses its link at once comes back.

What it measures, and how
-------------------------
* **The server** is the one of ``bench_mission.py`` (its own process, the real
  :class:`~stigmax.mission.server.MissionControl` with its defaults, so handshake admission is
  ``hello_rate_hz=200``, ``hello_burst=50``, ``max_pending_hellos=64`` unless ``--hello-rate-hz``
  etc. say otherwise), its store on a real filesystem.
* **The robots** are the real :class:`~stigmax.mission.client.RobotClient` (so the storm is met
  with the client's own jittered exponential backoff and its resend of un-acked deposits), in
  ``--workers`` load processes; every ``1/--hz`` s each sends a telemetry and a deposit. A thin
  subclass timestamps each deposit when it is handed to the client and its ack when it arrives.
  A deposit resent after a reconnect is counted apart, not timed (its wait includes the outage).
* **Storms** (``--mode``):
  - ``drop``: after a steady window, ``--storm-robots`` of the robots lose their TCP connection
    at the same instant (the client side aborts the transport, as a Wi-Fi access point dying
    would); they reconnect by themselves while the others keep sending. Reported: the time from
    the drop until every dropped robot is welcomed again, and the *other* robots' deposit -> ack
    p50/p99 during that interval, beside the same robots' figures in the steady window before.
  - ``restart``: the server is stopped (SIGINT, its orderly shutdown: every robot is closed with
    1001) and started again on the same port and data directory; every robot reconnects.
    Reported: the time from the new server's ``ready`` until all robots are welcomed again (and
    from the stop), then everyone's ack p99 in the seconds after.
  - ``both``: ``drop`` then ``restart`` on the same fleet.
* **Nothing lost**: after the load stops, every deposit ever handed to a client must be acked,
  and the store (opened read-only after the server stopped) must hold each exactly once with
  the same values; HTTP 503 refusals (the admission at work) are counted, errors are reported.

Run on a quiet machine: ``python benchmarks/bench_mission_storm.py --robots 500 --mode both``
(about a minute); writes ``benchmarks/results/mission_storm.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import signal
import sqlite3
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from websockets.exceptions import InvalidStatus

from bench_mission import SERVER_CHILD, Child, _machine_cpu, _spawn, summarize_ms
from stigmax.mission.client import Backoff, RobotClient
from stigmax.mission.messages import Ack, MessageError, decode_server_message

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks/results/mission_storm.json"
WORKER_FLAG = "--_worker"
OPERATOR_TOKEN = "bench-operator"


# =========================================================================== the load processes


class TimedRobot(RobotClient):
    """A :class:`RobotClient` that timestamps deposits and their acks, and its reconnects."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.sent_at: dict[int, float] = {}  # seq -> when handed to the client (not resent)
        self.acks: list[tuple[float, float]] = []  # (sent at, ms) of deposits acked first try
        self.resent: set[int] = set()
        self.resent_acked = 0
        self.welcomed_at: list[float] = []
        self.deposits: list[tuple[str, int, float, float, float]] = []
        self.telemetry_dropped = 0

    async def _open(self) -> Any:
        welcome = await super()._open()
        self.welcomed_at.append(time.monotonic())
        if self.connections > 1:  # what was un-acked at the drop went out again just now
            self.resent.update(self._unacked)
        return welcome

    def _on_message(self, raw: str | bytes) -> bool:
        now = time.monotonic()
        with contextlib.suppress(MessageError):
            msg = decode_server_message(raw)
            if isinstance(msg, Ack) and msg.seq in self._unacked:
                t0 = self.sent_at.pop(msg.seq, None)
                if msg.seq in self.resent:
                    self.resent.discard(msg.seq)
                    self.resent_acked += 1
                elif t0 is not None:
                    self.acks.append((t0, 1e3 * (now - t0)))
        return super()._on_message(raw)

    async def step(self, x: float, y: float) -> None:
        """One control step: telemetry (dropped while offline) and a deposit (kept until acked)."""
        if not await self.send_telemetry(x, y, 0.0):
            self.telemetry_dropped += 1
        now = time.monotonic()
        amount = 0.05 + 0.9 * random.random()
        seq = await self.deposit(x, y, amount)
        if self.connected and seq not in self.resent:
            self.sent_at[seq] = now
        else:
            self.resent.add(seq)  # sent at the reconnect: not timed
        self.deposits.append((self.robot_id, seq, x, y, amount))


async def _connect(robot: TimedRobot, gate: asyncio.Semaphore, refused: Counter[str]) -> None:
    """The first connection, retried with the client's backoff while the server answers 503."""
    backoff = Backoff(0.05, 2.0, 1.0)
    while True:
        async with gate:
            try:
                await robot.connect()
                return
            except InvalidStatus as e:
                refused[str(e.response.status_code)] += 1
        await asyncio.sleep(backoff.next_delay())


async def _worker(spec: dict[str, Any]) -> dict[str, Any]:
    tokens = json.loads(Path(spec["tokens"]).read_text())
    hz = spec["hz"]
    robots = [
        TimedRobot(spec["url"], rid, tokens[rid], open_timeout_s=10.0) for rid in spec["robot_ids"]
    ]
    storm_ids = set(spec["storm_ids"])
    refused: Counter[str] = Counter()
    gate = asyncio.Semaphore(16)
    await asyncio.gather(*(_connect(r, gate, refused) for r in robots))
    print(json.dumps({"event": "ready"}), flush=True)

    loop = asyncio.get_running_loop()
    commands: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
    fd = sys.stdin.fileno()
    buffer = bytearray()

    def read_stdin() -> None:
        data = os.read(fd, 65536)
        if not data:
            loop.remove_reader(fd)
            commands.put_nowait({"cmd": "abort"})
            return
        buffer.extend(data)
        while b"\n" in buffer:
            line, _, rest = bytes(buffer).partition(b"\n")
            buffer[:] = rest
            commands.put_nowait(json.loads(line))

    loop.add_reader(fd, read_stdin)
    stop = asyncio.Event()
    lags: list[float] = []

    async def drive(k: int, robot: TimedRobot) -> None:
        period = 1.0 / hz
        next_t = time.monotonic() + period * k / len(robots)
        rng = random.Random(k)
        x, y = rng.uniform(1.0, 19.0), rng.uniform(1.0, 19.0)
        while not stop.is_set():
            delay = next_t - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            now = time.monotonic()
            lags.append(1e3 * (now - next_t))
            next_t = max(next_t + period, now - period)
            await robot.step(x, y)

    drivers = [asyncio.create_task(drive(k, r)) for k, r in enumerate(robots)]
    drops: list[float] = []
    watchers: set[asyncio.Task[None]] = set()

    async def report_resumed(group: list[TimedRobot], since: float) -> None:
        """Prints ``resumed`` once every robot of ``group`` was welcomed after ``since``."""
        while not all(r.welcomed_at and r.welcomed_at[-1] > since for r in group):
            await asyncio.sleep(0.02)
        last = max(min(t for t in r.welcomed_at if t > since) for r in group) if group else since
        print(json.dumps({"event": "resumed", "at": last}), flush=True)

    def watch(group: list[TimedRobot], since: float) -> None:
        task = asyncio.create_task(report_resumed(group, since))
        watchers.add(task)
        task.add_done_callback(watchers.discard)

    while True:
        cmd = await commands.get()
        if cmd["cmd"] == "drop":
            drops.append(time.monotonic())
            group = [r for r in robots if r.robot_id in storm_ids]
            for r in group:
                ws = r.connection
                if ws is not None and ws.transport is not None:
                    ws.transport.abort()  # the link dies: no close frame either way
            print(json.dumps({"event": "dropped", "at": drops[-1]}), flush=True)
            watch(group, drops[-1])
        elif cmd["cmd"] == "restart":  # the server is about to stop: everyone comes back
            watch(robots, cmd["at"])
        elif cmd["cmd"] == "stop":
            break
        elif cmd["cmd"] == "abort":
            raise SystemExit("bench_mission_storm worker: the benchmark went away")
    stop.set()
    await asyncio.gather(*drivers)
    unacked_before = sum(len(r.unacked) for r in robots)
    with contextlib.suppress(asyncio.TimeoutError):
        await asyncio.wait_for(
            asyncio.gather(*(r.wait_acked(timeout=60.0) for r in robots)), spec["drain_s"]
        )
    await asyncio.gather(*(r.close() for r in robots))
    return {
        "acks": {r.robot_id: r.acks for r in robots},
        "welcomed_at": {r.robot_id: r.welcomed_at for r in robots},
        "connections": {r.robot_id: r.connections for r in robots},
        "failures": {r.robot_id: repr(r.failure) for r in robots if r.failure is not None},
        "resent_acked": sum(r.resent_acked for r in robots),
        "unacked_at_stop": unacked_before,
        "unacked": [[r.robot_id, seq] for r in robots for seq in r.unacked],
        "deposits": [d for r in robots for d in r.deposits],
        "telemetry_dropped_offline": sum(r.telemetry_dropped for r in robots),
        "errors": Counter(e.code for r in robots for e in r.errors),
        "first_connect_refused": refused,
        "lag_ms": summarize_ms(lags),
    }


def worker_main(argv: Sequence[str]) -> int:
    spec = json.loads(argv[0])
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    from stigmax.mission import aio

    result = aio.run(_worker(spec))
    Path(spec["out"]).write_text(json.dumps(result))
    print(json.dumps({"event": "done"}), flush=True)
    return 0


# =========================================================================== orchestration


async def _start_server(
    tmp: Path, data_dir: Path, tokens: Path, port: int, cfg: dict[str, Any], n: int, env: Any
) -> tuple[Child, str, float]:
    spec = {
        "data_dir": str(data_dir),
        "tick_hz": 10.0,
        "tokens": str(tokens),
        "stats_out": str(tmp / f"server_stats{n}.json"),
        "loop": "uvloop",
        "port": port,
        "config": cfg,
    }
    server = await _spawn(
        f"server {n}",
        [sys.executable, "-c", SERVER_CHILD, json.dumps(spec)],
        tmp / f"s{n}.err",
        env,
    )
    ready = await server.event(180.0, "its URL")
    return server, ready["url"], time.monotonic()


async def _event(child: Child, name: str, timeout: float) -> dict[str, Any]:
    """The child's next ``name`` event, skipping others (a late ``resumed``, say)."""
    deadline = time.monotonic() + timeout
    while True:
        msg = await child.event(max(0.1, deadline - time.monotonic()), f"{name!r}")
        if msg.get("event") == name:
            return msg


def _resumed(welcomed: dict[str, list[float]], ids: Sequence[str], after: float) -> float | None:
    """When the last of ``ids`` was welcomed again after ``after`` (None: one never was)."""
    last = after
    for rid in ids:
        again = [t for t in welcomed[rid] if t > after]
        if not again:
            return None
        last = max(last, min(again))
    return last


def _acks_between(acks: dict[str, list[list[float]]], ids: Sequence[str], a: float, b: float):
    return [ms for rid in ids for t0, ms in acks[rid] if a <= t0 < b]


async def run_storm(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    n, w = args.robots, args.workers
    ids = [f"robot{i:04d}" for i in range(n)]
    storm_n = n if args.storm_robots is None else args.storm_robots
    storm_ids = ids[:storm_n]
    steady_ids = ids[storm_n:]
    tokens = tmp / "tokens.json"
    tokens.write_text(json.dumps({rid: f"token-{rid}-{os.urandom(6).hex()}" for rid in ids}))
    data_dir = tmp / "mission"
    env = {**os.environ, "BENCH_OPERATOR_TOKEN": OPERATOR_TOKEN}
    env.setdefault("STIGMAX_CACHE", str(ROOT / ".jax_cache"))
    cfg = {
        "hello_rate_hz": args.hello_rate_hz,
        "hello_burst": args.hello_burst,
        "max_pending_hellos": args.max_pending_hellos,
    }
    server, url, _ = await _start_server(tmp, data_dir, tokens, 0, cfg, 0, env)
    port = int(urlsplit(url).port or 0)
    servers = [server]
    workers: list[Child] = []
    out: dict[str, Any] = {"config": cfg, "robots": n, "storm_robots": storm_n}
    busy0 = _machine_cpu()
    try:
        per = [ids[k::w] for k in range(w)]
        for k, chunk in enumerate(per):
            spec = {
                "url": url,
                "tokens": str(tokens),
                "robot_ids": chunk,
                "storm_ids": [r for r in chunk if r in set(storm_ids)],
                "hz": args.hz,
                "drain_s": 30.0,
                "out": str(tmp / f"worker{k}.json"),
            }
            workers.append(
                await _spawn(
                    f"load process {k}",
                    [sys.executable, str(Path(__file__).resolve()), WORKER_FLAG, json.dumps(spec)],
                    tmp / f"w{k}.err",
                    env,
                )
            )
        await asyncio.gather(*(_event(c, "ready", 120.0 + 0.2 * n) for c in workers))
        print(f"{n} robots connected over {w} load processes; steady {args.steady:g} s", flush=True)

        async def send(cmd: str, **extra: Any) -> None:
            for c in workers:
                assert c.proc.stdin is not None
                c.proc.stdin.write((json.dumps({"cmd": cmd, **extra}) + "\n").encode())
                await c.proc.stdin.drain()

        async def resumed(what: str) -> None:
            """Until every load process says its robots are back (or the timeout)."""
            try:
                await asyncio.gather(*(_event(c, "resumed", args.resume_timeout) for c in workers))
            except RuntimeError as e:
                print(f"not every robot resumed ({what}): {e}", flush=True)

        await asyncio.sleep(args.steady)
        marks: dict[str, float] = {}
        if args.mode in ("drop", "both"):
            await send("drop")
            drops = await asyncio.gather(*(_event(c, "dropped", 30.0) for c in workers))
            marks["drop"] = min(d["at"] for d in drops)
            await resumed("the dropped robots back")
            print(f"dropped {storm_n} robots, all back; then {args.settle:g} s", flush=True)
            await asyncio.sleep(args.settle)
        if args.mode in ("restart", "both"):
            marks["stop"] = time.monotonic()
            await send("restart", at=marks["stop"])
            await server.stop(signal.SIGINT, 60.0)
            server, _, marks["ready"] = await _start_server(
                tmp, data_dir, tokens, port, cfg, 1, env
            )
            servers.append(server)
            print(f"server restarted in {marks['ready'] - marks['stop']:.1f} s", flush=True)
            await resumed("every robot back")
            await asyncio.sleep(args.settle)
        marks["end"] = time.monotonic()
        await send("stop")
        await asyncio.gather(*(_event(c, "done", 180.0) for c in workers))
    finally:
        for c in workers:
            with contextlib.suppress(BaseException):
                await asyncio.shield(c.stop(signal.SIGTERM, 30.0))
        for s in servers:
            with contextlib.suppress(BaseException):
                await asyncio.shield(s.stop(signal.SIGINT, 60.0))
    busy1 = _machine_cpu()
    out["machine_cpu_cores_busy"] = (
        (busy1[0] - busy0[0]) / max(1e-9, busy1[1] - busy0[1]) * (os.cpu_count() or 1)
    )

    missing = [k for k in range(w) if not (tmp / f"worker{k}.json").exists()]
    if missing:
        tails = "; ".join(f"load process {k}{workers[k].tail() or ': no stderr'}" for k in missing)
        raise RuntimeError(f"load process(es) {missing} wrote no results: {tails}")
    results = [json.loads((tmp / f"worker{k}.json").read_text()) for k in range(w)]
    acks: dict[str, list[list[float]]] = {}
    welcomed: dict[str, list[float]] = {}
    for r in results:
        acks.update(r["acks"])
        welcomed.update(r["welcomed_at"])
    if "drop" in marks:
        t = marks["drop"]
        back = _resumed(welcomed, storm_ids, t)
        end = back if back is not None else marks["end"]
        out["drop"] = {
            "all_resumed_s": None if back is None else back - t,
            "other_robots": len(steady_ids),
            "other_ack_ms_during_storm": summarize_ms(_acks_between(acks, steady_ids, t, end)),
            "other_ack_ms_before": summarize_ms(
                _acks_between(acks, steady_ids, t - (end - t) - 1.0, t)
            ),
            "storm_ack_ms_after_resume": summarize_ms(
                _acks_between(acks, storm_ids, end, end + args.settle)
            ),
        }
    if "ready" in marks:
        back = _resumed(welcomed, ids, marks["ready"])
        end = back if back is not None else marks["end"]
        out["restart"] = {
            "server_down_s": marks["ready"] - marks["stop"],
            "all_resumed_after_ready_s": None if back is None else back - marks["ready"],
            "all_resumed_after_stop_s": None if back is None else back - marks["stop"],
            "ack_ms_after_resume": summarize_ms(
                _acks_between(acks, ids, end, min(marks["end"], end + args.settle))
            ),
        }
    deposits = [d for r in results for d in r["deposits"]]
    conn = sqlite3.connect(f"{(data_dir / 'mission.sqlite').resolve().as_uri()}?mode=ro", uri=True)
    try:
        rows = conn.execute("SELECT robot_id, seq, x, y, amount FROM deposits").fetchall()
    finally:
        conn.close()
    stored = {(r[0], r[1]): (r[2], r[3], r[4]) for r in rows}
    sent = {(d[0], d[1]): (d[2], d[3], d[4]) for d in deposits}
    stats = [json.loads((tmp / f"server_stats{k}.json").read_text())["stats"] for k in range(2)
             if (tmp / f"server_stats{k}.json").exists()]  # fmt: skip
    out["loss"] = {
        "deposits_sent": len(sent),
        "deposits_unacked": sum(len(r["unacked"]) for r in results),
        "deposits_missing_from_store": len(sent.keys() - stored.keys()),
        # the promise: an acked deposit is durable (the others are still held by their clients)
        "acked_deposits_missing_from_store": len(
            sent.keys() - stored.keys() - {(u[0], u[1]) for r in results for u in r["unacked"]}
        ),
        "store_rows_not_sent": len(stored.keys() - sent.keys()),
        "store_duplicate_rows": len(rows) - len(stored),
        "store_mismatched": sum(1 for k in sent.keys() & stored.keys() if sent[k] != stored[k]),
        "resent_and_acked": sum(r["resent_acked"] for r in results),
        "telemetry_dropped_while_offline": sum(r["telemetry_dropped_offline"] for r in results),
        "client_failures": {k: v for r in results for k, v in r["failures"].items()},
        "error_replies": dict(sum((Counter(r["errors"]) for r in results), Counter())),
    }
    out["server_stats"] = stats
    out["handshakes_refused_503"] = sum(s.get("hellos_refused_busy", 0) for s in stats)
    out["first_connect_refused"] = dict(
        sum((Counter(r["first_connect_refused"]) for r in results), Counter())
    )
    out["sender_lag_ms_p99"] = [r["lag_ms"]["p99"] for r in results]
    return out


def _report(r: dict[str, Any]) -> tuple[bool, list[str]]:
    def ms(s: dict[str, Any]) -> str:
        if not s["n"]:
            return "no samples"
        return f"p50 {s['p50']:.1f} / p99 {s['p99']:.1f} / max {s['max']:.1f} ms (n {s['n']})"

    print(f"\nMission Control reconnect storm: {r['robots']} robots, admission {r['config']}")
    if "drop" in r:
        d = r["drop"]
        print(f"drop of {r['storm_robots']} robots: all resumed in {d['all_resumed_s']} s")
        print(
            f"  the other {d['other_robots']} robots' deposit->ack before: {ms(d['other_ack_ms_before'])}"
        )
        print(f"  ... during the storm: {ms(d['other_ack_ms_during_storm'])}")
        print(f"  the dropped robots after resuming: {ms(d['storm_ack_ms_after_resume'])}")
    if "restart" in r:
        d = r["restart"]
        print(
            f"restart: server down {d['server_down_s']:.1f} s; all robots resumed "
            f"{d['all_resumed_after_ready_s']} s after it was ready "
            f"({d['all_resumed_after_stop_s']} s after the stop)"
        )
        print(f"  everyone's deposit->ack after resuming: {ms(d['ack_ms_after_resume'])}")
    loss = r["loss"]
    print(f"loss: {loss}")
    print(
        f"handshakes answered 503 by the admission: {r['handshakes_refused_503']}; "
        f"machine {r['machine_cpu_cores_busy']:.2f} cores busy; client sender lag p99 "
        f"{r['sender_lag_ms_p99']} ms"
    )
    why = [
        f"{k}: {loss[k]}"
        for k in (
            "deposits_unacked",
            "deposits_missing_from_store",
            "acked_deposits_missing_from_store",
            "store_rows_not_sent",
            "store_duplicate_rows",
            "store_mismatched",
        )
        if loss[k]
    ]
    if loss["client_failures"]:
        why.append(f"client failures: {len(loss['client_failures'])}")
    for part, key in (("drop", "all_resumed_s"), ("restart", "all_resumed_after_ready_s")):
        if part in r and r[part][key] is None:
            why.append(f"{part}: not every robot resumed")
    print("nothing lost, all resumed" if not why else "FAIL: " + "; ".join(why))
    return not why, why


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=500)
    p.add_argument("--hz", type=float, default=10.0, help="steps per robot per second")
    p.add_argument("--workers", type=int, default=2, help="load processes")
    p.add_argument("--mode", choices=("drop", "restart", "both"), default="both")
    p.add_argument(
        "--storm-robots", type=int, help="robots that drop in the drop storm (default: 80%%)"
    )
    p.add_argument("--steady", type=float, default=8.0, help="seconds of load before a storm")
    p.add_argument(
        "--settle", type=float, default=8.0, help="seconds of load after the fleet is back"
    )
    p.add_argument(
        "--resume-timeout", type=float, default=120.0, help="most seconds to wait for the fleet"
    )
    p.add_argument("--hello-rate-hz", type=float, default=200.0)
    p.add_argument("--hello-burst", type=int, default=50)
    p.add_argument("--max-pending-hellos", type=int, default=64)
    p.add_argument("--data-dir", help="where the temporary store goes (default: system temp)")
    p.add_argument("--out", default=str(DEFAULT_OUT))
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == [WORKER_FLAG]:
        return worker_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 1 <= args.robots <= 5000:
        parser.error(f"--robots {args.robots}: allowed 1..5000")
    if not 1 <= args.workers <= min(args.robots, 32):
        parser.error(f"--workers {args.workers}: allowed 1..min(robots, 32)")
    if args.storm_robots is None:
        args.storm_robots = max(1, (4 * args.robots) // 5)
    if not 1 <= args.storm_robots <= args.robots:
        parser.error(f"--storm-robots {args.storm_robots}: allowed 1..robots")
    with tempfile.TemporaryDirectory(prefix="bench-storm-", dir=args.data_dir) as tmp:
        r = asyncio.run(run_storm(args, Path(tmp)))
    ok, why = _report(r)
    from stigmax.evaluation.bench import machine_info
    from stigmax.fileio import atomic_write_text

    payload = {"machine": machine_info(), "args": vars(args), "ok": ok, "why": why, "results": r}
    atomic_write_text(Path(args.out), json.dumps(payload, indent=2))
    print(f"results: {args.out}")
    return 0 if ok else 2


if __name__ == "__main__":
    sys.exit(main())
