"""Tests for the training runner's logging: metrics.jsonl, TensorBoard, progress and NaN guard."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import struct
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.training.runlog import (
    METRICS_FILE,
    TB_DIR,
    MetricsLog,
    NonFiniteError,
    Progress,
    TensorBoardLog,
    check_finite,
    compact_number,
)

# --------------------------------------------------------------------------------------------
# metrics.jsonl
# --------------------------------------------------------------------------------------------


def test_metrics_round_trip_converts_numpy_and_jax_scalars(tmp_path: Path) -> None:
    with MetricsLog.for_run(tmp_path) as log:
        log.write(
            {
                "update": np.int64(3),
                "loss": jnp.float32(0.5),
                "ret": np.float32(1.25),
                "zero_d": np.array(7),
                "jax_zero_d": jnp.asarray(2.0),
                "flag": np.bool_(True),
                "bf16": jnp.asarray(1.5, jnp.bfloat16),
                "vec": np.array([1, 2]),
                "name": "ppo",
                "nested": {"a": jnp.int32(4)},
            }
        )
        log.write({"update": 4, "loss": 0.25})
    path = tmp_path / METRICS_FILE
    lines = path.read_text().splitlines()
    assert len(lines) == 2
    records = MetricsLog.read(path)
    assert records == MetricsLog.read(tmp_path)  # a run directory works too
    first = records[0]
    assert first == {
        "update": 3,
        "loss": 0.5,
        "ret": 1.25,
        "zero_d": 7,
        "jax_zero_d": 2.0,
        "flag": True,
        "bf16": 1.5,
        "vec": [1, 2],
        "name": "ppo",
        "nested": {"a": 4},
    }
    assert type(first["update"]) is int and type(first["loss"]) is float
    assert type(first["flag"]) is bool
    assert records[1] == {"update": 4, "loss": 0.25}


def test_metrics_nonfinite_become_null_and_are_listed(tmp_path: Path) -> None:
    path = tmp_path / METRICS_FILE
    with MetricsLog(path) as log:
        log.write({"update": 1, "loss": float("nan"), "kl": jnp.float32(jnp.inf), "ok": 1.0})
        log.write({"update": 2, "sub": {"x": -np.inf}})
        log.write({"update": 3, "ok": 2.0})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text  # strict JSON
    r1, r2, r3 = MetricsLog.read(path)
    assert r1["loss"] is None and r1["kl"] is None and r1["ok"] == 1.0
    assert r1["nonfinite"] == ["loss", "kl"]
    assert r2 == {"update": 2, "sub": {"x": None}, "nonfinite": ["sub/x"]}
    assert "nonfinite" not in r3


def test_metrics_rejects_reserved_key_and_unserialisable(tmp_path: Path) -> None:
    with MetricsLog(tmp_path / METRICS_FILE) as log:
        with pytest.raises(ValueError, match="reserved"):
            log.write({"nonfinite": []})
        with pytest.raises(TypeError, match="'obj'"):
            log.write({"obj": object()})


def _write_updates(path: Path, n: int) -> None:
    with MetricsLog(path) as log:
        log.write({"kind": "header"})  # no "update" key: always kept
        for u in range(1, n + 1):
            log.write({"update": u, "loss": 1.0 / u})


def test_read_skips_trailing_partial_line(tmp_path: Path) -> None:
    path = tmp_path / METRICS_FILE
    _write_updates(path, 3)
    with open(path, "a") as f:
        f.write('{"update": 4, "lo')  # a crash mid-line
    records = MetricsLog.read(path)
    assert [r.get("update") for r in records] == [None, 1, 2, 3]


def test_read_raises_on_damaged_middle_line(tmp_path: Path) -> None:
    path = tmp_path / METRICS_FILE
    path.write_text('{"update": 1}\nnot json\n{"update": 2}\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl:2"):
        MetricsLog.read(path)


def test_truncate_after_drops_later_records_and_partial_line(tmp_path: Path) -> None:
    path = tmp_path / METRICS_FILE
    _write_updates(path, 6)
    with open(path, "a") as f:
        f.write('{"update": 7, "lo')
    # Opened as the runner would on resume; the partial tail must not glue onto new records.
    log = MetricsLog(path)
    assert path.read_text().endswith("\n")
    assert log.truncate_after(4) == 2  # updates 5 and 6 (the partial line was repaired on open)
    assert [r.get("update") for r in MetricsLog.read(path)] == [None, 1, 2, 3, 4]
    log.write({"update": 5, "loss": 9.0})  # the append handle still works after os.replace
    log.close()
    assert [r.get("update") for r in MetricsLog.read(path)] == [None, 1, 2, 3, 4, 5]
    assert MetricsLog.read(path)[-1]["loss"] == 9.0


def test_truncate_after_counts_partial_line_it_finds(tmp_path: Path) -> None:
    path = tmp_path / METRICS_FILE
    with MetricsLog(path) as log:
        log.write({"update": 1})
        log.write({"step": 1})
        log.write({"step": 2})
        with open(path, "a") as f:
            f.write('{"step": 3, "x"')  # written behind the log's back, after it opened
        assert log.truncate_after(1, key="step") == 2  # step 2 plus the partial line
    assert MetricsLog.read(path) == [{"update": 1}, {"step": 1}]
    assert path.read_text().endswith("\n")


def test_truncate_after_nothing_to_drop_leaves_file(tmp_path: Path) -> None:
    path = tmp_path / METRICS_FILE
    _write_updates(path, 3)
    before = path.read_bytes()
    with MetricsLog(path) as log:
        assert log.truncate_after(10) == 0
    assert path.read_bytes() == before


def test_truncate_after_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / METRICS_FILE
    _write_updates(path, 5)
    before = path.read_bytes()
    log = MetricsLog(path)

    def broken_replace(src: object, dst: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        log.truncate_after(2)
    monkeypatch.undo()
    assert path.read_bytes() == before
    log.write({"update": 6})  # the log reopened its file even though the rewrite failed
    log.close()
    assert MetricsLog.read(path)[-1] == {"update": 6}


def test_metrics_reopen_completes_unterminated_record(tmp_path: Path) -> None:
    path = tmp_path / METRICS_FILE
    path.write_text('{"update": 1}\n{"update": 2}')  # complete object, newline missing
    with MetricsLog(path) as log:
        log.write({"update": 3})
    assert [r["update"] for r in MetricsLog.read(path)] == [1, 2, 3]


# --------------------------------------------------------------------------------------------
# TensorBoard
# --------------------------------------------------------------------------------------------


def _read_events(path: Path) -> list[object]:
    """Parses a TFRecord event file with tensorboardX's own protobufs (tensorboard may be absent)."""
    from tensorboardX.proto import event_pb2

    data = path.read_bytes()
    events = []
    pos = 0
    while pos < len(data):
        (length,) = struct.unpack("<Q", data[pos : pos + 8])
        pos += 12  # length + its masked CRC
        event = event_pb2.Event()
        event.ParseFromString(data[pos : pos + length])
        events.append(event)
        pos += length + 4  # payload + its masked CRC
    return events


