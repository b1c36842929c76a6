"""The Pi <-> ESP32 serial link: codec, stream splitting, both protocol ends, and the pty simulator."""

from __future__ import annotations

import json
import math
import re
import threading
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stigmax.robot.esp32_sim import SimulatedEsp32, cast_ray, integrate_pose, wrap_angle
from stigmax.robot.serial_link import (
    FRAME_START,
    MAX_FRAME_LEN,
    SCHEMAS,
    SEQ_MAX,
    ChecksumError,
    FrameError,
    FrameTooLongError,
    LineReader,
    McuProtocol,
    SerialLink,
    decode,
    encode,
    next_seq,
    open_link,
)

DOC = Path(__file__).resolve().parent.parent / "docs" / "serial_protocol.md"


def raw_frame(body: str | bytes) -> bytes:
    """A frame around arbitrary JSON text with a *correct* checksum (to reach the later checks)."""
    data = body.encode() if isinstance(body, str) else body
    return data + b"*" + f"{zlib.crc32(data):08x}".encode() + b"\n"


class FakeClock:
    """Simulated seconds; ``advance`` doubles as the link's ``sleep`` so waits cost no wall time."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


# ------------------------------------------------------------------------------------------ codec

EXAMPLES: list[dict[str, Any]] = [
    {"seq": 0, "t": "cmd", "l": 0.1, "r": -0.25},
    {"seq": SEQ_MAX, "t": "ping"},
    {"seq": 5, "t": "stop"},
    {"seq": 9, "t": "ack", "ack": 7},
    {"seq": 10, "t": "nak", "ack": -1, "err": "crc: bad checksum"},
    {"seq": 11, "t": "state", "enc_l": -5, "enc_r": 12, "tof": [0.5, 2.0], "wd": True, "ms": 99},
    {
        "seq": 12,
        "t": "state",
        "enc_l": 0,
        "enc_r": 0,
        "tof": [],
        "wd": False,
        "ms": 0,
        "ang": [0.0],
    },
    {"seq": 13, "t": "hello", "ang": [-1.047198, 0.0, 1.047198], "ms": 5, "tpr": 360, "wr": 0.02},
    {"seq": 14, "t": "grip", "close": True},
    {"seq": 15, "t": "grip", "close": False},
    {
        "seq": 16,
        "t": "state",
        "enc_l": 1,
        "enc_r": 2,
        "tof": [1.0],
        "wd": False,
        "ms": 7,
        "hold": True,
    },
    {"seq": 17, "t": "hello", "ang": [0.0], "ms": 5, "grip": True},
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: m["t"])
def test_round_trip(msg: dict[str, Any]) -> None:
    frame = encode(msg)
    assert frame.startswith(FRAME_START) and frame.endswith(b"\n") and frame.count(b"\n") == 1
    body, _, crc = frame[:-1].rpartition(b"*")
    assert crc == f"{zlib.crc32(body):08x}".encode()
    assert json.loads(body) == msg
    assert decode(frame) == msg
    assert decode(frame.rstrip(b"\n")) == msg
    assert decode(frame[:-1] + b"\r\n") == msg


def test_decode_normalises_numbers() -> None:
    msg = decode(raw_frame('{"seq":1,"t":"cmd","l":0,"r":1}'))
    assert msg == {"seq": 1, "t": "cmd", "l": 0.0, "r": 1.0}
    assert isinstance(msg["l"], float)


def test_seq_wraps() -> None:
    assert next_seq(0) == 1
    assert next_seq(SEQ_MAX) == 0


GOOD = encode({"seq": 3, "t": "cmd", "l": 0.1, "r": 0.2})

MALFORMED: list[tuple[str, bytes, type[FrameError], str]] = [
    ("bad crc", GOOD[:-2] + (b"0" if GOOD[-2:-1] != b"0" else b"1") + b"\n", ChecksumError, "bad checksum"),
    ("bit flip", GOOD.replace(b"0.1", b"0.3"), ChecksumError, "bad checksum"),
    ("truncated", GOOD[:20], FrameError, "missing '*<crc32>' trailer"),
    ("short crc", GOOD[:-4] + b"\n", FrameError, "not 8 lowercase hex"),
    ("upper hex", GOOD[:-9] + GOOD[-9:-1].upper() + b"\n", FrameError, "lowercase hex"),
    ("not json", raw_frame("hello there"), FrameError, "not JSON"),
    ("not object", raw_frame("[1,2]"), FrameError, "must be a JSON object"),
    ("non ascii", raw_frame(b'{"seq":1,"t":"ping","x":"\xc3\xa9"}'), FrameError, "non-ASCII"),
    ("unknown type", raw_frame('{"seq":1,"t":"jump"}'), FrameError, "unknown message type 'jump'"),
    ("unknown field", raw_frame('{"seq":1,"t":"ping","x":1}'), FrameError, "unknown field(s) 'x'"),
    ("missing field", raw_frame('{"seq":1,"t":"cmd","l":0.1}'), FrameError, "missing field 'r'"),
    ("wrong type", raw_frame('{"seq":1,"t":"cmd","l":"fast","r":0}'), FrameError, "field 'l' of 'cmd' must be a number"),
    ("bool as number", raw_frame('{"seq":1,"t":"cmd","l":true,"r":0}'), FrameError, "field 'l'"),
    ("float as int", raw_frame('{"seq":1,"t":"ack","ack":1.0}'), FrameError, "field 'ack' of 'ack' must be an integer"),
    ("bad list element", raw_frame('{"seq":1,"t":"state","enc_l":0,"enc_r":0,"tof":[1,"x"],"wd":true,"ms":0}'), FrameError, "field 'tof' of 'state' element 1"),
    ("negative tof", raw_frame('{"seq":1,"t":"state","enc_l":0,"enc_r":0,"tof":[-1],"wd":true,"ms":0}'), FrameError, "must be in [0.0, 100.0]"),
    ("nan", raw_frame('{"seq":1,"t":"cmd","l":NaN,"r":0}'), FrameError, "non-finite number 'NaN'"),
    ("inf", raw_frame('{"seq":1,"t":"cmd","l":-Infinity,"r":0}'), FrameError, "non-finite number '-Infinity'"),
    ("overflow to inf", raw_frame('{"seq":1,"t":"cmd","l":1e999,"r":0}'), FrameError, "must be a finite number, got inf"),
    ("too long", raw_frame('{"seq":1,"t":"nak","ack":1,"err":"' + "x" * 600 + '"}'), FrameTooLongError, "over the 512-byte limit"),
    ("missing seq", raw_frame('{"t":"ping"}'), FrameError, "missing field 'seq'"),
    ("negative seq", raw_frame('{"seq":-1,"t":"ping"}'), FrameError, "field 'seq' must be an integer in 0..2147483647"),
    ("seq too big", raw_frame('{"seq":2147483648,"t":"ping"}'), FrameError, "field 'seq'"),
    ("missing t", raw_frame('{"seq":1}'), FrameError, "missing field 't'"),
    ("inner newline", GOOD[:10] + b"\n" + GOOD[10:], FrameError, "line break"),
    ("long err", raw_frame('{"seq":1,"t":"nak","ack":1,"err":"' + "x" * 121 + '"}'), FrameError, "at most 120 characters"),
    ("long list", raw_frame('{"seq":1,"t":"hello","ms":0,"ang":[' + ",".join(["0"] * 33) + "]}"), FrameError, "at most 32 elements"),
    ("grip without close", raw_frame('{"seq":1,"t":"grip"}'), FrameError, "missing field 'close' in 'grip'"),
    ("grip close as int", raw_frame('{"seq":1,"t":"grip","close":1}'), FrameError, "field 'close' of 'grip' must be true or false, got int 1"),
    ("grip close as string", raw_frame('{"seq":1,"t":"grip","close":"true"}'), FrameError, "field 'close' of 'grip' must be true or false"),
    ("grip unknown field", raw_frame('{"seq":1,"t":"grip","close":true,"force":2}'), FrameError, "unknown field(s) 'force' in 'grip'"),
    ("hold not bool", raw_frame('{"seq":1,"t":"state","enc_l":0,"enc_r":0,"tof":[],"wd":true,"ms":0,"hold":0}'), FrameError, "field 'hold' of 'state' must be true or false"),
    ("hello grip not bool", raw_frame('{"seq":1,"t":"hello","ms":0,"ang":[0],"grip":"yes"}'), FrameError, "field 'grip' of 'hello' must be true or false"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("line", "cls", "needle"), [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED]
)
def test_malformed_frames_raise_frame_error_naming_the_problem(
    line: bytes, cls: type[FrameError], needle: str
) -> None:
    with pytest.raises(cls) as info:
        decode(line)
    assert needle in str(info.value)
    assert isinstance(info.value, ValueError)


def test_frame_error_carries_seq_only_when_trustworthy() -> None:
    with pytest.raises(FrameError) as info:
        decode(raw_frame('{"seq":77,"t":"ping","x":1}'))
    assert info.value.seq == 77 and info.value.kind == "malformed"
    with pytest.raises(ChecksumError) as crc:
        decode(GOOD.replace(b"0.1", b"0.3"))
    assert crc.value.seq is None and crc.value.kind == "crc"


def test_encode_refuses_bad_messages() -> None:
    with pytest.raises(FrameError, match="field 'l' of 'cmd' must be a finite number, got nan"):
        encode({"seq": 1, "t": "cmd", "l": math.nan, "r": 0.0})
    with pytest.raises(FrameError, match=r"unknown field\(s\) 'speed'"):
        encode({"seq": 1, "t": "cmd", "l": 0.0, "r": 0.0, "speed": 1})
    with pytest.raises(FrameError, match="field 'wd' of 'state' must be true or false, got int 1"):
        encode({"seq": 1, "t": "state", "enc_l": 0, "enc_r": 0, "tof": [], "wd": 1, "ms": 0})
    many = [0.1234567890123 + i for i in range(32)]
    with pytest.raises(FrameTooLongError, match="over the 512-byte limit"):
        encode({"seq": 1, "t": "state", "enc_l": 0, "enc_r": 0, "tof": many, "wd": False, "ms": 0})
    with pytest.raises(TypeError):
        decode("not bytes")  # type: ignore[arg-type]


def test_documented_example_frames_are_valid() -> None:
    frames = re.findall(rb'(\{"seq":[^\s]*\*[0-9a-f]{8})', DOC.read_bytes())
    assert len(frames) >= 10
    for f in frames:
        decode(f)  # raises if the document's example drifted from the code


def valid_message() -> st.SearchStrategy[dict[str, Any]]:
    def for_type(t: str) -> st.SearchStrategy[dict[str, Any]]:
        required: dict[str, st.SearchStrategy[Any]] = {
            "seq": st.integers(0, SEQ_MAX),
            "t": st.just(t),
        }
        optional: dict[str, st.SearchStrategy[Any]] = {}
        for name, spec in SCHEMAS[t].items():
            if spec.kind == "int":
                value: st.SearchStrategy[Any] = st.integers(int(spec.lo), int(spec.hi))  # type: ignore[arg-type]
            elif spec.kind == "float":
                value = st.floats(spec.lo, spec.hi, allow_nan=False, allow_infinity=False)
            elif spec.kind == "bool":
                value = st.booleans()
            elif spec.kind == "str":
                value = st.text(st.characters(codec="ascii"), max_size=spec.max_len)
            else:
                value = st.lists(st.floats(spec.lo, spec.hi), max_size=8)
            (required if spec.required else optional)[name] = value
        return st.fixed_dictionaries(required, optional=optional)

    return st.one_of([for_type(t) for t in sorted(SCHEMAS)])


@settings(max_examples=300, deadline=None)
@given(valid_message())
def test_property_valid_messages_round_trip(msg: dict[str, Any]) -> None:
    try:
        frame = encode(msg)
    except FrameTooLongError:
        return
    assert len(frame) <= MAX_FRAME_LEN and frame.startswith(FRAME_START)
    assert decode(frame) == msg


def _decode_or_frame_error(data: bytes) -> None:
    try:
        msg = decode(data)
    except FrameError:
        return
    assert msg["t"] in SCHEMAS and 0 <= msg["seq"] <= SEQ_MAX
    encode(msg)  # whatever decodes is itself a valid message


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=5), children, max_size=4)
    ),
    max_leaves=10,
)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_property_arbitrary_bytes_decode_or_frame_error(data: bytes) -> None:
    _decode_or_frame_error(data)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=300))
def test_property_arbitrary_text_with_valid_crc(text: str) -> None:
    _decode_or_frame_error(raw_frame(text.encode("utf-8")))


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["seq", "t", "l", "r", "ack", "err", "tof", "wd", "ms", "ang", "x"]),
        json_values | st.sampled_from(sorted(SCHEMAS)) | st.integers(-2, 3),
        max_size=7,
    )
)
def test_property_arbitrary_objects_with_valid_crc(obj: dict[str, Any]) -> None:
    _decode_or_frame_error(raw_frame(json.dumps(obj)))


# ------------------------------------------------------------------------------------- LineReader


def test_line_reader_handles_a_frame_split_over_reads() -> None:
    reader = LineReader()
    frames = [encode(m) for m in EXAMPLES]
    stream = b"".join(frames)
    out: list[bytes] = []
    for i in range(0, len(stream), 7):
        out += reader.feed(stream[i : i + 7])
    assert [decode(f) for f in out] == EXAMPLES
    assert reader.pending == 0 and reader.noise == 0
    for byte in frames[0]:
        out = reader.feed(bytes([byte]))
    assert [decode(f) for f in out] == [EXAMPLES[0]]


def test_line_reader_resynchronises_after_garbage() -> None:
    reader = LineReader()
    a, b, c = (encode(m) for m in EXAMPLES[:3])
    stream = (
        b"ets Jun  8 2016 00:22:57\r\nrst:0x1 (POWERON_RESET)\r\n"  # ESP32 boot banner
        + b"\x00\xff\xfe{junk"
        + a  # noise glued in front of a frame
        + b[:15]  # a frame cut off by a reset, then a whole one on the same line
        + c
        + b"\r\n\n"
    )
    out = reader.feed(stream)
    assert [decode(f) for f in out] == [EXAMPLES[0], EXAMPLES[2]]
    assert reader.noise == 4


def test_line_reader_drops_overlong_lines_and_recovers() -> None:
    reader = LineReader()
    good = encode(EXAMPLES[0])
    out = reader.feed(b"{" + b"x" * 700)  # overflows without a newline
    out += reader.feed(b"y" * 300 + b"\n" + good)
    assert [decode(f) for f in out] == [EXAMPLES[0]]
    assert reader.dropped_long == 1
    assert reader.pending == 0
    # An overlong complete line in one read; a frame right after junk that overflowed the buffer.
    out = reader.feed(b"{" + b"z" * 600 + b"\n" + b"q" * 600 + good)
    assert [decode(f) for f in out] == [EXAMPLES[0]]
    assert reader.dropped_long == 2
    with pytest.raises(ValueError, match="max_len"):
        LineReader(max_len=3)


# ----------------------------------------------------------------------------------- McuProtocol


def make_mcu(**kw: Any) -> tuple[McuProtocol, FakeClock]:
    clock = FakeClock()
    hello = {"ang": [0.0], "tpr": 360}
    return McuProtocol(clock=clock, hello=hello, **kw), clock


def replies(frames: list[bytes]) -> list[dict[str, Any]]:
    return [decode(f) for f in frames]


def test_mcu_applies_a_resent_command_once_and_acks_twice() -> None:
    mcu, _ = make_mcu()
    drive = encode({"seq": 40, "t": "cmd", "l": 0.1, "r": 0.2})
    first = replies(mcu.feed(drive))
    assert [(r["t"], r["ack"]) for r in first] == [("ack", 40)]
    assert mcu.wheel_speeds == (0.1, 0.2) and not mcu.watchdog_tripped
    # The host resends seq 40 because the ack was lost. The MCU acks it again; had it been
    # applied again it would also have fed the watchdog and bumped "applied".
    again = replies(mcu.feed(drive))
    assert [(r["t"], r["ack"]) for r in again] == [("ack", 40)]
    assert [r["seq"] for r in first + again] == [0, 1]  # the MCU's own seq counts every frame
    stats = mcu.stats
    assert stats["applied"] == 1 and stats["duplicates"] == 1 and stats["acks"] == 2
    # A resent "stop" is not re-applied either: the speeds set in between survive it.
    stop = encode({"seq": 41, "t": "stop"})
    mcu.feed(stop)
    assert mcu.wheel_speeds == (0.0, 0.0)
    mcu.feed(encode({"seq": 42, "t": "cmd", "l": 0.3, "r": 0.3}))
    mcu.feed(encode({"seq": 42, "t": "cmd", "l": 0.3, "r": 0.3}))
    assert mcu.wheel_speeds == (0.3, 0.3) and mcu.stats["duplicates"] == 2
    # Only the last applied seq is a duplicate: a UART keeps order, so an older seq cannot arrive
    # after a newer one, and a different seq (e.g. from a restarted host) is a new frame.
    mcu.feed(stop)
    assert mcu.wheel_speeds == (0.0, 0.0) and mcu.stats["applied"] == 4


def test_mcu_naks_corrupted_and_malformed_frames() -> None:
    mcu, _ = make_mcu()
    corrupted = GOOD.replace(b"0.1", b"0.3")
    (nak,) = replies(mcu.feed(corrupted))
    assert nak["t"] == "nak" and nak["ack"] == -1 and nak["err"].startswith("crc: bad checksum")
    (nak,) = replies(mcu.feed(raw_frame('{"seq":9,"t":"cmd","l":0.1,"r":0.1,"boost":1}')))
    assert nak["ack"] == 9 and "unknown field(s) 'boost'" in nak["err"]
    (nak,) = replies(
        mcu.feed(raw_frame('{"seq":10,"t":"state","enc_l":0,"enc_r":0,"tof":[],"wd":false,"ms":0}'))
    )
    assert nak["ack"] == 10 and nak["err"].startswith("unexpected")
    (nak,) = replies(mcu.feed(b"{" + b"x" * 600))
    assert nak["ack"] == -1 and nak["err"].startswith("too_long")
    assert mcu.wheel_speeds == (0.0, 0.0)
    s = mcu.stats
    assert (s["crc_errors"], s["malformed"], s["unexpected"], s["dropped_long"]) == (1, 1, 1, 1)
    assert s["applied"] == 0 and s["naks"] == 4
    # The nak texts are safe to send back: plain ASCII, bounded.
    (nak,) = replies(mcu.feed(raw_frame('{"seq":11,"t":"cmd","l":"' + '\\"' * 100 + '","r":0}')))
    assert len(nak["err"]) <= 120 and '"' not in nak["err"]


def test_mcu_clamps_speeds() -> None:
    mcu, _ = make_mcu(max_wheel_speed=0.3)
    mcu.feed(encode({"seq": 1, "t": "cmd", "l": 5.0, "r": -9.0}))
    assert mcu.wheel_speeds == (0.3, -0.3) and mcu.stats["clamped"] == 2


def test_mcu_watchdog_stops_motors_and_resumes_on_next_command() -> None:
    mcu, clock = make_mcu(watchdog_s=0.5)
    assert mcu.watchdog_tripped  # boots with the motors held until the first command
    mcu.feed(encode({"seq": 1, "t": "cmd", "l": 0.2, "r": 0.2}))
    assert mcu.wheel_speeds == (0.2, 0.2) and not mcu.watchdog_tripped
    clock.now += 0.3
    assert mcu.feed(encode({"seq": 2, "t": "ping"}))  # a ping feeds the watchdog
    clock.now += 0.45
    assert not mcu.check_watchdog() and mcu.wheel_speeds == (0.2, 0.2)
    clock.now += 0.1
    assert mcu.check_watchdog() and mcu.wheel_speeds == (0.0, 0.0)
    state = decode(mcu.state_frame(1, 2, [0.5]))
    assert state["wd"] is True and state["ms"] == 850
    # A resend of an old frame is not a sign of a live host: it neither feeds nor releases.
    mcu.feed(encode({"seq": 2, "t": "ping"}))
    assert mcu.watchdog_tripped
    # A ping keeps the motors stopped (it carries no speeds); the next cmd releases them.
    mcu.feed(encode({"seq": 3, "t": "ping"}))
    assert mcu.watchdog_tripped and mcu.wheel_speeds == (0.0, 0.0)
    mcu.feed(encode({"seq": 4, "t": "cmd", "l": -0.1, "r": 0.1}))
    assert not mcu.watchdog_tripped and mcu.wheel_speeds == (-0.1, 0.1)
    assert decode(mcu.state_frame(1, 2, [0.5]))["wd"] is False
    # The trip is also noticed when the next frame arrives, before that frame is applied.
    clock.now += 2.0
    mcu.feed(encode({"seq": 5, "t": "cmd", "l": 0.05, "r": 0.05}))
    assert mcu.stats["watchdog_trips"] == 2 and mcu.wheel_speeds == (0.05, 0.05)


def test_mcu_applies_each_grip_once_and_retries_a_close_with_a_new_seq() -> None:
    calls: list[bool] = []
    mcu, clock = make_mcu(on_grip=calls.append)
    assert not mcu.gripper_closed and mcu.grip_commands == 0  # the servo boots open
    close = encode({"seq": 20, "t": "grip", "close": True})
    assert [(r["t"], r["ack"]) for r in replies(mcu.feed(close))] == [("ack", 20)]
    assert calls == [True] and mcu.gripper_closed and mcu.grip_commands == 1
    # A resend (its ack was lost) is acked again but must not drive the servo a second time.
    assert [(r["t"], r["ack"]) for r in replies(mcu.feed(close))] == [("ack", 20)]
    assert calls == [True] and mcu.grip_commands == 1 and mcu.stats["duplicates"] == 1
    # The same request with a new seq is a new command: a grab that caught nothing is re-tried.
    mcu.feed(encode({"seq": 21, "t": "grip", "close": True}))
    assert calls == [True, True] and mcu.gripper_closed and mcu.grip_commands == 2
    mcu.feed(encode({"seq": 22, "t": "grip", "close": False}))
    assert calls == [True, True, False] and not mcu.gripper_closed
    assert mcu.stats["applied"] == 3
    # grip feeds the watchdog like any host frame, but (like ping) does not restart the motors.
    mcu.feed(encode({"seq": 23, "t": "cmd", "l": 0.2, "r": 0.2}))
    clock.now += 0.4
    mcu.feed(encode({"seq": 24, "t": "grip", "close": True}))
    clock.now += 0.4
    assert not mcu.check_watchdog() and mcu.wheel_speeds == (0.2, 0.2)
    clock.now += 0.2
    assert mcu.check_watchdog() and mcu.wheel_speeds == (0.0, 0.0)
    mcu.feed(encode({"seq": 25, "t": "grip", "close": False}))
    assert mcu.watchdog_tripped and mcu.wheel_speeds == (0.0, 0.0)
    assert mcu.gripper_closed is False  # the watchdog never touches the gripper; only grip does


def test_mcu_state_frame_carries_hold_only_when_given() -> None:
    mcu, _ = make_mcu()
    assert "hold" not in decode(mcu.state_frame(1, 2, [0.5]))
    assert decode(mcu.state_frame(1, 2, [0.5], hold=True))["hold"] is True
    assert decode(mcu.state_frame(1, 2, [0.5], hold=False))["hold"] is False
    # Without a callback, the owner notices grip commands through the counter.
    mcu.feed(encode({"seq": 1, "t": "grip", "close": True}))
    assert mcu.grip_commands == 1 and mcu.gripper_closed


def test_mcu_ping_gets_ack_and_hello_and_drop_next_is_silent() -> None:
    mcu, clock = make_mcu()
    clock.now += 1.234
    ack, hello = replies(mcu.feed(encode({"seq": 8, "t": "ping"})))
    assert ack == {"seq": 0, "t": "ack", "ack": 8}
    assert hello == {"seq": 1, "t": "hello", "ang": [0.0], "ms": 1234, "tpr": 360}
    mcu.drop_next(2)
    assert mcu.feed(encode({"seq": 9, "t": "cmd", "l": 0.1, "r": 0.1})) == []
    assert mcu.feed(encode({"seq": 9, "t": "cmd", "l": 0.1, "r": 0.1})) == []
    assert replies(mcu.feed(encode({"seq": 9, "t": "cmd", "l": 0.1, "r": 0.1})))[0]["ack"] == 9
    assert mcu.stats["dropped"] == 2 and mcu.wheel_speeds == (0.1, 0.1)
    with pytest.raises(ValueError, match="n must be an integer >= 0"):
        mcu.drop_next(-1)
    with pytest.raises(ValueError, match="watchdog_s must be a positive number"):
        McuProtocol(watchdog_s=0)
    with pytest.raises(FrameError, match="missing field 'ang' in 'hello'"):
        McuProtocol(hello={"tpr": 360})
    with pytest.raises(RuntimeError, match="without hello"):
        McuProtocol().hello_frame()


# ------------------------------------------------------------- SerialLink against in-process MCU


class FakePort:
    """A port wired straight to an McuProtocol, with scripted faults on the host's writes."""

    def __init__(self, mcu: McuProtocol, *, in_waiting: bool = True) -> None:
        self.mcu = mcu
        self.rx = bytearray()
        self.written: list[dict[str, Any]] = []
        self.drop_writes = 0
        self.corrupt_writes = 0
        self.extra: list[bytes] = []  # injected before the MCU's replies
        self.timeout = 0.001
        self._has_in_waiting = in_waiting

    def __getattr__(self, name: str) -> Any:
        if name == "in_waiting" and self._has_in_waiting:
            return len(self.rx)
        raise AttributeError(name)

    def write(self, data: bytes) -> int:
        self.written.append(decode(data))
        for f in self.extra:
            self.rx += f
        self.extra = []
        if self.drop_writes:
            self.drop_writes -= 1
        else:
            if self.corrupt_writes:
                self.corrupt_writes -= 1
                body = data[:-10]  # strip "*<crc>\n", add a field, re-checksum
                data = raw_frame(body[:-1] + b',"x":1}')
            for f in self.mcu.feed(data):
                self.rx += f
        return len(data)

    def read(self, size: int = 1) -> bytes:
        out = bytes(self.rx[:size])
        del self.rx[:size]
        return out


