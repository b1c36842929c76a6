"""What TLS costs Mission Control: the same robot load over ``ws://`` and ``wss://``, in one pass.

For each of the two schemes: ``stigmax mission-control`` in its own process (a fresh data dir,
``--tls-cert``/``--tls-key`` from a throwaway ``trustme`` CA for ``wss``), then ``--robots``
robots of this process over raw ``websockets`` (the message classes of
:mod:`stigmax.mission.messages`, the certificate verified against the CA): all connect, ten at a
time (each one's TCP + TLS + hello → welcome time is the *handshake*), then every step (``--hz``)
send a ``telemetry`` and a ``deposit`` at a random spot, every 5th step a ``patch_request``,
for ``--warmup`` unmeasured and ``--duration`` measured seconds. Measured here: handshake,
``deposit → ack`` and ``patch_request → patch`` (they include this process's own scheduling
delay: the load and the server share the machine), the server's CPU over the window
(``/proc/PID/stat``), and whether every deposit was acked. The load is smaller than
``bench_mission.py``'s: this isolates the cost of the encryption, not the server's limit.

Run on a quiet machine: ``python benchmarks/bench_mission_tls.py [--robots 100] [--duration 20]``;
writes ``benchmarks/results/mission_tls.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import random
import signal
import ssl
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import trustme
import websockets
from websockets.exceptions import InvalidStatus

from stigmax.mission.client import Backoff
from stigmax.mission.messages import (
    Ack,
    Deposit,
    Hello,
    Patch,
    PatchRequest,
    Telemetry,
    Welcome,
    decode_server_message,
    encode,
)

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "mission_tls.json"
STIGMAX = Path(sys.executable).parent / "stigmax"
ARENA = 20.0


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _ms(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    a = np.asarray(values) * 1000.0
    return {
        "n": len(values),
        "p50": round(float(np.percentile(a, 50)), 2),
        "p99": round(float(np.percentile(a, 99)), 2),
        "max": round(float(a.max()), 2),
    }


class Robot:
    """One robot's socket and its pending round trips (send times by seq)."""

    def __init__(self, rid: str, token: str) -> None:
        self.rid, self.token = rid, token
        self.ws: Any = None
        self.deposits: dict[int, float] = {}
        self.requests: list[float] = []
        self.acks: list[float] = []
        self.patches: list[float] = []
        self.measuring = False
        self.sent_deposits = 0
        self.acked = 0

    async def connect(self, url: str, ctx: ssl.SSLContext | None) -> float:
        """One handshake (TCP, TLS, WebSocket, hello → welcome), timed from its last attempt: an
        attempt the server's hello admission answers 503 is retried after a short pause."""
        backoff = Backoff(0.05, 2.0, 1.0)  # the robot client's schedule, as bench_mission's
        for attempt in range(50):
            t0 = time.perf_counter()
            try:
                self.ws = await websockets.connect(url, ssl=ctx, open_timeout=60, max_size=2**22)
                break
            except InvalidStatus as e:
                if e.response.status_code != 503 or attempt == 49:
                    raise
                await asyncio.sleep(backoff.next_delay())
        await self.ws.send(encode(Hello(robot_id=self.rid, token=self.token, protocol=1)))
        msg = decode_server_message(await self.ws.recv())
        assert isinstance(msg, Welcome), msg
        return time.perf_counter() - t0

    async def read(self) -> None:
        async for raw in self.ws:
            now = time.perf_counter()
            msg = decode_server_message(raw)
            if isinstance(msg, Ack):
                sent = self.deposits.pop(msg.seq, None)
                if sent is not None:
                    self.acked += 1
                    if self.measuring:
                        self.acks.append(now - sent)
            elif isinstance(msg, Patch) and self.requests:
                sent = self.requests.pop(0)
                if self.measuring:
                    self.patches.append(now - sent)

    async def run(self, hz: float, until: float, rng: random.Random) -> None:
        seq, period = 0, 1.0 / hz
        await asyncio.sleep(rng.random() * period)  # spread over the period
        step = 0
        while time.perf_counter() < until:
            x, y = rng.uniform(0.5, ARENA - 0.5), rng.uniform(0.5, ARENA - 0.5)
            seq += 1
            tele = Telemetry(
                seq=seq, t=time.monotonic(), x=x, y=y, heading=0.0, carrying=False, v=0.0, omega=0.0
            )
            await self.ws.send(encode(tele))
            seq += 1
            self.deposits[seq] = time.perf_counter()
            self.sent_deposits += 1
            await self.ws.send(encode(Deposit(seq=seq, x=x, y=y, amount=0.01)))
            if step % 5 == 0:
                seq += 1
                self.requests.append(time.perf_counter())
                await self.ws.send(encode(PatchRequest(seq=seq)))
            step += 1
            await asyncio.sleep(period)


