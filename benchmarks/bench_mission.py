"""Load benchmark of Mission Control: simulated robots at a fixed rate over loopback WebSockets.

What it measures, and why this way
----------------------------------
* **The server runs alone in its own process**, started with ``python -c`` on the real
  :class:`~stigmax.mission.server.MissionControl` (robot tokens loaded from a tokens file with
  :func:`~stigmax.mission.server.load_tokens`, an operator token, bound to ``127.0.0.1`` on a free
  port, ``tick_hz`` as given). Its ``data_dir`` is a fresh directory on a real filesystem (the
  system temp dir unless ``--data-dir`` says otherwise), so the ``synchronous=FULL`` (group) commit of
  every deposit is part of what is measured. The only thing added to the server process is a timer
  around ``MissionControl._step`` (the field tick), which changes nothing it does.
* **The load comes from other processes** (``--workers``, default 2, each one asyncio loop with
  ``robots / workers`` robots), speaking the real protocol over raw ``websockets`` with the
  message classes of :mod:`stigmax.mission.messages`: ``hello`` with the robot's token, then every
  step (``--hz``, default 10) a ``telemetry`` along the robot's own circle inside the arena, every
  ``--deposit-every`` steps a ``deposit`` at the robot's position, every ``--patch-every`` steps a
  ``patch_request``; ``bye`` at the end. Raw sockets rather than
  :class:`~stigmax.mission.client.RobotClient`, so every frame is timed where it leaves and arrives
  and nothing is resent or hidden. Server frames are decoded leniently (unknown keys ignored), so
  new optional fields of ``patch`` do not break the benchmark. Robots are spread evenly over the
  period, as independent robots would be.
* **Warm-up is excluded**: the server compiles its field tick before it listens; all robots
  connect, then run the full load for ``--warmup`` seconds unmeasured, then for ``--duration``
  seconds measured (a frame counts if it was *sent* in the window; rates count frames sent or
  received in it). Then the robots stop sending and wait up to ``--drain`` seconds for the
  outstanding acks, say bye, and the server is stopped with SIGINT (its orderly shutdown).
* **Round trips**: ``deposit → ack`` (the server acks a deposit once its group commit is
  durable, before a field tick applies it); ``patch_request → patch`` (time to the
  first patch received after the request); ``telemetry → patch`` (the same for telemetry,
  answered at the next tick; shown for context). All measured in the load processes, so they
  include the clients' own scheduling delay, shown as the *sender lag* (how late each step left
  against its schedule). The server's tick duration and interval come from the timer above.
* **Loss**: every deposit ever sent (warm-up included) must be acked once; after the server
  stopped, its SQLite ``deposits`` table (opened read-only) must hold exactly those deposits, with
  the same ``x``, ``y``, ``amount``; every telemetry frame must be in the ``telemetry`` table;
  the server must have received every frame the clients sent (its ``messages`` counter), refused
  none (no ``error`` replies) and dropped no connection.
* **Resources**: the server's CPU time over the window (``/proc/PID/stat``, all its threads), its
  ``VmRSS`` (sampled, and at the end of the window) and ``VmHWM`` (lifetime peak, JIT compile
  included); the load processes' CPU and the whole machine's, because on a small machine the
  clients and the server compete for the same cores and that is part of the result. CPU used by
  processes outside the benchmark is reported too: above 0.1 core the run is flagged as not
  quiet (``quiet_machine``), since a shared machine moves the tail latencies a lot.

The bar (issue 23): p99 < 20 ms for ``deposit → ack`` and for ``patch_request → patch`` with
500 robots at 10 Hz, and nothing lost. ``--loop asyncio`` runs the server and the load on
asyncio's own loop instead of uvloop (the before/after of that change, in one pass). Writes ``benchmarks/results/mission_load.json``.

Run on a quiet machine: ``python benchmarks/bench_mission.py [--robots 500] [--hz 10]
[--duration 30]``; for a quick check ``--robots 20 --duration 5 --out /tmp/mission.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import math
import os
import platform
import signal
import sqlite3
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from stigmax.mission.client import Backoff
from stigmax.mission.messages import (
    PROTOCOL_VERSION,
    Bye,
    Deposit,
    Hello,
    PatchRequest,
    Telemetry,
    encode,
)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks/results/mission_load.json"
BAR_P99_MS = 20.0
OPERATOR_TOKEN = "bench-operator"
QUIET_OTHER_CORES = 0.1  # more CPU than this used by other processes: not a quiet machine
WORKER_FLAG = "--_worker"  # internal: this file re-run as a load process

# =========================================================================== the server process

SERVER_CHILD = r"""
import asyncio, gc, json, os, signal, sys, time
from pathlib import Path

spec = json.loads(sys.argv[1])
from stigmax.jaxcache import enable_compilation_cache

enable_compilation_cache()  # as the CLI does: a warm cache makes the start (not the load) faster
from stigmax.mission.server import MissionConfig, MissionControl, load_tokens

steps = []  # (monotonic start, seconds) of every loop step: measurement only, no behaviour change
handled = []  # (monotonic start of a step, frames the server had read by then)
gc_pauses = []  # (generation, monotonic start, seconds) of every cyclic GC run: measurement only
_gc_started = [0.0]


def _gc_watch(phase, info):
    if phase == "start":
        _gc_started[0] = time.monotonic()
    else:
        gc_pauses.append((info["generation"], _gc_started[0], time.monotonic() - _gc_started[0]))


gc.callbacks.append(_gc_watch)
_step = getattr(MissionControl, "_step", None)
if _step is not None:
    async def _timed_step(self, *args, **kwargs):
        t0 = time.monotonic()
        try:
            return await _step(self, *args, **kwargs)
        finally:
            steps.append((t0, time.monotonic() - t0))
            handled.append((t0, self._stats["messages"]))

    MissionControl._step = _timed_step