def make_link(**kw: Any) -> tuple[SerialLink, FakePort, McuProtocol]:
    """A link on a simulated clock: each empty read advances it by the port's 1 ms timeout."""
    clock = kw.pop("clock", FakeClock())
    mcu = McuProtocol(hello={"ang": [0.0]})
    port = FakePort(mcu, in_waiting=kw.pop("in_waiting", True))
    link = SerialLink(
        port,
        initial_seq=kw.pop("initial_seq", 10),
        ack_timeout=0.01,
        clock=clock,
        sleep=clock.advance,
        **kw,
    )
    return link, port, mcu


@pytest.mark.parametrize("in_waiting", [True, False])
def test_link_acked_command(in_waiting: bool) -> None:
    link, port, mcu = make_link(in_waiting=in_waiting)
    assert link.send_command(0.1, -0.1)
    assert mcu.wheel_speeds == (0.1, -0.1)
    assert port.written == [{"seq": 10, "t": "cmd", "l": 0.1, "r": -0.1}]
    assert link.ping() and link.stop()
    assert [f["t"] for f in link.poll()] == ["hello"] and link.hello is not None
    s = link.stats
    assert (s["sent"], s["acked"], s["resent"], s["timeouts"], s["naks"]) == (3, 3, 0, 0, 0)
    assert link.next_seq == 13


