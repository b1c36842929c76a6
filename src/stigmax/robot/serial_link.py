"""The UART link between the Raspberry Pi (host) and the ESP32 (MCU): codec and both ends' logic.

Why this shape: a UART drops and flips bytes (loose wires, motor noise, a reset in mid-frame), and a
robot that keeps driving on a lost "stop" hurts someone. So every frame is one line of compact JSON
(easy to emit with ``snprintf`` on the MCU, easy to read in a terminal) with a CRC-32 trailer; the
host's frames carry a sequence number and are acknowledged, resent on a nak or a timeout, and applied
at most once; and the MCU stops the motors by itself when the host goes quiet (the watchdog).

Wire format, one frame per line::

    {"seq":7,"t":"cmd","l":0.1,"r":0.1}*a6c2bdae\n

``<json>*<crc>\\n`` where ``<crc>`` is ``zlib.crc32`` of the JSON bytes as 8 lowercase hex digits and
the whole line, newline included, is at most :data:`MAX_FRAME_LEN` bytes. ``docs/serial_protocol.md``
is the full specification; :data:`SCHEMAS` is its machine-readable part.

Contents:

* the pure codec :func:`encode` / :func:`decode` (raising :class:`FrameError` and its subclasses);
* :class:`LineReader`, which cuts a byte stream into candidate frames;
* :class:`SerialLink`, the host end (stop-and-wait with acks, naks, retries and timeouts);
* :class:`McuProtocol`, the MCU end as a pure object (used by the simulator, mirrored by firmware);
* :func:`open_link`, which opens a real port (or a pyserial URL) with pyserial.

None of the classes is thread-safe: each is meant to be driven by one thread (the robot runtime's
control loop on the host, the firmware's main loop on the MCU). Guard them with a lock if you must
share one.
"""

from __future__ import annotations

import json
import math
import numbers
import secrets
import time
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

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
    "McuProtocol",
    "SerialLink",
    "SerialPort",
    "decode",
    "encode",
    "next_seq",
    "open_link",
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


class SerialPort(Protocol):
    """What :class:`SerialLink` needs from a port: a pyserial ``Serial`` fits.

    ``read(n)`` must return at most ``n`` bytes and give up after a short timeout (pyserial's
    ``timeout``, which must be at most the link's ``ack_timeout``). An optional ``in_waiting``
    (bytes ready to read) lets the link read without waiting; an optional ``close()`` is called by
    :meth:`SerialLink.close`.
    """

    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes) -> int | None: ...


def _finite_speed(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} wheel speed must be a number in m/s, got {_show(value)}")
    speed = float(value)
    if not math.isfinite(speed):
        raise ValueError(f"{name} wheel speed must be finite, got {speed!r}")
    return speed


