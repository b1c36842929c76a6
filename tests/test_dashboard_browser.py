"""Mission Control's dashboard page in a real browser: headless Debian chromium via Playwright.

``tests/test_mission_server.py`` checks the dashboard *stream* with a bare WebSocket; only a
browser runs the page's own JavaScript, so only a browser catches a page that connects to the
wrong path, draws the field upside down, mislabels robots or wires a button to the wrong action.

Set-up: ``make test`` installs Debian's chromium (``/usr/bin/chromium``) and the PyPI
``playwright`` package, which drives it through ``executable_path`` (Playwright's own browser
download does not work on the CI machines). Without chromium these tests *fail* and say so,
because a silent skip would hide the missing set-up; ``STIGMAX_SKIP_BROWSER=1`` skips them.

The server is a real :class:`MissionControl` on a free loopback port, run on an asyncio loop in
a background thread of the test process. That keeps it in-process, so the tests read the
server's own state (``running``, ``field()``, ``stats``) and compare the pixels on the page
with the field the server holds, while Playwright's sync API drives the browser from the main
thread. Robots are :class:`RobotClient` instances on the server's loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import math
import os
import re
import shutil
import threading
import time
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import pytest

from stigmax.mission.client import RobotClient
from stigmax.mission.server import MissionConfig, MissionControl

if TYPE_CHECKING:
    from playwright.sync_api import Browser, Page

T = TypeVar("T")

TOKENS = {"r1": "t1", "r2": "t2"}
OPERATOR = "op-secret"
ARENA = 8.0
GRID = 32  # the grid size of the other mission tests: the field tick is compiled (cached) once
CANVAS = 720  # the page's canvas is 720 x 720 device pixels
CELL_PX = CANVAS / GRID
PX_PER_M = CANVAS / ARENA

SKIP_ENV = "STIGMAX_SKIP_BROWSER"
CHROMIUM = "/usr/bin/chromium"
# Without the background-networking flags chromium keeps dialling Google services, which this
# network refuses (log spam, slower start); no sandbox because CI runs as root.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-proxy-server",
]

START_TIMEOUT_S = 120.0  # the first MissionControl.start of a process compiles the field tick
UI_TIMEOUT_S = 20.0  # two pytest workers share two slow cores with JAX compiles
UI_TIMEOUT_MS = UI_TIMEOUT_S * 1000

SEARCHING = (0x27, 0xE0, 0xFF)  # the page's robot colours (see its legend)
CARRYING = (0xFF, 0xB0, 0x00)
DISCONNECTED = (0x77, 0x77, 0x77)
BLACK = (0, 0, 0)


# ----------------------------------------------------------------------------- helpers


def _js_round(x: float) -> int:
    """JavaScript's ``Math.round`` (halves go up, unlike Python's ``round``)."""
    return math.floor(x + 0.5)


def palette(i: int) -> tuple[int, int, int]:
    """The page's heat palette for byte ``i``, recomputed from its formula (black → pale yellow)."""
    t = i / 255
    r = _js_round(255 * min(1.0, 1.6 * t))
    g = _js_round(255 * max(0.0, min(1.0, 1.6 * t - 0.55)))
    b = _js_round(255 * max(0.0, min(1.0, 0.9 * math.sin(math.pi * t) + max(0.0, 2.5 * t - 1.6))))
    return r, g, b


def frame_bytes(field: np.ndarray) -> np.ndarray:
    """The bytes the server streams for ``field`` (scaled by its peak), row 0 at y = 0."""
    peak = float(field.max())
    if peak <= 0:
        return np.zeros(field.shape, np.uint8)
    return np.clip(np.rint(field * (255.0 / peak)), 0, 255).astype(np.uint8)


def close_colour(got: tuple[int, ...], want: tuple[int, int, int], tol: int = 2) -> bool:
    return all(abs(int(g) - w) <= tol for g, w in zip(got[:3], want, strict=True))


