"""Wire messages of Mission Control: the schema, the strict decoder and the rate limiter.

One JSON object per WebSocket frame, tagged by its ``"type"`` key; anything malformed or out of
range is refused with a :class:`MessageError` naming the field. Every message, its fields, the
coordinates, the error codes and the close codes are described in docs/protocol.md.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, Literal, get_args, get_origin

import msgspec

__all__ = [
    "CLOSE_CODES",
    "ERROR_CODES",
    "MAX_SEQ",
    "PROTOCOL_VERSION",
    "REPLACED_CLOSE_CODE",
    "UNSUPPORTED_PROTOCOL_CLOSE_CODE",
    "Ack",
    "Bye",
    "Control",
    "Deposit",
    "Error",
    "Hello",
    "Limits",
    "Message",
    "MessageError",
    "OperatorMessage",
    "Patch",
    "PatchRequest",
    "RateLimiter",
    "RobotMessage",
    "ServerMessage",
    "Telemetry",
    "Welcome",
    "decode_control_message",
    "decode_robot_message",
    "decode_server_message",
    "encode",
]

PROTOCOL_VERSION: Final = 1
"""The protocol version this module implements; ``Hello.protocol`` must equal it."""

MAX_SEQ: Final = 2**63 - 1
"""Largest sequence number: it must fit an SQLite INTEGER in the deposit log."""

ERROR_CODES: Final[dict[str, str]] = {
    "too_large": "the frame is longer than Limits.max_bytes (checked before parsing)",
    "bad_json": "not UTF-8 JSON, or nested too deeply",
    "bad_type": "not a JSON object, or a field has the wrong JSON type",
    "unknown_type": "the 'type' key names no message of this direction",
    "unknown_field": "a key that the message does not have",
    "missing_field": "a required key (or 'type') is absent",
    "not_finite": "a number is NaN or infinite",
    "out_of_range": "a number or choice outside what is allowed (arena, amount, speed, seq...)",
    "too_long": "a string longer than its limit",
    "bad_value": "a string that is empty or has characters that are not allowed",
    "unsupported_protocol": "Hello.protocol is not PROTOCOL_VERSION",
    "unauthenticated": (
        "unknown robot id or wrong token, a message before a successful hello, or a control "
        "without the right operator token"
    ),
    "rate_limited": "the robot sends faster than its token bucket allows; the message is dropped",
}
"""The fixed set of error codes, with what each means. Robots may switch on these strings."""

REPLACED_CLOSE_CODE: Final = 4001
"""Close code of a robot connection that a newer authenticated connection of the same robot id
took over; a client closed with it must not reconnect (the two would evict each other forever)."""

UNSUPPORTED_PROTOCOL_CLOSE_CODE: Final = 4002
"""Close code after an ``unsupported_protocol`` hello: this server speaks another version, so no
later frame of the connection can succeed; a client should not retry with the same version."""

CLOSE_CODES: Final[dict[int, str]] = {
    1000: "normal closure: the robot said bye",
    1001: "going away: the server is stopping (robots reconnect)",
    1008: "policy violation: unauthenticated (no valid hello), or a path with no endpoint",
    1009: "message too big: a frame beyond the transport cap, closed before it is read",
    1011: "internal error: an exception in this connection's handler (logged), keepalive timeout",
    REPLACED_CLOSE_CODE: "replaced: a newer connection of the same robot id took over",
    UNSUPPORTED_PROTOCOL_CLOSE_CODE: "unsupported protocol: the hello names another version",
}
"""Every WebSocket close code Mission Control sends (the server's side of the connection), with
what it means (docs/protocol.md); ``websockets`` itself sends 1001 (server stopping), 1009 (frame
too big) and 1011 on a keepalive timeout."""

_ROBOT_ID = re.compile(r"[A-Za-z0-9_.:-]+")
_REPR_MAX = 40


class MessageError(ValueError):
    """A refused message: ``code`` (one of :data:`ERROR_CODES`), human ``message``, ``field``.

    A ValueError so that callers that only care about "bad input" can catch that; the server
    turns it into an :class:`Error` frame with :meth:`to_error`.
    """

    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"unknown error code {code!r}; known: {sorted(ERROR_CODES)}")
        super().__init__(message)
        self.code = code
        self.message = message
        self.field = field

    def to_error(self) -> Error:
        """The wire message that tells the robot what was wrong."""
        return Error(code=self.code, message=self.message, field=self.field)

    def __repr__(self) -> str:
        return f"MessageError({self.code!r}, {self.message!r}, field={self.field!r})"


class _Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="type"):
    """Common config: immutable, strict, tagged by the ``"type"`` key."""


# --------------------------------------------------------------------------- robot -> server


class Hello(_Message, tag="hello"):
    """First frame of a connection: who the robot is and its secret. Answered by Welcome."""

    robot_id: str
    """1..max_id_len characters from [A-Za-z0-9_.:-]."""
    token: str
    """The robot's secret, 1..max_token_len characters; compared by the server."""
    protocol: int
    """The protocol version the robot speaks; must equal PROTOCOL_VERSION."""


class Telemetry(_Message, tag="telemetry"):
    """The robot's pose and motion; logged and answered with the robot's Patch."""

    seq: int
    """Robot message counter, 0..MAX_SEQ."""
    t: float
    """Robot clock in s, finite and ≥ 0 (only compared with the same robot's samples)."""
    x: float
    """Position in m, arena frame, in [0, arena_size]."""
    y: float
    """Position in m, arena frame, in [0, arena_size]."""
    heading: float
    """rad counter-clockwise from +x; any finite value, normalised to [-π, π] on decode."""
    carrying: bool
    """Whether the robot holds an item."""
    v: float
    """Forward speed in m/s, |v| ≤ max_speed (negative: reversing)."""
    omega: float
    """Turn rate in rad/s, |omega| ≤ max_turn_rate."""


class Deposit(_Message, tag="deposit"):
    """Lay pheromone at (x, y); acked once durable, resent with the same seq until acked."""

    seq: int
    """Robot message counter, 0..MAX_SEQ; (robot_id, seq) identifies the deposit."""
    x: float
    """Position in m, in [0, arena_size]."""
    y: float
    """Position in m, in [0, arena_size]."""
    amount: float
    """Pheromone to add, 0 < amount ≤ max_deposit (field units)."""


class PatchRequest(_Message, tag="patch_request"):
    """Optional: ask for the local patch now."""

    seq: int
    """Robot message counter, 0..MAX_SEQ."""


class Bye(_Message, tag="bye"):
    """Orderly disconnect."""


# --------------------------------------------------------------------------- server -> robot


class Welcome(_Message, tag="welcome"):
    """Accepts a Hello and gives the geometry needed to read patches."""

    robot_id: str
    """The robot id the server authenticated."""
    arena_size: float
    """Side of the square arena in m."""
    grid_size: int
    """Cells per side of the pheromone grid."""
    patch_radius: int
    """Patches are (2·patch_radius + 1)² cells centred on the robot's cell."""
    tick_hz: float
    """Field ticks (deposit/evaporation/diffusion steps) per second."""
    neighbour_radius: float | None = None
    """Range in m of the neighbour count sent with each patch (None: the server sends none)."""


class Ack(_Message, tag="ack"):
    """The deposit with this seq is durable; the robot may forget it."""

    seq: int
    """The acknowledged Deposit.seq."""


class Patch(_Message, tag="patch"):
    """The local square of the field around the robot, row-major; outside cells read 0.0."""

    tick: int
    """Field tick the values belong to."""
    x0: int
    """Column of the first cell (may be negative near the wall)."""
    y0: int
    """Row of the first cell (may be negative near the wall)."""
    size: int
    """Cells per side of the patch, ≥ 1."""
    values: list[float]
    """size·size values; values[r·size + k] is cell (y0 + r, x0 + k)."""
    neighbours: int = 0
    """Other connected robots within the server's ``neighbour_radius`` of this one (from their
    latest telemetry): the simulator's neighbour-count feature, which a robot cannot sense."""
    nearest: float | None = None
    """Distance in m to the nearest other robot within ``neighbour_radius``, None if none."""

    def __post_init__(self) -> None:
        """A patch whose values do not fill the square is a server bug; refuse to build it."""
        if self.size < 1 or len(self.values) != self.size * self.size:
            raise ValueError(
                f"patch of size {self.size} needs {self.size}² values, got {len(self.values)}"
            )


class Error(_Message, tag="error"):
    """A refused message: machine-readable code, human message, offending field."""

    code: str
    """One of ERROR_CODES."""
    message: str
    """For humans: names the field, the value and what is allowed."""
    field: str | None = None
    """The offending key, or None when the whole frame is at fault."""


# --------------------------------------------------------------------------- operator -> server


class Control(_Message, tag="control"):
    """Dashboard control of the mission."""

    action: Literal["start", "stop", "reset"]
    """start/stop the field tick, or reset the field to zero."""
    token: str
    """The operator secret, 1..max_token_len characters."""


RobotMessage = Hello | Telemetry | Deposit | PatchRequest | Bye
ServerMessage = Welcome | Ack | Patch | Error
OperatorMessage = Control
Message = RobotMessage | ServerMessage | OperatorMessage


@dataclass(frozen=True)
class Limits:
    """What the decoder allows; built once from the mission config."""

    arena_size: float
    """Side of the square arena in m; positions must lie in [0, arena_size]."""
    max_bytes: int = 4096
    """Longest accepted frame in bytes (UTF-8), checked before parsing."""
    max_deposit: float = 1.0
    """Largest Deposit.amount."""
    max_id_len: int = 64
    """Longest robot id, in characters."""
    max_token_len: int = 256
    """Longest token, in characters."""
    max_speed: float = 5.0
    """Largest |Telemetry.v| in m/s."""
    max_turn_rate: float = 20.0
    """Largest |Telemetry.omega| in rad/s."""

    def __post_init__(self) -> None:
        for name in ("arena_size", "max_deposit", "max_speed", "max_turn_rate"):
            value = getattr(self, name)
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            if not (ok and math.isfinite(value) and value > 0):
                raise ValueError(f"Limits.{name} must be a finite number > 0, got {value!r}")
        for name in ("max_bytes", "max_id_len", "max_token_len"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"Limits.{name} must be an int >= 1, got {value!r}")


# --------------------------------------------------------------------------- decoding

_raw_decoder = msgspec.json.Decoder(float_hook=float)  # 1e999 -> inf, caught as not_finite
_server_decoder = msgspec.json.Decoder(ServerMessage)
_encoder = msgspec.json.Encoder()


@dataclass(frozen=True)
class _Field:
    name: str
    type: Any
    required: bool


def _fields_of(cls: type[_Message]) -> tuple[_Field, ...]:
    return tuple(_Field(f.name, f.type, f.required) for f in msgspec.structs.fields(cls))


def _table(*classes: type[_Message]) -> dict[str, tuple[type[_Message], tuple[_Field, ...]]]:
    return {str(cls.__struct_config__.tag): (cls, _fields_of(cls)) for cls in classes}


_ROBOT_TABLE = _table(Hello, Telemetry, Deposit, PatchRequest, Bye)
_OPERATOR_TABLE = _table(Control)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= _REPR_MAX else text[: _REPR_MAX - 3] + "..."


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    return "object"


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    names = {bool: "boolean", int: "integer", float: "number", str: "string"}
    if tp in names:
        return names[tp]
    if get_args(tp):
        return " or ".join(_type_name(a) for a in get_args(tp))
    return "null" if tp is type(None) else getattr(tp, "__name__", str(tp))


def _parse(data: bytes | bytearray | memoryview | str, limits: Limits) -> Any:
    """Size check first (a huge frame must cost nothing), then UTF-8 JSON to Python objects."""
    raw = _sized_bytes(data, limits)
    try:
        return _raw_decoder.decode(raw)
    except msgspec.DecodeError as e:
        raise MessageError("bad_json", f"message is not valid JSON: {e}") from None
    except RecursionError:
        raise MessageError("bad_json", "message is nested too deeply") from None


def _sized_bytes(data: bytes | bytearray | memoryview | str, limits: Limits) -> bytes:
    """The frame as UTF-8 bytes, refused ``too_large`` before anything else is done with it."""
    if isinstance(data, str):
        if len(data) > limits.max_bytes:  # each character is at least one UTF-8 byte
            raise MessageError("too_large", _too_large(len(data), limits, "at least "))
        try:
            raw = data.encode("utf-8")
        except UnicodeEncodeError as e:
            raise MessageError("bad_json", f"message is not valid Unicode text: {e}") from None
    elif isinstance(data, bytes | bytearray | memoryview):
        raw = bytes(data)
    else:
        raise TypeError(f"expected bytes or str, got {type(data).__name__}")
    if len(raw) > limits.max_bytes:
        raise MessageError("too_large", _too_large(len(raw), limits, ""))
    return raw


def _too_large(n: int, limits: Limits, qualifier: str) -> str:
    return f"message is {qualifier}{n} bytes; allowed at most max_bytes={limits.max_bytes}"


def _structure(obj: Any, table: dict[str, tuple[type[_Message], tuple[_Field, ...]]]) -> _Message:
    """Checks the shape (object, type, keys, JSON types) and builds the struct."""
    if not isinstance(obj, dict):
        raise MessageError(
            "bad_type", f"message must be a JSON object, got a JSON {_json_type(obj)}"
        )
    if "type" not in obj:
        raise MessageError(
            "missing_field", f"message has no 'type'; allowed: {sorted(table)}", "type"
        )
    tag = obj["type"]
    if not isinstance(tag, str):
        raise MessageError(
            "bad_type", f"type must be a string, got a JSON {_json_type(tag)} {_show(tag)}", "type"
        )
    if tag not in table:
        raise MessageError(
            "unknown_type", f"type {_show(tag)} is unknown; allowed: {sorted(table)}", "type"
        )
    cls, fields = table[tag]
    known = {f.name for f in fields}
    unknown = sorted(k for k in obj if k != "type" and k not in known)
    if unknown:
        raise MessageError(
            "unknown_field",
            f"{tag}.{unknown[0]} is not a field of {tag}; allowed: {sorted(known)}",
            unknown[0],
        )
    values: dict[str, Any] = {}
    for f in fields:
        if f.name not in obj:
            if f.required:
                raise MessageError(
                    "missing_field", f"{tag}.{f.name} is missing (a {_type_name(f.type)})", f.name
                )
            continue
        value = obj[f.name]
        try:
            values[f.name] = msgspec.convert(value, f.type, strict=True)
        except msgspec.ValidationError:
            if f.type is float and isinstance(value, int) and not isinstance(value, bool):
                raise MessageError(  # an integer literal too large for a float, like 1e999
                    "not_finite",
                    f"{tag}.{f.name} = {_show(value)} overflows a float; allowed: a finite number",
                    f.name,
                ) from None
            if get_origin(f.type) is Literal and isinstance(value, str):
                raise MessageError(
                    "out_of_range",
                    f"{tag}.{f.name} = {_show(value)} is not allowed; "
                    f"allowed: {_type_name(f.type)}",
                    f.name,
                ) from None
            raise MessageError(
                "bad_type",
                f"{tag}.{f.name} must be a {_type_name(f.type)}, "
                f"got a JSON {_json_type(value)} {_show(value)}",
                f.name,
            ) from None
        if isinstance(values[f.name], float) and not math.isfinite(values[f.name]):
            raise MessageError(
                "not_finite",
                f"{tag}.{f.name} = {values[f.name]!r} is not finite; allowed: a finite number",
                f.name,
            )
    return cls(**values)


def _tag(msg: _Message) -> str:
    return str(msg.__struct_config__.tag)


def _check_range(msg: _Message, name: str, lo: float, hi: float, what: str) -> None:
    value = getattr(msg, name)
    if not lo <= value <= hi:
        raise MessageError(
            "out_of_range",
            f"{_tag(msg)}.{name} = {_show(value)} is out of range; allowed: {what}",
            name,
        )


def _check_seq(msg: _Message) -> None:
    _check_range(msg, "seq", 0, MAX_SEQ, f"an integer in [0, {MAX_SEQ}]")


def _check_position(msg: _Message, limits: Limits) -> None:
    for name in ("x", "y"):
        _check_range(msg, name, 0.0, limits.arena_size, f"[0, arena_size={limits.arena_size}] (m)")


def _check_string(msg: _Message, name: str, max_len: int, limit_name: str) -> None:
    value = getattr(msg, name)
    if len(value) > max_len:
        raise MessageError(
            "too_long",
            f"{_tag(msg)}.{name} is {len(value)} characters; allowed at most "
            f"{limit_name}={max_len}",
            name,
        )
    if not value:
        raise MessageError(
            "bad_value", f"{_tag(msg)}.{name} is empty; allowed: 1+ characters", name
        )


def _check_semantics(msg: _Message, limits: Limits) -> _Message:
    """Ranges and limits that depend on the mission; returns the (possibly normalised) message."""
    if isinstance(msg, Hello):
        _check_string(msg, "robot_id", limits.max_id_len, "max_id_len")
        if not _ROBOT_ID.fullmatch(msg.robot_id):
            raise MessageError(
                "bad_value",
                f"hello.robot_id = {_show(msg.robot_id)} has characters that are not allowed; "
                "allowed: [A-Za-z0-9_.:-]",
                "robot_id",
            )
        _check_string(msg, "token", limits.max_token_len, "max_token_len")
        if msg.protocol != PROTOCOL_VERSION:
            raise MessageError(
                "unsupported_protocol",
                f"hello.protocol = {_show(msg.protocol)} is not supported; "
                f"allowed: {PROTOCOL_VERSION}",
                "protocol",
            )
    elif isinstance(msg, Telemetry):
        _check_seq(msg)
        _check_range(msg, "t", 0.0, math.inf, ">= 0 (s)")
        _check_position(msg, limits)
        speed, turn = limits.max_speed, limits.max_turn_rate
        _check_range(msg, "v", -speed, speed, f"|v| <= max_speed={speed} (m/s)")
        _check_range(msg, "omega", -turn, turn, f"|omega| <= max_turn_rate={turn} (rad/s)")
        heading = math.remainder(msg.heading, 2 * math.pi)
        if heading != msg.heading:
            msg = msgspec.structs.replace(msg, heading=heading)
    elif isinstance(msg, Deposit):
        _check_seq(msg)
        _check_position(msg, limits)
        amount = msg.amount
        if not 0.0 < amount <= limits.max_deposit:
            raise MessageError(
                "out_of_range",
                f"deposit.amount = {_show(amount)} is out of range; "
                f"allowed: 0 < amount <= max_deposit={limits.max_deposit}",
                "amount",
            )
    elif isinstance(msg, PatchRequest):
        _check_seq(msg)
    elif isinstance(msg, Control):
        _check_string(msg, "token", limits.max_token_len, "max_token_len")
    return msg


def decode_robot_message(
    data: bytes | bytearray | memoryview | str, limits: Limits
) -> RobotMessage:
    """Parses and validates one frame from a robot; raises :class:`MessageError` on any fault.

    Order of checks: size (before parsing), JSON, object, ``type``, unknown keys, missing keys,
    JSON types, finiteness, then mission ranges. Only MessageError escapes for bytes/str input.
    """
    raw = _sized_bytes(data, limits)
    msg = _typed_robot_message(raw)
    if msg is None:  # something is wrong with it: the slow path finds what, with its code
        msg = _structure(_parse(raw, limits), _ROBOT_TABLE)
    return _check_semantics(msg, limits)  # type: ignore[return-value]


_robot_decoder = msgspec.json.Decoder(RobotMessage)


def _typed_robot_message(raw: bytes) -> _Message | None:
    """The fast path for a well-formed frame: msgspec's typed, strict decoding straight into the
    struct (what :func:`_structure` builds, at a fraction of the cost), or None when it fails or
    a float is not finite, so the slow path can name the fault."""
    try:
        msg = _robot_decoder.decode(raw)
    except (msgspec.MsgspecError, RecursionError):
        return None
    for name in msg.__struct_fields__:
        value = getattr(msg, name)
        if type(value) is float and not math.isfinite(value):
            return None
    return msg


def decode_control_message(data: bytes | bytearray | memoryview | str, limits: Limits) -> Control:
    """Parses and validates one operator frame (dashboard control), like robot messages.

    A control without a token (absent, null or empty) is refused ``unauthenticated`` before any
    other check of its fields: what is missing is the operator's authority, not a field value.
    """
    obj = _parse(data, limits)
    if isinstance(obj, dict) and obj.get("type") == "control" and obj.get("token") in (None, ""):
        raise MessageError(
            "unauthenticated",
            "control.token is missing or empty; every control needs the operator token",
            "token",
        )
    msg = _check_semantics(_structure(obj, _OPERATOR_TABLE), limits)
    return msg  # type: ignore[return-value]


def decode_server_message(data: bytes | str) -> ServerMessage:
    """Robot side (clients, simulators, tests): parses a server frame, trusting its ranges.

    Only the schema is checked (msgspec's strict typed decoding); codes are coarse: ``bad_json``
    for unparsable frames, ``bad_type`` for every schema mismatch.
    """
    try:
        return _server_decoder.decode(data)
    except msgspec.ValidationError as e:
        raise MessageError("bad_type", f"server message does not match the schema: {e}") from None
    except msgspec.DecodeError as e:
        raise MessageError("bad_json", f"server message is not valid JSON: {e}") from None


def encode(msg: Message) -> bytes:
    """One message as compact UTF-8 JSON with its ``"type"`` key (any direction, for symmetry)."""
    return _encoder.encode(msg)


# --------------------------------------------------------------------------- rate limiting


class RateLimiter:
    """Token bucket per robot: ``burst`` messages at once, then ``rate_hz`` on average.

    A robot that floods the server (a stuck loop, a replayed log) must not starve the others or
    the field tick; the server drops what :meth:`allow` refuses and answers ``rate_limited``.
    The clock is injectable so tests need not sleep; a clock that steps backwards adds nothing.
    """

    def __init__(
        self, rate_hz: float, burst: int, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
        if isinstance(burst, bool) or not isinstance(burst, int) or burst < 1:
            raise ValueError(f"burst must be an int >= 1, got {burst!r}")
        self.rate_hz = float(rate_hz)
        self.burst = burst
        self._clock = clock
        self._tokens = float(burst)
        self._last = clock()

    @property
    def tokens(self) -> float:
        """Tokens available now (after refilling), for dashboards and tests."""
        self._refill()
        return self._tokens

    def _refill(self) -> None:
        now = self._clock()
        elapsed = max(0.0, now - self._last)
        self._last = max(self._last, now)
        self._tokens = min(float(self.burst), self._tokens + elapsed * self.rate_hz)

    def allow(self) -> bool:
        """Takes one token if there is one: True means "process this message"."""
        self._refill()
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False