def test_link_grip_is_acked_resent_with_its_seq_and_applied_once() -> None:
    calls: list[bool] = []
    mcu = McuProtocol(hello={"ang": [0.0], "grip": True}, on_grip=calls.append)
    port = FakePort(mcu)
    clock = FakeClock()
    link = SerialLink(port, initial_seq=10, ack_timeout=0.01, clock=clock, sleep=clock.advance)
    assert link.grip(True) and mcu.gripper_closed and calls == [True]
    assert port.written == [{"seq": 10, "t": "grip", "close": True}]
    port.drop_writes = 1  # the first try is lost: resent with the same seq, applied once
    assert link.grip(False) and calls == [True, False] and not mcu.gripper_closed
    assert [w["seq"] for w in port.written] == [10, 11, 11]
    s = link.stats
    assert (s["sent"], s["acked"], s["resent"], s["timeouts"], s["failed"]) == (3, 2, 1, 1, 0)
    port.drop_writes = 99
    assert not link.grip(True) and link.stats["failed"] == 1 and calls == [True, False]
    with pytest.raises(ValueError, match="close must be True or False, got int 1"):
        link.grip(1)  # type: ignore[arg-type]


def test_link_resends_at_once_on_nak_with_the_same_seq() -> None:
    link, port, mcu = make_link()
    port.corrupt_writes = 2  # MCU sees a malformed frame with a trustworthy seq -> nak(seq)
    assert link.send_command(0.2, 0.2)
    assert [w["seq"] for w in port.written] == [10, 10, 10]
    s = link.stats
    assert (s["naks"], s["resent"], s["timeouts"], s["acked"]) == (2, 2, 0, 1)
    assert mcu.stats["applied"] == 1


