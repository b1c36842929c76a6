"""Mission Control's configuration: :class:`MissionConfig` (validated on construction) and the
robot-token file reader :func:`load_tokens`. No JAX here: the robot side may import it.
"""

from __future__ import annotations

import dataclasses
import hmac
import ipaddress
import json
import math
import os
import re
import ssl
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

from stigmax.mission.messages import Limits

__all__ = ["MissionConfig", "is_loopback", "load_tokens", "tokens_equal"]

_ROBOT_ID = re.compile(r"[A-Za-z0-9_.:-]{1,64}")
_MAX_TOKEN_LEN = 256


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is the loopback interface."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def tokens_equal(expected: str, given: str) -> bool:
    """Constant-time comparison of a configured secret with the one a client sent."""
    return hmac.compare_digest(expected.encode("utf-8"), given.encode("utf-8"))


def _bad(name: str, value: Any, allowed: str) -> ValueError:
    shown = repr(value)
    if len(shown) > 60:
        shown = shown[:57] + "..."
    return ValueError(f"MissionConfig.{name} = {shown} is not allowed; allowed: {allowed}")


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_int(name: str, value: Any, lo: int, hi: int | None = None) -> None:
    ok = isinstance(value, int) and not isinstance(value, bool)
    if not ok or value < lo or (hi is not None and value > hi):
        raise _bad(name, value, f"an integer in [{lo}, {'∞' if hi is None else hi}]")


def _check_float(
    name: str, value: Any, lo: float, hi: float = math.inf, *, lo_open: bool = False
) -> None:
    ok = _is_number(value) and math.isfinite(value)
    if ok:
        ok = (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        left = "(" if lo_open else "["
        raise _bad(name, value, f"a finite number in {left}{lo}, {hi}]")


def _check_tokens(name: str, tokens: Any) -> dict[str, str]:
    if not isinstance(tokens, Mapping):
        raise _bad(name, tokens, "a mapping robot_id -> token")
    out: dict[str, str] = {}
    for robot_id, token in tokens.items():
        if not isinstance(robot_id, str) or not _ROBOT_ID.fullmatch(robot_id):
            raise _bad(name, robot_id, "robot ids of 1..64 characters from [A-Za-z0-9_.:-]")
        if not isinstance(token, str) or not 1 <= len(token) <= _MAX_TOKEN_LEN:
            raise ValueError(  # never echo a token
                f"MissionConfig.{name}[{robot_id!r}]: the token is not allowed; "
                f"allowed: a string of 1..{_MAX_TOKEN_LEN} characters"
            )
        out[robot_id] = token
    return out


def read_yaml_or_json(p: Path, what: str, *, quote_error: bool) -> Any:
    """A ``.json`` file as JSON, anything else as YAML (an empty YAML file reads as ``None``).

    Errors are ``ValueError`` naming ``what`` and the path; ``quote_error`` adds the parser's message.
    """
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"{what} {p}: cannot read it ({e})") from None
    try:
        if p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as e:
        detail = str(e) if quote_error else type(e).__name__
        raise ValueError(f"{what} {p}: not valid YAML/JSON ({detail})") from None
    return data


def load_tokens(path: str | os.PathLike[str]) -> dict[str, str]:
    """Reads a robot-token file: a YAML or JSON mapping ``robot_id: token``.

    Kept out of the main config so the config can be committed and the secrets cannot.
    """
    p = Path(path)
    # The parser's message may quote the file's text, i.e. a token: only its type is shown.
    data = read_yaml_or_json(p, "tokens file", quote_error=False)
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ValueError(f"tokens file {p}: expected a mapping robot_id -> token")
    return _check_tokens("robot_tokens", data)