def wait_until(
    probe: Callable[[], T], ok: Callable[[T], bool], what: str, timeout: float = UI_TIMEOUT_S
) -> T:
    """Polls ``probe`` until ``ok`` accepts its value; fails naming ``what`` and the last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = probe()
        if ok(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not reached in {timeout:.0f} s; last value: {value!r}")
        time.sleep(0.1)


def canvas_cells(page: Page) -> list[list[tuple[int, ...]]]:
    """RGBA of the canvas at the centre of every grid cell, indexed ``[row][col]`` with row 0 at
    y = 0 (the bottom of the picture), i.e. the field's own indexing."""
    top_down = page.evaluate(
        """(n) => {
            const c = document.getElementById("field");
            const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
            const s = c.width / n, out = [];
            for (let r = 0; r < n; r++) {
              const row = [];
              for (let col = 0; col < n; col++) {
                const o = 4 * (Math.floor((r + 0.5) * s) * c.width + Math.floor((col + 0.5) * s));
                row.push([d[o], d[o + 1], d[o + 2], d[o + 3]]);
              }
              out.push(row);
            }
            return out;
        }""",
        GRID,
    )
    return [[tuple(px) for px in row] for row in reversed(top_down)]


def canvas_pixel(page: Page, x: int, y: int) -> tuple[int, ...]:
    """RGBA of one canvas pixel (canvas coordinates: y down)."""
    return tuple(
        page.evaluate(
            """([x, y]) => Array.from(document.getElementById("field").getContext("2d")
                                .getImageData(x, y, 1, 1).data)""",
            [x, y],
        )
    )


def to_canvas(x: float, y: float) -> tuple[float, float]:
    """Arena metres (y up) to canvas pixels (y down)."""
    return x * PX_PER_M, CANVAS - y * PX_PER_M


def field_mismatches(page: Page, field: np.ndarray) -> list[str]:
    """Cells whose colour on the canvas is not the palette colour of the server's field there
    (one byte of rounding slack); empty when the page shows exactly the field."""
    want = frame_bytes(field)
    got = canvas_cells(page)
    bad = []
    for r in range(GRID):
        for c in range(GRID):
            b = int(want[r, c])
            options = [palette(v) for v in range(max(0, b - 1), min(255, b + 1) + 1)]
            px = got[r][c]
            if px[3] != 255 or not any(close_colour(px, o) for o in options):
                bad.append(f"cell (row {r}, col {c}): byte {b} -> {palette(b)}, canvas {px}")
    return bad


def robot_rows(page: Page) -> list[list[str]]:
    """The text of the robots table, one list of cells per row."""
    return page.eval_on_selector_all(
        "#robots tr", "rows => rows.map(r => Array.from(r.cells, c => c.textContent))"
    )


def wait_text(page: Page, selector: str, pattern: str | re.Pattern[str]) -> None:
    """Waits until the element's text matches (Playwright retries until the timeout)."""
    from playwright.sync_api import expect

    expect(page.locator(selector)).to_have_text(pattern, timeout=UI_TIMEOUT_MS)


# ----------------------------------------------------------------------------- server


class MissionThread:
    """A MissionControl on its own event loop in a daemon thread, with robots on that loop.

    Every touch of server or robot state goes through :meth:`call` / :meth:`read`, i.e. runs on
    the server's loop: its counters are plain dicts the loop mutates.
    """

    def __init__(self, cfg: MissionConfig) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="mission", daemon=True)
        self.thread.start()
        self.robots: dict[str, RobotClient] = {}

        async def make() -> MissionControl:
            return MissionControl(cfg)

        self.mc = self.call(make())
        try:
            self.call(self.mc.start(), START_TIMEOUT_S)
        except BaseException:
            self._stop_loop()
            raise

    def call(self, coro: Coroutine[Any, Any, T], timeout: float = UI_TIMEOUT_S) -> T:
        """Runs ``coro`` on the server's loop and returns its result (bounded: a hang fails)."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def read(self, fn: Callable[[], T]) -> T:
        """Evaluates ``fn`` on the server's loop, so it sees a consistent state."""

        async def get() -> T:
            return fn()

        return self.call(get())

    def robot(self, robot_id: str) -> RobotClient:
        """Connects a robot with its token (its ``welcome`` is awaited)."""

        async def connect() -> RobotClient:
            client = RobotClient(self.mc.url, robot_id, TOKENS[robot_id])
            await client.connect()
            return client

        client = self.call(connect())
        self.robots[robot_id] = client
        return client

    def close(self) -> None:
        for client in self.robots.values():
            with contextlib.suppress(Exception):
                self.call(client.close())
        try:
            self.call(self.mc.stop(), 60.0)
        finally:
            self._stop_loop()

    def _stop_loop(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10.0)
        if not self.thread.is_alive():
            self.loop.close()


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    """Headless Debian chromium; fails with the fix when missing.

    Module scope, not session: Playwright's sync API keeps an event loop running on the main
    thread while it is open, and every ``asyncio.run`` in the same process (the other mission
    tests on this pytest worker) would fail with "cannot be called from a running event loop".
    """
    if os.environ.get(SKIP_ENV) == "1":
        pytest.skip(f"{SKIP_ENV}=1: the dashboard browser tests are skipped")
    how = f"run `make test`, which installs it (or set {SKIP_ENV}=1 to skip these tests)"
    try:
        from playwright.sync_api import Error as PlaywrightError
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail(f"the Python package playwright is not installed: {how}", pytrace=False)
    path = CHROMIUM if os.access(CHROMIUM, os.X_OK) else shutil.which("chromium")
    if path is None:
        pytest.fail(f"chromium is not installed ({CHROMIUM} is missing): {how}", pytrace=False)
    with sync_playwright() as pw:
        try:
            b = pw.chromium.launch(executable_path=path, args=CHROMIUM_ARGS, timeout=60_000)
        except PlaywrightError as e:
            pytest.fail(f"chromium at {path} does not start ({e}): {how}", pytrace=False)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def mission(tmp_path: Path) -> Iterator[MissionThread]:
    """A fresh server: no evaporation or diffusion, so the field the page must show is exactly
    the deposits, and 10 dashboard frames a second so the page follows quickly."""
    cfg = MissionConfig(
        data_dir=tmp_path / "mission",
        arena_size=ARENA,
        grid_size=GRID,
        tick_hz=20.0,
        evaporation=0.0,
        diffusion=0.0,
        robot_tokens=TOKENS,
        operator_token=OPERATOR,
        dashboard_hz=10.0,
    )
    server = MissionThread(cfg)
    try:
        yield server
    finally:
        server.close()