@pytest.mark.parametrize("in_waiting", [True, False])
def test_link_times_out_resends_and_gives_up(in_waiting: bool) -> None:
    clock = FakeClock()
    link, port, _ = make_link(retries=2, clock=clock, in_waiting=in_waiting)
    port.drop_writes = 99
    t0 = clock.now
    assert not link.send_command(0.2, 0.2)
    s = link.stats
    assert (s["sent"], s["resent"], s["timeouts"], s["failed"], s["acked"]) == (3, 2, 3, 1, 0)
    # Three tries, each given up once ack_timeout (10 ms) of the link's clock had passed, waiting
    # in steps of the port's 1 ms read timeout: 30 ms of simulated time, none of the wall's.
    assert clock.now - t0 == pytest.approx(3 * 0.01, abs=3 * 0.001 + 1e-9)
    port.drop_writes = 1
    t1 = clock.now
    assert link.ping()  # the next request carries a new seq and still works
    assert [w["seq"] for w in port.written] == [10, 10, 10, 11, 11]
    assert clock.now - t1 == pytest.approx(0.01, abs=0.001 + 1e-9)  # one timeout, then the ack


def test_link_ignores_stale_and_duplicate_acks() -> None:
    link, port, mcu = make_link()
    assert link.send_command(0.1, 0.1)  # seq 10
    # Before the reply to seq 11: a stale ack for seq 10, a duplicate, and a nak for another seq.
    port.extra = [
        mcu.frame("ack", ack=10),
        mcu.frame("ack", ack=10),
        mcu.frame("nak", ack=3, err="old"),
    ]
    assert link.send_command(0.2, 0.2)
    s = link.stats
    assert s["ignored"] == 3 and s["acked"] == 2 and s["resent"] == 0
    # Acks that arrive when nothing is outstanding are ignored too, and poll() does not return them.
    port.rx += mcu.frame("ack", ack=11)
    assert link.poll() == [] and link.stats["ignored"] == 4
    # Stale acks alone never complete a request.
    port.drop_writes = 99
    port.extra = [mcu.frame("ack", ack=11), mcu.frame("ack", ack=10)]
    assert not link.send_command(0.3, 0.3)
    assert link.stats["ignored"] == 6 and link.stats["failed"] == 1


