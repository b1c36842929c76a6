"""Mission store: idempotent durable deposits, crash survival, snapshots and recovery, replay."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

import stigmax
from stigmax.mission.store import Event, MissionStore, StoredDeposit, TelemetryRecord

CELL = 1.0  # the test field: 8 x 8 cells of 1 m over an 8 m arena


def add_deposit(field: np.ndarray, d: StoredDeposit) -> None:
    """The server's deposit rule, reduced: add the amount to the cell under (x, y), in place."""
    field[int(d.y // CELL), int(d.x // CELL)] += d.amount


def _count(path: Path, table: str) -> int:
    """Rows visible to a separate connection, i.e. committed rows."""
    conn = sqlite3.connect(path)
    try:
        return conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
    finally:
        conn.close()


def _telemetry(store: MissionStore, tick: int, robot: str = "r1", seq: int = 0) -> None:
    store.log_telemetry(
        robot, tick, seq=seq, t=tick * 0.1, x=1.0, y=2.0, heading=0.5, carrying=True, v=0.1,
        omega=0.0,
    )  # fmt: skip


@pytest.fixture
def db(tmp_path: Path) -> Path:
    return tmp_path / "mission.sqlite"


# ----------------------------------------------------------------------------- deposits


def test_duplicate_deposit_is_stored_once(db: Path) -> None:
    with MissionStore(db) as store:
        assert store.log_deposit("r1", 5, 10, 1.0, 2.0, 0.5) is True
        assert store.log_deposit("r1", 5, 11, 3.0, 3.0, 0.9) is False  # a resend: first wins
        assert store.log_deposit("r2", 5, 11, 3.0, 3.0, 0.9) is True  # another robot's seq 5
        deposits = store.deposits_after(0)
    assert [(d.robot_id, d.seq, d.tick, d.x, d.amount) for d in deposits] == [
        ("r1", 5, 10, 1.0, 0.5),
        ("r2", 5, 11, 3.0, 0.9),
    ]
    with MissionStore(db) as store:  # also across a reopen
        assert store.log_deposit("r1", 5, 12, 1.0, 2.0, 0.5) is False
        assert len(store.deposits_after(0)) == 2
        assert store.last_deposit_id == deposits[-1].id


def test_a_batch_larger_than_one_insert_is_stored_once_each(db: Path) -> None:
    """``log_batch`` inserts in chunks of 2000 rows: 4,500 deposits (with a resend inside the
    batch and one of a deposit logged before) are each stored once and flagged right."""
    n = 4500
    with MissionStore(db) as store:
        assert store.log_deposit("r1", 2999, 0, 1.0, 1.0, 0.5) is True
        rows = [("r1", seq, 1, 1.0 + seq % 7, 2.0, 0.001 * (seq % 9 + 1)) for seq in range(n)]
        rows.insert(3000, ("r1", 10, 1, 5.0, 5.0, 0.9))  # a resend of seq 10 in the same batch
        fresh = store.log_batch((), rows)
        assert len(fresh) == n + 1
        assert fresh.count(False) == 2  # seq 2999 (logged before) and the resend of seq 10
        assert fresh[2999] is False and fresh[3000] is False and fresh[10] is True
        stored = store.deposits_after(0)
        assert sorted(d.seq for d in stored) == list(range(n))  # once each
        assert next(d for d in stored if d.seq == 10).amount == pytest.approx(0.002)
        assert next(d for d in stored if d.seq == 2999).amount == 0.5  # the first copy wins
    assert _count(db, "deposits") == n


def test_deposit_is_committed_when_log_returns(db: Path) -> None:
    with MissionStore(db, telemetry_batch=1000, telemetry_interval_s=1e9) as store:
        _telemetry(store, 1)
        _telemetry(store, 2)
        assert _count(db, "telemetry") == 0  # batched: not yet committed
        store.log_deposit("r1", 0, 2, 1.0, 1.0, 0.1)
        assert _count(db, "deposits") == 1  # durable before the server acks
        assert _count(db, "telemetry") == 2  # the commit carried the pending batch along
        mode = store.conn.execute("PRAGMA journal_mode").fetchone()[0]
        sync = store.conn.execute("PRAGMA synchronous").fetchone()[0]
    assert (mode, sync) == ("wal", 2)  # 2 = FULL


def test_deposits_since_and_after(db: Path) -> None:
    with MissionStore(db) as store:
        for seq, tick in enumerate([3, 1, 4, 1, 5]):
            store.log_deposit("r1", seq, tick, 1.0, 1.0, 0.1)
        assert [d.seq for d in store.deposits_since(3)] == [0, 2, 4]  # log order, tick >= 3
        assert [d.seq for d in store.deposits_after(2)] == [2, 3, 4]
        with pytest.raises(ValueError, match="finite"):
            store.log_deposit("r1", 99, 1, float("nan"), 1.0, 0.1)


# ----------------------------------------------------------------------------- telemetry


def test_telemetry_batches_by_count_and_interval(db: Path) -> None:
    now = [0.0]
    with MissionStore(db, telemetry_batch=3, telemetry_interval_s=5.0, clock=lambda: now[0]) as s:
        _telemetry(s, 1)
        _telemetry(s, 2)
        assert _count(db, "telemetry") == 0
        _telemetry(s, 3)
        assert _count(db, "telemetry") == 3  # third row completes the batch
        _telemetry(s, 4)
        now[0] = 6.0
        _telemetry(s, 5)
        assert _count(db, "telemetry") == 5  # the batch is older than the interval
        _telemetry(s, 6)
        s.flush()
        assert _count(db, "telemetry") == 6
        _telemetry(s, 7)
    assert _count(db, "telemetry") == 7  # close commits the rest
    with MissionStore(db) as s:
        (rec,) = list(s.replay(7, 7, kinds=["telemetry"]))
    assert isinstance(rec, TelemetryRecord)
    assert (rec.robot_id, rec.tick, rec.t, rec.carrying) == ("r1", 7, pytest.approx(0.7), True)


# ----------------------------------------------------------------------------- crash

CHILD = """
import sys, types
# Load stigmax.mission without stigmax/__init__.py, which imports JAX (seconds of startup).
pkg = types.ModuleType("stigmax")
pkg.__path__ = [sys.argv[1]]
sys.modules["stigmax"] = pkg
import numpy as np
from stigmax.mission.store import MissionStore

# Telemetry is never committed on its own here, so only log_deposit's commit makes deposits
# durable: a store that acked before committing would lose the deposits after a snapshot.
store = MissionStore(sys.argv[2], telemetry_batch=10**6, telemetry_interval_s=1e9)
field = np.zeros((8, 8))
seq = 0
while True:
    x, y, amount = seq % 8 + 0.5, (seq // 8) % 8 + 0.5, (seq % 5 + 1) / 10
    store.log_telemetry("r1", seq, seq=seq, t=seq / 10, x=x, y=y, heading=0.0,
                        carrying=False, v=0.0, omega=0.0)
    store.log_deposit("r1", seq, seq, x, y, amount)
    field[int(y), int(x)] += amount
    if seq in (100, 200):
        store.save_snapshot(field, seq, store.last_deposit_id)
    print(seq, flush=True)  # the ack: only after log_deposit returned
    seq += 1
"""


def test_acknowledged_deposits_survive_sigkill(db: Path) -> None:
    package_dir = str(Path(stigmax.__file__).parent)
    proc = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(CHILD), package_dir, str(db)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    watchdog = threading.Timer(60.0, proc.kill)  # never hang the suite
    watchdog.start()
    acked: list[int] = []
    try:
        assert proc.stdout is not None
        while len(acked) < 300:
            line = proc.stdout.readline()
            if not line:
                pytest.fail(f"child stopped early: {proc.stderr.read() if proc.stderr else ''}")
            acked.append(int(line))
        os.kill(proc.pid, signal.SIGKILL)  # mid-stream: it is writing as fast as it can
        # Read the rest through the same file object: readline() may already hold more lines in
        # its buffer, which communicate() (reading the raw pipe) would silently skip.
        rest = proc.stdout.read()
        proc.wait()
    finally:
        watchdog.cancel()
    assert proc.returncode == -signal.SIGKILL
    # lines printed before the kill are acks too; a cut-off last line is not
    acked += [int(line) for line in rest.splitlines(keepends=True) if line.endswith("\n")]

    with MissionStore(db) as store:
        stored = store.deposits_after(0)
        seqs = [d.seq for d in stored]
        assert set(acked) <= set(seqs)  # nothing acknowledged is lost
        assert seqs == list(range(len(seqs)))  # no holes, no duplicates
        assert len(seqs) - 1 <= max(acked) + 1  # at most the one in flight beyond the acks
        # the child never evaporates, so the recovered field is exactly every logged deposit
        field, tick = store.recover(add_deposit, initial_field=np.zeros((8, 8)))
        expected = np.zeros((8, 8))
        for d in stored:
            add_deposit(expected, d)
        np.testing.assert_allclose(field, expected)
        assert tick == stored[-1].tick
        assert store.load_latest() is not None  # snapshots were taken before the kill
    assert not list(store.snapshot_dir.glob(".snapshot-*"))  # temp files cleaned on reopen


# ----------------------------------------------------------------------------- snapshots


def test_recover_is_snapshot_plus_later_deposits(db: Path) -> None:
    with MissionStore(db) as store:
        store.log_deposit("r1", 0, 1, 0.5, 0.5, 0.3)
        store.log_deposit("r1", 1, 2, 1.5, 0.5, 0.3)
        # evaporation made the field different from a plain sum of deposits: the snapshot wins
        snap = np.full((8, 8), 0.01)
        snap[0, 0] = 0.2
        store.save_snapshot(snap, 5, store.last_deposit_id)
        store.log_deposit("r2", 0, 6, 2.5, 3.5, 0.4)
        store.log_deposit("r2", 1, 7, 2.5, 3.5, 0.1)
        store.log_deposit("r2", 1, 7, 2.5, 3.5, 0.1)  # resend: not applied twice

    with MissionStore(db) as store:  # a restart
        loaded = store.load_latest()
        assert loaded is not None
        np.testing.assert_array_equal(loaded.field, snap)
        assert (loaded.tick, loaded.last_deposit_id) == (5, 2)
        field, tick = store.recover(add_deposit)
    expected = snap.copy()
    expected[3, 2] += 0.5
    np.testing.assert_allclose(field, expected)
    assert tick == 7


def test_recover_with_functional_callback_and_without_snapshot(db: Path) -> None:
    with MissionStore(db) as store:
        with pytest.raises(ValueError, match="initial_field"):
            store.recover(add_deposit)
        store.log_deposit("r1", 0, 3, 0.5, 0.5, 0.25)
        store.log_deposit("r1", 1, 4, 0.5, 0.5, 0.25)
        initial = np.zeros((8, 8))

        def functional(field: np.ndarray, d: StoredDeposit) -> np.ndarray:
            out = field.copy()
            add_deposit(out, d)
            return out

        field, tick = store.recover(functional, initial_field=initial)
    assert field[0, 0] == pytest.approx(0.5) and tick == 4
    assert not initial.any()  # the caller's array is not modified


def _save_three(store: MissionStore) -> list[Path]:
    paths = []
    for tick in (10, 20, 30):
        paths.append(store.save_snapshot(np.full((4, 4), float(tick)), tick, tick // 10))
    return paths


def test_only_the_newest_snapshots_are_kept(db: Path) -> None:
    with MissionStore(db) as store:
        paths = _save_three(store)
        assert sorted(store.snapshot_dir.iterdir()) == paths[1:]
        assert [e.detail["file"] for e in store.events(kind="snapshot")] == [p.name for p in paths]
        latest = store.load_latest()
    assert latest is not None and latest.tick == 30 and latest.last_deposit_id == 3


@pytest.mark.parametrize("damage", ["empty", "header", "half", "minus-one", "bitflip", "garbage"])
def test_damaged_latest_snapshot_falls_back_to_previous(db: Path, damage: str) -> None:
    with MissionStore(db) as store:
        paths = _save_three(store)
        latest = paths[-1]
        data = latest.read_bytes()
        if damage == "empty":
            data = b""
        elif damage == "header":
            data = data[:10]
        elif damage == "half":
            data = data[: len(data) // 2]
        elif damage == "minus-one":
            data = data[:-1]
        elif damage == "bitflip":  # inside the field's float data, zip structure intact
            pos = data.index(np.float64(30.0).tobytes())
            data = data[:pos] + bytes([data[pos] ^ 0x01]) + data[pos + 1 :]
        else:
            data = os.urandom(len(data))
        latest.write_bytes(data)
        with pytest.raises(ValueError):
            MissionStore.read_snapshot(latest)
        snap = store.load_latest()
        assert snap is not None
        assert (snap.tick, snap.last_deposit_id) == (20, 2)
        np.testing.assert_array_equal(snap.field, np.full((4, 4), 20.0))
        # the next save is numbered after the damaged one and becomes the latest
        store.save_snapshot(np.zeros((4, 4)), 40, 4)
        snap = store.load_latest()
        assert snap is not None and snap.tick == 40


def test_snapshot_with_inconsistent_contents_is_refused(db: Path) -> None:
    """A well-formed zip whose metadata does not match its checksum (here: the tick was
    rewritten) is refused by the SHA-256 even though every zip CRC is right."""
    with MissionStore(db) as store:
        paths = _save_three(store)
        with np.load(paths[-1]) as z:
            parts = {k: z[k] for k in z.files}
        parts["tick"] = np.int64(31)
        with paths[-1].open("wb") as f:
            np.savez(f, **parts)
        with pytest.raises(ValueError, match="checksum"):
            MissionStore.read_snapshot(paths[-1])
        snap = store.load_latest()
        assert snap is not None and snap.tick == 20


def test_no_good_snapshot_at_all(db: Path) -> None:
    with MissionStore(db) as store:
        assert store.load_latest() is None
        path = store.save_snapshot(np.ones((2, 2)), 1, 0)
        path.write_bytes(b"PK\x03\x04 not really")
        assert store.load_latest() is None
        with pytest.raises(TypeError):
            store.save_snapshot(np.array([["a"]]), 1, 0)


def test_interrupted_save_leaves_no_snapshot(db: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with MissionStore(db) as store:
        store.save_snapshot(np.ones((2, 2)), 1, 0)

        def crash(*args: object, **kwargs: object) -> None:
            raise OSError("disk full")

        monkeypatch.setattr(os, "replace", crash)
        with pytest.raises(OSError, match="disk full"):
            store.save_snapshot(np.zeros((2, 2)), 2, 0)
        monkeypatch.undo()
        assert [p.name for p in store.snapshot_dir.iterdir()] == ["snapshot-00000001.npz"]
        snap = store.load_latest()
        assert snap is not None and snap.tick == 1
    # a temp file left by a killed process is removed on open, never read as a snapshot
    leftover = store.snapshot_dir / ".snapshot-abc.tmp"
    leftover.write_bytes(b"half written")
    with MissionStore(db) as store:
        assert not leftover.exists()
        snap = store.load_latest()
        assert snap is not None and snap.tick == 1


# ----------------------------------------------------------------------------- events & replay


def test_events_round_trip_and_filters(db: Path) -> None:
    with MissionStore(db) as store:
        store.log_event(1, "connect", "r1", {"addr": "10.0.0.5"})
        store.log_event(2, "control", None, {"action": "start"})
        store.log_event(3, "error", "r1", {"code": "out_of_range", "field": "x"})
        store.log_event(4, "disconnect", "r1")
        with pytest.raises(ValueError):
            store.log_event(5, "error", "r1", {"value": float("nan")})  # not JSON
        assert [e.kind for e in store.events(robot_id="r1")] == ["connect", "error", "disconnect"]
        assert store.events(kind="control")[0].detail == {"action": "start"}
        assert [e.tick for e in store.events(since_tick=3)] == [3, 4]
        assert store.events(kind="disconnect")[0].detail == {}


def test_replay_is_in_tick_order(db: Path) -> None:
    wall = [1000.0]

    def wall_clock() -> float:
        wall[0] += 1.0
        return wall[0]

    with MissionStore(db, wall_clock=wall_clock, telemetry_batch=1000) as store:
        store.log_event(5, "control", None, {"action": "start"})
        _telemetry(store, 3, seq=1)
        store.log_deposit("r1", 1, 4, 1.0, 1.0, 0.5)
        store.log_event(1, "connect", "r1")
        _telemetry(store, 4, seq=2)
        store.log_event(4, "error", "r1", {"code": "bad_json"})
        _telemetry(store, 2, seq=3)  # still uncommitted: replay flushes first
        records = list(store.replay())
        assert [r.tick for r in records] == [1, 2, 3, 4, 4, 4, 5]
        # within tick 4: the order of logging
        assert [type(r) for r in records[3:6]] == [StoredDeposit, TelemetryRecord, Event]
        assert [r.tick for r in store.replay(2, 4)] == [2, 3, 4, 4, 4]
        only = list(store.replay(kinds=("event",)))
        assert [(r.tick, r.kind) for r in only] == [(1, "connect"), (4, "error"), (5, "control")]
        with pytest.raises(ValueError, match="unknown kinds"):
            store.replay(kinds=("video",))
        # a half-consumed replay does not block writing
        it = store.replay()
        next(it)
        store.log_deposit("r1", 2, 6, 1.0, 1.0, 0.5)
        it.close()
    with MissionStore(db) as store:  # and a mission replays the same after a restart
        assert [r.tick for r in store.replay()] == [1, 2, 3, 4, 4, 4, 5, 6]


def test_close_is_idempotent_and_final(db: Path) -> None:
    store = MissionStore(db)
    store.close()
    store.close()
    with pytest.raises(RuntimeError, match="closed"):
        store.log_deposit("r1", 0, 0, 1.0, 1.0, 0.1)


def test_refuses_unknown_schema_and_bad_arguments(db: Path) -> None:
    conn = sqlite3.connect(db)
    conn.execute("PRAGMA user_version=99")
    conn.close()
    with pytest.raises(RuntimeError, match="schema version 99"):
        MissionStore(db)
    with pytest.raises(ValueError, match="keep_snapshots"):
        MissionStore(db.with_name("other.sqlite"), keep_snapshots=1)
