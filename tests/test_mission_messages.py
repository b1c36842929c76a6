"""Wire messages of Mission Control: round trips, the refusal table, fuzzing, rate limiting."""

from __future__ import annotations

import json
import math
from typing import Any

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stigmax.mission.messages import (
    ERROR_CODES,
    MAX_SEQ,
    PROTOCOL_VERSION,
    Ack,
    Bye,
    Control,
    Deposit,
    Error,
    Hello,
    Limits,
    MessageError,
    Patch,
    PatchRequest,
    RateLimiter,
    Telemetry,
    Welcome,
    decode_control_message,
    decode_robot_message,
    decode_server_message,
    encode,
)

LIMITS = Limits(arena_size=4.0, max_deposit=1.0, max_id_len=16, max_token_len=32)

VALID: dict[str, dict[str, Any]] = {
    "hello": {"type": "hello", "robot_id": "bot-1", "token": "s3cret", "protocol": 1},
    "telemetry": {
        "type": "telemetry",
        "seq": 7,
        "t": 12.5,
        "x": 1.0,
        "y": 2.0,
        "heading": 0.5,
        "carrying": False,
        "v": 0.2,
        "omega": -0.1,
    },
    "deposit": {"type": "deposit", "seq": 8, "x": 3.0, "y": 0.5, "amount": 0.25},
    "patch_request": {"type": "patch_request", "seq": 9},
    "bye": {"type": "bye"},
}


def _with(kind: str, **changes: Any) -> bytes:
    msg = dict(VALID[kind])
    for key, value in changes.items():
        if value is _DROP:
            del msg[key]
        else:
            msg[key] = value
    return json.dumps(msg).encode()


_DROP = object()


def _raw(text: str) -> bytes:
    return text.encode()


# ----------------------------------------------------------------------------- round trips

ROBOT_MESSAGES = [
    Hello(robot_id="bot-1", token="s3cret", protocol=PROTOCOL_VERSION),
    Telemetry(seq=0, t=0.0, x=0.0, y=4.0, heading=-3.0, carrying=True, v=-1.0, omega=2.0),
    Deposit(seq=MAX_SEQ, x=4.0, y=0.0, amount=1.0),
    PatchRequest(seq=3),
    Bye(),
]

SERVER_MESSAGES = [
    Welcome(robot_id="bot-1", arena_size=4.0, grid_size=64, patch_radius=2, tick_hz=10.0),
    Ack(seq=12),
    Patch(tick=5, x0=-1, y0=3, size=2, values=[0.0, 0.5, 1.5, 2.0]),
    Error(code="out_of_range", message="deposit.x = 9.0 is out of range", field="x"),
    Error(code="bad_json", message="not JSON"),
]


@pytest.mark.parametrize("msg", ROBOT_MESSAGES, ids=lambda m: type(m).__name__)
def test_robot_messages_round_trip(msg: Any) -> None:
    data = encode(msg)
    assert json.loads(data)["type"] == msg.__struct_config__.tag
    assert decode_robot_message(data, LIMITS) == msg
    assert decode_robot_message(data.decode(), LIMITS) == msg  # text frames too
    assert decode_robot_message(bytearray(data), LIMITS) == msg
    assert decode_robot_message(memoryview(data), LIMITS) == msg


@pytest.mark.parametrize("msg", SERVER_MESSAGES, ids=lambda m: type(m).__name__)
def test_server_messages_round_trip(msg: Any) -> None:
    assert decode_server_message(encode(msg)) == msg