@pytest.fixture
def page(browser: Browser, mission: MissionThread) -> Iterator[Page]:
    """The dashboard, opened and live: ``#status`` says connected and a first frame is drawn.

    A page's uncaught JavaScript errors land in ``page.errors`` (asserted empty by the tests).
    """
    context = browser.new_context(viewport={"width": 1280, "height": 900}, device_scale_factor=1)
    p = context.new_page()
    errors: list[str] = []
    p.on("pageerror", lambda e: errors.append(str(e)))
    p.errors = errors  # type: ignore[attr-defined]
    p.set_default_timeout(UI_TIMEOUT_MS)
    try:
        p.goto(mission.mc.dashboard_url, wait_until="load")
        wait_text(p, "#status", "connected")
        wait_text(p, "#tick", re.compile(r"^\d+$"))  # "-" until the first frame is drawn
        yield p
    finally:
        context.close()


# ----------------------------------------------------------------------------- tests


def test_page_shows_the_field_and_the_robots(
    page: Page, mission: MissionThread, tmp_path: Path
) -> None:
    """The canvas is the server's field cell by cell (right way up), robots appear as coloured
    darts pointing along their heading, the table and the count follow connects and
    disconnects, and a screenshot shows the same picture."""
    mc = mission.mc
    assert field_mismatches(page, np.zeros((GRID, GRID), np.float32)) == []  # black, opaque
    assert page.inner_text("#robots-count") == "0" and robot_rows(page) == []

    # Deposits first, before any telemetry: robots without a position are not drawn, so the
    # whole canvas must be the field. Off-centre and asymmetric: a flipped or transposed
    # picture does not match.
    r1 = mission.robot("r1")
    r2 = mission.robot("r2")
    wait_text(page, "#robots-count", "2")
    wait_until(
        lambda: robot_rows(page),
        lambda rows: rows == [["r1", "-", "-", "-", "up"], ["r2", "-", "-", "-", "up"]],
        "a row per connected robot, no position yet",
    )
    for x, y, amount in [(5.0, 6.0, 1.0), (1.3, 6.9, 0.5), (7.0, 0.6, 0.25)]:
        mission.call(r1.deposit(x, y, amount))
    mission.call(r1.wait_acked(UI_TIMEOUT_S))
    mission.call(mc.wait_ticks(1))  # acked once durable; the next tick applies them
    field = mission.read(mc.field)
    assert float(field.sum()) == pytest.approx(1.75, abs=1e-5)
    assert field.max() > 0 and not np.allclose(field, field[::-1])  # up/down matters
    wait_until(lambda: field_mismatches(page, field), lambda bad: bad == [], "canvas == field")
    assert float(page.inner_text("#peak")) == pytest.approx(float(field.max()), rel=5e-3)
    brightest = np.unravel_index(int(np.argmax(field)), field.shape)
    assert canvas_cells(page)[brightest[0]][brightest[1]][:3] == palette(255)

    # Telemetry: r1 searching, heading 0 (east); r2 carrying, heading pi/2 (north).
    a, b = (2.0, 1.5), (6.0, 1.5)
    mission.call(r1.send_telemetry(*a, 0.0))
    mission.call(r2.send_telemetry(*b, math.pi / 2, carrying=True))
    wait_until(
        lambda: robot_rows(page),
        lambda rows: (
            rows == [["r1", "2.00", "1.50", "-", "up"], ["r2", "6.00", "1.50", "carrying", "up"]]
        ),
        "the table shows the telemetry",
    )
    assert page.inner_text("#robots-count") == "2"

    # Each dart's tip is 12 px ahead of its position, its tail 8 px behind: 6 px ahead is
    # inside, 6 px to the side is not. The field there is black, so "not the robot colour"
    # is a real check of the rotation (canvas y is down, arena y is up).
    ax, ay = (round(v) for v in to_canvas(*a))
    bx, by = (round(v) for v in to_canvas(*b))
    wait_until(
        lambda: canvas_pixel(page, ax + 6, ay),
        lambda px: close_colour(px, SEARCHING),
        "r1 drawn searching-blue, pointing east",
    )
    assert close_colour(canvas_pixel(page, ax, ay - 6), BLACK)  # not pointing north
    assert close_colour(canvas_pixel(page, bx, by - 6), CARRYING)  # carrying-amber, north
    assert close_colour(canvas_pixel(page, bx + 6, by), BLACK)  # not east

    # The screenshot is what a person sees: the canvas sits at 1:1 in the page, so the
    # brightest field cell and r1's dart have the same colours in the PNG.
    shot = tmp_path / "dashboard.png"
    page.screenshot(path=str(shot))
    data = shot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    from PIL import Image

    img = Image.open(io.BytesIO(data)).convert("RGB")
    assert img.size == (1280, 900)
    assert len(img.getcolors(maxcolors=1 << 20) or []) > 50  # text, palette, darts: not blank
    box = page.locator("#field").bounding_box()
    assert box is not None
    scale = (box["width"] - 2) / CANVAS  # 1 px border
    assert scale == pytest.approx(1.0, abs=0.01)

    def shot_px(cx: float, cy: float) -> tuple[int, ...]:
        return img.getpixel((int(box["x"] + 1 + cx * scale), int(box["y"] + 1 + cy * scale)))

    br, bc = brightest
    cell_centre = ((bc + 0.5) * CELL_PX, CANVAS - (br + 0.5) * CELL_PX)
    assert close_colour(shot_px(*cell_centre), palette(255), tol=4)
    assert close_colour(shot_px(ax + 6, ay), SEARCHING, tol=4)

    # A robot that leaves stays listed, greyed out, and no longer counts as connected.
    mission.call(r2.close())
    wait_text(page, "#robots-count", "1")
    rows = wait_until(lambda: robot_rows(page), lambda rows: rows[1][4] == "down", "r2 down")
    assert rows[0][4] == "up"
    assert close_colour(canvas_pixel(page, bx, by - 6), DISCONNECTED)
    assert page.errors == []  # type: ignore[attr-defined]


