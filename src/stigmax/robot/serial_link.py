"""The host (Raspberry Pi) end of the serial link to the ESP32, and the link's public names.

:class:`SerialLink` sends ``cmd``/``grip``/``ping``/``stop`` requests stop-and-wait (acks, naks,
resends with the same seq, timeouts) and collects ``state``/``hello`` telemetry; :func:`open_link`
opens a real port or pyserial URL. The codec lives in :mod:`stigmax.robot.framing` and the MCU end
in :mod:`stigmax.robot.mcu_protocol`; both are re-exported here. See ``docs/robot.md``.
"""

from __future__ import annotations

import math
import numbers
import secrets
import time
from collections.abc import Callable
from typing import Any, Protocol

from stigmax.robot.framing import (
    FRAME_START,
    HOST_TYPES,
    MAX_ERR_LEN,
    MAX_FRAME_LEN,
    MAX_RAYS,
    MCU_TYPES,
    SCHEMAS,
    SEQ_MAX,
    ChecksumError,
    FieldSpec,
    FrameError,
    FrameTooLongError,
    LineReader,
    _is_int,
    _is_number,
    _show,
    decode,
    encode,
    next_seq,
    validate_message,
)
from stigmax.robot.mcu_protocol import McuProtocol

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


class SerialPort(Protocol):
    """What :class:`SerialLink` needs from a port: a pyserial ``Serial`` fits.

    ``read(n)`` must return at most ``n`` bytes and give up after a short timeout (pyserial's
    ``timeout``, which must be at most the link's ``ack_timeout``). An optional ``in_waiting``
    (bytes ready to read) lets the link read without waiting; an optional ``close()`` is called by
    :meth:`SerialLink.close`.
    """

    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes) -> int | None: ...


_MIN_IDLE_S = 0.0005
"""Shortest idle wait between empty reads while an ack is awaited, s."""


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
        clock: monotonic seconds; the ack deadlines are measured on it.
        read_size: bytes per read on ports without ``in_waiting``.
        sleep: called with a few milliseconds (the port's read timeout, at least 0.5 ms) each time
            a wait for bytes comes back empty. None: ``time.sleep`` for ports without
            ``in_waiting`` (their reads return at once) and nothing for ports with it (their
            ``read(1)`` already waited). A test that passes a fake ``clock`` passes a ``sleep``
            that advances it, so ack timeouts run in simulated time.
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
        sleep: Callable[[float], None] | None = None,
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
        self._sleep = sleep
        self._idle_s = max(float(port_timeout or 0.0), _MIN_IDLE_S)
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

    def wait(self, until: Callable[[], bool], timeout: float) -> bool:
        """Reads (keeping the frames for :meth:`poll`) until ``until()`` holds; False when
        ``timeout`` seconds of the link's clock pass first.

        E.g. ``link.wait(lambda: (link.latest_state or {}).get("seq") == n, 5.0)`` waits for the
        ``state`` frame with MCU seq ``n``, as a lockstep simulation does after each physics step.
        """
        deadline = self._clock() + timeout
        while not until():
            if self._clock() >= deadline:
                return False
            self._pump(wait=True)
        return True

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
                # A port that returns at once: do not spin flat out.
                if self._sleep is None:
                    time.sleep(_MIN_IDLE_S)
                else:
                    self._sleep(self._idle_s)
            return data
        if ready:
            return port.read(ready)
        if not wait:
            return b""
        first = port.read(1)  # waits up to the port's timeout for the first byte
        if not first:
            if self._sleep is not None:
                self._sleep(self._idle_s)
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
    clock: Callable[[], float] = time.monotonic,
    **serial_kwargs: Any,
) -> SerialLink:
    """A :class:`SerialLink` on a device path (``/dev/ttyAMA0``, ``/dev/pts/3``) or pyserial URL.

    ``read_timeout`` is pyserial's ``timeout``: how long one read waits for a first byte; keep it well
    under ``ack_timeout``. ``clock`` is the link's (see :class:`SerialLink`). Other keyword arguments
    go to ``serial.serial_for_url``.
    """
    try:
        import serial
    except ImportError as e:  # pragma: no cover - pyserial is installed where this runs
        raise ImportError("open_link needs pyserial: pip install pyserial") from e
    ser = serial.serial_for_url(port, baudrate=baudrate, timeout=read_timeout, **serial_kwargs)
    try:
        return SerialLink(
            ser, ack_timeout=ack_timeout, retries=retries, initial_seq=initial_seq, clock=clock
        )
    except BaseException:
        ser.close()
        raise
