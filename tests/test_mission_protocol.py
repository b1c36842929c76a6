"""Mission Control behaves as its protocol page (docs/protocol.md) says, and the page lists what
the code can send.

Behaviour: an ``unsupported_protocol`` hello is answered and the connection closed with
``UNSUPPORTED_PROTOCOL_CLOSE_CODE``; a dashboard ``control`` without a token is answered
``unauthenticated`` and does nothing. Docs against code: the page's tables of error codes, close
codes, HTTP statuses, endpoints and messages equal the sets found in the source (the error-code
and close-code literals every ``fail``/``error_frame``/``MessageError``/``close`` call passes, the
statuses of ``respond``, the paths, the message tags).
"""

from __future__ import annotations

import asyncio
import json
import re
from collections.abc import Awaitable
from pathlib import Path
from typing import Any, TypeVar

import pytest
import websockets
from websockets.exceptions import ConnectionClosed

from stigmax.mission import messages
from stigmax.mission.dashboard import DASHBOARD_PATHS, DASHBOARD_WS_PATH
from stigmax.mission.messages import (
    CLOSE_CODES,
    ERROR_CODES,
    UNSUPPORTED_PROTOCOL_CLOSE_CODE,
    Error,
    Hello,
    decode_server_message,
    encode,
)
from stigmax.mission.robot_endpoint import ROBOT_PATH
from stigmax.mission.server import MissionConfig, MissionControl

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "protocol.md"
SOURCES = sorted((ROOT / "src" / "stigmax" / "mission").glob("*.py"))
T = TypeVar("T")


def run(coro: Awaitable[T], timeout: float = 45.0) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


def config(tmp_path: Path) -> MissionConfig:
    return MissionConfig(
        data_dir=tmp_path / "mission",
        arena_size=8.0,
        grid_size=32,
        tick_hz=20.0,
        robot_tokens={"r1": "t1"},
        operator_token="op",
    )


def test_an_unsupported_protocol_hello_is_answered_then_the_connection_is_closed(
    tmp_path: Path,
) -> None:
    async def body() -> None:
        async with MissionControl(config(tmp_path)) as mc:
            ws = await websockets.connect(mc.url)
            await ws.send(encode(Hello(robot_id="r1", token="t1", protocol=2)), text=True)
            err = decode_server_message(await ws.recv())
            assert isinstance(err, Error)
            assert (err.code, err.field) == ("unsupported_protocol", "protocol")
            assert "allowed: 1" in err.message
            with pytest.raises(ConnectionClosed) as closed:
                await asyncio.wait_for(ws.recv(), 5.0)
            assert closed.value.rcvd is not None
            assert closed.value.rcvd.code == UNSUPPORTED_PROTOCOL_CLOSE_CODE == 4002
            assert mc.stats.get("connections", 0) == 0 and mc.stats["auth_failures"] == 1
            # The right version on a new connection is welcomed.
            ws = await websockets.connect(mc.url)
            await ws.send(encode(Hello(robot_id="r1", token="t1", protocol=1)), text=True)
            assert decode_server_message(await ws.recv()).robot_id == "r1"  # type: ignore[union-attr]
            await ws.close()

    run(body())


def test_a_control_without_a_token_is_unauthenticated_and_does_nothing(tmp_path: Path) -> None:
    async def body() -> None:
        async with MissionControl(config(tmp_path)) as mc:
            async with websockets.connect(mc.dashboard_ws_url) as dash:

                async def reply() -> dict[str, Any]:
                    while True:
                        msg = json.loads(await asyncio.wait_for(dash.recv(), 5.0))
                        if msg["type"] != "frame":
                            return msg

                for no_token in (
                    {"type": "control", "action": "stop"},
                    {"type": "control", "action": "stop", "token": ""},
                    {"type": "control", "action": "stop", "token": None},
                    {"type": "control", "action": "explode"},  # authority before the action
                ):
                    await dash.send(json.dumps(no_token))
                    err = await reply()
                    assert (err["type"], err["code"], err["field"]) == (
                        "error",
                        "unauthenticated",
                        "token",
                    ), no_token
                assert mc.running and mc.stats.get("control.stop", 0) == 0
                await dash.send(json.dumps({"type": "control", "action": "stop", "token": "op"}))
                assert (await reply())["type"] == "control_ok"
                assert not mc.running
            refused = mc.store.events(kind="control_refused")
            assert len(refused) == 4

    run(body())


# --------------------------------------------------------------------------- docs against code


def _section(title: str) -> str:
    text = PAGE.read_text(encoding="utf-8")
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end >= 0 else len(text)]


def _first_column(title: str) -> list[str]:
    """The first cells of the table in section ``title`` (backticks stripped), header skipped."""
    rows = [line for line in _section(title).splitlines() if line.startswith("|")]
    cells = [row.split("|")[1].strip() for row in rows[2:]]
    return [c.strip("`") for c in cells]


def _source() -> str:
    return "\n".join(p.read_text(encoding="utf-8") for p in SOURCES)


def test_the_page_lists_exactly_the_error_codes_the_code_can_send() -> None:
    documented = _first_column("Error codes")
    assert len(documented) == len(set(documented))
    assert set(documented) == set(ERROR_CODES)
    emitted = set(re.findall(r'(?:fail|error_frame|MessageError)\(\s*"([a-z_]+)"', _source()))
    assert emitted == set(ERROR_CODES), emitted ^ set(ERROR_CODES)


def test_the_page_lists_exactly_the_close_codes_the_server_sends() -> None:
    documented = {int(c) for c in _first_column("Close codes")}
    assert documented == set(CLOSE_CODES)
    closes = re.findall(r"\.close\(\s*([0-9]+|[A-Z_]+)\s*,", _source())
    sent = {int(c) if c.isdigit() else getattr(messages, c) for c in closes}
    assert sent, "no close(...) call found: the regex no longer matches the code"
    # 1001 (server stopping) and 1009 (frame too big) are sent by websockets itself.
    assert sent | {1001, 1009} == set(CLOSE_CODES)


def test_the_page_lists_every_http_status_endpoint_and_message() -> None:
    statuses = {int(s) for s in _first_column("HTTP answers")}
    responded = {int(s) for s in re.findall(r"respond\(\s*(\d{3})", _source())}
    assert responded and responded | {101, 426} == statuses  # 101, 426: websockets' own
    endpoints = _section("Endpoints")
    for path in (ROBOT_PATH, DASHBOARD_WS_PATH, *DASHBOARD_PATHS):
        assert f"`{path}`" in endpoints, path
    text = PAGE.read_text(encoding="utf-8")
    classes = (*messages.RobotMessage.__args__, *messages.ServerMessage.__args__)
    tags = [str(cls.__struct_config__.tag) for cls in classes]
    for tag in [*tags, "control", "control_ok", "frame"]:
        assert f"**`{tag}`**" in text, f"message {tag!r} is not documented"
