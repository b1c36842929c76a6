"""Frames, videos and the live viewer: pixels land where the world says, files are whole or absent."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np
import pytest

from stigmax.core.scene import Scene
from stigmax.render import frames as F
from stigmax.render.frames import render_frame
from stigmax.render.video import write_video


def _scene(**changes: Any) -> Scene:
    """A 2 m × 1 m arena with no agents; tests add what they look at."""
    base: dict[str, Any] = {
        "width": 2.0,
        "height": 1.0,
        "agent_pos": np.zeros((0, 2)),
        "agent_heading": np.zeros(0),
        "agent_radius": 0.05,
        "agent_alive": np.zeros(0, bool),
        "agent_load": np.zeros(0, bool),
    }
    base.update(changes)
    return Scene(**base)


def _agents(pos: list[tuple[float, float]], **changes: Any) -> dict[str, Any]:
    n = len(pos)
    out: dict[str, Any] = {
        "agent_pos": np.asarray(pos, float),
        "agent_heading": np.zeros(n),
        "agent_alive": np.ones(n, bool),
        "agent_load": np.zeros(n, bool),
    }
    out.update(changes)
    return out


def _pixel(frame: np.ndarray, x: float, y: float, scene: Scene) -> np.ndarray:
    """The pixel at world point ``(x, y)`` (y up)."""
    s = frame.shape[1] / scene.width
    col = min(int(x * s), frame.shape[1] - 1)
    row = min(int((scene.height - y) * s), frame.shape[0] - 1)
    return frame[row, col].astype(int)


BG = np.asarray(F.BACKGROUND)

# imageio starts ffmpeg with fork+exec; JAX (imported by other test modules) warns about any fork, but
# exec right after fork is safe.
pytestmark = pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called:RuntimeWarning")


# ---------------------------------------------------------------------------- frames


@pytest.mark.parametrize(
    ("width", "height", "size", "shape"),
    [(2.0, 1.0, 512, (256, 512, 3)), (1.0, 1.0, 300, (300, 300, 3)), (1.0, 3.0, 90, (90, 30, 3))],
)
def test_frame_shape_dtype_and_aspect(width: float, height: float, size: int, shape: tuple) -> None:
    frame = render_frame(_scene(width=width, height=height), size)
    assert frame.shape == shape and frame.dtype == np.uint8
    assert frame.flags.writeable and frame.flags.c_contiguous


def test_empty_scene_is_background() -> None:
    frame = render_frame(_scene(), 128)
    assert (frame == BG).all()


def test_agents_are_drawn_where_they_are_with_load_colours_and_y_up() -> None:
    scene = _scene(
        agent_radius=0.06,
        **_agents(
            [(0.3, 0.25), (1.7, 0.75), (1.0, 0.5)],
            agent_load=np.array([False, True, False]),
            agent_alive=np.array([True, True, False]),
        ),
    )
    frame = render_frame(scene, 512, show_text=False)
    # Sampled beside the centre: the heading line (+x here) starts at the centre.
    idle, loaded, dead = (_pixel(frame, x, y + 0.03, scene) for x, y in scene.agent_pos)
    # Bottom-left agent shows in the bottom half of the image: world y points up.
    assert (idle == F.AGENT_IDLE).all()
    assert (loaded == F.AGENT_LOADED).all()
    # A dead agent is an outline: background at its centre, grey on its rim.
    assert (dead == BG).all()
    rim = _pixel(frame, 1.0 + 0.06 * 0.9, 0.5, scene)
    assert (rim == F.DEAD_COLOUR).all()
    # Mirror points (y flipped) hold nothing.
    assert (_pixel(frame, 0.3, 0.75, scene) == BG).all()


def test_heading_line_points_along_the_heading() -> None:
    scene = _scene(agent_radius=0.05, **_agents([(1.0, 0.5)], agent_heading=np.array([np.pi / 2])))
    frame = render_frame(scene, 512, show_text=False)
    # Heading +y (up in the world): the line sticks out above the disc, not below it.
    assert (_pixel(frame, 1.0, 0.5 + 0.07, scene) == F.HEADING_COLOUR).all()
    assert (_pixel(frame, 1.0, 0.5 - 0.07, scene) == BG).all()


def test_field_is_brighter_where_strong_and_faint_trails_show() -> None:
    field = np.zeros((1, 10, 20), np.float32)
    field[0, 2, 5] = 10.0  # strong cell: x in [0.5, 0.6], y in [0.2, 0.3]
    field[0, 7, 15] = 0.1  # a trail at 1 % of the peak
    with_field = render_frame(_scene(field=field), 512, show_text=False, smooth_field=False)
    without = render_frame(_scene(), 512, show_text=False)
    strong = _pixel(with_field, 0.55, 0.25, _scene())
    faint = _pixel(with_field, 1.55, 0.75, _scene())
    assert strong.sum() > _pixel(without, 0.55, 0.25, _scene()).sum() + 300
    assert faint.sum() > BG.sum() + 30, "a 1 % trail should stay visible"
    assert strong.sum() > faint.sum()
    assert (_pixel(with_field, 1.0, 0.5, _scene()) == BG).all()
    # Channel 0 is green, channel 1 magenta.
    two = np.zeros((2, 10, 20), np.float32)
    two[0, 2, 5] = 1.0
    two[1, 7, 15] = 1.0
    frame = render_frame(_scene(field=two), 512, show_text=False)
    g = _pixel(frame, 0.55, 0.25, _scene())
    m = _pixel(frame, 1.55, 0.75, _scene())
    assert g[1] > g[0] and g[1] > g[2]
    assert m[0] > m[1] and m[2] > m[1]


def test_fixed_field_scale_keeps_brightness_comparable() -> None:
    weak = np.full((1, 4, 8), 0.5, np.float32)
    strong = np.full((1, 4, 8), 5.0, np.float32)
    a = render_frame(_scene(field=weak), 64, show_text=False, field_scale=5.0)
    b = render_frame(_scene(field=strong), 64, show_text=False, field_scale=5.0)
    assert a.sum() < b.sum()
    # Per-frame scaling makes two uniform fields look the same.
    c = render_frame(_scene(field=weak), 64, show_text=False)
    d = render_frame(_scene(field=strong), 64, show_text=False)
    np.testing.assert_array_equal(c, d)


def test_obstacles_nest_and_items() -> None:
    scene = _scene(
        circles=np.array([[0.4, 0.5, 0.2]]),
        rects=np.array([[1.3, 0.1, 1.6, 0.4]]),
        nest=(1.0, 0.6, 0.2),
        items=np.array([[1.8, 0.8]]),
        agent_radius=0.05,
    )
    frame = render_frame(scene, 512, show_text=False)
    assert (_pixel(frame, 0.4, 0.5, scene) == F.OBSTACLE_FILL).all()
    assert (_pixel(frame, 1.45, 0.25, scene) == F.OBSTACLE_FILL).all()
    assert (_pixel(frame, 1.45, 0.6, scene) == BG).all()  # the rect's y-mirror
    assert (_pixel(frame, 1.0, 0.6, scene) == BG).all()  # the nest is a ring: its centre is empty
    assert (_pixel(frame, 1.0 + 0.198, 0.6, scene) == F.NEST_COLOUR).all()
    assert (_pixel(frame, 1.8, 0.8, scene) == F.ITEM_COLOUR).all()


def test_text_overlay() -> None:
    plain = render_frame(_scene(), 256)
    titled = render_frame(_scene(title="foraging-v0 t=3", lines=["food 2/36"]), 256)
    hidden = render_frame(
        _scene(title="foraging-v0 t=3", lines=["food 2/36"]), 256, show_text=False
    )
    assert not np.array_equal(plain[:30, :100], titled[:30, :100])
    assert (titled[:30, :100] > 200).any()  # light text
    np.testing.assert_array_equal(plain, hidden)


def test_bad_scenes_raise() -> None:
    with pytest.raises(ValueError, match="positive"):
        render_frame(_scene(width=0.0))
    with pytest.raises(ValueError, match=r"\(C, H, W\)"):
        render_frame(_scene(field=np.zeros((1, 1, 2, 2))))


def _busy_scene() -> Scene:
    """The 20 m foraging arena at its busiest: a full field, 100 agents, items, nest, obstacle, text."""
    rng = np.random.default_rng(0)
    n = 100
    return _scene(
        width=20.0,
        height=20.0,
        agent_radius=0.2,
        field=rng.random((1, 64, 64)).astype(np.float32),
        items=rng.random((36, 2)) * 20,
        nest=(10.0, 10.0, 1.5),
        circles=np.array([[5.0, 5.0, 1.0]]),
        title="busy",
        lines=["a", "b"],
        **_agents(list(map(tuple, rng.random((n, 2)) * 20)), agent_heading=rng.random(n)),
    )


def test_busy_frame_draws_every_layer_deterministically() -> None:
    """The scene benchmarks/bench_render.py times: every layer lands, the same way every time."""
    scene = _busy_scene()
    field_before = scene.field.copy()
    frame = render_frame(scene)
    assert frame.shape == (512, 512, 3) and frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, render_frame(scene))
    np.testing.assert_array_equal(scene.field, field_before)  # the scene is not touched

    def count(colour: tuple[int, int, int]) -> int:
        return int(np.all(frame == np.asarray(colour, np.uint8), axis=-1).sum())

    for colour in (F.AGENT_IDLE, F.HEADING_COLOUR, F.ITEM_COLOUR, F.NEST_COLOUR, F.OBSTACLE_FILL):
        assert count(colour) > 0, colour
    assert frame.mean() > np.mean(F.BACKGROUND) + 20  # the field brightens the whole arena
    assert (_pixel(frame, 5.0, 5.0, scene) == F.OBSTACLE_FILL).all()
    assert (_pixel(frame, 10.0 + 1.45, 10.0, scene) == F.NEST_COLOUR).all()


# ---------------------------------------------------------------------------- video


def _frames(n: int, h: int = 31, w: int = 45) -> list[np.ndarray]:
    """Distinct frames (a moving bar), odd-sized to exercise padding."""
    out = []
    for i in range(n):
        f = np.zeros((h, w, 3), np.uint8)
        f[:, (i * 3) % w] = 255
        f[..., 2] = 20 * i
        out.append(f)
    return out


def test_mp4_round_trip(tmp_path: Path) -> None:
    target = tmp_path / "nested" / "deeper" / "run.mp4"
    out = write_video(iter(_frames(12)), target, fps=12)
    assert out == target and target.is_file()
    reader = imageio.get_reader(target, format="FFMPEG")
    try:
        got = [frame for frame in reader]
        fps = reader.get_meta_data()["fps"]
    finally:
        reader.close()
    assert len(got) == 12 and fps == 12
    assert got[0].shape == (32, 46, 3)  # padded to even sizes
    assert os.listdir(target.parent) == ["run.mp4"]


def test_gif_round_trip(tmp_path: Path) -> None:
    target = tmp_path / "run.gif"
    write_video(_frames(7), target, fps=10)
    got = imageio.mimread(target)
    assert len(got) == 7 and got[0].shape[:2] == (31, 45)
    assert os.listdir(tmp_path) == ["run.gif"]


@pytest.mark.parametrize("name", ["run.avi", "run", "run.MP4.bak"])
def test_bad_suffix_rejected(tmp_path: Path, name: str) -> None:
    with pytest.raises(ValueError, match=r"allowed: \.mp4, \.gif"):
        write_video(_frames(2), tmp_path / name)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_failed_write_leaves_nothing_and_keeps_old_file(tmp_path: Path, suffix: str) -> None:
    target = tmp_path / f"run{suffix}"
    write_video(_frames(3), target)
    before = target.read_bytes()

    def crashing():
        yield from _frames(4)
        raise RuntimeError("simulation crashed")

    with pytest.raises(RuntimeError, match="crashed"):
        write_video(crashing(), target)
    assert target.read_bytes() == before
    assert os.listdir(tmp_path) == [target.name]
    with pytest.raises(ValueError, match="differs"):
        write_video([*_frames(2), np.zeros((8, 8, 3), np.uint8)], target)
    with pytest.raises(ValueError, match="no frames"):
        write_video([], tmp_path / f"empty{suffix}")
    with pytest.raises(ValueError, match="uint8"):
        write_video([np.zeros((8, 8, 3), np.float32)], target)
    assert os.listdir(tmp_path) == [target.name]


def test_rendered_frames_make_a_video(tmp_path: Path) -> None:
    scenes = [_scene(**_agents([(0.2 + 0.1 * i, 0.5)])) for i in range(5)]
    path = write_video((render_frame(s, 128) for s in scenes), tmp_path / "a.mp4", fps=5)
    reader = imageio.get_reader(path, format="FFMPEG")
    try:
        assert sum(1 for _ in reader) == 5
    finally:
        reader.close()


# ---------------------------------------------------------------------------- viewer


@pytest.fixture
def viewer(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    from stigmax.render.viewer import Viewer

    v = Viewer("test", fps=200)
    yield v
    v.close()


def _post_key(v: Any, key: str) -> None:
    pg = v._pg
    pg.event.post(pg.event.Event(pg.KEYDOWN, key=getattr(pg, key)))


def test_viewer_shows_and_quits(viewer: Any) -> None:
    frame = render_frame(_scene(**_agents([(1.0, 0.5)])), 128)
    for _ in range(3):
        assert viewer.show(frame)
    assert viewer.show(np.zeros((20, 30, 3), np.uint8))  # a new size reopens the window
    _post_key(viewer, "K_q")
    assert not viewer.show(frame)
    assert not viewer.is_open and not viewer.show(frame)
    viewer.close()  # idempotent


def test_viewer_pause_resume_and_escape(viewer: Any) -> None:
    frame = np.zeros((16, 16, 3), np.uint8)
    _post_key(viewer, "K_SPACE")
    _post_key(viewer, "K_SPACE")
    assert viewer.show(frame) and not viewer.paused
    # Paused: show() waits until space comes again (posted from another thread here), so it
    # cannot return before that key was posted, however fast or slow the machine is.
    _post_key(viewer, "K_SPACE")
    resumed = threading.Event()

    def resume() -> None:
        resumed.set()
        _post_key(viewer, "K_SPACE")

    timer = threading.Timer(0.1, resume)
    timer.start()
    assert viewer.show(frame)
    assert resumed.is_set() and not viewer.paused
    timer.join()
    _post_key(viewer, "K_ESCAPE")
    assert not viewer.show(frame)


def test_viewer_window_close_and_bad_frame(viewer: Any) -> None:
    with pytest.raises(ValueError, match="uint8"):
        viewer.show(np.zeros((4, 4, 3), np.float32))
    pg = viewer._pg
    pg.event.post(pg.event.Event(pg.QUIT))
    assert not viewer.show(np.zeros((4, 4, 3), np.uint8))


def test_importing_stigmax_does_not_import_pygame() -> None:
    code = (
        "import sys, stigmax, stigmax.render.viewer, stigmax.render.frames, stigmax.render.video;"
        "assert 'pygame' not in sys.modules, 'pygame imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