def test_control_round_trip_and_refusals() -> None:
    for action in ("start", "stop", "reset"):
        msg = Control(action=action, token="op")
        assert decode_control_message(encode(msg), LIMITS) == msg
    with pytest.raises(MessageError) as e:
        decode_control_message(b'{"type":"control","action":"jump","token":"op"}', LIMITS)
    assert (e.value.code, e.value.field) == ("out_of_range", "action")
    assert "jump" in e.value.message and "'reset'" in e.value.message
    with pytest.raises(MessageError) as e:
        decode_control_message(b'{"type":"control","action":1,"token":"op"}', LIMITS)
    assert (e.value.code, e.value.field) == ("bad_type", "action")
    with pytest.raises(MessageError) as e:  # a robot message is not an operator message
        decode_control_message(encode(Bye()), LIMITS)
    assert e.value.code == "unknown_type"
    with pytest.raises(MessageError) as e:
        decode_robot_message(encode(Control(action="stop", token="op")), LIMITS)
    assert e.value.code == "unknown_type"
    with pytest.raises(MessageError) as e:
        decode_control_message(b'{"type":"control","action":"stop","token":""}', LIMITS)
    assert (e.value.code, e.value.field) == ("unauthenticated", "token")
    for no_token in (b'{"type":"control","action":"stop"}', b'{"type":"control","token":null}'):
        with pytest.raises(MessageError) as e:  # before any other field is looked at
            decode_control_message(no_token, LIMITS)
        assert (e.value.code, e.value.field) == ("unauthenticated", "token")


def test_accepted_edges_and_normalisation() -> None:
    # ints are fine for floats; the arena bounds and max_deposit are inclusive
    d = decode_robot_message(b'{"type":"deposit","seq":0,"x":0,"y":4,"amount":1}', LIMITS)
    assert d == Deposit(seq=0, x=0.0, y=4.0, amount=1.0)
    assert isinstance(d.x, float)
    tel = decode_robot_message(_with("telemetry", heading=3 * math.pi + 0.25), LIMITS)
    assert isinstance(tel, Telemetry)
    assert tel.heading == pytest.approx(-math.pi + 0.25)
    assert -math.pi <= tel.heading <= math.pi
    # key order does not matter, "type" may come last
    assert decode_robot_message(b'{"seq":3,"type":"patch_request"}', LIMITS) == PatchRequest(3)


# ----------------------------------------------------------------------------- refusals