@dataclasses.dataclass(frozen=True)
class MissionConfig:
    """Everything Mission Control needs; validated on construction (errors name the field).

    Build it directly, with :meth:`from_mapping` or with :meth:`from_file` (YAML/JSON whose keys
    are these field names, plus ``tokens_file`` to read ``robot_tokens`` from a separate file).
    """

    host: str = "127.0.0.1"
    """Interface to bind; loopback by default (see "Security model" in docs/mission.md)."""
    port: int = 0
    """TCP port; 0 picks a free one (read it back from :attr:`MissionControl.port`)."""
    arena_size: float = 20.0
    """Side of the square arena in m."""
    grid_size: int = 64
    """Cells per side of the pheromone grid."""
    patch_radius: int = 3
    """Patches are (2·patch_radius + 1)² cells around the robot's cell."""
    tick_hz: float = 10.0
    """Field ticks per second."""
    evaporation: float = 0.01
    """Fraction of every cell lost per tick, in [0, 1]."""
    diffusion: float = 0.05
    """Diffusion coefficient per tick, in [0, 0.25] (the explicit scheme's stability limit)."""
    max_deposit: float = 1.0
    """Largest amount of one deposit."""
    robot_tokens: Mapping[str, str] = dataclasses.field(default_factory=dict, repr=False)
    """robot_id -> token; only these robots may connect."""
    operator_token: str | None = dataclasses.field(default=None, repr=False)
    """Secret for dashboard controls; None refuses every control."""
    data_dir: Path = Path("runs/mission")
    """Where the SQLite store and the snapshots live (relative paths: to the working dir)."""
    snapshot_every: int = 50
    """Ticks between field snapshots."""
    rate_hz: float = 50.0
    """Per-robot sustained message rate (token bucket refill, messages/s)."""
    rate_burst: int = 100
    """Per-robot burst (token bucket size)."""
    max_message_bytes: int = 4096
    """Longest accepted frame; longer ones are answered ``too_large``."""
    max_speed: float = 5.0
    """Largest |telemetry.v| in m/s."""
    max_turn_rate: float = 20.0
    """Largest |telemetry.omega| in rad/s."""
    neighbour_radius: float = 2.0
    """Range in m of the neighbour count and nearest distance sent with each patch (set it to
    the policy's ``SimParams.neighbour_radius``, scaled to the arena, as ``stigmax robot``
    prints it)."""
    dashboard_hz: float = 4.0
    """Dashboard frames per second."""
    dashboard_max_cells: int = 128
    """Dashboard field side at most this many cells (block-averaged when the grid is larger)."""
    deposit_batch: int = 256
    """Deposits per compiled field call (more in one tick are applied in several calls)."""
    max_outbox: int = 256
    """Replies (acks, errors) queued per connection before the server stops reading it."""
    hello_rate_hz: float = 200.0
    """Robot handshakes admitted per second on average (a token bucket on the server's clock);
    beyond it an upgrade is answered HTTP 503 and the robot retries after its backoff, so a
    reconnect storm cannot starve the robots already connected ("Reconnect storms" in
    docs/mission.md)."""
    hello_burst: int = 50
    """Robot handshakes admitted at once before ``hello_rate_hz`` applies (the bucket's size)."""
    max_pending_hellos: int = 64
    """Robot connections at most between their upgrade and the end of their hello; more
    upgrades are answered HTTP 503 meanwhile."""
    hello_timeout_s: float = 10.0
    """A connection must authenticate within this time."""
    close_timeout_s: float = 2.0
    """How long a close handshake may take before the socket is dropped."""
    socket_send_buffer: int | None = None
    """SO_SNDBUF of each accepted socket in bytes (None: the OS default, autotuned up to
    ``net.ipv4.tcp_wmem``); a small value bounds the kernel memory a client that stops reading
    can pin, at some cost in throughput over long links."""
    tls_cert: Path | None = None
    """PEM certificate (chain) of the server; with ``tls_key`` the one port serves ``wss://`` and
    ``https://`` instead of ``ws://`` and ``http://`` ("Security model" in docs/mission.md)."""
    tls_key: Path | None = None
    """PEM private key of ``tls_cert`` (not encrypted: the server starts unattended)."""

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise _bad("host", self.host, "a non-empty host name or address")
        _check_int("port", self.port, 0, 65535)
        _check_float("arena_size", self.arena_size, 0.0, lo_open=True)
        _check_int("grid_size", self.grid_size, 1, 8192)
        _check_int("patch_radius", self.patch_radius, 0, self.grid_size)
        _check_float("tick_hz", self.tick_hz, 0.0, 1000.0, lo_open=True)
        _check_float("evaporation", self.evaporation, 0.0, 1.0)
        _check_float("diffusion", self.diffusion, 0.0, 0.25)
        _check_float("max_deposit", self.max_deposit, 0.0, lo_open=True)
        object.__setattr__(
            self, "robot_tokens", MappingProxyType(_check_tokens("robot_tokens", self.robot_tokens))
        )
        tok = self.operator_token
        if tok is not None and (not isinstance(tok, str) or not 1 <= len(tok) <= _MAX_TOKEN_LEN):
            raise ValueError(
                "MissionConfig.operator_token is not allowed; "
                f"allowed: None or a string of 1..{_MAX_TOKEN_LEN} characters"
            )
        if not isinstance(self.data_dir, str | os.PathLike):
            raise _bad("data_dir", self.data_dir, "a path")
        object.__setattr__(self, "data_dir", Path(self.data_dir))
        _check_int("snapshot_every", self.snapshot_every, 1)
        _check_float("rate_hz", self.rate_hz, 0.0, lo_open=True)
        _check_int("rate_burst", self.rate_burst, 1)
        _check_int("max_message_bytes", self.max_message_bytes, 256, 1 << 20)
        _check_float("max_speed", self.max_speed, 0.0, lo_open=True)
        _check_float("max_turn_rate", self.max_turn_rate, 0.0, lo_open=True)
        _check_float("neighbour_radius", self.neighbour_radius, 0.0)
        _check_float("dashboard_hz", self.dashboard_hz, 0.0, 60.0, lo_open=True)
        _check_int("dashboard_max_cells", self.dashboard_max_cells, 8, 2048)
        _check_int("deposit_batch", self.deposit_batch, 1, 1 << 16)
        _check_int("max_outbox", self.max_outbox, 1)
        _check_float("hello_rate_hz", self.hello_rate_hz, 0.0, 1e6, lo_open=True)
        _check_int("hello_burst", self.hello_burst, 1, 1 << 20)
        _check_int("max_pending_hellos", self.max_pending_hellos, 1, 1 << 20)
        _check_float("hello_timeout_s", self.hello_timeout_s, 0.0, lo_open=True)
        _check_float("close_timeout_s", self.close_timeout_s, 0.0, lo_open=True)
        if self.socket_send_buffer is not None:
            _check_int("socket_send_buffer", self.socket_send_buffer, 4096, 1 << 26)
        for name in ("tls_cert", "tls_key"):
            value = getattr(self, name)
            if value is not None:
                if not isinstance(value, str | os.PathLike) or not os.fspath(value):
                    raise _bad(name, value, "None or the path of a PEM file")
                object.__setattr__(self, name, Path(value))
        if (self.tls_cert is None) != (self.tls_key is None):
            given, missing = (
                ("tls_cert", "tls_key") if self.tls_key is None else ("tls_key", "tls_cert")
            )
            raise ValueError(
                f"MissionConfig.{given} is set but {missing} is not; allowed: both (TLS: the "
                "certificate and its private key) or neither (plain ws://)"
            )

    @property
    def tls(self) -> bool:
        """Whether the server speaks TLS (``wss://``, ``https://``)."""
        return self.tls_cert is not None

    def tls_context(self) -> ssl.SSLContext | None:
        """The server's TLS context from ``tls_cert`` and ``tls_key`` (None without TLS).

        Raises:
            ValueError: naming the field and the file: missing, unreadable, not PEM, or a key
                that does not belong to the certificate.
        """
        if self.tls_cert is None or self.tls_key is None:
            return None
        for name, path in (("tls_cert", self.tls_cert), ("tls_key", self.tls_key)):
            try:
                path.read_bytes()
            except FileNotFoundError:
                raise ValueError(f"MissionConfig.{name}: {path} does not exist") from None
            except OSError as e:
                raise ValueError(f"MissionConfig.{name}: cannot read {path} ({e})") from None
        ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        try:
            # An encrypted key gets an empty password (an error) instead of a prompt on stdin.
            ctx.load_cert_chain(self.tls_cert, self.tls_key, password=lambda: b"")
        except ssl.SSLError as e:
            why = (
                "the key does not belong to the certificate"
                if "KEY_VALUES_MISMATCH" in str(e)
                else "expected a PEM certificate (chain) and its unencrypted PEM private key"
            )
            raise ValueError(
                f"MissionConfig.tls_cert={self.tls_cert}, tls_key={self.tls_key}: {why} ({e})"
            ) from None
        return ctx

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> MissionConfig:
        """Builds a config from a mapping of field names (``tokens_file`` reads the tokens)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"mission config must be a mapping, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        values = dict(data)
        tokens_file = values.pop("tokens_file", None)
        unknown = sorted(str(k) for k in values if k not in names)
        if unknown:
            raise ValueError(
                f"mission config: unknown key {unknown[0]!r}; "
                f"allowed: {sorted([*names, 'tokens_file'])}"
            )
        if tokens_file is not None:
            tokens = dict(values.get("robot_tokens") or {})
            tokens.update(load_tokens(tokens_file))
            values["robot_tokens"] = tokens
        return cls(**values)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> MissionConfig:
        """Reads a YAML or JSON config file (see :meth:`from_mapping`)."""
        data = read_yaml_or_json(Path(path), "mission config", quote_error=True)
        return cls.from_mapping(data or {})

    def limits(self) -> Limits:
        """The decoder limits that follow from this config."""
        return Limits(
            arena_size=float(self.arena_size),
            max_bytes=self.max_message_bytes,
            max_deposit=float(self.max_deposit),
            max_speed=float(self.max_speed),
            max_turn_rate=float(self.max_turn_rate),
        )

    @property
    def cell_size(self) -> float:
        """Side of a grid cell in m."""
        return self.arena_size / self.grid_size

    def summary(self) -> dict[str, Any]:
        """The non-secret settings, for the ``start`` event and the dashboard."""
        skip = {"robot_tokens", "operator_token"}
        out = {
            f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in skip
        }
        out["data_dir"] = str(self.data_dir)
        out["tls_cert"] = None if self.tls_cert is None else str(self.tls_cert)
        out["tls_key"] = None if self.tls_key is None else str(self.tls_key)
        out["robots"] = sorted(self.robot_tokens)
        out["operator_token_set"] = self.operator_token is not None
        return out