def test_link_counts_bad_frames_from_the_mcu() -> None:
    link, port, mcu = make_link()
    good_state = mcu.state_frame(3, 4, [1.0])
    port.rx += good_state.replace(b'"enc_l":3', b'"enc_l":8')  # crc error
    port.rx += raw_frame('{"seq":1,"t":"state"}')  # malformed
    port.rx += b'{"seq":' + b"9" * 600 + b"\n"  # overlong
    port.rx += encode({"seq": 2, "t": "cmd", "l": 0.0, "r": 0.0})  # host-side type
    port.rx += good_state
    frames = link.poll()
    assert frames == [decode(good_state)] and link.latest_state == decode(good_state)
    s = link.stats
    assert (s["crc_errors"], s["malformed"], s["dropped_long"], s["unexpected"]) == (1, 1, 1, 1)


def test_link_rejects_bad_arguments() -> None:
    link, _, _ = make_link()
    with pytest.raises(ValueError, match="left wheel speed must be finite, got nan"):
        link.send_command(math.nan, 0.0)
    with pytest.raises(ValueError, match="right wheel speed must be a number in m/s, got str"):
        link.send_command(0.0, "fast")  # type: ignore[arg-type]
    port = FakePort(McuProtocol())
    port.timeout = None  # type: ignore[assignment]
    with pytest.raises(ValueError, match="read timeout is None"):
        SerialLink(port)
    port.timeout = 0.5
    with pytest.raises(ValueError, match="exceeds ack_timeout"):
        SerialLink(port)
    with pytest.raises(ValueError, match="retries must be an integer >= 0"):
        SerialLink(FakePort(McuProtocol()), retries=-1)
    with pytest.raises(ValueError, match="initial_seq"):
        SerialLink(FakePort(McuProtocol()), initial_seq=SEQ_MAX + 1)


def test_open_link_with_pyserial_loopback() -> None:
    # loop:// echoes our own frames: valid, but host-side types, so no ack -> timeouts.
    with open_link("loop://", ack_timeout=0.01, retries=1) as link:
        assert not link.ping()
        s = link.stats
        assert (s["sent"], s["timeouts"], s["unexpected"], s["failed"]) == (2, 2, 2, 1)
    with pytest.raises(ValueError, match="exceeds ack_timeout"):
        open_link("loop://", read_timeout=1.0)


# -------------------------------------------------------------------------- simulator physics