class SerialLink:
    """The host (Pi) end of the link: stop-and-wait requests, telemetry collection, counters.

    Each request (``cmd``, ``grip``, ``ping``, ``stop``) gets the next sequence number and is
    written; the link then reads until the MCU's ``ack`` for that seq arrives (True) or
    ``ack_timeout`` passes.
    On a ``nak`` (for that seq, or -1 = "an unreadable frame") it resends at once; on a timeout it
    resends; after ``retries`` resends it gives up (False). Resends reuse the seq, so the MCU applies
    the request once even when only the ack was lost. Acks for other seqs (stale, or duplicates of an
    answered request) are ignored. Telemetry read meanwhile is kept for :meth:`poll`.

    Not thread-safe: drive it from one thread (the control loop).

    Args:
        port: a :class:`SerialPort`, e.g. from :func:`open_link`.
        ack_timeout: seconds to wait for each ack.
        retries: resends after the first try.
        initial_seq: first sequence number; random by default so that a restarted host is not
            mistaken for a duplicate of its previous life's last frame.
        clock: monotonic seconds (injectable for tests).
        read_size: bytes per read on ports without ``in_waiting``.
    """

    def __init__(
        self,
        port: SerialPort,
        *,
        ack_timeout: float = 0.05,
        retries: int = 3,
        initial_seq: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        read_size: int = 4096,
    ) -> None:
        if not _is_number(ack_timeout) or not 0 < ack_timeout < math.inf:
            raise ValueError(
                f"ack_timeout must be a positive number of seconds, got {ack_timeout!r}"
            )
        if not _is_int(retries) or retries < 0:
            raise ValueError(f"retries must be an integer >= 0, got {retries!r}")
        if initial_seq is None:
            initial_seq = secrets.randbelow(SEQ_MAX + 1)
        if not _is_int(initial_seq) or not 0 <= initial_seq <= SEQ_MAX:
            raise ValueError(f"initial_seq must be an integer in 0..{SEQ_MAX}, got {initial_seq!r}")
        if not _is_int(read_size) or read_size < 1:
            raise ValueError(f"read_size must be a positive integer, got {read_size!r}")
        port_timeout = getattr(port, "timeout", 0.0)
        if port_timeout is None:
            raise ValueError(
                "the port's read timeout is None (reads block forever); open it with a timeout "
                f"<= ack_timeout ({ack_timeout} s), e.g. open_link(..., read_timeout=0.005)"
            )
        if port_timeout > ack_timeout:
            raise ValueError(
                f"the port's read timeout {port_timeout} s exceeds ack_timeout {ack_timeout} s; "
                "acks could not be waited for on time"
            )
        self.ack_timeout = float(ack_timeout)
        self.retries = retries
        self._port = port
        self._clock = clock
        self._read_size = read_size
        self._seq = initial_seq
        self._reader = LineReader()
        self._pending: list[dict[str, Any]] = []
        self._latest_state: dict[str, Any] | None = None
        self._hello: dict[str, Any] | None = None
        self._waiting: int | None = None  # seq of the request awaiting its ack
        self._reply: str | None = None  # "ack" or "nak" for that request
        self._counts = dict.fromkeys(
            (
                "sent",
                "resent",
                "acked",
                "naks",
                "timeouts",
                "failed",
                "received",
                "crc_errors",
                "malformed",
                "dropped_long",
                "ignored",
                "unexpected",
            ),
            0,
        )

    @property
    def stats(self) -> dict[str, int]:
        """Counters since the link was made (a copy).

        ``sent``: frames written, resends included; ``resent``: resends; ``acked``: requests
        acknowledged; ``naks``: naks received; ``timeouts``: ack waits that ran out; ``failed``:
        requests given up; ``received``: valid frames read; ``crc_errors``, ``malformed``,
        ``dropped_long``: frames refused; ``ignored``: stale or duplicate acks/naks;
        ``unexpected``: valid frames of a host-side type; ``noise``: noise fragments skipped.
        """
        out = dict(self._counts)
        out["dropped_long"] += self._reader.dropped_long
        out["noise"] = self._reader.noise
        return out

    @property
    def latest_state(self) -> dict[str, Any] | None:
        """The newest ``state`` frame received, or None before the first."""
        return self._latest_state

    @property
    def hello(self) -> dict[str, Any] | None:
        """The newest ``hello`` frame (scan angles, robot constants), or None before the first."""
        return self._hello

    @property
    def next_seq(self) -> int:
        """The sequence number the next request will carry."""
        return self._seq

    def send_command(self, left: float, right: float) -> bool:
        """Sets the wheel speeds in m/s (the MCU clamps them); True once acknowledged.

        Raises:
            ValueError: a speed is not a finite number.
        """
        return self._request("cmd", l=_finite_speed("left", left), r=_finite_speed("right", right))

    def grip(self, close: bool) -> bool:
        """Closes (``True``: grab) or opens (``False``: release) the gripper; True once acknowledged.

        Like every request it is applied at most once however often it is resent, and it feeds the
        watchdog (without restarting stopped motors). Whether an item was actually taken is not in
        the ack (the MCU acks before the servo has moved): read ``hold`` in the next ``state``.
        Sending ``True`` again after a close that caught nothing re-tries the grab. An MCU whose
        ``hello`` lacks ``"grip": true`` has no gripper and acks the request without doing anything.

        Raises:
            ValueError: ``close`` is not a bool (a truthy number would be an easy slip here).
        """
        if not isinstance(close, bool):
            raise ValueError(f"close must be True or False, got {_show(close)}")
        return self._request("grip", close=close)

    def ping(self) -> bool:
        """Keeps the watchdog fed without changing speeds; the MCU answers with ack and ``hello``."""
        return self._request("ping")

    def stop(self) -> bool:
        """Stops both wheels now; True once acknowledged."""
        return self._request("stop")

    def poll(self) -> list[dict[str, Any]]:
        """The ``state``/``hello`` frames received since the last call, reading what is available.

        Does not wait on ports with ``in_waiting``; other ports wait at most their read timeout.
        Corrupted frames only bump the counters in :attr:`stats`.
        """
        self._pump(wait=False)
        out, self._pending = self._pending, []
        return out

    def close(self) -> None:
        """Closes the port if it has a ``close()``."""
        close = getattr(self._port, "close", None)
        if close is not None:
            close()

    def __enter__(self) -> SerialLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(self, t: str, **fields: Any) -> bool:
        seq = self._seq
        self._seq = next_seq(seq)
        frame = encode({"seq": seq, "t": t, **fields})
        for attempt in range(self.retries + 1):
            if attempt:
                self._counts["resent"] += 1
            self._port.write(frame)
            self._counts["sent"] += 1
            if self._await_reply(seq) == "ack":
                self._counts["acked"] += 1
                return True
        self._counts["failed"] += 1
        return False

    def _await_reply(self, seq: int) -> str:
        """``"ack"``, ``"nak"`` or ``"timeout"`` for the request with this seq."""
        self._waiting, self._reply = seq, None
        deadline = self._clock() + self.ack_timeout
        try:
            while True:
                self._pump(wait=True)
                if self._reply is not None:
                    return self._reply
                if self._clock() >= deadline:
                    self._counts["timeouts"] += 1
                    return "timeout"
        finally:
            self._waiting, self._reply = None, None

    def _read(self, wait: bool) -> bytes:
        port = self._port
        ready = getattr(port, "in_waiting", None)
        if ready is None:
            data = port.read(self._read_size)
            if not data and wait:
                time.sleep(0.0005)  # a non-blocking port: do not spin flat out
            return data
        if ready:
            return port.read(ready)
        if not wait:
            return b""
        first = port.read(1)  # waits up to the port's timeout for the first byte
        if not first:
            return b""
        ready = port.in_waiting
        return first + port.read(ready) if ready else first

    def _pump(self, wait: bool) -> None:
        data = self._read(wait)
        if not data:
            return
        for line in self._reader.feed(data):
            try:
                msg = decode(line)
            except ChecksumError:
                self._counts["crc_errors"] += 1
                continue
            except FrameTooLongError:
                self._counts["dropped_long"] += 1
                continue
            except FrameError:
                self._counts["malformed"] += 1
                continue
            self._counts["received"] += 1
            self._dispatch(msg)

    def _dispatch(self, msg: dict[str, Any]) -> None:
        t = msg["t"]
        if t == "ack":
            if self._waiting is not None and msg["ack"] == self._waiting and self._reply != "ack":
                self._reply = "ack"  # an ack beats a nak read in the same batch
            else:
                self._counts["ignored"] += 1
        elif t == "nak":
            self._counts["naks"] += 1
            if (
                self._waiting is not None
                and self._reply is None
                and msg["ack"] in (-1, self._waiting)
            ):
                self._reply = "nak"
            else:
                self._counts["ignored"] += 1
        elif t in ("state", "hello"):
            if t == "state":
                self._latest_state = msg
            else:
                self._hello = msg
            self._pending.append(msg)
        else:
            self._counts["unexpected"] += 1


