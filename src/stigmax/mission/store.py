"""Durable store of a mission: the deposit log, telemetry, events and field snapshots.

SQLite (WAL, ``synchronous=FULL``: nothing acknowledged is lost) plus atomic, checksummed
``.npz`` snapshots, and recovery as the latest good snapshot plus the deposits logged after it.
What may be lost by design, the files and how the server uses the store: "The store" in
docs/mission.md.
"""

from __future__ import annotations

import hashlib
import heapq
import json
import logging
import math
import os
import re
import sqlite3
import tempfile
import threading
import time
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from stigmax._closing import Closing

__all__ = [
    "Event",
    "MissionStore",
    "Snapshot",
    "StoredDeposit",
    "TelemetryRecord",
]

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
_SNAPSHOT_FORMAT = 1
_SNAPSHOT_NAME = re.compile(r"snapshot-(\d{8,})\.npz")
_TMP_PREFIX = ".snapshot-"
_TMP_SUFFIX = ".tmp"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS deposits (
    id        INTEGER PRIMARY KEY AUTOINCREMENT,  -- never reused: recovery relies on id order
    robot_id  TEXT    NOT NULL,
    seq       INTEGER NOT NULL,
    tick      INTEGER NOT NULL,                   -- field tick the deposit is applied at
    x         REAL    NOT NULL,                   -- m, arena frame
    y         REAL    NOT NULL,
    amount    REAL    NOT NULL,
    wall_time REAL    NOT NULL,                   -- server time.time() when logged
    UNIQUE (robot_id, seq)
);
CREATE INDEX IF NOT EXISTS deposits_tick ON deposits (tick);
CREATE TABLE IF NOT EXISTS telemetry (
    id        INTEGER PRIMARY KEY,
    robot_id  TEXT    NOT NULL,
    seq       INTEGER NOT NULL,
    tick      INTEGER NOT NULL,                   -- field tick when received
    t         REAL    NOT NULL,                   -- robot clock, s
    x         REAL    NOT NULL,
    y         REAL    NOT NULL,
    heading   REAL    NOT NULL,                   -- rad
    carrying  INTEGER NOT NULL,                   -- 0/1
    v         REAL    NOT NULL,                   -- m/s
    omega     REAL    NOT NULL,                   -- rad/s
    wall_time REAL    NOT NULL
);
CREATE INDEX IF NOT EXISTS telemetry_tick ON telemetry (tick);
CREATE TABLE IF NOT EXISTS events (
    id        INTEGER PRIMARY KEY,
    tick      INTEGER NOT NULL,
    kind      TEXT    NOT NULL,                   -- connect, disconnect, error, control, ...
    robot_id  TEXT,                               -- NULL for server or operator events
    detail    TEXT    NOT NULL,                   -- JSON object
    wall_time REAL    NOT NULL
);
CREATE INDEX IF NOT EXISTS events_tick ON events (tick);
"""


class StoredDeposit(NamedTuple):
    """One row of the deposit log."""

    id: int
    robot_id: str
    seq: int
    tick: int
    x: float
    y: float
    amount: float
    wall_time: float


class TelemetryRecord(NamedTuple):
    """One telemetry sample as logged."""

    id: int
    robot_id: str
    seq: int
    tick: int
    t: float
    x: float
    y: float
    heading: float
    carrying: bool
    v: float
    omega: float
    wall_time: float


class Event(NamedTuple):
    """Something that happened: a connect, a disconnect, an error, a control, a snapshot."""

    id: int
    tick: int
    kind: str
    robot_id: str | None
    detail: dict[str, Any]
    wall_time: float


class Snapshot(NamedTuple):
    """A saved field: ``(field, tick, last_deposit_id)``."""

    field: np.ndarray
    tick: int
    last_deposit_id: int


Record = StoredDeposit | TelemetryRecord | Event
_KINDS = ("event", "telemetry", "deposit")


def _deposit(row: tuple[Any, ...]) -> StoredDeposit:
    return StoredDeposit(*row)


def _telemetry(row: tuple[Any, ...]) -> TelemetryRecord:
    r = list(row)
    r[8] = bool(r[8])
    return TelemetryRecord(*r)


def _event(row: tuple[Any, ...]) -> Event:
    id_, tick, kind, robot_id, detail, wall_time = row
    return Event(id_, tick, kind, robot_id, json.loads(detail), wall_time)


_DEPOSIT_COLS = "id, robot_id, seq, tick, x, y, amount, wall_time"
_TELEMETRY_COLS = "id, robot_id, seq, tick, t, x, y, heading, carrying, v, omega, wall_time"
_TELEMETRY_INSERT_COLS = "robot_id, seq, tick, t, x, y, heading, carrying, v, omega, wall_time"
_EVENT_COLS = "id, tick, kind, robot_id, detail, wall_time"


TelemetryRow = tuple[str, int, int, float, float, float, float, bool, float, float]
"""``(robot_id, seq, tick, t, x, y, heading, carrying, v, omega)``."""
DepositRow = tuple[str, int, int, float, float, float]
"""``(robot_id, seq, tick, x, y, amount)``."""
EventRow = tuple[int, str, str | None, str]
"""``(tick, kind, robot_id, detail)``, detail already JSON text (see :meth:`event_json`)."""


def _chunks(rows: list[Any], n: int) -> list[list[Any]]:
    return [rows[i : i + n] for i in range(0, len(rows), n)]


def _require_finite(**values: float) -> None:
    for name, value in values.items():
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")


def _fsync_dir(directory: Path) -> None:
    """Makes a rename or unlink in ``directory`` durable (POSIX: the entry lives in the dir)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _checksum(field: np.ndarray, tick: int, last_deposit_id: int) -> np.ndarray:
    h = hashlib.sha256()
    h.update(f"{field.dtype.str}|{field.shape}|{tick}|{last_deposit_id}|".encode())
    h.update(np.ascontiguousarray(field).tobytes())
    return np.frombuffer(h.digest(), dtype=np.uint8)