def test_tensorboard_writes_readable_scalars(tmp_path: Path) -> None:
    with TensorBoardLog.for_run(tmp_path) as tb:
        n = tb.scalars(
            3,
            {
                "loss": jnp.float32(0.5),
                "ret": np.float64(2.0),
                "steps": 10,
                "bad": float("nan"),
                "inf": np.inf,
                "name": "x",
                "vec": np.ones(3),
            },
            prefix="train/",
        )
        assert n == 3
        tb.scalars(4, {"loss": 0.25}, prefix="train")
        tb.flush()
    files = list((tmp_path / TB_DIR).glob("events.out.tfevents.*"))
    assert len(files) == 1 and files[0].stat().st_size > 0
    scalars = {
        (e.step, v.tag): v.simple_value
        for e in _read_events(files[0])
        if e.HasField("summary")
        for v in e.summary.value
    }
    assert scalars == {
        (3, "train/loss"): 0.5,
        (3, "train/ret"): 2.0,
        (3, "train/steps"): 10.0,
        (4, "train/loss"): 0.25,
    }


# --------------------------------------------------------------------------------------------
# Progress
# --------------------------------------------------------------------------------------------


def test_progress_disabled_prints_nothing_to_stdout(capsys: pytest.CaptureFixture[str]) -> None:
    with Progress(1000, enabled=False, plain_every=None) as p:
        for i in range(10):
            p.update(i * 100, {"rate": 1234.0, "return": 1.5})
    out, err = capsys.readouterr()
    assert out == "" and err == ""