def open_link(
    port: str,
    baudrate: int = 115200,
    *,
    ack_timeout: float = 0.05,
    retries: int = 3,
    read_timeout: float = 0.005,
    initial_seq: int | None = None,
    **serial_kwargs: Any,
) -> SerialLink:
    """A :class:`SerialLink` on a device path (``/dev/ttyAMA0``, ``/dev/pts/3``) or pyserial URL.

    ``read_timeout`` is pyserial's ``timeout``: how long one read waits for a first byte; keep it well
    under ``ack_timeout``. Other keyword arguments go to ``serial.serial_for_url``.
    """
    try:
        import serial
    except ImportError as e:  # pragma: no cover - pyserial is installed where this runs
        raise ImportError("open_link needs pyserial: pip install pyserial") from e
    ser = serial.serial_for_url(port, baudrate=baudrate, timeout=read_timeout, **serial_kwargs)
    try:
        return SerialLink(ser, ack_timeout=ack_timeout, retries=retries, initial_seq=initial_seq)
    except BaseException:
        ser.close()
        raise


def _ascii_reason(text: str) -> str:
    """A nak reason that fits :data:`MAX_ERR_LEN` once JSON-encoded (no quotes, no escapes)."""
    clean = text.encode("ascii", "replace").decode("ascii")
    clean = "".join(c if 32 <= ord(c) < 127 and c not in '"\\' else "'" for c in clean)
    return clean[:MAX_ERR_LEN]


