"""``--layout FILE``: a simulated arena without the simulator (the robot install's only way to
run simulated robots). A layout survives the round trip through its file; bad files are refused
naming the key, the value and what is allowed; the CLI refuses a layout of another arena size."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stigmax.robot.cli import main_robot
from stigmax.robot.world import Layout


def _layout() -> Layout:
    return Layout(
        arena_size=2.0,
        nest=(1.0, 1.0),
        nest_radius=0.15,
        items=np.array([[0.3, 0.4], [1.6, 1.2]]),
        circles=((0.5, 1.5, 0.1),),
        rects=((1.2, 0.2, 1.4, 0.3),),
    )


def test_a_layout_round_trips_through_json_and_yaml(tmp_path: Path) -> None:
    layout = _layout()
    for name, text in (
        ("a.json", json.dumps(layout.to_dict())),
        ("a.yaml", "\n".join(f"{k}: {json.dumps(v)}" for k, v in layout.to_dict().items())),
    ):
        (tmp_path / name).write_text(text)
        back = Layout.load(tmp_path / name)
        assert back.to_dict() == layout.to_dict()
        np.testing.assert_array_equal(back.items, layout.items)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"arena_size": -1}, r"arena_size = -1; allowed: a number > 0"),
        ({"nest": [1.0]}, r"nest = \[1.0\]; allowed: \[x, y\]"),
        ({"nest_radius": "big"}, r"nest_radius = 'big'; allowed: a number >= 0"),
        ({"items": [[0.1, 0.2, 0.3]]}, r"items must be a list of \[x, y\] positions"),
        ({"items": [[3.0, 0.2]]}, r"items\[0\] = \[3.0, 0.2\] is outside the arena \[0, 2.0\]"),
        ({"circles": [[0.1, 0.2]]}, r"circles must be a list of \[cx, cy, radius\]"),
        ({"walls": []}, r"unknown key 'walls'"),
    ],
)
def test_a_bad_layout_is_refused_naming_the_key(change: dict, message: str) -> None:
    data = {**_layout().to_dict(), **change}
    with pytest.raises(ValueError, match=message):
        Layout.from_mapping(data)


def test_the_cli_refuses_a_layout_of_another_arena(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "layout.json").write_text(json.dumps(_layout().to_dict()))
    argv = ["--simulated", "1", "--policy", "rules", "--arena-size", "3", "--duration", "1"]
    assert main_robot([*argv, "--layout", str(tmp_path / "layout.json")]) == 2
    err = capsys.readouterr().err
    assert "arena_size 2.0 m, the robots' arena is 3.0 m" in err