BIG = "é" * (LIMITS.max_bytes // 2 + 10)  # fewer characters than max_bytes, more bytes

REFUSED: list[tuple[str, bytes | str, str, str | None]] = [
    # (id, frame, code, field)
    ("oversized", b'{"type":"bye"' + b" " * 5000 + b"}", "too_large", None),
    ("oversized-garbage", b"\xff" * 5000, "too_large", None),
    (
        "oversized-utf8-text",
        json.dumps({"type": "bye", "x": BIG}, ensure_ascii=False),
        "too_large",
        None,
    ),
    ("oversized-text", "x" * 5000, "too_large", None),
    ("empty", b"", "bad_json", None),
    ("truncated", b'{"type":"deposit","seq":1', "bad_json", None),
    ("trailing-comma", b'{"type":"bye",}', "bad_json", None),
    ("not-utf8", b'{"type":"bye","x":"\xff"}', "bad_json", None),
    (
        "nan-literal",
        _raw('{"type":"deposit","seq":1,"x":NaN,"y":1,"amount":0.5}'),
        "bad_json",
        None,
    ),
    ("deep-nesting", b"[" * 1500 + b"]" * 1500, "bad_json", None),
    ("array", b"[1, 2]", "bad_type", None),
    ("string", b'"hello"', "bad_type", None),
    ("null", b"null", "bad_type", None),
    ("type-not-string", b'{"type": 5}', "bad_type", "type"),
    ("no-type", b'{"seq": 1}', "missing_field", "type"),
    ("unknown-type", b'{"type": "teleport"}', "unknown_type", "type"),
    ("server-type-from-robot", encode(Ack(seq=1)), "unknown_type", "type"),
    ("type-case", b'{"type": "Hello"}', "unknown_type", "type"),
    ("unknown-field", _with("deposit", z=1.0), "unknown_field", "z"),
    ("unknown-field-bye", _with("bye", reason="done"), "unknown_field", "reason"),
    ("missing-amount", _with("deposit", amount=_DROP), "missing_field", "amount"),
    ("missing-carrying", _with("telemetry", carrying=_DROP), "missing_field", "carrying"),
    ("missing-token", _with("hello", token=_DROP), "missing_field", "token"),
    ("seq-string", _with("deposit", seq="8"), "bad_type", "seq"),
    ("seq-float", _with("deposit", seq=8.0), "bad_type", "seq"),
    ("seq-bool", _with("patch_request", seq=True), "bad_type", "seq"),
    ("x-string", _with("deposit", x="1.0"), "bad_type", "x"),
    ("x-bool", _with("deposit", x=True), "bad_type", "x"),
    ("x-null", _with("telemetry", x=None), "bad_type", "x"),
    ("carrying-int", _with("telemetry", carrying=1), "bad_type", "carrying"),
    ("robot-id-int", _with("hello", robot_id=5), "bad_type", "robot_id"),
    ("protocol-float", _with("hello", protocol=1.5), "bad_type", "protocol"),
    (
        "x-overflow",
        _raw('{"type":"deposit","seq":1,"x":1e999,"y":1,"amount":0.5}'),
        "not_finite",
        "x",
    ),
    ("infinity-literal", _with("deposit", amount=-math.inf), "bad_json", None),
    (
        "amount-overflow",
        _raw('{"type":"deposit","seq":1,"x":1,"y":1,"amount":-1e400}'),
        "not_finite",
        "amount",
    ),
    (
        "t-overflow",
        _raw(json.dumps(VALID["telemetry"]).replace("12.5", "2e308")),
        "not_finite",
        "t",
    ),
    ("x-huge-int", _with("deposit", x=10**400), "not_finite", "x"),
    ("x-negative", _with("deposit", x=-0.01), "out_of_range", "x"),
    ("x-beyond", _with("deposit", x=4.01), "out_of_range", "x"),
    ("y-beyond", _with("telemetry", y=5), "out_of_range", "y"),
    ("amount-zero", _with("deposit", amount=0.0), "out_of_range", "amount"),
    ("amount-negative", _with("deposit", amount=-0.5), "out_of_range", "amount"),
    ("amount-too-big", _with("deposit", amount=1.01), "out_of_range", "amount"),
    ("seq-negative", _with("deposit", seq=-1), "out_of_range", "seq"),
    ("seq-too-big", _with("patch_request", seq=MAX_SEQ + 1), "out_of_range", "seq"),
    ("seq-huge", _with("telemetry", seq=10**30), "out_of_range", "seq"),
    ("t-negative", _with("telemetry", t=-1.0), "out_of_range", "t"),
    ("v-too-fast", _with("telemetry", v=-5.5), "out_of_range", "v"),
    ("omega-too-fast", _with("telemetry", omega=21.0), "out_of_range", "omega"),
    ("robot-id-long", _with("hello", robot_id="r" * 17), "too_long", "robot_id"),
    ("token-long", _with("hello", token="t" * 33), "too_long", "token"),
    ("robot-id-empty", _with("hello", robot_id=""), "bad_value", "robot_id"),
    ("robot-id-space", _with("hello", robot_id="bot 1"), "bad_value", "robot_id"),
    ("token-empty", _with("hello", token=""), "bad_value", "token"),
    ("protocol", _with("hello", protocol=2), "unsupported_protocol", "protocol"),
]


@pytest.mark.parametrize(
    ("data", "code", "field"), [r[1:] for r in REFUSED], ids=[r[0] for r in REFUSED]
)
def test_refused(data: bytes | str, code: str, field: str | None) -> None:
    with pytest.raises(MessageError) as info:
        decode_robot_message(data, LIMITS)
    err = info.value
    assert err.code == code, err.message
    assert err.code in ERROR_CODES
    assert err.field == field
    assert str(err) == err.message
    if field is not None:
        assert field in err.message  # the human message names the field...
    if code in ("out_of_range", "too_long", "too_large", "unknown_type", "unsupported_protocol"):
        assert "allowed" in err.message  # ...and what is allowed
    wire = err.to_error()
    assert decode_server_message(encode(wire)) == Error(code=code, message=err.message, field=field)


def test_out_of_range_message_names_value_and_limit() -> None:
    with pytest.raises(MessageError) as info:
        decode_robot_message(_with("deposit", amount=1.5), LIMITS)
    assert "deposit.amount = 1.5" in info.value.message
    assert "max_deposit=1.0" in info.value.message
    with pytest.raises(MessageError) as info:
        decode_robot_message(_with("deposit", x=9.0), LIMITS)
    assert "9.0" in info.value.message and "arena_size=4.0" in info.value.message


def test_size_is_checked_before_parsing(monkeypatch: pytest.MonkeyPatch) -> None:
    import stigmax.mission.messages as messages

    class Exploding:
        def decode(self, data: bytes) -> Any:
            raise AssertionError("parsed an oversized frame")

    monkeypatch.setattr(messages, "_raw_decoder", Exploding())
    with pytest.raises(MessageError) as info:
        decode_robot_message(b"{" * (LIMITS.max_bytes + 1), LIMITS)
    assert info.value.code == "too_large"
    # exactly max_bytes is allowed (and reaches the parser)
    with pytest.raises(AssertionError):
        decode_robot_message(b" " * LIMITS.max_bytes, LIMITS)


def test_misuse_raises_plain_errors() -> None:
    with pytest.raises(TypeError):
        decode_robot_message(42, LIMITS)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown error code"):
        MessageError("oops", "no such code")
    with pytest.raises(ValueError, match="arena_size"):
        Limits(arena_size=0.0)
    with pytest.raises(ValueError, match="arena_size"):
        Limits(arena_size=math.nan)
    with pytest.raises(ValueError, match="max_bytes"):
        Limits(arena_size=1.0, max_bytes=0)
    with pytest.raises(ValueError, match="needs"):
        Patch(tick=0, x0=0, y0=0, size=2, values=[1.0])
    with pytest.raises(MessageError) as info:
        decode_server_message(b'{"type":"patch","tick":0,"x0":0,"y0":0,"size":2,"values":[1]}')
    assert info.value.code == "bad_type"
    with pytest.raises(MessageError) as info:
        decode_server_message(b"{")
    assert info.value.code == "bad_json"
    with pytest.raises(MessageError) as info:
        decode_server_message(b'{"type":"ack","seq":1,"extra":2}')
    assert info.value.code == "bad_type"


# ----------------------------------------------------------------------------- fuzzing


def _assert_valid(msg: Any) -> None:
    """Whatever the decoder lets through satisfies every documented invariant."""
    assert isinstance(msg, Hello | Telemetry | Deposit | PatchRequest | Bye)
    for name in msg.__struct_fields__:
        value = getattr(msg, name)
        if isinstance(value, float):
            assert math.isfinite(value)
    if hasattr(msg, "seq"):
        assert type(msg.seq) is int and 0 <= msg.seq <= MAX_SEQ
    if hasattr(msg, "x"):
        assert 0.0 <= msg.x <= LIMITS.arena_size and 0.0 <= msg.y <= LIMITS.arena_size
    if isinstance(msg, Deposit):
        assert 0.0 < msg.amount <= LIMITS.max_deposit
    if isinstance(msg, Telemetry):
        assert type(msg.carrying) is bool
        assert -math.pi <= msg.heading <= math.pi
    if isinstance(msg, Hello):
        assert 1 <= len(msg.robot_id) <= LIMITS.max_id_len
        assert 1 <= len(msg.token) <= LIMITS.max_token_len
    # and it survives a round trip unchanged
    assert decode_robot_message(encode(msg), LIMITS) == msg


def _decode_or_refuse(data: bytes | str) -> None:
    try:
        msg = decode_robot_message(data, LIMITS)
    except MessageError as e:
        assert e.code in ERROR_CODES
        assert e.message
    else:
        _assert_valid(msg)


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=5), children, max_size=3)
    ),
    max_leaves=8,
)
field_names = st.sampled_from(sorted({k for v in VALID.values() for k in v} | {"type", "zz"}))