def test_buttons_need_the_operator_token_and_drive_the_server(
    page: Page, mission: MissionThread
) -> None:
    """Stop without a token or with a wrong one leaves the mission running and says why; with
    the operator token, Stop freezes the tick, Start resumes it and Reset zeroes the field —
    on the server and on the page."""
    mc = mission.mc
    dialogs: list[str] = []
    answers = [False, True]  # Reset asks to confirm: cancel the first, accept the second

    def on_dialog(dialog: Any) -> None:
        dialogs.append(dialog.type)
        if answers.pop(0):
            dialog.accept()
        else:
            dialog.dismiss()

    page.on("dialog", on_dialog)
    robot = mission.robot("r1")  # no telemetry: nothing but the field is drawn
    mission.call(robot.deposit(4.0, 4.0, 1.0))
    mission.call(robot.wait_acked(UI_TIMEOUT_S))
    wait_text(page, "#running", "running")
    wait_until(lambda: float(page.inner_text("#peak")), lambda v: v > 0, "peak > 0")

    def stats() -> dict[str, int]:
        return mission.read(lambda: mc.stats)

    def page_tick() -> int:
        return int(page.inner_text("#tick"))

    # No token: the page sends nothing, says why and points at the token field (no prompt).
    page.fill("#token", "")
    page.click("#btn-stop")
    wait_text(page, "#message", re.compile("need the operator token", re.IGNORECASE))
    assert page.evaluate("document.activeElement.id") == "token"
    assert dialogs == []
    assert mission.read(lambda: mc.running) is True
    # Wrong token: the server refuses it (unauthenticated) and the page shows the refusal.
    page.fill("#token", "not-the-token")
    page.click("#btn-stop")
    wait_text(page, "#message", re.compile(r"refused \(unauthenticated\).*wrong operator token"))
    assert stats().get("error.unauthenticated", 0) >= 1
    assert "control.stop" not in stats()
    assert mission.read(lambda: mc.running) is True
    t0 = page_tick()
    wait_until(page_tick, lambda t: t > t0 + 2, "the tick still advances")
    assert page.inner_text("#running") == "running"

    # The operator token: Stop.
    page.fill("#token", OPERATOR)
    page.click("#btn-stop")
    wait_text(page, "#message", re.compile(r"^stop done at tick \d+$"))
    assert mission.read(lambda: mc.running) is False
    wait_text(page, "#running", "stopped")
    frozen = mission.read(lambda: mc.tick)
    wait_until(page_tick, lambda t: t == frozen, "the page shows the frozen tick")
    sent = stats().get("latest_sent", 0)  # the dashboard's frames (r1 has no pose: no patches)
    mission.call(mc.wait_ticks(12))  # twelve loop steps while stopped ...
    wait_until(lambda: stats().get("latest_sent", 0), lambda n: n >= sent + 3, "three frames")
    assert page_tick() == frozen == mission.read(lambda: mc.tick)  # ... and the tick stood still

    # Start: the tick moves again.
    page.click("#btn-start")
    wait_text(page, "#message", re.compile(r"^start done at tick \d+$"))
    assert mission.read(lambda: mc.running) is True
    wait_text(page, "#running", "running")
    wait_until(page_tick, lambda t: t > frozen + 2, "the tick advances after Start")

    # Reset: the field is zero on the server and black on the page.
    assert mission.read(mc.total_mass) == pytest.approx(1.0, abs=1e-5)
    assert field_mismatches(page, np.zeros((GRID, GRID), np.float32)) != []
    page.click("#btn-reset")  # cancelled at the confirmation: nothing happens
    wait_text(page, "#message", "reset cancelled")
    assert mission.read(mc.total_mass) == pytest.approx(1.0, abs=1e-5)
    page.click("#btn-reset")  # confirmed
    wait_text(page, "#message", re.compile(r"^reset done at tick \d+$"))
    assert mission.read(mc.total_mass) == 0.0
    assert not mission.read(mc.field).any()
    wait_text(page, "#peak", "0.00")
    assert field_mismatches(page, np.zeros((GRID, GRID), np.float32)) == []
    assert mission.read(lambda: mc.running) is True
    assert {k: v for k, v in stats().items() if k.startswith("control.")} == {
        "control.stop": 1,
        "control.start": 1,
        "control.reset": 1,
    }
    assert dialogs == ["confirm", "confirm"]  # only Reset asks, and only to confirm
    assert page.errors == []  # type: ignore[attr-defined]


def test_a_lost_link_greys_out_the_last_frame(page: Page, mission: MissionThread) -> None:
    """When Mission Control goes away, the page must not keep showing the last frame as live."""
    robot = mission.robot("r1")
    mission.call(robot.send_telemetry(2.0, 1.5, 0.0))
    wait_text(page, "#robots-count", "1")
    wait_text(page, "#running", "running")
    spot = tuple(int(v) for v in to_canvas(6.0, 6.0))  # no field, no robot there: black
    before = canvas_pixel(page, *spot)
    mission.call(mission.mc.stop(), 60.0)
    wait_text(page, "#status", re.compile("disconnected"))
    wait_text(page, "#running", "-")
    wait_text(page, "#robots-count", "-")
    after = canvas_pixel(page, *spot)
    assert before[:3] == (0, 0, 0)
    assert after[:3] == pytest.approx((77, 77, 77), abs=2)  # one 60% grey veil over black