async def main():
    loop = asyncio.get_running_loop()
    done = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, done.set)

    fd = sys.stdin.fileno()

    def orphan_watch():  # stdin closes when the benchmark exits, even by SIGKILL: stop then
        try:
            data = os.read(fd, 4096)
        except OSError:
            data = b""
        if not data:
            loop.remove_reader(fd)
            done.set()

    loop.add_reader(fd, orphan_watch)
    cfg = MissionConfig(
        host="127.0.0.1",
        port=int(spec.get("port", 0)),
        data_dir=Path(spec["data_dir"]),
        tick_hz=float(spec["tick_hz"]),
        robot_tokens=load_tokens(spec["tokens"]),
        operator_token=os.environ["BENCH_OPERATOR_TOKEN"],
        **spec.get("config", {}),
    )
    t0 = time.monotonic()
    async with MissionControl(cfg) as mc:
        if spec.get("settle_gc", True):
            from stigmax.mission import aio

            aio.settle_gc()  # as `stigmax mission-control` does once the server is up
        limits = {"rate_hz": cfg.rate_hz, "rate_burst": cfg.rate_burst,
                  "arena_size": cfg.arena_size, "grid_size": cfg.grid_size,
                  "patch_radius": cfg.patch_radius, "tick_hz": cfg.tick_hz}
        print(json.dumps({"event": "ready", "url": mc.url, "start_s": time.monotonic() - t0,
                          "config": limits}), flush=True)
        await done.wait()
        t_stop = time.monotonic()
    out = {"stats": mc.stats, "steps": steps, "handled": handled, "gc": gc_pauses,
           "stop_s": time.monotonic() - t_stop}
    Path(spec["stats_out"]).write_text(json.dumps(out))


if spec["loop"] == "uvloop":
    from stigmax.mission import aio

    aio.run(main())  # what `stigmax mission-control` runs on
else:
    asyncio.run(main())