@st.composite
def mutated_messages(draw: st.DrawFn) -> bytes:
    msg = dict(draw(st.sampled_from(list(VALID.values()))))
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["drop", "set", "tag", "numeric"]))
        key = draw(field_names)
        if op == "drop":
            msg.pop(key, None)
        elif op == "set":
            msg[key] = draw(json_values)
        elif op == "tag":
            msg["type"] = draw(st.sampled_from([*VALID, "ack", "control", ""]))
        else:
            msg[key] = draw(st.floats(-10, 10) | st.integers(-10, 10))
    return json.dumps(msg).encode()


@st.composite
def byte_mutations(draw: st.DrawFn) -> bytes:
    data = bytearray(json.dumps(draw(st.sampled_from(list(VALID.values())))).encode())
    for _ in range(draw(st.integers(1, 4))):
        pos = draw(st.integers(0, len(data)))
        op = draw(st.sampled_from(["flip", "insert", "delete"]))
        if op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=4))
        elif data and pos < len(data):
            if op == "flip":
                data[pos] = draw(st.integers(0, 255))
            else:
                del data[pos]
    return bytes(data)


FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(st.binary(max_size=300))
def test_fuzz_arbitrary_bytes(data: bytes) -> None:
    _decode_or_refuse(data)


@FUZZ
@given(st.text(max_size=300))
def test_fuzz_arbitrary_text(data: str) -> None:
    _decode_or_refuse(data)


