"""The MCU end of the serial link as a pure object: what the ESP32 firmware does, minus hardware.

:class:`McuProtocol` acknowledges and applies host frames at most once, naks bad ones, clamps wheel
speeds, works the gripper command and runs the watchdog that stops the motors when the host goes
quiet. Time comes from an injected clock, so the simulator and tests drive it in simulated time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any

from stigmax.robot.framing import (
    HOST_TYPES,
    MAX_ERR_LEN,
    MAX_FRAME_LEN,
    FrameError,
    LineReader,
    _is_int,
    _is_number,
    decode,
    encode,
    next_seq,
)

__all__ = ["McuProtocol"]

_UINT32_MAX = 2**32 - 1
_WATCHDOG_EPS_S = 1e-9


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

    @property
    def next_frame_seq(self) -> int:
        """The sequence number the MCU's next outgoing frame will carry."""
        return self._seq

    def uptime_ms(self) -> int:
        """Milliseconds since construction, wrapping at 2**32 like the firmware's ``millis()``."""
        return int((self._clock() - self._t0) * 1000.0 + 1e-6) % (_UINT32_MAX + 1)

    def check_watchdog(self) -> bool:
        """Trips the watchdog if the host has been silent too long; returns whether it is tripped.

        The firmware's main loop calls this every iteration; :meth:`feed` calls it first too.
        Silence is compared with ``watchdog_s`` less a nanosecond, so a simulated clock that
        counts in ticks trips on the tick that reaches it despite float rounding.
        """
        silent = self._clock() - self._last_alive
        if not self._tripped and silent >= self.watchdog_s - _WATCHDOG_EPS_S:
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