def test_integrate_pose_is_exact() -> None:
    x, y, th = integrate_pose(0.0, 0.0, 0.0, 0.1, 0.1, 0.1, 2.0)
    assert (x, y, th) == pytest.approx((0.2, 0.0, 0.0))
    # A quarter circle of radius 0.5: wheels at v(1 -+ L/2R), wheel base 0.1, omega = v / R.
    v, r, base = 0.2, 0.5, 0.1
    vl, vr = v * (1 - base / (2 * r)), v * (1 + base / (2 * r))
    pose = (0.0, 0.0, 0.0)
    steps = 100
    dt = (math.pi / 2) * r / v / steps
    for _ in range(steps):
        pose = integrate_pose(*pose, vl, vr, base, dt)
    assert pose == pytest.approx((0.5, 0.5, math.pi / 2), abs=1e-9)
    # One big step gives the same arc: exact, not Euler.
    assert integrate_pose(0.0, 0.0, 0.0, vl, vr, base, dt * steps) == pytest.approx(pose, abs=1e-9)
    x, y, th = integrate_pose(0.0, 0.0, 3.0, -0.05, 0.05, 0.1, 1.0)  # spin in place
    assert (x, y) == pytest.approx((0.0, 0.0), abs=1e-12) and th == pytest.approx(wrap_angle(4.0))


def test_cast_ray_against_walls_and_circles() -> None:
    arena = (2.0, 1.0)
    assert cast_ray(0.5, 0.5, 0.0, arena, (), 5.0) == pytest.approx(1.5)
    assert cast_ray(0.5, 0.5, math.pi, arena, (), 5.0) == pytest.approx(0.5)
    assert cast_ray(0.5, 0.5, math.pi / 2, arena, (), 5.0) == pytest.approx(0.5)
    assert cast_ray(0.5, 0.5, math.pi / 4, arena, (), 5.0) == pytest.approx(0.5 * math.sqrt(2))
    assert cast_ray(0.5, 0.5, 0.0, arena, (), 1.0) == 1.0  # beyond range -> range
    obstacle = [(1.2, 0.5, 0.2)]
    assert cast_ray(0.5, 0.5, 0.0, arena, obstacle, 5.0) == pytest.approx(0.5)
    assert cast_ray(0.5, 0.5, math.pi, arena, obstacle, 5.0) == pytest.approx(0.5)  # behind
    assert cast_ray(0.5, 0.5, 0.5, arena, obstacle, 5.0) == pytest.approx(
        cast_ray(0.5, 0.5, 0.5, arena, (), 5.0)
    )  # passes beside it
    assert cast_ray(1.2, 0.5, 0.0, arena, obstacle, 5.0) == 0.0  # inside


def drive(sim: SimulatedEsp32, seq: int, left: float, right: float) -> None:
    sim.protocol.feed(encode({"seq": seq, "t": "cmd", "l": left, "r": right}))


def test_sim_steps_walls_obstacles_encoders_and_clamp() -> None:
    sim = SimulatedEsp32(arena=(1.0, 1.0), start_pose=(0.5, 0.5, 0.0))
    drive(sim, 1, 1.0, 1.0)  # clamped to 0.3 m/s
    for _ in range(30):  # 0.3 s at 0.3 m/s: 0.09 m; the watchdog (0.5 s) stays quiet
        sim.step()
    x, y, th = sim.pose
    assert x == pytest.approx(0.59) and y == pytest.approx(0.5) and th == 0.0
    ticks = 0.09 / (2 * math.pi * 0.02) * 360
    assert sim.encoders == (math.floor(ticks), math.floor(ticks))
    assert sim.wheel_speeds == (0.3, 0.3)
    for i in range(2, 10):  # keep it fed and drive into the wall
        drive(sim, i, 0.3, 0.3)
        for _ in range(40):
            sim.step()
    assert sim.pose[0] == pytest.approx(1.0 - 0.05)  # the disc touches the wall
    assert sim.encoders[0] > 2 * ticks  # wheels slip: encoders keep counting
    sim2 = SimulatedEsp32(obstacles=[(1.5, 1.0, 0.1)], start_pose=(1.0, 1.0, 0.0))
    for i in range(1, 10):
        drive(sim2, i, 0.3, 0.3)
        for _ in range(40):
            sim2.step()
    assert sim2.pose[0] == pytest.approx(1.5 - 0.1 - 0.05)
    assert sim2.scan()[2] == pytest.approx(0.05, abs=1e-4)  # centre ray hits the obstacle


def test_sim_noise_is_seeded() -> None:
    def run(seed: int, noise: float) -> tuple[tuple[float, float, float], list[float]]:
        sim = SimulatedEsp32(seed=seed, wheel_noise_std=noise, tof_noise_std=noise / 10)
        drive(sim, 1, 0.2, 0.2)
        for _ in range(20):
            sim.step()
        return sim.pose, sim.scan()

    assert run(1, 0.1) == run(1, 0.1)
    noisy, clean = run(1, 0.1), run(1, 0.0)
    assert noisy != run(2, 0.1) and noisy[0] != clean[0]
    assert noisy[0][0] == pytest.approx(clean[0][0], abs=0.02)
    assert noisy[1] == pytest.approx(clean[1], abs=0.05) and noisy[1] != clean[1]


def test_sim_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError, match="physics_hz must be a positive number, got 0"):
        SimulatedEsp32(physics_hz=0)
    with pytest.raises(ValueError, match=r"telemetry_hz \(200\) must be <= physics_hz"):
        SimulatedEsp32(telemetry_hz=200)
    with pytest.raises(ValueError, match=r"n_rays must be an integer in 1\.\.32, got 40"):
        SimulatedEsp32(n_rays=40)
    with pytest.raises(ValueError, match="start_pose"):
        SimulatedEsp32(start_pose=(0.01, 1.0, 0.0))
    with pytest.raises(ValueError, match=r"obstacles\[0\] radius"):
        SimulatedEsp32(obstacles=[(1.0, 1.0, -1.0)])
    with pytest.raises(ValueError, match=r"tof_angles\[1\] must be in \[-pi, pi\]"):
        SimulatedEsp32(tof_angles=[0.0, 4.0])
    with pytest.raises(RuntimeError, match="not started"):
        _ = SimulatedEsp32().port
    assert SimulatedEsp32(n_rays=1).tof_angles == (0.0,)
    assert SimulatedEsp32(n_rays=3, tof_fov_deg=90).tof_angles == pytest.approx(
        (-math.pi / 4, 0.0, math.pi / 4), abs=1e-6
    )


# ---------------------------------------------------------------------- end to end over a pty


WAIT_S = 10.0
"""Hang guard for frames that must arrive over the pty; nothing asserts how long they take."""


def wait_for(
    link: SerialLink, pred: Callable[[dict[str, Any]], bool], timeout: float = WAIT_S
) -> dict[str, Any] | None:
    """The first frame ``pred`` accepts among those the link reads, or None after ``timeout``."""
    found: list[dict[str, Any]] = []

    def seen() -> bool:
        found.extend(f for f in link.poll() if pred(f))
        return bool(found)

    return found[0] if link.wait(seen, timeout) else None