@FUZZ
@given(mutated_messages())
def test_fuzz_mutated_messages(data: bytes) -> None:
    _decode_or_refuse(data)


@FUZZ
@given(byte_mutations())
def test_fuzz_byte_mutations(data: bytes) -> None:
    _decode_or_refuse(data)


@settings(max_examples=200, deadline=None)
@given(
    seq=st.integers(0, MAX_SEQ),
    x=st.floats(0, 4),
    y=st.floats(0, 4),
    amount=st.floats(0, 1, exclude_min=True),
)
def test_every_valid_deposit_is_accepted(seq: int, x: float, y: float, amount: float) -> None:
    msg = Deposit(seq=seq, x=x, y=y, amount=amount)
    assert decode_robot_message(encode(msg), LIMITS) == msg


def test_lone_surrogate_text_is_refused_not_crashing() -> None:
    with pytest.raises(MessageError) as info:
        decode_robot_message('{"type":"bye","x":"\ud800"}', LIMITS)
    assert info.value.code == "bad_json"


# ----------------------------------------------------------------------------- rate limiting


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_rate_limiter_burst_then_refill() -> None:
    clock = FakeClock()
    limiter = RateLimiter(rate_hz=2.0, burst=3, clock=clock)
    assert [limiter.allow() for _ in range(4)] == [True, True, True, False]
    clock.now += 0.25  # half a token
    assert not limiter.allow()
    clock.now += 0.25  # now one token
    assert limiter.allow()
    assert not limiter.allow()
    clock.now += 100.0  # refills to the burst, not beyond
    assert limiter.tokens == pytest.approx(3.0)
    assert [limiter.allow() for _ in range(4)] == [True, True, True, False]


def test_rate_limiter_sustained_rate_and_backwards_clock() -> None:
    clock = FakeClock()
    limiter = RateLimiter(rate_hz=10.0, burst=1, clock=clock)
    allowed = 0
    for _ in range(1000):  # 1000 attempts over 10 s at 100 Hz
        clock.now += 0.01
        allowed += limiter.allow()
    assert allowed == pytest.approx(100, abs=2)
    clock.now -= 50.0  # a clock stepping back must not mint tokens
    assert not limiter.allow()
    clock.now += 0.05  # still behind the last reading
    assert not limiter.allow()


def test_rate_limiter_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        RateLimiter(rate_hz=0.0, burst=1)
    with pytest.raises(ValueError):
        RateLimiter(rate_hz=math.inf, burst=1)
    with pytest.raises(ValueError):
        RateLimiter(rate_hz=1.0, burst=0)
    with pytest.raises(ValueError):
        RateLimiter(rate_hz=1.0, burst=True)  # type: ignore[arg-type]


def test_messages_are_immutable_and_strict_structs() -> None:
    msg = Deposit(seq=1, x=1.0, y=1.0, amount=0.5)
    with pytest.raises(AttributeError):
        msg.x = 2.0  # type: ignore[misc]
    assert msgspec.json.decode(encode(msg)) == {
        "type": "deposit",
        "seq": 1,
        "x": 1.0,
        "y": 1.0,
        "amount": 0.5,
    }
