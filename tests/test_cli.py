"""Tiny-budget smoke runs of every CLI command, and its error handling."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import pandas as pd
import pytest

from stigmax.cli import main, parse_overrides

# One worker runs the module: its commands compile the same small foraging programs, which the
# disk cache then shares.
pytestmark = pytest.mark.xdist_group("cli")

TINY = ["--set", "num_agents=4", "--set", "max_steps=12"]


def test_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "foraging-v0" in out and "rules" in out and "random" in out


def test_run_writes_metrics_and_video(tmp_path: Path) -> None:
    video = tmp_path / "v.gif"
    args = ["run", "foraging-v0", "--episodes", "2", "--out", str(tmp_path), *TINY]
    assert main([*args, "--video", str(video), "--video-steps", "6"]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    episodes = metrics["rules"]["episodes"]
    assert len(episodes["food_delivered"]) == 2 and all(x == 12 for x in episodes["length"])
    assert iio.imread(video).shape[0] == 7  # the reset state and 6 steps


def test_bad_override_is_one_clear_error(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code = main(["run", "foraging-v0", "--set", "evaporation=3", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "'evaporation' = 3.0" in err and "0.0 <= value <= 1.0" in err
    code = main(["run", "foraging-v0", "--set", "num_agent=3", "--out", str(tmp_path)])
    assert code == 2 and "num_agents" in capsys.readouterr().err


def test_parse_overrides_types() -> None:
    assert parse_overrides(["a=1", "b=0.5", "c=false", "d=x"]) == {
        "a": 1,
        "b": 0.5,
        "c": False,
        "d": "x",
    }
    with pytest.raises(SystemExit):
        parse_overrides(["novalue"])


DEMO_TINY = [
    "--set", "env_config.num_agents=4",
    "--set", "env_config.max_steps=12",
    "--set", "algo.num_envs=2",
    "--set", "algo.rollout_len=10",
    "--set", "algo.total_env_steps=40",
    "--set", "algo.hidden=8",
    "--set", "run.log_every=2",
    "--set", "run.eval_episodes=1",
    "--set", "run.progress=false",
]  # fmt: skip


def test_demo_trains_compares_and_writes_report_figures_and_video(tmp_path: Path) -> None:
    config = str(Path(__file__).parents[1] / "configs/train/foraging.yaml")
    argv = ["demo", "--config", config, "--out", str(tmp_path), "--episodes", "2"]
    assert main([*argv, *DEMO_TINY]) == 0
    report = (tmp_path / "report.md").read_text()
    assert "## Learned vs rule-based vs random" in report and "**welch**" in report
    assert "## The pheromone field on and off" in report
    table = pd.read_csv(tmp_path / "results.csv")
    assert set(table.policy) == {"mappo", "rules", "random"}
    assert len(table) == 2 * (3 + 4)  # episodes x study cells
    assert len(list((tmp_path / "figures").glob("*.png"))) == 4
    assert (tmp_path / "foraging_learned.mp4").stat().st_size > 0
    assert (tmp_path / "train" / "mappo" / "seed0" / "config.yaml").is_file()
    # A second demo reuses the finished run; a different training config for it is refused clearly.
    assert main([*argv, *DEMO_TINY, "--set", "algo.epochs=2"]) == 2


def test_bench_sim_tiny(tmp_path: Path) -> None:
    out = tmp_path / "sim.json"
    assert main(["bench", "sim", "--grid", "4x2", "--repeats", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())["results"][0]
    assert result["num_agents"] == 4 and result["num_envs"] == 2
    assert result["agent_steps_per_s"] > 0 and result["peak_rss_mib"] > 0


def test_view_runs_headless(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("SDL_AUDIODRIVER", "dummy")
    assert main(["view", "foraging-v0", "--steps", "3", "--fps", "0", *TINY]) == 0


def test_bench_rejects_malformed_grid(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "sim", "--grid", "32by64"]) == 2
    assert "AGENTSxENVS" in capsys.readouterr().err


def test_train_rejects_bad_config_with_a_clear_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = str(Path(__file__).parents[1] / "configs/train/foraging.yaml")
    assert main(["train", config, "--set", "algo.epoch=3", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "mappo: unknown key 'epoch'" in err and "Did you mean 'epochs'" in err
    assert main(["train", str(tmp_path / "missing.yaml")]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="give a CONFIG file or --resume RUN"):
        main(["train"])


def test_mission_control_is_reachable_from_the_cli(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["mission-control", "--port", "99999"]) == 2
    assert "port" in capsys.readouterr().err


def test_run_builds_a_composite_policy_from_modules(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    args = ["run", "boxes-v0", "--policy", "boxes_fsm", "--episodes", "1", "--out", str(tmp_path)]
    args += [
        "--module",
        "search=boxes_search_pso",
        "--module",
        "transport=boxes_transport_scripted",
    ]
    args += ["--set", "max_steps=5", "--set", "num_agents=2", "--set", "num_boxes=1"]
    args += ["--set", "num_big_boxes=0"]
    video = tmp_path / "v.gif"
    assert main([*args, "--video", str(video), "--video-steps", "4", "--video-every", "2"]) == 0
    assert iio.imread(video).shape[0] == 3  # the reset state and steps 2 and 4
    result = json.loads((tmp_path / "metrics.json").read_text())["boxes_fsm"]
    assert result["episodes"]["path_length"][0] > 0.0
    assert main([*args[:4], "--module", "search", "--out", str(tmp_path)]) == 2
    assert "ARG=VALUE" in capsys.readouterr().err