class McuProtocol:
    """The MCU end of the link as a pure object: what the ESP32 firmware does, minus the hardware.

    Feed it received bytes; it returns the frames to send back (``ack``, ``nak``, and a ``hello``
    after each ``ping``) and keeps the wheel speeds the motors should run at. Rules:

    * a valid host frame is acknowledged; a frame with the seq of the last applied one is a resend
      (its ack was lost): acked again, not applied again;
    * a corrupted or malformed frame gets a ``nak`` (with its seq when it could be trusted, else -1)
      so the host resends at once rather than waiting for its timeout;
    * the watchdog: when no new host frame (``cmd``, ``grip``, ``ping`` or ``stop``) arrives for
      ``watchdog_s`` seconds the wheel speeds drop to 0 and ``wd`` becomes true, until the next
      ``cmd`` (or ``stop``). A ``ping`` or ``grip`` keeps the watchdog fed but does not restart
      stopped motors. The MCU boots with the watchdog tripped: the motors wait for the host's first
      command. The watchdog leaves the gripper alone: a robot that lost its host keeps its item
      rather than dropping it wherever it stopped;
    * the gripper: each applied ``grip`` sets :attr:`gripper_closed`, bumps :attr:`grip_commands`
      and calls ``on_grip(close)``, once per frame (a resend is not applied, so the servo is not
      driven twice). A ``close: true`` while already closed is applied too (a new seq is a new
      request): it is how the host re-tries a grab that closed on nothing. What was grabbed is the
      owner's business (a break-beam on the robot); it reports it through ``hold`` in
      :meth:`state_frame`.

    Not thread-safe. Time comes from ``clock`` (seconds; uptime counts from construction), so tests
    and the simulator can drive it.

    Args:
        watchdog_s: seconds of host silence before the motors stop.
        max_wheel_speed: wheel speeds are clamped to +-this (m/s).
        clock: monotonic seconds.
        hello: fields of the ``hello`` frame besides ``seq``, ``t`` and ``ms`` (must include
            ``ang``; add ``"grip": True`` when there is a gripper); None to send no hello.
        on_grip: called with ``close`` once per applied ``grip`` frame, inside :meth:`feed` /
            :meth:`handle_line` and before the ack is built (so the grab has happened by the time
            the host sees its ack). None: the owner polls :attr:`grip_commands` instead.
    """

    def __init__(
        self,
        *,
        watchdog_s: float = 0.5,
        max_wheel_speed: float = 0.3,
        clock: Callable[[], float] = time.monotonic,
        hello: Mapping[str, Any] | None = None,
        on_grip: Callable[[bool], None] | None = None,
    ) -> None:
        if not _is_number(watchdog_s) or not 0 < watchdog_s < math.inf:
            raise ValueError(f"watchdog_s must be a positive number of seconds, got {watchdog_s!r}")
        if not _is_number(max_wheel_speed) or not 0 <= max_wheel_speed < math.inf:
            raise ValueError(f"max_wheel_speed must be a number >= 0 m/s, got {max_wheel_speed!r}")
        self.watchdog_s = float(watchdog_s)
        self.max_wheel_speed = float(max_wheel_speed)
        self._clock = clock
        self._t0 = clock()
        self._hello = dict(hello) if hello is not None else None
        if self._hello is not None:
            encode({"seq": 0, "t": "hello", "ms": 0, **self._hello})  # refuse a bad hello now
        self.reader = LineReader()
        self._left = 0.0
        self._right = 0.0
        self._tripped = True
        self._last_alive = self._t0
        self._last_seq: int | None = None
        self._seq = 0
        self._drop = 0
        self._on_grip = on_grip
        self._gripper_closed = False  # the servo boots open
        self._grip_commands = 0
        self._counts = dict.fromkeys(
            (
                "received",
                "applied",
                "duplicates",
                "acks",
                "naks",
                "crc_errors",
                "malformed",
                "dropped_long",
                "unexpected",
                "clamped",
                "dropped",
                "watchdog_trips",
            ),
            0,
        )

    @property
    def stats(self) -> dict[str, int]:
        """Counters (a copy): ``received`` valid frames, ``applied``, ``duplicates`` (resends acked
        but not applied), ``acks``/``naks`` sent, ``crc_errors``, ``malformed``, ``dropped_long``,
        ``unexpected`` (MCU-side types from the host), ``clamped`` speeds, ``dropped`` by
        :meth:`drop_next`, ``watchdog_trips``."""
        return dict(self._counts)

    @property
    def wheel_speeds(self) -> tuple[float, float]:
        """(left, right) speeds the motors should run at, m/s, after clamping and the watchdog."""
        return self._left, self._right

    @property
    def watchdog_tripped(self) -> bool:
        """Whether the watchdog holds the motors stopped (the ``wd`` telemetry field)."""
        return self._tripped

    @property
    def gripper_closed(self) -> bool:
        """The last commanded gripper state: True after a ``grip`` with ``close: true``.

        False at boot (the servo starts open). Says what was commanded, not whether anything is
        held: that is the ``hold`` field, which the owner supplies to :meth:`state_frame`.
        """
        return self._gripper_closed

    @property
    def grip_commands(self) -> int:
        """How many ``grip`` frames were applied (resends excluded).

        For owners without an ``on_grip`` callback: a change since the last look means a new
        command to carry out, even when it repeats the previous state (a re-tried grab).
        """
        return self._grip_commands

    def uptime_ms(self) -> int:
        """Milliseconds since construction, wrapping at 2**32 like the firmware's ``millis()``."""
        return int((self._clock() - self._t0) * 1000.0 + 1e-6) % (_UINT32_MAX + 1)

    def check_watchdog(self) -> bool:
        """Trips the watchdog if the host has been silent too long; returns whether it is tripped.

        The firmware's main loop calls this every iteration; :meth:`feed` calls it first too.
        """
        if not self._tripped and self._clock() - self._last_alive >= self.watchdog_s:
            self._tripped = True
            self._left = self._right = 0.0
            self._counts["watchdog_trips"] += 1
        return self._tripped

    def drop_next(self, n: int) -> None:
        """Fault injection: silently ignore the next ``n`` incoming frames (no ack, no nak)."""
        if not _is_int(n) or n < 0:
            raise ValueError(f"n must be an integer >= 0, got {n!r}")
        self._drop += n

    def feed(self, data: bytes) -> list[bytes]:
        """Handles received bytes; returns the frames to send back, in order."""
        self.check_watchdog()
        before = self.reader.dropped_long
        lines = self.reader.feed(data)
        replies = [
            self._nak(-1, f"too_long: line over {MAX_FRAME_LEN} bytes dropped")
            for _ in range(self.reader.dropped_long - before)
        ]
        self._counts["dropped_long"] += self.reader.dropped_long - before
        for line in lines:
            replies.extend(self.handle_line(line))
        return replies

    def handle_line(self, line: bytes) -> list[bytes]:
        """Handles one candidate frame (from :attr:`reader`); returns the frames to send back."""
        if self._drop:
            self._drop -= 1
            self._counts["dropped"] += 1
            return []
        try:
            msg = decode(line)
        except FrameError as e:
            key = {"crc": "crc_errors", "too_long": "dropped_long"}.get(e.kind, "malformed")
            self._counts[key] += 1
            return [self._nak(-1 if e.seq is None else e.seq, f"{e.kind}: {e}")]
        self._counts["received"] += 1
        seq, t = msg["seq"], msg["t"]
        if t not in HOST_TYPES:
            self._counts["unexpected"] += 1
            return [self._nak(seq, f"unexpected: type {t!r} is not sent by the host")]
        if seq == self._last_seq:
            self._counts["duplicates"] += 1
            return [self._ack(seq)]
        self._last_seq = seq
        self._apply(msg)
        replies = [self._ack(seq)]
        if t == "ping" and self._hello is not None:
            replies.append(self.hello_frame())
        return replies

    def frame(self, t: str, **fields: Any) -> bytes:
        """An encoded MCU frame of type ``t`` with the MCU's next sequence number."""
        out = encode({"seq": self._seq, "t": t, **fields})
        self._seq = next_seq(self._seq)
        return out

    def hello_frame(self) -> bytes:
        """The ``hello`` frame (sent at boot and after each ping).

        Raises:
            RuntimeError: the protocol was made without ``hello`` fields.
        """
        if self._hello is None:
            raise RuntimeError("this McuProtocol was made without hello fields")
        return self.frame("hello", ms=self.uptime_ms(), **self._hello)

    def state_frame(
        self, enc_l: int, enc_r: int, tof: list[float], hold: bool | None = None
    ) -> bytes:
        """A ``state`` telemetry frame; ``wd`` and ``ms`` come from the protocol itself.

        ``hold``: whether the gripper holds an item (the owner's sensor, not the protocol's guess
        from :attr:`gripper_closed`: a close can catch nothing); None, for an MCU without a
        gripper, leaves the field out.
        """
        fields: dict[str, Any] = {
            "enc_l": enc_l,
            "enc_r": enc_r,
            "tof": list(tof),
            "wd": self._tripped,
            "ms": self.uptime_ms(),
        }
        if hold is not None:
            fields["hold"] = hold
        return self.frame("state", **fields)

    def _ack(self, seq: int) -> bytes:
        self._counts["acks"] += 1
        return self.frame("ack", ack=seq)

    def _nak(self, seq: int, reason: str) -> bytes:
        self._counts["naks"] += 1
        return self.frame("nak", ack=seq, err=_ascii_reason(reason))

    def _clamp(self, v: float) -> float:
        c = min(max(v, -self.max_wheel_speed), self.max_wheel_speed)
        if c != v:
            self._counts["clamped"] += 1
        return c

    def _apply(self, msg: dict[str, Any]) -> None:
        self._last_alive = self._clock()
        t = msg["t"]
        if t == "cmd":
            self._left, self._right = self._clamp(msg["l"]), self._clamp(msg["r"])
            self._tripped = False
        elif t == "stop":
            self._left = self._right = 0.0
            self._tripped = False
        self._counts["applied"] += 1
        if t == "grip":
            self._gripper_closed = msg["close"]
            self._grip_commands += 1
            if self._on_grip is not None:
                self._on_grip(msg["close"])