"""


# =========================================================================== the load processes


class ServerFrame(msgspec.Struct):
    """What a robot reads from a server frame; unknown keys are ignored on purpose (new optional
    patch fields must not break the benchmark), missing ones are None."""

    type: str
    seq: int | None = None
    tick: int | None = None
    size: int | None = None
    values: list[float] | None = None
    code: str | None = None


_frame_decoder = msgspec.json.Decoder(ServerFrame)


@dataclass
class Window:
    """The measured interval, in ``time.monotonic()`` seconds (one clock for all processes)."""

    start: float
    end: float

    def __contains__(self, t: float) -> bool:
        return self.start <= t < self.end


@dataclass
class SimRobot:
    """One simulated robot on one raw WebSocket: a sender on a fixed schedule, a receiver."""

    robot_id: str
    token: str
    index: int  # 0..total-1 over all load processes: sets its circle and its phase
    total: int
    hz: float
    deposit_every: int
    patch_every: int
    arena: float = 20.0
    ws: Any = None
    seq: int = 0
    pending_acks: dict[int, float] = field(default_factory=dict)  # seq -> send time
    patch_waiting: list[float] = field(default_factory=list)  # send times of open requests
    telemetry_waiting: float | None = None  # oldest telemetry not yet followed by a patch
    deposits: list[tuple[str, int, float, float, float]] = field(default_factory=list)
    sent: Counter[str] = field(default_factory=Counter)  # all frames, whole run
    sent_window: Counter[str] = field(default_factory=Counter)
    received: Counter[str] = field(default_factory=Counter)
    received_window: Counter[str] = field(default_factory=Counter)
    errors: Counter[str] = field(default_factory=Counter)
    ack_ms: list[float] = field(default_factory=list)
    ack_sent_at: list[float] = field(default_factory=list)  # send times of the ack_ms samples
    patch_ms: list[float] = field(default_factory=list)
    telemetry_patch_ms: list[float] = field(default_factory=list)
    lag_ms: list[float] = field(default_factory=list)
    seq_of_last_deposit: int = -1
    late_steps: int = 0  # steps more than a period late (skipped, not bursted)
    unknown_acks: int = 0  # acks for no outstanding seq (a duplicate or a stranger's)
    bad_frames: int = 0
    unexpected_close: str | None = None
    closing: bool = False
    receiver: asyncio.Task[None] | None = None
    window: Window | None = None

    def pose(self, t: float) -> tuple[float, float, float, float, float]:
        """(x, y, heading, v, omega) on this robot's circle at time ``t``: every robot its own
        radius, speed and starting angle, all well inside the arena."""
        c = self.arena / 2
        frac = (self.index * 0.6180339887) % 1.0
        radius = self.arena * (0.08 + 0.36 * frac)
        v = 0.4 + 0.8 * ((self.index * 0.381966) % 1.0)  # m/s
        omega = v / radius
        theta = 2 * math.pi * self.index / self.total + omega * t
        x = min(max(c + radius * math.cos(theta), 0.0), self.arena)
        y = min(max(c + radius * math.sin(theta), 0.0), self.arena)
        return x, y, theta + math.pi / 2, v, omega

    def _next_seq(self) -> int:
        self.seq += 1
        return self.seq

    async def connect(self, url: str, timeout: float) -> None:
        """Opens the socket, says hello with the token, waits for the welcome."""
        self.ws = await connect(url, open_timeout=timeout, max_size=2**22, compression=None)
        hello = Hello(robot_id=self.robot_id, token=self.token, protocol=PROTOCOL_VERSION)
        await self.ws.send(encode(hello), text=True)
        self.sent["hello"] += 1
        frame = _frame_decoder.decode(await asyncio.wait_for(self.ws.recv(), timeout))
        if frame.type != "welcome":
            raise ConnectionError(f"{self.robot_id}: hello answered {frame.type} ({frame.code})")
        self.received["welcome"] += 1
        self.receiver = asyncio.create_task(self._receive(), name=f"recv-{self.robot_id}")

    async def _receive(self) -> None:
        """Times every ack and patch against what is outstanding; counts everything else."""
        ws = self.ws
        try:
            async for raw in ws:
                now = time.monotonic()
                try:
                    frame = _frame_decoder.decode(raw)
                except msgspec.MsgspecError:
                    self.bad_frames += 1
                    continue
                kind = frame.type
                self.received[kind] += 1
                win = self.window
                if win is not None and now in win:
                    self.received_window[kind] += 1
                if kind == "ack":
                    t0 = self.pending_acks.pop(frame.seq, None) if frame.seq is not None else None
                    if t0 is None:
                        self.unknown_acks += 1
                    elif win is not None and t0 in win:
                        self.ack_ms.append(1e3 * (now - t0))
                        self.ack_sent_at.append(t0)
                elif kind == "patch":
                    if (
                        frame.size is None
                        or frame.values is None
                        or len(frame.values) != frame.size * frame.size
                    ):
                        self.bad_frames += 1
                    if win is not None:
                        self.patch_ms.extend(
                            1e3 * (now - t0) for t0 in self.patch_waiting if t0 in win
                        )
                        t0 = self.telemetry_waiting
                        if t0 is not None and t0 in win:
                            self.telemetry_patch_ms.append(1e3 * (now - t0))
                    self.patch_waiting.clear()
                    self.telemetry_waiting = None
                elif kind == "error":
                    self.errors[str(frame.code)] += 1
        except ConnectionClosed:
            pass
        if not self.closing:
            self.unexpected_close = f"code {ws.close_code} {ws.close_reason!r}"

    async def run(self, t_start: float, window: Window) -> None:
        """Sends on schedule from ``t_start`` (plus this robot's phase) to the window's end.

        A step more than one period late is skipped rather than sent in a burst, and counted:
        a burst would measure the generator's hiccup, not the server.
        """
        self.window = window
        period = 1.0 / self.hz
        next_t = t_start + period * self.index / self.total
        step = 0
        ws = self.ws
        while next_t < window.end and self.unexpected_close is None:
            delay = next_t - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            now = time.monotonic()
            if now - next_t > period:
                self.late_steps += 1
                next_t = now
            in_win = now in window
            if in_win:
                self.lag_ms.append(1e3 * (now - next_t))
            x, y, heading, v, omega = self.pose(now - t_start)
            tel = Telemetry(
                seq=self._next_seq(),
                t=now,
                x=x,
                y=y,
                heading=heading,
                carrying=False,
                v=v,
                omega=omega,
            )
            frames: list[tuple[str, bytes]] = [("telemetry", encode(tel))]
            if self.telemetry_waiting is None:
                self.telemetry_waiting = now
            if step % self.deposit_every == 0:
                amount = 0.05 + 0.9 * ((self.index + step) * 0.137 % 1.0)
                dep = Deposit(seq=self._next_seq(), x=x, y=y, amount=amount)
                self.deposits.append((self.robot_id, dep.seq, x, y, amount))
                self.pending_acks[dep.seq] = now
                self.seq_of_last_deposit = dep.seq
                frames.append(("deposit", encode(dep)))
            if self.patch_every and step % self.patch_every == 0:
                self.patch_waiting.append(now)
                frames.append(("patch_request", encode(PatchRequest(seq=self._next_seq()))))
            for kind, data in frames:
                try:
                    await ws.send(data, text=True)
                except ConnectionClosed:  # not sent: it must not count as sent (or lost)
                    if kind == "deposit":
                        self.deposits.pop()
                        self.pending_acks.pop(self.seq_of_last_deposit, None)
                    elif kind == "patch_request":
                        self.patch_waiting.pop()
                    if self.unexpected_close is None:
                        self.unexpected_close = f"send failed: code {ws.close_code}"
                    return
                self.sent[kind] += 1
                if in_win:
                    self.sent_window[kind] += 1
            step += 1
            next_t += period

    async def drain(self, deadline: float) -> None:
        """Waits (until ``deadline``) for every outstanding ack and patch request."""
        while (self.pending_acks or self.patch_waiting) and self.unexpected_close is None:
            if time.monotonic() > deadline:
                return
            await asyncio.sleep(0.02)

    async def close(self, timeout: float) -> None:
        """``bye``, then waits for the server to close the socket (bounded)."""
        self.closing = True
        if self.ws is None:
            return
        with contextlib.suppress(ConnectionClosed, OSError):
            await self.ws.send(encode(Bye()), text=True)
            self.sent["bye"] += 1
        if self.receiver is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self.receiver), timeout)
            except asyncio.TimeoutError:
                self.receiver.cancel()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.ws.close(), timeout)


async def _worker(spec: dict[str, Any]) -> dict[str, Any]:
    """One load process: connect its robots, report ready, run the schedule it is sent, drain."""
    tokens = json.loads(Path(spec["tokens"]).read_text())
    ids = spec["robot_ids"]
    robots = [
        SimRobot(
            robot_id=rid,
            token=tokens[rid],
            index=spec["first_index"] + i,
            total=spec["total"],
            hz=spec["hz"],
            deposit_every=spec["deposit_every"],
            patch_every=spec["patch_every"],
            arena=spec["arena_size"],
        )
        for i, rid in enumerate(ids)
    ]
    loop = asyncio.get_running_loop()
    abort = asyncio.Event()
    lines: asyncio.Queue[str] = asyncio.Queue()

    fd = sys.stdin.fileno()
    buffer = bytearray()

    def read_stdin() -> None:  # the parent's orders, one JSON line; EOF (it died) aborts
        try:
            data = os.read(fd, 65536)
        except OSError:
            data = b""
        if not data:
            loop.remove_reader(fd)
            abort.set()
            return
        buffer.extend(data)
        while b"\n" in buffer:
            line, _, rest = bytes(buffer).partition(b"\n")
            buffer[:] = rest
            lines.put_nowait(line.decode())

    loop.add_reader(fd, read_stdin)
    t0 = time.monotonic()
    gate = asyncio.Semaphore(16)  # a few handshakes at a time, like robots booting

    refused_503 = 0

    async def connect(r: SimRobot) -> None:
        """Retried with the robot client's backoff while the server's admission answers 503."""
        nonlocal refused_503
        backoff = Backoff(0.05, 2.0, 1.0)
        while True:
            async with gate:
                try:
                    await r.connect(spec["url"], spec["connect_timeout"])
                    return
                except InvalidStatus as e:
                    if e.response.status_code != 503:
                        raise
                    refused_503 += 1
            await asyncio.sleep(backoff.next_delay())

    await asyncio.gather(*(connect(r) for r in robots))
    connect_s = time.monotonic() - t0
    print(
        json.dumps({"event": "ready", "connect_s": connect_s, "refused_503": refused_503}),
        flush=True,
    )

    order = asyncio.ensure_future(lines.get())
    aborted = asyncio.ensure_future(abort.wait())
    await asyncio.wait({order, aborted}, return_when=asyncio.FIRST_COMPLETED)
    if not order.done():
        raise SystemExit("bench_mission worker: the benchmark went away before the start")
    aborted.cancel()
    plan = json.loads(order.result())
    window = Window(plan["measure_start"], plan["measure_end"])
    runs = asyncio.gather(*(r.run(plan["load_start"], window) for r in robots))
    watch = asyncio.ensure_future(abort.wait())
    await asyncio.wait({runs, watch}, return_when=asyncio.FIRST_COMPLETED)
    if not runs.done():
        runs.cancel()
        raise SystemExit("bench_mission worker: the benchmark went away during the run")
    runs.result()  # re-raises a failed send
    t_drain = time.monotonic()
    deadline = t_drain + plan["drain_s"]
    await asyncio.gather(*(r.drain(deadline) for r in robots))
    drain_s = time.monotonic() - t_drain
    await asyncio.gather(*(r.close(5.0) for r in robots))

    def total(name: str) -> Counter[str]:
        out: Counter[str] = Counter()
        for r in robots:
            out.update(getattr(r, name))
        return out

    def cat(name: str) -> list[float]:
        return [v for r in robots for v in getattr(r, name)]

    return {
        "robots": len(robots),
        "connect_s": connect_s,
        "drain_s": drain_s,
        "sent": total("sent"),
        "sent_window": total("sent_window"),
        "received": total("received"),
        "received_window": total("received_window"),
        "errors": total("errors"),
        "ack_ms": cat("ack_ms"),
        "ack_sent_at": cat("ack_sent_at"),
        "patch_ms": cat("patch_ms"),
        "telemetry_patch_ms": cat("telemetry_patch_ms"),
        "lag_ms": cat("lag_ms"),
        "late_steps": sum(r.late_steps for r in robots),
        "unknown_acks": sum(r.unknown_acks for r in robots),
        "bad_frames": sum(r.bad_frames for r in robots),
        "unacked": sum(len(r.pending_acks) for r in robots),
        "unacked_keys": [[r.robot_id, seq] for r in robots for seq in r.pending_acks],
        "patch_requests_unanswered": sum(len(r.patch_waiting) for r in robots),
        "unexpected_closes": {r.robot_id: r.unexpected_close for r in robots if r.unexpected_close},
        "deposits": [d for r in robots for d in r.deposits],
    }


def worker_main(argv: Sequence[str]) -> int:
    """Entry of a load process: ``bench_mission.py --_worker SPEC_JSON``; results to a file."""
    spec = json.loads(argv[0])
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if spec["loop"] == "uvloop":
        from stigmax.mission import aio

        result = aio.run(_worker(spec))
    else:
        result = asyncio.run(_worker(spec))
    Path(spec["out"]).write_text(json.dumps(result))
    print(json.dumps({"event": "done"}), flush=True)
    return 0


# =========================================================================== measurement helpers


def _proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process, all threads (``/proc/PID/stat`` fields 14, 15)."""
    text = Path(f"/proc/{pid}/stat").read_text()
    rest = text[text.rfind(")") + 2 :].split()
    return (int(rest[11]) + int(rest[12])) / os.sysconf("SC_CLK_TCK")


def _proc_mem_mib(pid: int) -> dict[str, float]:
    """VmRSS (now) and VmHWM (peak) of a process in MiB."""
    out: dict[str, float] = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024
    return out


def _machine_cpu() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot, from ``/proc/stat``."""
    fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    tick = os.sysconf("SC_CLK_TCK")
    total = sum(fields[:8])
    idle = fields[3] + fields[4]  # idle + iowait
    return (total - idle) / tick, total / tick


def _filesystem_of(path: Path) -> str:
    """Type and mount point of the filesystem holding ``path`` (durability depends on it)."""
    best, kind = "", "?"
    with contextlib.suppress(OSError):
        for line in Path("/proc/self/mounts").read_text().splitlines():
            parts = line.split()
            mount, fstype = parts[1], parts[2]
            target = str(path.resolve())
            if (target == mount or target.startswith(mount.rstrip("/") + "/")) and len(mount) > len(
                best
            ):
                best, kind = mount, fstype
    return f"{kind} on {best or '?'}"


def summarize_ms(values: Sequence[float]) -> dict[str, float | int | None]:
    """n, mean, p50/p95/p99 and max of a latency sample in ms (None when empty)."""
    import numpy as np

    if not values:
        return {"n": 0, "mean": None, "p50": None, "p95": None, "p99": None, "max": None}
    a = np.asarray(values, np.float64)
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {
        "n": int(a.size),
        "mean": float(a.mean()),
        "p50": float(p50),
        "p95": float(p95),
        "p99": float(p99),
        "max": float(a.max()),
    }


def verify_store(
    db: Path, deposits: list[list[Any]], unacked: list[list[Any]], telemetry_sent: int
) -> dict[str, Any]:
    """Compares the stopped server's SQLite store with what the clients sent.

    ``acked_missing`` breaks the server's promise (an acked deposit is durable); ``missing``
    also counts deposits never acked (an overloaded server that never read them).

    Read-only (``mode=ro``): the benchmark must not repair what it checks. Exact comparison of
    ``x``, ``y``, ``amount``: JSON floats round-trip exactly through msgspec and SQLite REAL.
    """
    conn = sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True)
    try:
        rows = conn.execute("SELECT robot_id, seq, x, y, amount FROM deposits").fetchall()
        telemetry_rows = conn.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0]
    finally:
        conn.close()
    stored = {(r[0], r[1]): (r[2], r[3], r[4]) for r in rows}
    sent = {(d[0], d[1]): (d[2], d[3], d[4]) for d in deposits}
    missing = sent.keys() - stored.keys()
    acked_missing = missing - {(k[0], k[1]) for k in unacked}
    extra = stored.keys() - sent.keys()
    mismatched = sum(1 for k in sent.keys() & stored.keys() if sent[k] != stored[k])
    return {
        "deposits_sent": len(sent),
        "deposits_stored": len(rows),
        "missing": len(missing),
        "acked_missing": len(acked_missing),
        "extra": len(extra),
        "mismatched": mismatched,
        "duplicate_rows": len(rows) - len(stored),
        "telemetry_sent": telemetry_sent,
        "telemetry_stored": int(telemetry_rows),
        "examples_missing": [list(k) for k in sorted(missing)[:5]],
    }


# =========================================================================== orchestration


@dataclass
class Child:
    """A child process with its stdout read line by line and its stderr in a file."""

    name: str
    proc: asyncio.subprocess.Process
    stderr_path: Path

    async def event(self, timeout: float, what: str) -> dict[str, Any]:
        """The next JSON line on stdout; a clear error if it exits or takes too long."""
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise RuntimeError(f"{self.name}: no {what} within {timeout:.0f} s{self.tail()}")
            try:
                line = await asyncio.wait_for(self.proc.stdout.readline(), remaining)
            except asyncio.TimeoutError:
                continue
            if not line:
                await self.proc.wait()
                raise RuntimeError(
                    f"{self.name} exited (code {self.proc.returncode}) before {what}{self.tail()}"
                )
            with contextlib.suppress(ValueError):
                msg = json.loads(line)
                if isinstance(msg, dict) and "event" in msg:
                    return msg

    def tail(self) -> str:
        with contextlib.suppress(OSError):
            text = self.stderr_path.read_text(errors="replace").strip()
            if text:
                return ":\n" + text[-3000:]
        return ""

    async def stop(self, sig: int, timeout: float) -> None:
        """Sends ``sig``, waits ``timeout``, then kills: never leaves a process behind."""
        if self.proc.returncode is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            self.proc.send_signal(sig)
        try:
            await asyncio.wait_for(self.proc.wait(), timeout)
        except asyncio.TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                self.proc.kill()
            await self.proc.wait()


async def _spawn(name: str, argv: list[str], stderr_path: Path, env: dict[str, str]) -> Child:
    # A new session: Ctrl-C reaches only the benchmark, which then stops the children in order
    # (load first, the server last and gracefully, so its store closes cleanly).
    with stderr_path.open("wb") as err:
        proc = await asyncio.create_subprocess_exec(
            *argv,
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
            stderr=err,
            env=env,
            start_new_session=True,
        )
    return Child(name, proc, stderr_path)


async def _sample_memory(pid: int, samples: list[tuple[float, float]], stop: asyncio.Event) -> None:
    """VmRSS of the server every 0.25 s, for its peak during the run."""
    while not stop.is_set():
        with contextlib.suppress(OSError):
            samples.append((time.monotonic(), _proc_mem_mib(pid).get("VmRSS", 0.0)))
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), 0.25)


async def run_benchmark(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    """Server up, load processes connected, warm-up, measured window, drain, stop, verify."""
    n, w = args.robots, args.workers
    ids = [f"robot{i:04d}" for i in range(n)]
    tokens_path = tmp / "tokens.json"
    tokens_path.write_text(json.dumps({rid: f"token-{rid}-{os.urandom(6).hex()}" for rid in ids}))
    os.chmod(tokens_path, 0o600)
    data_dir = tmp / "mission"
    env = {**os.environ, "BENCH_OPERATOR_TOKEN": OPERATOR_TOKEN}
    env.setdefault("STIGMAX_CACHE", str(ROOT / ".jax_cache"))
    server_spec = {
        "data_dir": str(data_dir),
        "tick_hz": args.tick_hz,
        "tokens": str(tokens_path),
        "stats_out": str(tmp / "server_stats.json"),
        "loop": args.loop,
        "settle_gc": not args.no_settle_gc,
    }
    main_task = asyncio.current_task()
    if main_task is not None:  # SIGTERM cleans up like Ctrl-C (asyncio.run handles SIGINT)
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, main_task.cancel)
    children: list[Child] = []
    server: Child | None = None
    workers: list[Child] = []
    stop_sampling = asyncio.Event()
    sampler: asyncio.Task[None] | None = None
    try:
        t = time.monotonic()
        server = await _spawn(
            "server",
            [sys.executable, "-c", SERVER_CHILD, json.dumps(server_spec)],
            tmp / "server.err",
            env,
        )
        children.append(server)
        ready = await server.event(args.server_timeout, "its URL")
        server_start_s = time.monotonic() - t
        server_cfg = ready["config"]
        url = ready["url"]
        per_robot_rate = args.hz * (
            1 + 1 / args.deposit_every + (1 / args.patch_every if args.patch_every else 0)
        )
        if per_robot_rate > server_cfg["rate_hz"]:
            raise ValueError(
                f"each robot would send {per_robot_rate:g} frames/s, above the server's "
                f"rate_hz={server_cfg['rate_hz']:g}: lower --hz or raise --deposit-every/--patch-every"
            )
        print(f"server up in {server_start_s:.1f} s at {url} (pid {server.proc.pid})", flush=True)

        sizes = [n // w + (1 if k < n % w else 0) for k in range(w)]
        first = 0
        for k, size in enumerate(sizes):
            spec = {
                "url": url,
                "tokens": str(tokens_path),
                "robot_ids": ids[first : first + size],
                "first_index": first,
                "total": n,
                "hz": args.hz,
                "deposit_every": args.deposit_every,
                "patch_every": args.patch_every,
                "arena_size": server_cfg["arena_size"],
                "connect_timeout": 10.0,
                "out": str(tmp / f"worker{k}.json"),
                "loop": args.loop,
            }
            first += size
            child = await _spawn(
                f"load process {k}",
                [sys.executable, str(Path(__file__).resolve()), WORKER_FLAG, json.dumps(spec)],
                tmp / f"worker{k}.err",
                env,
            )
            children.append(child)
            workers.append(child)
        connect_timeout = 60.0 + 0.2 * n
        readies = await asyncio.gather(*(c.event(connect_timeout, "connecting") for c in workers))
        print(
            f"{n} robots connected over {w} load process(es) in "
            f"{max(r['connect_s'] for r in readies):.1f} s "
            f"({sum(r.get('refused_503', 0) for r in readies)} handshakes answered 503 first)",
            flush=True,
        )

        samples: list[tuple[float, float]] = []
        sampler = asyncio.create_task(_sample_memory(server.proc.pid, samples, stop_sampling))
        load_start = time.monotonic() + 0.5
        window = Window(load_start + args.warmup, load_start + args.warmup + args.duration)
        plan = {
            "load_start": load_start,
            "measure_start": window.start,
            "measure_end": window.end,
            "drain_s": args.drain,
        }
        for c in workers:
            assert c.proc.stdin is not None
            c.proc.stdin.write((json.dumps(plan) + "\n").encode())
            await c.proc.stdin.drain()
        print(
            f"warm-up {args.warmup:g} s, then measuring {args.duration:g} s ...",
            flush=True,
        )

        # CPU at the window's edges: sleep to them (this process stays out of the way).
        await asyncio.sleep(max(0.0, window.start - time.monotonic()))
        pids = {
            "server": server.proc.pid,
            **{c.name: c.proc.pid for c in workers},
            "benchmark": os.getpid(),
        }
        cpu0 = {k: _proc_cpu_s(p) for k, p in pids.items()}
        machine0, t0 = _machine_cpu(), time.monotonic()
        await asyncio.sleep(max(0.0, window.end - time.monotonic()))
        cpu1 = {k: _proc_cpu_s(p) for k, p in pids.items()}
        machine1, t1 = _machine_cpu(), time.monotonic()
        mem_end = _proc_mem_mib(server.proc.pid)
        elapsed = t1 - t0
        machine_busy = (machine1[0] - machine0[0]) / elapsed
        ours = sum(cpu1[k] - cpu0[k] for k in pids) / elapsed

        await asyncio.gather(*(c.event(args.drain + 60.0, "finishing") for c in workers))
        for c in workers:
            await c.proc.wait()
            if c.proc.returncode != 0:
                raise RuntimeError(f"{c.name} failed (code {c.proc.returncode}){c.tail()}")
        stop_sampling.set()
        await sampler
        mem_before_stop = _proc_mem_mib(server.proc.pid)
        t_stop = time.monotonic()
        await server.stop(signal.SIGINT, 60.0)
        server_stop_s = time.monotonic() - t_stop
        if server.proc.returncode != 0:
            raise RuntimeError(
                f"the server exited with code {server.proc.returncode}{server.tail()}"
            )
    finally:
        stop_sampling.set()
        if sampler is not None:
            with contextlib.suppress(BaseException):
                await sampler
        for c in reversed(children):  # load first, then the server (gracefully)
            sig = signal.SIGINT if c is server else signal.SIGTERM
            with contextlib.suppress(BaseException):
                await asyncio.shield(c.stop(sig, 60.0 if c is server else 10.0))

    # -------------------------------------------------------------- results
    results = [json.loads((tmp / f"worker{k}.json").read_text()) for k in range(w)]
    server_out = json.loads((tmp / "server_stats.json").read_text())
    stats: dict[str, int] = server_out["stats"]

    def add(name: str) -> Counter[str]:
        out: Counter[str] = Counter()
        for r in results:
            out.update(r[name])
        return out

    def cat(name: str) -> list[float]:
        return [v for r in results for v in r[name]]

    sent, sent_win = add("sent"), add("sent_window")
    recv, recv_win = add("received"), add("received_window")
    errors = add("errors")
    deposits = [d for r in results for d in r["deposits"]]
    unacked_keys = [k for r in results for k in r["unacked_keys"]]
    store = verify_store(data_dir / "mission.sqlite", deposits, unacked_keys, sent["telemetry"])
    steps = [(s, d) for s, d in server_out["steps"] if s in window]
    handled = [(s, m) for s, m in server_out.get("handled", []) if s in window]
    # Frames the server read during the window over the CPU it used then: a cost per frame that
    # holds on a loaded machine too (CPU time counts only while the server runs).
    read_in_window = handled[-1][1] - handled[0][1] if len(handled) > 1 else 0
    span = handled[-1][0] - handled[0][0] if len(handled) > 1 else 0.0
    starts = [s for s, _ in steps]
    intervals = [1e3 * (b - a) for a, b in itertools.pairwise(starts)]
    rss_window = [v for ts, v in samples if ts in window]
    unexpected = {k: v for r in results for k, v in r["unexpected_closes"].items()}
    loss = {
        "deposits_unacked": sum(r["unacked"] for r in results),
        "acks_unknown_or_duplicate": sum(r["unknown_acks"] for r in results),
        **store,
        "frames_sent_total": sum(sent.values()),
        "frames_server_received": stats.get("messages", 0),
        "error_replies": dict(errors),
        "bad_frames": sum(r["bad_frames"] for r in results),
        "patch_requests_unanswered": sum(r["patch_requests_unanswered"] for r in results),
        "unexpected_disconnects": len(unexpected),
        "unexpected_disconnect_examples": dict(list(unexpected.items())[:5]),
        "patches_dropped_latest_only": stats.get("latest_dropped", 0),
        "backpressure_waits": stats.get("backpressure_waits", 0),
        "server_exceptions": stats.get("exceptions", 0),
    }
    return {
        "server_start_s": server_start_s,
        "server_stop_s": server_stop_s,
        "server_url": url,
        "server_config": server_cfg,
        "data_fs": _filesystem_of(tmp),
        "connect_s": max(r["connect_s"] for r in readies),
        "drain_s": max(r["drain_s"] for r in results),
        "window_s": elapsed,
        "round_trip_ms": {
            "deposit_to_ack": summarize_ms(cat("ack_ms")),
            "patch_request_to_patch": summarize_ms(cat("patch_ms")),
            "telemetry_to_patch": summarize_ms(cat("telemetry_patch_ms")),
        },
        "sender_lag_ms": summarize_ms(cat("lag_ms")),
        "late_steps": sum(r["late_steps"] for r in results),
        "messages_per_s": {
            "clients_to_server": sum(sent_win.values()) / args.duration,
            "server_to_clients": sum(recv_win.values()) / args.duration,
            "clients_to_server_by_type": {
                k: v / args.duration for k, v in sorted(sent_win.items())
            },
            "server_to_clients_by_type": {
                k: v / args.duration for k, v in sorted(recv_win.items())
            },
        },
        "frames_total": {"sent": dict(sent), "received": dict(recv)},
        "server": {
            "pid": pids["server"],
            "cpu_percent_of_one_core": 100 * (cpu1["server"] - cpu0["server"]) / elapsed,
            "frames_read_per_s": read_in_window / span if span else None,
            "cpu_us_per_frame_read": (
                1e6 * (cpu1["server"] - cpu0["server"]) / (read_in_window * elapsed / span)
                if read_in_window and span
                else None
            ),
            "rss_mib_end": mem_end.get("VmRSS"),
            "rss_mib_max_sampled": max(rss_window) if rss_window else None,
            "rss_mib_before_stop": mem_before_stop.get("VmRSS"),
            "hwm_mib_peak": mem_before_stop.get("VmHWM"),
            "ticks": len(steps),
            "tick_ms": summarize_ms([1e3 * d for _, d in steps]),
            "tick_interval_ms": summarize_ms(intervals),
            "gc_pauses_in_window": {
                f"gen{g}": {
                    "count": len(
                        p := [
                            1e3 * d
                            for gg, t, d in server_out.get("gc", [])
                            if gg == g and t in window
                        ]
                    ),
                    "total_ms": sum(p),
                    "max_ms": max(p) if p else 0.0,
                }
                for g in (0, 1, 2)
            },
            "stats": stats,
        },
        "load_processes": {
            "cpu_percent_of_one_core": {
                c.name: 100 * (cpu1[c.name] - cpu0[c.name]) / elapsed for c in workers
            },
        },
        "benchmark_process_cpu_percent": 100 * (cpu1["benchmark"] - cpu0["benchmark"]) / elapsed,
        # In cores, from /proc/stat; "other" is what processes outside this benchmark used:
        # on a shared machine it explains numbers that a quiet machine would not show.
        "machine_cpu_cores_busy": machine_busy,
        "other_processes_cpu_cores": max(0.0, machine_busy - ours),
        "quiet_machine": machine_busy - ours <= QUIET_OTHER_CORES,
        "loss": loss,
    }


# =========================================================================== verdict and report


def verdict(r: dict[str, Any]) -> tuple[bool, list[str]]:
    """PASS iff both round-trip p99s are under the bar and nothing was lost; else the reasons."""
    why: list[str] = []
    for name in ("deposit_to_ack", "patch_request_to_patch"):
        s = r["round_trip_ms"][name]
        if s["n"] == 0:
            why.append(f"{name}: no samples")
        elif s["p99"] >= BAR_P99_MS:
            why.append(f"{name} p99 {s['p99']:.1f} ms >= {BAR_P99_MS:g} ms")
    loss = r["loss"]
    checks = {
        "deposits never acked": loss["deposits_unacked"],
        "ACKED deposits missing from the store": loss["acked_missing"],
        "deposits missing from the store": loss["missing"],
        "deposits in the store that were not sent": loss["extra"],
        "stored deposits with other values": loss["mismatched"],
        "telemetry frames not in the store": loss["telemetry_sent"] - loss["telemetry_stored"],
        "frames the server did not receive": loss["frames_sent_total"]
        - loss["frames_server_received"],
        "error replies": sum(loss["error_replies"].values()),
        "malformed server frames": loss["bad_frames"],
        "unexpected disconnects": loss["unexpected_disconnects"],
        "server exceptions": loss["server_exceptions"],
    }
    why += [f"{name}: {count}" for name, count in checks.items() if count]
    return not why, why


def _fmt(v: float | None, spec: str = "7.1f") -> str:
    return format(v, spec) if v is not None else "      -"


def print_report(args: argparse.Namespace, r: dict[str, Any], ok: bool, why: list[str]) -> None:
    """The human-readable table; the JSON has everything."""
    print()
    print(
        f"Mission Control load: {args.robots} robots x {args.hz:g} Hz over {args.workers} load "
        f"process(es), tick {r['server_config']['tick_hz']:g} Hz, {args.duration:g} s measured "
        f"after {args.warmup:g} s warm-up; store on {r['data_fs']}"
    )
    print(f"{'round trip (ms)':<34}{'n':>8}{'p50':>8}{'p95':>8}{'p99':>8}{'max':>8}")
    rows = [*r["round_trip_ms"].items(), ("sender lag (client)", r["sender_lag_ms"])]
    rows += [("server tick duration", r["server"]["tick_ms"])]
    rows += [("server tick interval", r["server"]["tick_interval_ms"])]
    for name, s in rows:
        print(
            f"{name.replace('_', ' '):<34}{s['n']:>8}{_fmt(s['p50'], '8.1f')}"
            f"{_fmt(s['p95'], '8.1f')}{_fmt(s['p99'], '8.1f')}{_fmt(s['max'], '8.1f')}"
        )
    m = r["messages_per_s"]
    by_in = ", ".join(f"{k} {v:,.0f}" for k, v in m["clients_to_server_by_type"].items())
    by_out = ", ".join(f"{k} {v:,.0f}" for k, v in m["server_to_clients_by_type"].items())
    print(f"messages/s clients -> server: {m['clients_to_server']:,.0f} ({by_in})")
    print(f"messages/s server -> clients: {m['server_to_clients']:,.0f} ({by_out})")
    s = r["server"]
    gcp = s["gc_pauses_in_window"]
    print(
        "server GC in the window: "
        + ", ".join(
            f"gen{g} {gcp[f'gen{g}']['count']}x (max {gcp[f'gen{g}']['max_ms']:.1f} ms)"
            for g in (0, 1, 2)
        )
    )
    if s.get("cpu_us_per_frame_read") is not None:
        print(
            f"server read {s['frames_read_per_s']:,.0f} frames/s at "
            f"{s['cpu_us_per_frame_read']:.0f} us of CPU per frame read (all its threads, "
            "replies, ticks and commits included)"
        )
    s = r["server"]
    load_cpu = " + ".join(
        f"{v:.0f}%" for v in r["load_processes"]["cpu_percent_of_one_core"].values()
    )
    print(
        f"CPU (% of one core): server {s['cpu_percent_of_one_core']:.0f}%, load {load_cpu}; "
        f"machine {r['machine_cpu_cores_busy']:.2f} of {os.cpu_count()} cores busy, "
        f"{r['other_processes_cpu_cores']:.2f} of them outside this benchmark "
        "(clients and server share the cores)"
    )
    print(
        f"server memory: VmRSS end {s['rss_mib_end']:.0f} MiB, max sampled "
        f"{_fmt(s['rss_mib_max_sampled'], '.0f')} MiB, VmHWM peak {s['hwm_mib_peak']:.0f} MiB"
    )
    loss = r["loss"]
    print(
        f"deposits: sent {loss['deposits_sent']:,}, unacked {loss['deposits_unacked']}, "
        f"stored {loss['deposits_stored']:,} (missing {loss['missing']}, of them acked "
        f"{loss['acked_missing']}, extra {loss['extra']}, "
        f"mismatched {loss['mismatched']}); telemetry sent {loss['telemetry_sent']:,}, stored "
        f"{loss['telemetry_stored']:,}; frames sent {loss['frames_sent_total']:,}, server got "
        f"{loss['frames_server_received']:,}"
    )
    print(
        f"errors {loss['error_replies'] or 'none'}, unexpected disconnects "
        f"{loss['unexpected_disconnects']}, patches dropped (latest-only) "
        f"{loss['patches_dropped_latest_only']}, late client steps {r['late_steps']}"
    )
    if not r["quiet_machine"]:
        print(
            f"warning: other processes used {r['other_processes_cpu_cores']:.2f} cores during "
            "the window; these numbers are not from a quiet machine"
        )
    print(f"verdict: {'PASS' if ok else 'FAIL'}" + ("" if ok else " (" + "; ".join(why) + ")"))


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"sqlite": sqlite3.sqlite_version, "platform": platform.platform()}
    for pkg in ("websockets", "msgspec", "numpy", "jaxlib"):
        with contextlib.suppress(PackageNotFoundError):
            out[pkg] = version(pkg)
    return out


# =========================================================================== CLI


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=500, help="simulated robots (default 500)")
    parser.add_argument("--hz", type=float, default=10.0, help="steps per robot per second")
    parser.add_argument("--duration", type=float, default=30.0, help="measured seconds")
    parser.add_argument("--warmup", type=float, default=5.0, help="unmeasured seconds of load")
    parser.add_argument("--workers", type=int, default=2, help="load-generator processes")
    parser.add_argument(
        "--deposit-every", type=int, default=1, help="a deposit every N steps (default 1)"
    )
    parser.add_argument(
        "--patch-every",
        type=int,
        default=5,
        help="a patch_request every N steps (default 5; 0: none)",
    )
    parser.add_argument("--tick-hz", type=float, default=10.0, help="server field ticks per s")
    parser.add_argument("--drain", type=float, default=10.0, help="max seconds to wait for acks")
    parser.add_argument("--server-timeout", type=float, default=180.0, help="server start limit")
    parser.add_argument(
        "--data-dir", help="where to create the temporary mission store (default: system temp)"
    )
    parser.add_argument(
        "--loop",
        choices=("uvloop", "asyncio"),
        default="uvloop",
        help="event loop of the server and the load processes (default uvloop, as the CLI)",
    )
    parser.add_argument(
        "--no-settle-gc",
        action="store_true",
        help="leave the server's start-up objects to the cyclic GC (the code before issue 23)",
    )
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="results JSON")
    return parser


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuses what cannot make a meaningful run, with the reason."""

    def finite(name: str, lo: float, hi: float, lo_open: bool = True) -> None:
        v = getattr(args, name.replace("-", "_"))
        ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi
        if not ok:
            parser.error(f"--{name} {v:g}: allowed {'(' if lo_open else '['}{lo:g}, {hi:g}]")

    if not 1 <= args.robots <= 10_000:
        parser.error(f"--robots {args.robots}: allowed 1..10000")
    if not 1 <= args.workers <= min(args.robots, 64):
        parser.error(f"--workers {args.workers}: allowed 1..min(robots, 64)")
    finite("hz", 0.0, 100.0)
    finite("tick-hz", 0.0, 1000.0)
    finite("duration", 0.0, 3600.0)
    finite("warmup", 0.0, 600.0, lo_open=False)
    finite("drain", 0.0, 600.0)
    finite("server-timeout", 0.0, 3600.0)
    if args.deposit_every < 1:
        parser.error(f"--deposit-every {args.deposit_every}: allowed >= 1")
    if args.patch_every < 0:
        parser.error(f"--patch-every {args.patch_every}: allowed >= 0 (0: no patch requests)")
    if args.data_dir is not None and not Path(args.data_dir).is_dir():
        parser.error(f"--data-dir {args.data_dir}: not a directory")
    if not sys.platform.startswith("linux"):
        parser.error("needs Linux (/proc for CPU and memory)")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == [WORKER_FLAG]:
        return worker_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    check_args(parser, args)
    try:
        with tempfile.TemporaryDirectory(prefix="bench-mission-", dir=args.data_dir) as tmp:
            r = asyncio.run(run_benchmark(args, Path(tmp)))
    except (KeyboardInterrupt, asyncio.CancelledError):
        print("bench_mission: interrupted; every process it started is stopped", file=sys.stderr)
        return 130
    except (RuntimeError, ValueError, OSError) as e:
        print(f"bench_mission: error: {e}", file=sys.stderr)
        return 1
    ok, why = verdict(r)
    print_report(args, r, ok, why)

    from stigmax.evaluation.bench import machine_info
    from stigmax.fileio import atomic_write_text

    config = {
        k: getattr(args, k)
        for k in (
            "robots",
            "hz",
            "duration",
            "warmup",
            "workers",
            "deposit_every",
            "patch_every",
            "loop",
            "no_settle_gc",
        )
    }
    config["tick_hz"] = args.tick_hz
    payload = {
        "machine": {**machine_info(), **_versions()},
        "config": config,
        "bar": f"p99 < {BAR_P99_MS:g} ms (deposit->ack and patch_request->patch), nothing lost",
        "bar_met": ok,
        "verdict": "PASS" if ok else "FAIL: " + "; ".join(why),
        "results": r,
    }
    atomic_write_text(Path(args.out), json.dumps(payload, indent=2))
    print(f"results: {args.out}")
    return 0 if ok else 2


if __name__ == "__main__":
    sys.exit(main())