def test_progress_plain_lines_are_throttled(capsys: pytest.CaptureFixture[str]) -> None:
    now = [0.0]
    p = Progress(
        100_000,
        initial=20_000,
        enabled=True,  # stdout is captured, not a terminal: plain mode anyway
        unit="env-steps",
        keys=("return", "food"),
        clock=lambda: now[0],
    )
    for step in range(20_000, 100_001, 1000):
        now[0] += 1.0  # one update per second for 80 s: 30 s apart gives two lines
        p.update(step, {"rate": 52_345.0, "return": 12.3456, "food": 7.0, "ignored": 1.0})
    p.close()
    out, err = capsys.readouterr()
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("train: 49k/100k (49%)")
    assert "52.3k env-steps/s" in lines[0]
    assert "return 12.3  food 7" in lines[0]
    assert "ignored" not in lines[0]
    assert lines[0].endswith("elapsed 30s")


def test_progress_plain_to_custom_stream() -> None:
    now = [0.0]
    buf = io.StringIO()
    p = Progress(10, enabled=False, plain_every=5, stream=buf, clock=lambda: now[0])
    p.update(1, {"return": float("nan")})
    now[0] = 6.0
    p.update(2, {"return": float("nan")})
    assert buf.getvalue() == "train: 2/10 (20%)  return nan  elapsed 6s\n"


def test_compact_number() -> None:
    assert compact_number(1234) == "1234"
    assert compact_number(12_345) == "12.3k"
    assert compact_number(4_560_000) == "4.56M"
    assert compact_number(3.0) == "3"
    assert compact_number(0.012345) == "0.0123"
    assert compact_number(-250.4) == "-250"
    assert compact_number(float("inf")) == "inf"


# --------------------------------------------------------------------------------------------
# NaN guard
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Losses:
    policy_loss: float
    value_loss: object


def test_check_finite_passes_on_finite_trees() -> None:
    check_finite({"loss": 0.5, "n": 3, "name": "ppo"}, "update 1")
    check_finite(
        {"params": {"w": jnp.ones((3, 4)), "b": np.zeros(4, np.float32)}, "step": jnp.int32(2)},
        "update 1",
    )
    check_finite(_Losses(1.0, {"v": jnp.zeros(2)}), "update 1")
    check_finite({}, "update 1")


def test_check_finite_names_scalar_in_dict() -> None:
    with pytest.raises(NonFiniteError) as info:
        check_finite({"loss": {"policy_loss": 0.1, "value_loss": float("nan")}}, "update 12")
    err = info.value
    assert isinstance(err, FloatingPointError)
    assert str(err) == (
        "update 12: loss/value_loss is nan; training stopped before writing a checkpoint. "
        "Lower the learning rate or check the rewards."
    )
    assert err.key == "loss/value_loss" and err.where == "update 12"


def test_check_finite_finds_nan_in_nested_dataclass_array() -> None:
    w = np.ones((2, 3), np.float32)
    w[1, 2] = np.inf
    tree = {
        "ok": jnp.ones(5),
        "state": [_Losses(0.0, {"params": {"dense": {"kernel": jnp.asarray(w)}}})],
    }
    with pytest.raises(NonFiniteError, match="update 3") as info:
        check_finite(tree, "update 3", hint="")
    err = info.value
    assert err.key == "state/0/value_loss/params/dense/kernel"
    assert err.value == np.inf
    assert str(err) == (
        "update 3: state/0/value_loss/params/dense/kernel has 1 non-finite of 6 values "
        "(first inf at index (1, 2))"
    )


def test_check_finite_on_bare_jax_scalar_and_bfloat16() -> None:
    with pytest.raises(NonFiniteError, match=r"^eval: value is -inf"):
        check_finite(jnp.float32(-jnp.inf), "eval")
    with pytest.raises(NonFiniteError, match="x has 1 non-finite"):
        check_finite({"x": jnp.asarray([1.0, jnp.nan], jnp.bfloat16)}, "eval")


def test_jsonl_lines_are_plain_json(tmp_path: Path) -> None:
    path = tmp_path / METRICS_FILE
    with MetricsLog(path) as log:
        log.write({"update": 1, "loss": jnp.float32(0.5)})
    assert json.loads(path.read_text()) == {"update": 1, "loss": 0.5}