class MissionStore(Closing):
    """SQLite log of a mission plus atomic field snapshots; see "The store" in docs/mission.md.

    ``path`` is the database file; snapshots go to ``snapshot_dir`` (default
    ``<path without suffix>.snapshots``). ``clock`` (monotonic, for telemetry batching) and
    ``wall_clock`` (the ``wall_time`` column) are injectable for tests.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        snapshot_dir: str | os.PathLike[str] | None = None,
        keep_snapshots: int = 2,
        telemetry_batch: int = 100,
        telemetry_interval_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        if keep_snapshots < 2:
            raise ValueError(f"keep_snapshots must be >= 2 (a fallback), got {keep_snapshots}")
        if telemetry_batch < 1:
            raise ValueError(f"telemetry_batch must be >= 1, got {telemetry_batch}")
        self.path = Path(path)
        self.snapshot_dir = (
            Path(snapshot_dir)
            if snapshot_dir is not None
            else self.path.with_name(self.path.stem + ".snapshots")
        )
        self.keep_snapshots = keep_snapshots
        self.telemetry_batch = telemetry_batch
        self.telemetry_interval_s = telemetry_interval_s
        self._clock = clock
        self._wall_clock = wall_clock
        self._lock = threading.RLock()
        self._pending_telemetry = 0
        self._batch_started = 0.0

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.snapshot_dir.mkdir(parents=True, exist_ok=True)
        self._remove_temp_files()
        # isolation_level=None: no implicit transactions, so every commit point is explicit here.
        conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        try:
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            if version not in (0, SCHEMA_VERSION):  # before touching a foreign database
                raise RuntimeError(
                    f"{self.path}: schema version {version}, this code reads {SCHEMA_VERSION}"
                )
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise RuntimeError(f"{self.path}: SQLite refused WAL mode (got {mode!r})")
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA busy_timeout=5000")
            conn.executescript(_SCHEMA)
            conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        except BaseException:
            conn.close()
            raise
        self._conn: sqlite3.Connection | None = conn

    # ------------------------------------------------------------------ connection plumbing

    @property
    def conn(self) -> sqlite3.Connection:
        """The open connection; raises once the store is closed."""
        if self._conn is None:
            raise RuntimeError(f"mission store {self.path} is closed")
        return self._conn

    def _commit(self) -> None:
        """Commits the open transaction (pending telemetry and whatever joined it)."""
        conn = self.conn
        if conn.in_transaction:
            try:
                conn.execute("COMMIT")
            except BaseException:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                raise
        self._pending_telemetry = 0

    def flush(self) -> None:
        """Commits pending telemetry now (the server may call it at every tick)."""
        with self._lock:
            self._commit()

    def close(self) -> None:
        """Commits pending telemetry and closes the database; a second call does nothing."""
        with self._lock:
            if self._conn is None:
                return
            try:
                self._commit()
            finally:
                self._conn.close()
                self._conn = None

    # ------------------------------------------------------------------ writing

    def log_deposit(
        self, robot_id: str, seq: int, tick: int, x: float, y: float, amount: float
    ) -> bool:
        """Logs one deposit durably; False if ``(robot_id, seq)`` was logged before (a resend).

        When this returns, the row is committed with ``synchronous=FULL``: the server may ack.
        A resend keeps the first copy, whatever the new values. (:meth:`log_batch` for many.)
        """
        return self.log_batch((), [(robot_id, seq, tick, x, y, amount)])[0]

    def log_batch(
        self,
        telemetry: Sequence[TelemetryRow] = (),
        deposits: Sequence[DepositRow] = (),
        events: Sequence[EventRow] = (),
    ) -> list[bool]:
        """Logs telemetry and deposits in one transaction (a group commit); per deposit, whether
        it was new (False: ``(robot_id, seq)`` was logged before, or earlier in this batch).

        With deposits, the transaction is committed (one fsync for the whole batch) before this
        returns, so every deposit in it may be acked. Telemetry alone joins the open batch and is
        committed by the telemetry batching rule, as :meth:`log_telemetry`. One multi-row INSERT
        per table: few sqlite3 calls, so the writing thread seldom waits for the GIL.

        Args:
            telemetry: ``(robot_id, seq, tick, t, x, y, heading, carrying, v, omega)`` rows.
            deposits: ``(robot_id, seq, tick, x, y, amount)`` rows.
            events: ``(tick, kind, robot_id, detail_json)`` rows, committed before this
                returns, like deposits (many connects then cost one fsync, not one each).
        """
        for r in deposits:
            _require_finite(x=r[3], y=r[4], amount=r[5])
        now = self._wall_clock()
        seen: set[tuple[str, int]] = set()
        fresh: list[tuple[Any, ...]] = []
        first: list[bool] = []
        for r in deposits:  # a resend inside the batch is a duplicate of the first copy
            key = (r[0], int(r[1]))
            first.append(key not in seen)
            if key not in seen:
                seen.add(key)
                fresh.append((r[0], int(r[1]), int(r[2]), float(r[3]), float(r[4]), float(r[5])))
        with self._lock:
            conn = self.conn
            if not conn.in_transaction:
                conn.execute("BEGIN")
                self._batch_started = self._clock()
            try:
                for chunk in _chunks(list(telemetry), 1000):
                    conn.execute(
                        f"INSERT INTO telemetry ({_TELEMETRY_INSERT_COLS}) VALUES "
                        + ",".join(["(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"] * len(chunk)),
                        [v for r in chunk for v in (*r[:7], int(bool(r[7])), r[8], r[9], now)],
                    )
                inserted: set[tuple[str, int]] = set()
                for chunk in _chunks(fresh, 2000):
                    cur = conn.execute(
                        "INSERT OR IGNORE INTO deposits (robot_id, seq, tick, x, y, amount, "
                        "wall_time) VALUES "
                        + ",".join(["(?, ?, ?, ?, ?, ?, ?)"] * len(chunk))
                        + " RETURNING robot_id, seq",
                        [v for r in chunk for v in (*r, now)],
                    )
                    inserted.update((rid, int(q)) for rid, q in cur.fetchall())
                if events:
                    conn.executemany(
                        "INSERT INTO events (tick, kind, robot_id, detail, wall_time) "
                        "VALUES (?, ?, ?, ?, ?)",
                        [(int(t), k, rid, d, now) for t, k, rid, d in events],
                    )
            except BaseException:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                self._pending_telemetry = 0
                raise
            self._pending_telemetry += len(telemetry)
            if (
                deposits
                or events
                or self._pending_telemetry >= self.telemetry_batch
                or self._clock() - self._batch_started >= self.telemetry_interval_s
            ):
                self._commit()
        return [ok and (r[0], int(r[1])) in inserted for ok, r in zip(first, deposits, strict=True)]

    @property
    def last_deposit_id(self) -> int:
        """Id of the newest logged deposit (0 if none): what a snapshot taken now includes."""
        with self._lock:
            row = self.conn.execute("SELECT MAX(id) FROM deposits").fetchone()
        return int(row[0] or 0)

    def log_telemetry(
        self,
        robot_id: str,
        tick: int,
        *,
        seq: int,
        t: float,
        x: float,
        y: float,
        heading: float,
        carrying: bool,
        v: float,
        omega: float,
    ) -> None:
        """Logs a telemetry sample; committed in batches (a crash may lose the last batch)."""
        self.log_batch([(robot_id, seq, tick, t, x, y, heading, carrying, v, omega)])

    def log_event(
        self,
        tick: int,
        kind: str,
        robot_id: str | None = None,
        detail: Mapping[str, Any] | None = None,
    ) -> None:
        """Logs an event durably (it also commits pending telemetry); detail must be JSON."""
        text = self.event_json(detail)
        with self._lock:
            self.conn.execute(
                "INSERT INTO events (tick, kind, robot_id, detail, wall_time) "
                "VALUES (?, ?, ?, ?, ?)",
                (tick, kind, robot_id, text, self._wall_clock()),
            )
            self._commit()

    @staticmethod
    def event_json(detail: Mapping[str, Any] | None) -> str:
        """An event's detail as the JSON text stored (ValueError/TypeError if it is not JSON)."""
        return json.dumps(dict(detail or {}), allow_nan=False, sort_keys=True)

    # ------------------------------------------------------------------ reading

    def deposits_since(self, tick: int) -> list[StoredDeposit]:
        """Deposits applied at ``tick`` or later, in log (id) order."""
        with self._lock:
            rows = self.conn.execute(
                f"SELECT {_DEPOSIT_COLS} FROM deposits WHERE tick >= ? ORDER BY id", (tick,)
            ).fetchall()
        return [_deposit(r) for r in rows]

    def deposits_after(self, deposit_id: int) -> list[StoredDeposit]:
        """Deposits with ``id > deposit_id``, in log order: those a snapshot does not hold."""
        with self._lock:
            rows = self.conn.execute(
                f"SELECT {_DEPOSIT_COLS} FROM deposits WHERE id > ? ORDER BY id", (deposit_id,)
            ).fetchall()
        return [_deposit(r) for r in rows]

    def events(
        self,
        *,
        kind: str | None = None,
        robot_id: str | None = None,
        since_tick: int | None = None,
    ) -> list[Event]:
        """Logged events, filtered, in (tick, logging) order."""
        where, args = [], []
        for column, value in (("kind", kind), ("robot_id", robot_id)):
            if value is not None:
                where.append(f"{column} = ?")
                args.append(value)
        if since_tick is not None:
            where.append("tick >= ?")
            args.append(since_tick)
        clause = f" WHERE {' AND '.join(where)}" if where else ""
        with self._lock:
            rows = self.conn.execute(
                f"SELECT {_EVENT_COLS} FROM events{clause} ORDER BY tick, wall_time, id", args
            ).fetchall()
        return [_event(r) for r in rows]

    def replay(
        self,
        start_tick: int = 0,
        end_tick: int | None = None,
        *,
        kinds: Collection[str] = _KINDS,
    ) -> Iterator[Record]:
        """Everything logged with ``start_tick <= tick <= end_tick``, merged in tick order.

        Within a tick, records come in logging (wall-clock) order. ``kinds`` picks among
        ``"event"``, ``"telemetry"`` and ``"deposit"``. Pending telemetry is committed first;
        the rows are streamed from a separate read-only connection (WAL readers do not block
        the writer), so a long replay neither holds the lock nor loads the mission in memory.
        """
        bad = set(kinds) - set(_KINDS)
        if bad:
            raise ValueError(f"unknown kinds {sorted(bad)}; allowed: {list(_KINDS)}")
        self.flush()
        hi = end_tick if end_tick is not None else 2**63 - 1
        return self._replay(start_tick, hi, tuple(kinds))

    def _replay(self, lo: int, hi: int, kinds: tuple[str, ...]) -> Iterator[Record]:
        reader = sqlite3.connect(
            f"{self.path.resolve().as_uri()}?mode=ro", uri=True, check_same_thread=False
        )
        try:
            sources = {
                "event": ("events", _EVENT_COLS, _event),
                "telemetry": ("telemetry", _TELEMETRY_COLS, _telemetry),
                "deposit": ("deposits", _DEPOSIT_COLS, _deposit),
            }
            streams = []
            for kind in kinds:
                table, cols, make = sources[kind]
                cur = reader.execute(
                    f"SELECT {cols} FROM {table} WHERE tick BETWEEN ? AND ? "
                    "ORDER BY tick, wall_time, id",
                    (lo, hi),
                )
                streams.append(map(make, cur))
            yield from heapq.merge(*streams, key=lambda r: (r.tick, r.wall_time))
        finally:
            reader.close()

    # ------------------------------------------------------------------ snapshots

    def _snapshot_files(self) -> list[tuple[int, Path]]:
        """(number, path) of every snapshot-named file, oldest first, good or not."""
        found = []
        for p in self.snapshot_dir.iterdir():
            m = _SNAPSHOT_NAME.fullmatch(p.name)
            if m:
                found.append((int(m.group(1)), p))
        return sorted(found)

    def _remove_temp_files(self) -> None:
        """Leftovers of a save interrupted by a crash: never renamed, so never a snapshot."""
        for p in self.snapshot_dir.glob(f"{_TMP_PREFIX}*{_TMP_SUFFIX}"):
            p.unlink(missing_ok=True)

    def save_snapshot(self, field: np.ndarray, tick: int, last_deposit_id: int) -> Path:
        """Writes the field atomically and keeps only the newest ``keep_snapshots`` files.

        ``last_deposit_id``: the id of the last deposit already applied to ``field``; recovery
        re-applies only later ones. Returns the snapshot's path.
        """
        arr = np.asarray(field)
        if arr.dtype.kind not in "biuf":
            raise TypeError(f"field must be a numeric array, got dtype {arr.dtype}")
        tick, last_deposit_id = int(tick), int(last_deposit_id)
        with self._lock:
            files = self._snapshot_files()
            number = files[-1][0] + 1 if files else 1
            final = self.snapshot_dir / f"snapshot-{number:08d}.npz"
            fd, tmp_name = tempfile.mkstemp(
                prefix=_TMP_PREFIX, suffix=_TMP_SUFFIX, dir=self.snapshot_dir
            )
            tmp = Path(tmp_name)
            try:
                with os.fdopen(fd, "wb") as f:
                    np.savez(
                        f,
                        field=arr,
                        tick=np.int64(tick),
                        last_deposit_id=np.int64(last_deposit_id),
                        format=np.int64(_SNAPSHOT_FORMAT),
                        checksum=_checksum(arr, tick, last_deposit_id),
                    )
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, final)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
            _fsync_dir(self.snapshot_dir)
            for _, old in self._snapshot_files()[: -self.keep_snapshots]:
                old.unlink(missing_ok=True)
            _fsync_dir(self.snapshot_dir)
            self.log_event(
                tick, "snapshot", detail={"file": final.name, "last_deposit_id": last_deposit_id}
            )
        return final

    @staticmethod
    def read_snapshot(path: Path) -> Snapshot:
        """Reads and verifies one snapshot file; raises ValueError if it is unusable."""
        try:
            with np.load(path, allow_pickle=False) as z:
                field = np.array(z["field"])
                tick = int(z["tick"])
                last_id = int(z["last_deposit_id"])
                fmt = int(z["format"])
                checksum = np.array(z["checksum"])
        except Exception as e:  # a damaged zip fails in many ways (BadZipFile, EOFError, ...)
            raise ValueError(f"{path}: unreadable snapshot ({type(e).__name__}: {e})") from e
        if fmt != _SNAPSHOT_FORMAT:
            raise ValueError(f"{path}: snapshot format {fmt}, this code reads {_SNAPSHOT_FORMAT}")
        if not np.array_equal(checksum, _checksum(field, tick, last_id)):
            raise ValueError(f"{path}: snapshot checksum mismatch")
        return Snapshot(field, tick, last_id)

    def load_latest(self) -> Snapshot | None:
        """The newest snapshot that reads back intact, or None; damaged ones are skipped."""
        for _, path in reversed(self._snapshot_files()):
            try:
                return self.read_snapshot(path)
            except ValueError as e:
                log.warning("skipping damaged snapshot: %s", e)
        return None

    def recover(
        self,
        apply_deposit: Callable[[np.ndarray, StoredDeposit], np.ndarray | None],
        initial_field: np.ndarray | None = None,
    ) -> tuple[np.ndarray, int]:
        """The field after a restart: latest good snapshot + every later deposit, in order.

        ``apply_deposit(field, deposit)`` adds one deposit; it returns the new field or None
        when it changed ``field`` in place. Without any good snapshot, the replay starts from
        ``initial_field`` (a copy; required then) at tick 0 with every logged deposit. Returns
        ``(field, tick)``, tick being the newest of the snapshot's and the deposits' ticks.
        """
        snap = self.load_latest()
        if snap is None:
            if initial_field is None:
                raise ValueError("no usable snapshot: pass initial_field to replay the whole log")
            field, tick, last_id = np.array(initial_field, copy=True), 0, 0
        else:
            field, tick, last_id = snap
        for deposit in self.deposits_after(last_id):
            out = apply_deposit(field, deposit)
            if out is not None:
                field = out
            tick = max(tick, deposit.tick)
        return field, tick
