"""Logging for the training runner (``stigmax train``): metrics file, TensorBoard, progress, NaN guard.

A run directory holds everything a run logged, in forms that survive a crash and a resume:

* ``metrics.jsonl`` (:class:`MetricsLog`): one JSON object per update, synced line by line, so a
  crash loses at most the line being written, and any tool (``jq``, pandas) can read it without
  this package. On resume the runner cuts it back to the checkpoint's update with
  :meth:`MetricsLog.truncate_after`, so the file never holds two different histories.
* ``tb/`` (:class:`TensorBoardLog`): the same scalars as TensorBoard event files, for curves.
* :class:`Progress`: a live bar on a terminal; a sparse plain line on stderr otherwise, so CI logs
  show that training moves without being flooded with carriage returns.
* :func:`check_finite`: stops training on the first NaN or inf, naming where it is, before a
  poisoned state can be written as a checkpoint.

Heavy imports (JAX, tensorboardX, rich) happen inside the functions that need them, so reading a
metrics file does not start JAX.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from stigmax._closing import Closing
from stigmax.fileio import atomic_write_text

METRICS_FILE = "metrics.jsonl"
"""Name of the metrics file inside a run directory."""

TB_DIR = "tb"
"""Name of the TensorBoard event folder inside a run directory."""

NONFINITE_KEY = "nonfinite"
"""Field of a metrics record that lists the keys whose values were NaN or inf (stored as null)."""

DEFAULT_HINT = (
    "training stopped before writing a checkpoint. Lower the learning rate or check the rewards."
)
"""What :func:`check_finite` tells the user after naming the bad value."""


# --------------------------------------------------------------------------------------------
# Value conversion shared by the metrics file and TensorBoard
# --------------------------------------------------------------------------------------------


def _to_python(value: Any, key: str, nonfinite: list[str]) -> Any:
    """Turns numpy/JAX scalars and arrays into JSON-ready Python values.

    Training code hands over whatever it has (``jnp.float32`` from a jitted step, ``np.int64``
    counters, 0-d arrays); ``json`` accepts none of them. Non-finite floats become ``None`` and
    their key is appended to ``nonfinite``, because strict JSON has no NaN and a reader must still
    be able to tell "was NaN" from "was not logged".
    """
    if value is None or isinstance(value, (str, bool)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        if math.isfinite(value):
            return float(value)
        nonfinite.append(key)
        return None
    if isinstance(value, Mapping):
        return {
            str(k): _to_python(v, f"{key}/{k}" if key else str(k), nonfinite)
            for k, v in value.items()
        }
    if isinstance(value, (list, tuple)):
        return [_to_python(v, f"{key}/{i}", nonfinite) for i, v in enumerate(value)]
    if hasattr(value, "__array__"):
        import numpy as np

        arr = np.asarray(value)
        if arr.dtype.kind == "c":
            arr = None  # a cast to float64 would silently drop the imaginary part
        elif arr.dtype.kind not in "biuf":
            try:  # ml_dtypes such as bfloat16 are not a numpy kind json knows; go through float64
                arr = arr.astype(np.float64)
            except (TypeError, ValueError):
                arr = None
        if arr is not None:
            return _to_python(arr.item() if arr.ndim == 0 else arr.tolist(), key, nonfinite)
    raise TypeError(
        f"metrics value {key!r} has type {type(value).__name__}, which JSON cannot hold"
    )


def _as_number(value: Any) -> float | None:
    """The value as a finite Python float, or ``None`` when it is not a finite real scalar."""
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, (int, float)):
        x = float(value)
    elif hasattr(value, "__array__"):
        import numpy as np

        try:
            arr = np.asarray(value)
        except Exception:
            return None
        if arr.ndim != 0 or not (arr.dtype.kind in "biuf" or arr.dtype.kind == "V"):
            return None
        try:
            x = float(arr)
        except (TypeError, ValueError):
            return None
    else:
        return None
    return x if math.isfinite(x) else None


# --------------------------------------------------------------------------------------------
# metrics.jsonl
# --------------------------------------------------------------------------------------------


def _parse_lines(text: str, path: Path) -> tuple[list[tuple[str, dict[str, Any]]], bool]:
    """Splits a metrics file into ``(line, record)`` pairs and says whether a partial tail was cut.

    A final segment without its newline is what a crash mid-write leaves; it is kept only if it
    still parses as a JSON object (the crash hit between the object and its newline). A bad line
    anywhere else means the file was damaged some other way, which should not pass silently.
    """
    lines = text.split("\n")
    tail = lines.pop()  # text after the last newline; "" when the file ends cleanly
    out: list[tuple[str, dict[str, Any]]] = []
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}:{lineno}: not a JSON record ({err})") from err
        if not isinstance(record, dict):
            raise ValueError(
                f"{path}:{lineno}: expected a JSON object, got {type(record).__name__}"
            )
        out.append((line, record))
    partial = False
    if tail.strip():
        try:
            record = json.loads(tail)
        except json.JSONDecodeError:
            record = None
        if isinstance(record, dict):
            out.append((tail, record))
        else:
            partial = True
    return out, partial


class MetricsLog(Closing):
    """Appends one JSON object per line to a run's ``metrics.jsonl``.

    Each line is flushed and ``fsync``-ed as it is written: training runs for hours and the last
    minutes before a crash are the ones worth reading. Opening a file whose last line was cut off
    by a crash first removes that fragment, so new records never glue onto it.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._repair_tail()
        self._file: IO[str] | None = self._open()

    @classmethod
    def for_run(cls, run_dir: str | os.PathLike[str]) -> MetricsLog:
        """The metrics log of a run directory (``<run_dir>/metrics.jsonl``)."""
        return cls(Path(run_dir) / METRICS_FILE)

    def _open(self) -> IO[str]:
        return open(self.path, "a", encoding="utf-8")

    def _repair_tail(self) -> None:
        """Makes the file end in a newline: drops a partial last line, or ends a complete one."""
        if not self.path.exists() or self.path.stat().st_size == 0:
            return
        with open(self.path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            if f.read(1) == b"\n":
                return
            f.seek(0)
            data = f.read()
        cut = data.rfind(b"\n") + 1
        try:
            complete = isinstance(json.loads(data[cut:]), dict)
        except (json.JSONDecodeError, UnicodeDecodeError):
            complete = False
        with open(self.path, "r+b") as f:
            if complete:
                f.seek(0, os.SEEK_END)
                f.write(b"\n")
            else:
                f.truncate(cut)
            f.flush()
            os.fsync(f.fileno())

    def write(self, record: Mapping[str, Any]) -> None:
        """Appends ``record`` as one line and syncs it to disk.

        numpy/JAX scalars and 0-d arrays become Python numbers (larger arrays become lists);
        NaN/inf become ``null`` and their keys (``a/b`` for nested dicts) are listed under
        ``"nonfinite"``, so the line stays strict JSON without hiding that something went wrong.
        """
        if self._file is None:
            raise ValueError(f"{self.path}: metrics log is closed")
        if NONFINITE_KEY in record:
            raise ValueError(f"{NONFINITE_KEY!r} is reserved for the keys of non-finite values")
        nonfinite: list[str] = []
        out = {str(k): _to_python(v, str(k), nonfinite) for k, v in record.items()}
        if nonfinite:
            out[NONFINITE_KEY] = nonfinite
        line = json.dumps(out, allow_nan=False) + "\n"
        self._file.write(line)
        self._file.flush()
        os.fsync(self._file.fileno())

    def truncate_after(self, step: int, key: str = "update") -> int:
        """Keeps only records with ``record[key] <= step``; returns how many records were dropped.

        Used on resume: the checkpoint is at ``step``, so anything logged after it belongs to a
        history that is about to be recomputed. The file is rewritten atomically (temp file +
        ``os.replace``), so a crash during the rewrite leaves the old file, never half of one.
        Records without ``key`` (or with a non-numeric one, such as a header) are kept. A partial
        trailing line is dropped and counted as one dropped record.
        """
        if not self.path.exists():
            return 0
        if self._file is not None:
            self._file.close()
            self._file = None
        try:
            text = self.path.read_text(encoding="utf-8")
            pairs, partial = _parse_lines(text, self.path)
            kept = [line for line, rec in pairs if not (_is_real(rec.get(key)) and rec[key] > step)]
            dropped = len(pairs) - len(kept) + int(partial)
            if dropped or (not text.endswith("\n") and text):
                atomic_write_text(self.path, "".join(line + "\n" for line in kept))
            return dropped
        finally:
            self._file = self._open()

    @staticmethod
    def read(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
        """All complete records of a metrics file, skipping a trailing partial line.

        ``path`` may be the file or its run directory. Safe to call while a run is still writing:
        the line being written is the only one that can be partial.
        """
        p = Path(path)
        if p.is_dir():
            p = p / METRICS_FILE
        pairs, _ = _parse_lines(p.read_text(encoding="utf-8"), p)
        return [rec for _, rec in pairs]

    def close(self) -> None:
        """Closes the file; further writes raise."""
        if self._file is not None:
            self._file.close()
            self._file = None


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


# --------------------------------------------------------------------------------------------
# TensorBoard
# --------------------------------------------------------------------------------------------


class TensorBoardLog(Closing):
    """A thin wrapper over ``tensorboardX.SummaryWriter`` that takes whole metric dicts.

    The metrics file is the record of truth; TensorBoard is for looking at curves. So values that
    TensorBoard cannot plot (NaN, inf, strings, arrays) are skipped rather than raised on: a bad
    value is already flagged in ``metrics.jsonl`` and stopped by :func:`check_finite`.
    """

    def __init__(self, logdir: str | os.PathLike[str], flush_secs: int = 30) -> None:
        from tensorboardX import SummaryWriter

        self.logdir = Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        self._writer: Any = SummaryWriter(logdir=str(self.logdir), flush_secs=flush_secs)
        self._closed = False

    @classmethod
    def for_run(cls, run_dir: str | os.PathLike[str], flush_secs: int = 30) -> TensorBoardLog:
        """The TensorBoard log of a run directory (event files under ``<run_dir>/tb/``)."""
        return cls(Path(run_dir) / TB_DIR, flush_secs=flush_secs)

    def scalars(self, step: int, values: Mapping[str, Any], prefix: str = "") -> int:
        """Writes each finite numeric value as scalar ``prefix/name`` at ``step``.

        Returns how many were written, so a caller can notice when everything was skipped.
        """
        base = prefix.rstrip("/")
        written = 0
        for name, value in values.items():
            x = _as_number(value)
            if x is None:
                continue
            tag = f"{base}/{name}" if base else str(name)
            self._writer.add_scalar(tag, x, global_step=int(step))
            written += 1
        return written

    def flush(self) -> None:
        """Pushes buffered events to disk (tensorboardX writes from a background thread)."""
        if not self._closed:
            self._writer.flush()

    def close(self) -> None:
        """Flushes and closes the event file; safe to call twice."""
        if not self._closed:
            self._writer.close()
            self._closed = True


# --------------------------------------------------------------------------------------------
# Progress
# --------------------------------------------------------------------------------------------


def compact_number(x: float) -> str:
    """Formats a number in at most about five characters: ``1234``, ``12.3k``, ``4.56M``, ``0.0123``.

    A progress line has room for several fields; full-precision floats would push it off screen.
    """
    if isinstance(x, bool):
        return str(x)
    if not math.isfinite(x):
        return str(float(x))
    ax = abs(x)
    # (threshold, divisor, suffix): below 10k a plain integer is still short enough
    for threshold, divisor, suffix in (
        (1e12, 1e12, "T"),
        (1e9, 1e9, "G"),
        (1e6, 1e6, "M"),
        (1e4, 1e3, "k"),
    ):
        if ax >= threshold:
            return f"{x / divisor:.3g}{suffix}"
    if isinstance(x, int) or float(x).is_integer():
        return str(int(x))
    if ax >= 100:
        return f"{x:.0f}"
    return f"{x:.3g}"


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _format_duration(seconds: float) -> str:
    s = int(seconds)
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s" if m else f"{s}s"


class Progress(Closing):
    """Training progress: a rich bar on a terminal, a sparse plain line elsewhere.

    ``update`` takes the absolute number of steps done (not an increment), so a resumed run and a
    runner that skips updates both report the truth. ``fields`` may carry ``"rate"`` (steps per
    second in the unit named by ``unit``, e.g. agent-steps or env-steps, which the runner measures
    itself because rich's own estimate would count updates) and any metrics to show; ``keys``
    picks and orders those, e.g. ``("return", "food")``.

    When ``enabled`` is False or stdout is not a terminal, nothing goes to stdout; at most one
    plain line every ``plain_every`` seconds goes to stderr (``None`` silences it), so CI logs show
    progress without thousands of redraws.
    """

    def __init__(
        self,
        total_steps: int,
        initial: int = 0,
        enabled: bool = True,
        description: str = "train",
        *,
        unit: str = "agent-steps",
        keys: Sequence[str] | None = None,
        plain_every: float | None = 30.0,
        stream: IO[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total_steps = int(total_steps)
        self.description = description
        self.unit = unit
        self.keys = tuple(keys) if keys is not None else None
        self.plain_every = plain_every
        self._stream = stream
        self._clock = clock
        self._start = clock()
        self._last_plain = self._start
        self._done = int(initial)
        self._bar: Any = None
        self._task: Any = None
        if enabled and _is_terminal(sys.stdout):
            from rich.progress import (
                BarColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(
                TextColumn("[bold]{task.description}"),
                BarColumn(bar_width=30),
                TextColumn("{task.fields[count]}"),
                TextColumn("{task.fields[rate]}"),
                TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(),
                TextColumn("eta"),
                TimeRemainingColumn(),
            )
            self._bar.start()
            self._task = self._bar.add_task(
                description,
                total=self.total_steps,
                completed=self._done,
                count=self._count_text(self._done),
                rate="",
                info="",
            )

    def _count_text(self, done: int) -> str:
        return f"{compact_number(done)}/{compact_number(self.total_steps)}"

    def _texts(self, fields: Mapping[str, Any]) -> tuple[str, str]:
        """The rate text and the ``name value`` text of the chosen fields."""
        rate = _as_number(fields.get("rate"))
        rate_text = f"{compact_number(rate)} {self.unit}/s" if rate is not None else ""
        names = self.keys if self.keys is not None else [k for k in fields if k != "rate"]
        parts = []
        for name in names:
            if name not in fields:
                continue
            value = fields[name]
            x = _as_number(value)
            if x is None and isinstance(value, (int, float)):
                x = float(value)  # keep nan/inf visible: that is news worth showing
            if x is not None:
                parts.append(f"{name} {compact_number(x)}")
        return rate_text, "  ".join(parts)

    def update(self, steps_done: int, fields: Mapping[str, Any] | None = None) -> None:
        """Sets the number of steps done and the fields to show."""
        self._done = int(steps_done)
        fields = fields or {}
        if self._bar is not None:
            rate_text, info = self._texts(fields)
            self._bar.update(
                self._task,
                completed=self._done,
                count=self._count_text(self._done),
                rate=rate_text,
                info=info,
            )
            return
        if self.plain_every is None:
            return
        now = self._clock()
        if now - self._last_plain < self.plain_every:
            return
        self._last_plain = now
        rate_text, info = self._texts(fields)
        pct = 100.0 * self._done / self.total_steps if self.total_steps > 0 else 100.0
        pieces = [f"{self.description}: {self._count_text(self._done)} ({pct:.0f}%)"]
        pieces += [p for p in (rate_text, info) if p]
        pieces.append(f"elapsed {_format_duration(now - self._start)}")
        stream = self._stream if self._stream is not None else sys.stderr
        print("  ".join(pieces), file=stream, flush=True)

    def close(self) -> None:
        """Stops the live bar (leaving its last state on screen); safe to call twice."""
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


# --------------------------------------------------------------------------------------------
# NaN guard
# --------------------------------------------------------------------------------------------


class NonFiniteError(FloatingPointError):
    """A NaN or inf reached training state or metrics.

    Carries ``where`` (e.g. ``"update 12"``), ``key`` (the pytree key path, ``loss/value_loss``)
    and ``value`` (the first non-finite value) so the runner can log them as well as print them.
    """

    def __init__(self, message: str, where: str = "", key: str = "", value: Any = None) -> None:
        super().__init__(message)
        self.where = where
        self.key = key
        self.value = value


def _leaves_with_path(
    tree: Any, prefix: tuple[Any, ...] = ()
) -> Iterator[tuple[tuple[Any, ...], Any]]:
    """Pytree leaves with their key paths, also looking inside unregistered dataclasses.

    JAX treats a plain ``@dataclass`` as a leaf; a config or metrics dataclass that is not
    registered as a pytree would then hide its NaNs from the guard.
    """
    from jax.tree_util import GetAttrKey, tree_flatten_with_path

    flat, _ = tree_flatten_with_path(tree)
    for path, leaf in flat:
        full = prefix + tuple(path)
        if dataclasses.is_dataclass(leaf) and not isinstance(leaf, type):
            for field in dataclasses.fields(leaf):
                yield from _leaves_with_path(
                    getattr(leaf, field.name), (*full, GetAttrKey(field.name))
                )
        else:
            yield full, leaf


def _finite_flag(leaf: Any) -> Any:
    """A (possibly on-device) boolean "all finite", or ``None`` for leaves that cannot be NaN."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    if isinstance(leaf, jax.Array):
        if jnp.issubdtype(leaf.dtype, jnp.inexact):
            return jnp.isfinite(leaf).all()  # reduced on device: only one bool crosses to host
        return None
    if isinstance(leaf, (bool, int, str, bytes)) or leaf is None:
        return None
    try:
        arr = np.asarray(leaf)
    except Exception:
        return None
    if not jnp.issubdtype(arr.dtype, jnp.inexact):
        return None
    return bool(np.isfinite(arr).all())


def check_finite(tree_or_dict: Any, where: str, hint: str = DEFAULT_HINT) -> None:
    """Raises :class:`NonFiniteError` naming the first NaN/inf leaf of a pytree or metrics dict.

    Call it on the loss metrics and the new parameters after each update, outside ``jit``: once a
    NaN is in the parameters every later update and checkpoint is garbage, and "loss is nan at
    update 12" is far easier to act on than a flat curve found the next morning. Any non-finite
    element of an array leaf counts. The check reduces each leaf on its device and fetches all
    flags at once, so it costs one host sync per call.
    """
    import jax
    import numpy as np
    from jax.tree_util import keystr

    leaves = list(_leaves_with_path(tree_or_dict))
    flags = jax.device_get([_finite_flag(leaf) for _, leaf in leaves])
    for (path, leaf), ok in zip(leaves, flags, strict=True):
        if ok is None or bool(ok):
            continue
        key = keystr(path, simple=True, separator="/") or "value"
        arr = np.asarray(leaf)
        bad = ~np.isfinite(arr)
        if arr.ndim == 0:
            value = arr.item()
            what = f"{key} is {value}"
        else:
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            value = arr[index].item()
            what = (
                f"{key} has {int(bad.sum())} non-finite of {arr.size} values "
                f"(first {value} at index {index})"
            )
        message = f"{where}: {what}"
        if hint:
            message += f"; {hint}"
        raise NonFiniteError(message, where=where, key=key, value=value)