def is_state(f: dict[str, Any]) -> bool:
    return f["t"] == "state"


def stepped_sim(**kw: Any) -> SimulatedEsp32:
    """A simulated ESP32 whose thread only serves the pty: time passes when the test says so."""
    return SimulatedEsp32(realtime=False, **kw)


def test_pty_command_moves_the_robot_and_encoders_agree() -> None:
    with stepped_sim(arena=(3.0, 2.0), start_pose=(0.5, 1.0, 0.0)) as sim:
        with open_link(sim.port, initial_seq=SEQ_MAX - 1) as link:  # also crosses the seq wrap
            assert link.ping()
            hello = wait_for(link, lambda f: f["t"] == "hello")
            assert hello is not None and hello["ang"] == pytest.approx(
                [math.radians(a) for a in (-60, -30, 0, 30, 60)], abs=1e-6
            )
            assert hello["tpr"] == 360 and hello["wr"] == 0.02 and hello["wd_ms"] == 500
            x0 = sim.pose[0]
            for _ in range(5):  # 0.5 simulated s at 0.2 m/s, a command every 0.1 s
                assert link.send_command(0.2, 0.2)
                assert sim.advance(0.1) == 10
            assert link.stop()
            assert link.next_seq < 20  # wrapped past SEQ_MAX
            x, y, heading = sim.pose
            assert x - x0 == pytest.approx(0.2 * 0.5, abs=1e-9)
            assert y == pytest.approx(1.0) and heading == pytest.approx(0.0)
            assert sim.sim_time == pytest.approx(0.5)
            wheel_travel = (x - x0) / (2 * math.pi * 0.02) * 360
            enc_l, enc_r = sim.encoders
            assert enc_l == enc_r == math.floor(wheel_travel)
            # Stopped: the next telemetry reports the same counts, no watchdog, and no motion.
            sim.advance(0.05)
            state = wait_for(link, lambda f: is_state(f) and f["ms"] == 550)
            assert state is not None and (state["enc_l"], state["enc_r"]) == (enc_l, enc_r)
            assert not state["wd"] and sim.wheel_speeds == (0.0, 0.0) and sim.pose[0] == x
            assert link.stats["crc_errors"] == 0 and link.stats["failed"] == 0


def test_pty_corrupted_frames_are_counted_and_telemetry_continues() -> None:
    with stepped_sim() as sim, open_link(sim.port) as link:
        sim.advance(0.01)  # the first tick sends a state
        assert wait_for(link, is_state) is not None
        before = link.stats["crc_errors"]
        sim.corrupt_next(3)
        sim.advance(0.5)  # ten states at 20 Hz: the first three corrupted
        assert wait_for(link, lambda f: is_state(f) and f["ms"] == 500) is not None
        assert link.stats["crc_errors"] - before == 3 and sim.stats["corrupted"] == 3
        sim.advance(0.15)  # later telemetry still decodes
        assert wait_for(link, lambda f: is_state(f) and f["ms"] == 650) is not None
        assert link.stats["crc_errors"] - before == 3
    # A corrupted ack is recovered by the resend; the command still lands once. (Simulated time
    # stands still, so no telemetry: the next outgoing frame is surely the ack.)
    with stepped_sim() as sim, open_link(sim.port) as link:
        assert link.ping()
        before = link.stats
        sim.corrupt_next(1)
        assert link.send_command(0.1, 0.1)
        s = link.stats
        assert s["crc_errors"] - before["crc_errors"] == 1
        assert s["resent"] - before["resent"] >= 1 and s["timeouts"] - before["timeouts"] >= 1
        assert sim.wheel_speeds == (0.1, 0.1)
        assert sim.stats["duplicates"] >= 1 and sim.stats["applied"] == 2
        assert link.stop()


def test_pty_dropped_frames_make_the_host_resend() -> None:
    with stepped_sim() as sim, open_link(sim.port) as link:
        sim.drop_next(2)
        assert link.send_command(0.15, -0.15)
        s = link.stats
        assert s["resent"] >= 2 and s["timeouts"] >= 2 and s["acked"] == 1
        assert sim.wheel_speeds == (0.15, -0.15)
        assert sim.stats["dropped"] == 2 and sim.stats["applied"] == 1
        sim.drop_next(4)
        assert not link.ping()  # all four tries dropped: reported, not hidden
        assert link.stats["failed"] == 1
        assert link.stop()


def test_pty_watchdog_stops_a_silent_host() -> None:
    with stepped_sim(arena=(3.0, 2.0), start_pose=(0.5, 1.0, 0.0)) as sim:
        with open_link(sim.port) as link:
            assert link.send_command(0.2, 0.2)  # applied at simulated time 0
            sim.advance(0.49)  # 490 ms of host silence: still driving
            assert not sim.protocol.watchdog_tripped and sim.wheel_speeds == (0.2, 0.2)
            assert wait_for(link, lambda f: is_state(f) and f["ms"] == 450 and not f["wd"])
            sim.advance(0.01)  # the 500 ms tick (watchdog_s = 0.5): the motors stop on it
            assert sim.protocol.watchdog_tripped and sim.wheel_speeds == (0.0, 0.0)
            assert sim.stats["watchdog_trips"] == 1
            stopped = wait_for(link, lambda f: is_state(f) and f["wd"])
            assert stopped is not None and stopped["ms"] == 500
            # It moved on ticks 1..49 (10 ms each) and stood still on the 50th.
            x_stop = sim.pose[0]
            assert x_stop - 0.5 == pytest.approx(0.2 * 0.49, abs=1e-9)
            sim.advance(1.0)
            assert sim.pose[0] == x_stop and sim.stats["watchdog_trips"] == 1
            # The next command releases the motors.
            assert link.send_command(0.1, 0.1)
            assert not sim.protocol.watchdog_tripped and sim.wheel_speeds == (0.1, 0.1)
            sim.advance(0.05)
            assert wait_for(link, lambda f: is_state(f) and f["ms"] == 1550 and not f["wd"])
            assert sim.pose[0] == pytest.approx(x_stop + 0.1 * 0.05, abs=1e-9)
            assert link.stop()


def test_sim_realtime_ticks_follow_its_clock() -> None:
    """The real-time thread runs the ticks its clock says are due, catching up at most 10."""
    clock = FakeClock()
    tick = 1 / 64  # a binary fraction: the fake clock's sums are exact
    with SimulatedEsp32(physics_hz=64, telemetry_hz=16, clock=clock) as sim:
        assert wait_for_ticks(sim, 0)  # the clock stands still: so does the physics
        clock.advance(5 * tick)
        assert wait_for_ticks(sim, 5) and sim.sim_time == 5 * tick
        clock.advance(1.0)  # 64 ticks due: ten are run, then the schedule restarts from now
        assert wait_for_ticks(sim, 15) and sim.stats["overruns"] == 1
        clock.advance(2 * tick)
        assert wait_for_ticks(sim, 17) and sim.stats["overruns"] == 1


