"""The serial protocol's wire format: frame codec, schemas and the stream splitter.

One frame is one line ``<json>*<crc32>\\n`` of at most :data:`MAX_FRAME_LEN` bytes; :data:`SCHEMAS`
holds every message type's fields. :func:`encode` / :func:`decode` check a frame completely (raising
:class:`FrameError` and its subclasses) and :class:`LineReader` cuts a noisy byte stream into
candidate frames. ``docs/serial_protocol.md`` is the specification, ``docs/robot.md`` the design.
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = [
    "FRAME_START",
    "HOST_TYPES",
    "MAX_ERR_LEN",
    "MAX_FRAME_LEN",
    "MAX_RAYS",
    "MCU_TYPES",
    "SCHEMAS",
    "SEQ_MAX",
    "ChecksumError",
    "FieldSpec",
    "FrameError",
    "FrameTooLongError",
    "LineReader",
    "decode",
    "encode",
    "next_seq",
    "validate_message",
]

MAX_FRAME_LEN = 512
"""Longest frame on the wire in bytes, trailing newline included (the MCU's line buffer size)."""

SEQ_MAX = 2**31 - 1
"""Largest sequence number; after it the sender wraps to 0 (fits a signed 32-bit int in C)."""

FRAME_START = b'{"seq":'
"""Every encoded frame starts with these bytes. Inside a JSON string ``"`` is always escaped, so
this byte sequence can only occur at the start of a frame: :class:`LineReader` resynchronises on it."""

MAX_RAYS = 32
"""Most ToF rays a ``state``/``hello`` frame may carry (they must also fit in MAX_FRAME_LEN)."""

MAX_ERR_LEN = 120
"""Longest ``err`` text in a ``nak``; the MCU truncates its reason to this many ASCII characters."""

HOST_TYPES = frozenset({"cmd", "grip", "ping", "stop"})
"""Message types the host sends; the MCU acknowledges each one."""

MCU_TYPES = frozenset({"ack", "nak", "state", "hello"})
"""Message types the MCU sends; the host acknowledges none of them."""

_INT32 = (-(2**31), 2**31 - 1)
_UINT32_MAX = 2**32 - 1
_TWO_PI = 2.0 * math.pi
_HEX = frozenset(b"0123456789abcdef")


class FrameError(ValueError):
    """A frame that cannot be accepted; the message says which check failed and why.

    Attributes:
        kind: ``"malformed"`` here, ``"crc"`` for :class:`ChecksumError`, ``"too_long"`` for
            :class:`FrameTooLongError`; the link uses it to pick a counter, the MCU puts it in its nak.
        seq: the frame's sequence number when it could be read and trusted (the checksum was good and
            ``seq`` itself was valid), else None. The MCU echoes it in the nak so the host knows
            which frame to resend.
    """

    kind = "malformed"

    def __init__(self, message: str, *, seq: int | None = None) -> None:
        super().__init__(message)
        self.seq = seq


class ChecksumError(FrameError):
    """The CRC-32 in the trailer does not match the JSON: the frame was corrupted or truncated."""

    kind = "crc"


class FrameTooLongError(FrameError):
    """The frame is longer than :data:`MAX_FRAME_LEN` (it would overflow the MCU's line buffer)."""

    kind = "too_long"


@dataclass(frozen=True)
class FieldSpec:
    """One field of one message type: its JSON type, allowed range and meaning.

    Attributes:
        kind: ``"int"`` (JSON integer, never a bool), ``"float"`` (any finite JSON number, returned as
            float), ``"bool"``, ``"str"`` or ``"floats"`` (a JSON list of finite numbers).
        lo, hi: inclusive bounds for numbers and for every element of a ``"floats"`` list.
        max_len: most characters of a ``"str"`` or most elements of a ``"floats"`` list.
        required: whether the field must be present.
        unit: the physical unit, for the documentation and error messages.
        doc: what the field means.
    """

    kind: str
    lo: float | None = None
    hi: float | None = None
    max_len: int | None = None
    required: bool = True
    unit: str = ""
    doc: str = ""


SCHEMAS: dict[str, dict[str, FieldSpec]] = {
    # host -> MCU
    "cmd": {
        "l": FieldSpec("float", unit="m/s", doc="left wheel speed; the MCU clamps it to +-vmax"),
        "r": FieldSpec("float", unit="m/s", doc="right wheel speed; the MCU clamps it to +-vmax"),
    },
    "grip": {
        "close": FieldSpec("bool", doc="true = close the gripper (grab), false = open (release)"),
    },
    "ping": {},
    "stop": {},
    # MCU -> host
    "ack": {
        "ack": FieldSpec("int", 0, SEQ_MAX, doc="seq of the host frame being acknowledged"),
    },
    "nak": {
        "ack": FieldSpec("int", -1, SEQ_MAX, doc="seq of the refused host frame, -1 if unreadable"),
        "err": FieldSpec("str", max_len=MAX_ERR_LEN, doc="why the frame was refused"),
    },
    "state": {
        "enc_l": FieldSpec("int", *_INT32, unit="ticks", doc="left encoder, cumulative, signed"),
        "enc_r": FieldSpec("int", *_INT32, unit="ticks", doc="right encoder, cumulative, signed"),
        "tof": FieldSpec(
            "floats", 0.0, 100.0, MAX_RAYS, unit="m", doc="ToF distance per scan angle"
        ),
        "wd": FieldSpec("bool", doc="true while the watchdog holds the motors stopped"),
        "ms": FieldSpec("int", 0, _UINT32_MAX, unit="ms", doc="MCU uptime, wraps at 2**32"),
        "ang": FieldSpec(
            "floats", -_TWO_PI, _TWO_PI, MAX_RAYS, False, "rad", "scan angles (normally in hello)"
        ),
        "hold": FieldSpec(
            "bool", required=False, doc="true while the gripper holds an item (no gripper: absent)"
        ),
    },
    "hello": {
        "ang": FieldSpec(
            "floats", -_TWO_PI, _TWO_PI, MAX_RAYS, unit="rad", doc="scan angles, 0 = straight ahead"
        ),
        "ms": FieldSpec("int", 0, _UINT32_MAX, unit="ms", doc="MCU uptime, wraps at 2**32"),
        "tpr": FieldSpec("int", 1, 1_000_000, required=False, doc="encoder ticks per wheel turn"),
        "wr": FieldSpec("float", 1e-4, 1.0, required=False, unit="m", doc="wheel radius"),
        "wb": FieldSpec("float", 1e-3, 10.0, required=False, unit="m", doc="wheel base"),
        "vmax": FieldSpec("float", 0.0, 10.0, required=False, unit="m/s", doc="wheel speed clamp"),
        "wd_ms": FieldSpec("int", 1, 60_000, required=False, unit="ms", doc="watchdog timeout"),
        "grip": FieldSpec("bool", required=False, doc="true: the MCU has a gripper (obeys grip)"),
    },
}
"""Every message type and its fields besides ``seq`` and ``t`` (which every frame carries)."""


def next_seq(seq: int) -> int:
    """The sequence number after ``seq``: +1, wrapping from :data:`SEQ_MAX` to 0."""
    return (seq + 1) % (SEQ_MAX + 1)


def _show(value: Any) -> str:
    """A short description of a bad value for an error message: type and (truncated) repr."""
    text = repr(value)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{type(value).__name__} {text}"


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_range(where: str, value: float, spec: FieldSpec, seq: int | None) -> None:
    if (spec.lo is not None and value < spec.lo) or (spec.hi is not None and value > spec.hi):
        unit = f" {spec.unit}" if spec.unit else ""
        raise FrameError(f"{where} must be in [{spec.lo}, {spec.hi}]{unit}, got {value!r}", seq=seq)


def _check_number(where: str, value: Any, spec: FieldSpec, seq: int | None) -> float:
    if not _is_number(value):
        raise FrameError(f"{where} must be a number, got {_show(value)}", seq=seq)
    if isinstance(value, float) and not math.isfinite(value):
        raise FrameError(f"{where} must be a finite number, got {value!r}", seq=seq)
    _check_range(where, value, spec, seq)
    return float(value)


def _check_field(t: str, name: str, spec: FieldSpec, value: Any, seq: int) -> Any:
    """The field's value, normalised (ints stay ints, numbers become floats), or FrameError."""
    where = f"field {name!r} of {t!r}"
    if spec.kind == "int":
        if not _is_int(value):
            raise FrameError(f"{where} must be an integer, got {_show(value)}", seq=seq)
        _check_range(where, value, spec, seq)
        return int(value)
    if spec.kind == "float":
        return _check_number(where, value, spec, seq)
    if spec.kind == "bool":
        if not isinstance(value, bool):
            raise FrameError(f"{where} must be true or false, got {_show(value)}", seq=seq)
        return value
    if spec.kind == "str":
        if not isinstance(value, str):
            raise FrameError(f"{where} must be a string, got {_show(value)}", seq=seq)
        if spec.max_len is not None and len(value) > spec.max_len:
            raise FrameError(
                f"{where} must be at most {spec.max_len} characters, got {len(value)}", seq=seq
            )
        return value
    if spec.kind == "floats":
        if not isinstance(value, list):
            raise FrameError(f"{where} must be a list of numbers, got {_show(value)}", seq=seq)
        if spec.max_len is not None and len(value) > spec.max_len:
            raise FrameError(
                f"{where} must have at most {spec.max_len} elements, got {len(value)}", seq=seq
            )
        return [_check_number(f"{where} element {i}", v, spec, seq) for i, v in enumerate(value)]
    raise AssertionError(f"schema bug: unknown field kind {spec.kind!r}")  # pragma: no cover


def validate_message(obj: Any) -> dict[str, Any]:
    """Checks a message against :data:`SCHEMAS`; returns a normalised copy (``seq`` and ``t`` first).

    Raises:
        FrameError: naming the field, the bad value and what is allowed. ``seq`` is set on the
            error once the frame's own ``seq`` has been validated.
    """
    if not isinstance(obj, Mapping):
        raise FrameError(f"a frame must be a JSON object, got {_show(obj)}")
    if "seq" not in obj:
        raise FrameError(f"missing field 'seq' (every frame needs an integer in 0..{SEQ_MAX})")
    seq = obj["seq"]
    if not _is_int(seq) or not 0 <= seq <= SEQ_MAX:
        raise FrameError(f"field 'seq' must be an integer in 0..{SEQ_MAX}, got {_show(seq)}")
    allowed_types = ", ".join(sorted(SCHEMAS))
    if "t" not in obj:
        raise FrameError(f"missing field 't' (the message type, one of {allowed_types})", seq=seq)
    t = obj["t"]
    if not isinstance(t, str):
        raise FrameError(f"field 't' must be a string, got {_show(t)}", seq=seq)
    schema = SCHEMAS.get(t)
    if schema is None:
        raise FrameError(f"unknown message type {t!r} (allowed: {allowed_types})", seq=seq)
    unknown = sorted(str(k) for k in obj if k not in schema and k not in ("seq", "t"))
    if unknown:
        allowed = ", ".join(["seq", "t", *schema])
        raise FrameError(
            f"unknown field(s) {', '.join(map(repr, unknown))} in {t!r} (allowed: {allowed})",
            seq=seq,
        )
    out: dict[str, Any] = {"seq": int(seq), "t": t}
    for name, spec in schema.items():
        if name not in obj:
            if spec.required:
                raise FrameError(f"missing field {name!r} in {t!r} ({spec.doc})", seq=seq)
            continue
        out[name] = _check_field(t, name, spec, obj[name], seq)
    return out


def encode(obj: Mapping[str, Any]) -> bytes:
    """One wire frame ``<json>*<crc>\\n`` for a message, after checking it against its schema.

    The JSON is compact, ASCII-only and has ``seq`` first (so it starts with :data:`FRAME_START`).

    Raises:
        FrameError: the message does not fit its schema.
        FrameTooLongError: the frame would exceed :data:`MAX_FRAME_LEN` bytes.
    """
    msg = validate_message(obj)
    body = json.dumps(msg, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    raw = body.encode("ascii")
    frame = raw + b"*" + f"{zlib.crc32(raw):08x}".encode("ascii") + b"\n"
    if len(frame) > MAX_FRAME_LEN:
        raise FrameTooLongError(
            f"encoded {msg['t']!r} frame is {len(frame)} bytes, over the {MAX_FRAME_LEN}-byte "
            "limit (send fewer rays or round the values)"
        )
    return frame


def _reject_constant(name: str) -> Any:
    raise FrameError(f"non-finite number {name!r} in JSON (only finite numbers are allowed)")


def decode(line: bytes) -> dict[str, Any]:
    """The message in one received line (with or without its ``\\n``/``\\r\\n``), validated.

    Checks, in order: length, one line, the ``*<crc>`` trailer, the checksum, ASCII, JSON, the
    schema. Numbers in ``"float"`` fields come back as floats.

    Raises:
        FrameTooLongError, ChecksumError, FrameError: with a message saying what is wrong.
        TypeError: ``line`` is not bytes-like (a programming error, not a line error).
    """
    if not isinstance(line, (bytes, bytearray, memoryview)):
        raise TypeError(f"decode() needs bytes, got {type(line).__name__}")
    data = bytes(line)
    if data.endswith(b"\n"):
        data = data[:-1]
    if data.endswith(b"\r"):
        data = data[:-1]
    if len(data) + 1 > MAX_FRAME_LEN:
        raise FrameTooLongError(
            f"frame is {len(data) + 1} bytes with its newline, over the {MAX_FRAME_LEN}-byte limit"
        )
    if b"\n" in data or b"\r" in data:
        raise FrameError("frame contains a line break (a frame is exactly one line)")
    body, star, crc_text = data.rpartition(b"*")
    if not star:
        raise FrameError("missing '*<crc32>' trailer (expected '<json>*<8 lowercase hex digits>')")
    if len(crc_text) != 8 or not set(crc_text) <= _HEX:
        raise FrameError(
            f"checksum {crc_text[:16]!r} is not 8 lowercase hex digits (truncated frame?)"
        )
    actual = zlib.crc32(body)
    if int(crc_text, 16) != actual:
        raise ChecksumError(
            f"bad checksum: frame says {crc_text.decode('ascii')}, its JSON hashes to "
            f"{actual:08x} (corrupted or truncated frame)"
        )
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as e:
        raise FrameError(f"non-ASCII byte 0x{body[e.start]:02x} at offset {e.start}") from None
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except FrameError:
        raise
    except (ValueError, RecursionError) as e:
        raise FrameError(f"not JSON: {e}") from None
    return validate_message(obj)


class LineReader:
    """Cuts a byte stream into candidate frames, tolerating partial reads, noise and overlong lines.

    Why not ``readline``: a UART delivers arbitrary chunks, boot messages and noise. This keeps a
    partial line across :meth:`feed` calls, starts each frame at the last :data:`FRAME_START` in
    the line (bytes before it are noise from a glitch or a frame cut off by a reset), falls back to
    the first ``{`` for frames from other encoders, and drops a line that grows past ``max_len``
    bytes without a newline (counted in :attr:`dropped_long`) until the next newline or frame start.
    Lines with no ``{`` at all (e.g. the ESP32 ROM's boot banner) are counted in :attr:`noise` and
    dropped. Empty lines are ignored.

    Attributes:
        dropped_long: overlong lines dropped.
        noise: noise fragments discarded (lines without a frame, garbage before a frame start).
    """

    def __init__(self, max_len: int = MAX_FRAME_LEN) -> None:
        if not _is_int(max_len) or max_len < len(FRAME_START) + 10:
            raise ValueError(
                f"max_len must be an integer >= {len(FRAME_START) + 10}, got {max_len!r}"
            )
        self.max_len = max_len
        self.dropped_long = 0
        self.noise = 0
        self._buf = bytearray()
        self._discarding = False  # inside an overlong line already counted in dropped_long

    @property
    def pending(self) -> int:
        """Bytes of an incomplete line held back until its newline arrives."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[bytes]:
        """The complete candidate frames (without line terminators) that ``data`` finishes."""
        out: list[bytes] = []
        self._buf += data
        while (i := self._buf.find(b"\n")) >= 0:
            raw = bytes(self._buf[:i])
            del self._buf[: i + 1]
            continued, self._discarding = self._discarding, False
            frame = self._extract(raw, continued)
            if frame is not None:
                out.append(frame)
        if len(self._buf) >= self.max_len:
            # No newline within max_len bytes: cannot end as a valid frame, unless a frame start
            # follows the junk.
            j = self._buf.rfind(FRAME_START)
            if j > 0 and len(self._buf) - j < self.max_len:
                del self._buf[:j]
                self.noise += 1
            else:
                if not self._discarding:
                    self.dropped_long += 1
                self._discarding = True
                keep = len(FRAME_START) - 1  # a frame start may straddle this read
                del self._buf[:-keep]
        return out

    def _extract(self, raw: bytes, continued: bool) -> bytes | None:
        raw = raw.rstrip(b"\r")
        j = raw.rfind(FRAME_START)
        if j < 0 and not continued:
            j = raw.find(b"{")
        if j < 0:
            if raw.strip() and not continued:
                self.noise += 1
            return None
        if j > 0 and not continued:
            self.noise += 1
        frame = raw[j:]
        if len(frame) + 1 > self.max_len:
            self.dropped_long += 1
            return None
        return frame