async def one_scheme(
    args: argparse.Namespace, scheme: str, pki: dict[str, Path], tmp: Path
) -> dict:
    tokens = {f"b{i}": f"tok-{i}" for i in range(args.robots)}
    (tmp / "tokens.json").write_text(json.dumps(tokens))
    cfg = {"arena_size": ARENA, "grid_size": 64, "tick_hz": 10.0}
    (tmp / "mission.json").write_text(json.dumps(cfg))
    cmd = [str(STIGMAX), "mission-control", "--config", str(tmp / "mission.json"),
           "--tokens", str(tmp / "tokens.json"), "--port", "0",
           "--data-dir", str(tmp / f"data-{scheme}")]  # fmt: skip
    ctx = None
    if scheme == "wss":
        cmd += ["--tls-cert", str(pki["cert"]), "--tls-key", str(pki["key"])]
        ctx = ssl.create_default_context(cafile=str(pki["ca"]))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    url = None
    for line in proc.stdout:
        if "robots connect to:" in line:
            url = line.split("robots connect to:", 1)[1].strip()
            break
    assert url is not None and url.startswith(scheme + "://"), f"server did not start: {url}"
    robots = [Robot(rid, tok) for rid, tok in tokens.items()]
    try:
        handshakes: list[float] = []
        for i in range(0, len(robots), 10):  # 10 at a time: below the server's hello admission
            batch = robots[i : i + 10]
            handshakes += await asyncio.gather(*(r.connect(url, ctx) for r in batch))
        readers = [asyncio.create_task(r.read()) for r in robots]
        rng = random.Random(0)
        start = time.perf_counter()
        until = start + args.warmup + args.duration
        loops = [
            asyncio.create_task(r.run(args.hz, until, random.Random(rng.random()))) for r in robots
        ]
        await asyncio.sleep(args.warmup)
        for r in robots:
            r.measuring = True
        cpu0, t0 = _cpu_s(proc.pid), time.perf_counter()
        await asyncio.gather(*loops)
        cpu1, t1 = _cpu_s(proc.pid), time.perf_counter()
        deadline = time.perf_counter() + 10.0
        while any(r.deposits for r in robots) and time.perf_counter() < deadline:
            await asyncio.sleep(0.1)
        for r in robots:
            await r.ws.close()
        for t in readers:
            t.cancel()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
    return {
        "scheme": scheme,
        "handshake_ms": _ms(list(handshakes)),
        "deposit_ack_ms": _ms([v for r in robots for v in r.acks]),
        "patch_request_patch_ms": _ms([v for r in robots for v in r.patches]),
        "server_cpu_cores": round((cpu1 - cpu0) / (t1 - t0), 3),
        "deposits_sent": sum(r.sent_deposits for r in robots),
        "deposits_unacked": sum(r.sent_deposits - r.acked for r in robots),
    }


def make_pki(tmp: Path) -> dict[str, Path]:
    ca = trustme.CA()
    cert = ca.issue_cert("127.0.0.1", "localhost")
    paths = {"ca": tmp / "ca.pem", "cert": tmp / "server.pem", "key": tmp / "server.key"}
    ca.cert_pem.write_to_path(str(paths["ca"]))
    cert.private_key_pem.write_to_path(str(paths["key"]))
    for i, pem in enumerate(cert.cert_chain_pems):
        pem.write_to_path(str(paths["cert"]), append=i > 0)
    return paths


def _cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


async def main(args: argparse.Namespace) -> dict[str, Any]:
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-mission-tls-") as d:
        tmp = Path(d)
        pki = make_pki(tmp)
        results = [await one_scheme(args, s, pki, tmp) for s in ("ws", "wss")]
    return {
        "robots": args.robots,
        "hz": args.hz,
        "duration_s": args.duration,
        "machine": f"{_cpu_model()}, {os.cpu_count()} cores",
        # Above the core count, other processes competed with the server and the load: the
        # figures then say little about TLS itself (rerun on a quiet machine).
        "loadavg_1min_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
        "python": platform.python_version(),
        "openssl": ssl.OPENSSL_VERSION,
        "websockets": websockets.__version__,
        "date": time.strftime("%Y-%m-%d"),
        "results": results,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=100, help="robots (default 100)")
    p.add_argument("--hz", type=float, default=10.0, help="steps per robot per second")
    p.add_argument("--duration", type=float, default=20.0, help="measured seconds")
    p.add_argument("--warmup", type=float, default=3.0, help="unmeasured seconds of load")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="results JSON")
    return p


if __name__ == "__main__":
    args = build_parser().parse_args()
    if args.robots < 1 or args.hz <= 0 or args.duration <= 0 or args.warmup < 0:
        raise SystemExit("--robots >= 1, --hz > 0, --duration > 0 and --warmup >= 0 are required")
    report = asyncio.run(main(args))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    for r in report["results"]:
        h, a, p = r["handshake_ms"], r["deposit_ack_ms"], r["patch_request_patch_ms"]
        print(
            f"{r['scheme']:>3}: handshake p50 {h['p50']} p99 {h['p99']} ms; deposit->ack p50 "
            f"{a['p50']} p99 {a['p99']} ms; patch_request->patch p50 {p['p50']} p99 {p['p99']} "
            f"ms; server {r['server_cpu_cores']} cores; {r['deposits_unacked']} unacked"
        )