def wait_for_ticks(sim: SimulatedEsp32, n: int) -> bool:
    """Whether the thread reaches ``n`` ticks (and no more within a short grace) in WAIT_S."""
    end = time.monotonic() + WAIT_S
    while sim.stats["ticks"] < n and time.monotonic() < end:
        time.sleep(0.002)
    time.sleep(0.05)  # nothing more is due: it must not run further ticks
    return sim.stats["ticks"] == n


def test_pty_tof_against_a_wall_at_a_known_distance() -> None:
    with stepped_sim(arena=(1.8, 2.0), start_pose=(1.0, 1.0, 0.0)) as sim:
        with open_link(sim.port) as link:
            sim.advance(0.01)
            state = wait_for(link, is_state)
            assert state is not None
            expected = [1 / math.sin(math.pi / 3), 0.8 / math.cos(math.pi / 6), 0.8]
            expected += expected[1::-1]
            assert state["tof"] == pytest.approx(expected, abs=1e-3)
            assert state["tof"] == pytest.approx(sim.scan(), abs=1e-9)
    with stepped_sim(arena=(6.0, 6.0), start_pose=(3.0, 3.0, math.pi / 2)) as sim:
        with open_link(sim.port) as link:
            sim.advance(0.01)
            state = wait_for(link, is_state)
            assert state is not None and state["tof"] == [2.0] * 5  # no echo within range


# ------------------------------------------------------------------------ gripper in the simulator


class FakeGripper:
    """A world stub: records where the robot grabbed and released; ``reach`` decides each grab.

    Locked because the simulator calls it from its own thread while the test reads it.
    """

    def __init__(self, reach: bool = True) -> None:
        self.reach = reach
        self.grabs: list[tuple[float, float]] = []
        self.releases: list[tuple[float, float]] = []
        self._lock = threading.Lock()

    def grab(self, x: float, y: float) -> bool:
        with self._lock:
            self.grabs.append((x, y))
            return self.reach

    def release(self, x: float, y: float) -> None:
        with self._lock:
            self.releases.append((x, y))

    def calls(self) -> tuple[int, int]:
        with self._lock:
            return len(self.grabs), len(self.releases)


def next_state(link: SerialLink, sim: SimulatedEsp32) -> dict[str, Any] | None:
    """The ``state`` the next 50 simulated ms end with (frames already read predate it)."""
    link.poll()
    sim.advance(0.05)
    want = sim.last_state_seq
    return wait_for(link, lambda f: is_state(f) and f["seq"] == want)


def grip_frame(seq: int, close: bool) -> bytes:
    return encode({"seq": seq, "t": "grip", "close": close})


def test_sim_gripper_grabs_and_releases_once_per_seq() -> None:
    world = FakeGripper()
    sim = SimulatedEsp32(start_pose=(0.7, 0.4, 0.0), gripper=world)
    assert not sim.holding and not sim.gripper_closed
    sim.protocol.feed(grip_frame(1, True))
    sim.protocol.feed(grip_frame(1, True))  # a resend: acked, not applied, grab not called again
    assert world.grabs == [(0.7, 0.4)] and sim.holding and sim.gripper_closed
    sim.protocol.feed(grip_frame(2, True))  # closing while holding: nothing to grab
    assert world.calls() == (1, 0) and sim.holding
    sim.protocol.feed(grip_frame(3, False))
    sim.protocol.feed(grip_frame(3, False))
    assert world.releases == [(0.7, 0.4)] and not sim.holding and not sim.gripper_closed
    sim.protocol.feed(grip_frame(4, False))  # opening while empty: nothing to release
    assert world.calls() == (1, 1)
    assert sim.stats["duplicates"] == 2 and sim.stats["applied"] == 4
    # Without a gripper the grip frame is acked and ignored; holding stays False.
    bare = SimulatedEsp32()
    (ack,) = replies(bare.protocol.feed(grip_frame(1, True)))
    assert ack["ack"] == 1 and not bare.holding and bare.gripper_closed


def test_pty_gripper_grabs_and_releases_at_the_true_pose() -> None:
    world = FakeGripper()
    with stepped_sim(start_pose=(0.6, 0.8, 0.0), gripper=world) as sim:
        with open_link(sim.port) as link:
            assert link.ping()
            hello = wait_for(link, lambda f: f["t"] == "hello")
            assert hello is not None and hello["grip"] is True
            state = next_state(link, sim)
            assert state is not None and state["hold"] is False
            assert link.grip(True)
            assert world.grabs == [pytest.approx((0.6, 0.8))] and sim.holding
            state = next_state(link, sim)
            assert state is not None and state["hold"] is True
            # Carry it 0.2 m/s x 0.15 s further, stop, and release it there.
            for _ in range(3):
                assert link.send_command(0.2, 0.2)
                sim.advance(0.05)
            assert link.stop()
            assert link.grip(False)
            (released,) = world.releases
            assert released == pytest.approx(sim.pose[:2])
            assert released == pytest.approx((0.6 + 0.2 * 0.15, 0.8), abs=1e-9)
            state = next_state(link, sim)
            assert state is not None and state["hold"] is False and not sim.holding
            assert world.calls() == (1, 1) and link.stats["failed"] == 0


def test_pty_gripper_close_on_nothing_then_retry() -> None:
    world = FakeGripper(reach=False)
    with stepped_sim(gripper=world) as sim, open_link(sim.port) as link:
        assert link.grip(True)
        assert world.calls() == (1, 0) and sim.gripper_closed and not sim.holding
        state = next_state(link, sim)
        assert state is not None and state["hold"] is False
        world.reach = True  # an item came into reach: closing again (a new seq) re-tries
        assert link.grip(True)
        assert world.calls() == (2, 0) and sim.holding
        state = next_state(link, sim)
        assert state is not None and state["hold"] is True
    # A corrupted ack makes the host resend the same seq: the grab still happens once. (No
    # simulated time passes, so no telemetry: the corrupted frame is surely the ack.)
    world = FakeGripper()
    with stepped_sim(gripper=world) as sim, open_link(sim.port) as link:
        assert link.ping()
        sim.corrupt_next(1)
        assert link.grip(True)
        assert link.stats["resent"] >= 1 and sim.stats["duplicates"] >= 1
        assert world.calls() == (1, 0) and sim.holding


def test_pty_without_gripper_sends_neither_grip_nor_hold() -> None:
    with stepped_sim() as sim, open_link(sim.port) as link:
        assert link.ping()
        hello = wait_for(link, lambda f: f["t"] == "hello")
        assert hello is not None and "grip" not in hello
        assert link.grip(True)  # acked and ignored
        state = next_state(link, sim)
        assert state is not None and "hold" not in state and not sim.holding
