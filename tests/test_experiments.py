"""The experiment machinery: parsing, cells, analyses, the local and Ray executors, resume, the report."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml

from stigmax.experiments import load, parse, run_experiment
from stigmax.experiments import run as run_mod
from stigmax.experiments.analysis import run_analysis, verdict
from stigmax.experiments.spec import apply_quick, level_label

ROOT = Path(__file__).resolve().parents[1]
TINY_ENV = {"num_agents": 4, "max_steps": 20, "grid_size": 16, "items_per_source": 4}


def tiny_raw(**changes: Any) -> dict[str, Any]:
    """Two studies sharing a cell (rules, nominal), three cells in all, scripted policies only."""
    raw = {
        "name": "tiny",
        "env": "foraging-v0",
        "env_config": dict(TINY_ENV),
        "episodes": 3,
        "studies": [
            {
                "name": "policies",
                "factors": {"policy": ["rules", "random"]},
                "metrics": ["food_delivered", "coverage"],
                "analyses": [
                    {"test": "anova1", "metric": "coverage", "factor": "policy"},
                    {
                        "test": "welch",
                        "metric": "coverage",
                        "factor": "policy",
                        "reference": "rules",
                        "expect": {"random": "lower"},
                    },
                ],
                "figures": [{"kind": "bars", "metrics": ["coverage"], "x": "policy"}],
            },
            {
                "name": "noise",
                "factors": {
                    "policy": ["rules"],
                    "condition": {"nominal": {}, "noisy": {"sensor_noise": 0.3}},
                },
                "metrics": ["coverage"],
                "analyses": [
                    {"test": "wilcoxon", "metric": "coverage", "factor": "condition"}
                    | {"a": "nominal", "b": "noisy"}
                ],
                "figures": [
                    {"kind": "paired", "metric": "coverage", "factor": "condition"}
                    | {"a": "nominal", "b": "noisy"}
                ],
            },
        ],
    }
    raw.update(changes)
    return raw


# ------------------------------------------------------------------------------------ parsing
@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda r: r.update(bogus=1), "bogus"),
        (lambda r: r["studies"][0]["factors"].update(swarm_sise=[2]), "swarm_sise"),
        (lambda r: r["studies"][0]["factors"].update(policy=["nobody"]), "'nobody'"),
        (lambda r: r["studies"][0]["analyses"].append({"test": "anova9", "metric": "x"}), "anova9"),
        (
            lambda r: r["studies"][0]["analyses"].append(
                {"test": "anova1", "metric": "coverage", "factor": "size"}
            ),
            "'size' is not a factor",
        ),
        (
            lambda r: r["studies"][0]["analyses"].append(
                {"test": "welch", "metric": "coverage", "factor": "policy"}
            ),
            "reference",
        ),
        (lambda r: r.update(episodes=0), "episodes"),
        (
            lambda r: r["studies"][1]["factors"]["condition"].update(bad={"sensor_noise": -1}),
            "noise",
        ),
        (lambda r: r["studies"].append(copy.deepcopy(r["studies"][0])), "unique 'name'"),
        (lambda r: r.update(training={"t": {"config": "nope.yaml"}}), "nope.yaml"),
    ],
)
def test_parse_rejects_bad_input_naming_the_field(mutate: Any, message: str) -> None:
    raw = tiny_raw()
    mutate(raw)
    with pytest.raises(ValueError, match=message):
        parse(raw)


def test_cells_are_shared_across_studies_and_repeat_per_training_seed() -> None:
    exp = parse(tiny_raw())
    assert len(exp.study_cells()) == 4
    assert len(exp.cells()) == 3  # (rules, nominal) appears in both studies, runs once
    raw = tiny_raw(
        training={
            "ppo": {"config": str(ROOT / "configs/train/foraging.yaml"), "seeds": [3, 5]}
            | {"factors": {"train_pheromone": True}}
        }
    )
    raw["studies"][0]["factors"]["policy"] = ["ppo", "rules"]
    exp = parse(raw)
    ppo = [c for c in exp.cells() if c.policy == "ppo"]
    assert sorted(c.train_seed for c in ppo) == [3, 5]
    assert [(t.name, s) for t, s in exp.trainings_needed()] == [("ppo", 3), ("ppo", 5)]
    assert exp.training["ppo"].overrides(3)["run.seed"] == 3
    assert exp.training["ppo"].factors == {"train_pheromone": "on"}


def test_quick_keeps_the_named_levels_seeds_and_budget() -> None:
    raw = tiny_raw(
        training={"ppo": {"config": str(ROOT / "configs/train/foraging.yaml"), "seeds": [0, 1, 2]}},
        quick={
            "episodes": 1,
            "training_seeds": [0],
            "training_set": {"algo.total_env_steps": 100},
            "levels": {"condition": ["nominal"]},
        },
    )
    quick = apply_quick(raw)
    assert quick["episodes"] == 1 and "quick" not in quick
    assert quick["training"]["ppo"] == {
        "config": raw["training"]["ppo"]["config"],
        "seeds": [0],
        "set": {"algo.total_env_steps": 100},
    }
    assert list(quick["studies"][1]["factors"]["condition"]) == ["nominal"]
    assert len(parse(raw, quick=True).cells()) == 2
    with pytest.raises(ValueError, match="keeps no level"):
        apply_quick(tiny_raw(quick={"levels": {"condition": ["absent"]}}))


def test_level_labels() -> None:
    assert [level_label(v) for v in (True, False, 5, 5.0, 0.5, "x")] == [
        "on",
        "off",
        "5",
        "5",
        "0.5",
        "x",
    ]


# ----------------------------------------------------------------------------------- analyses
def frame_of(groups: dict[str, list[float]], factor: str = "policy") -> pd.DataFrame:
    rows = [
        {factor: k, "train_seed": 0, "episode": i, "m": v}
        for k, vs in groups.items()
        for i, v in enumerate(vs)
    ]
    return pd.DataFrame(rows)


def test_welch_expectations_use_holm_and_direction() -> None:
    rng = np.random.default_rng(0)
    frame = frame_of(
        {
            "a": list(10 + rng.normal(size=30)),
            "b": list(5 + rng.normal(size=30)),
            "c": list(10 + rng.normal(size=30)),
        }
    )
    spec = {"test": "welch", "metric": "m", "factor": "policy", "reference": "a"}
    good = run_analysis(frame, spec | {"expect": {"b": "lower", "c": "same"}}, 0.05)
    assert [c["passed"] for c in good["checks"]] == [True, True]
    assert good["result"]["b"]["p_holm"] >= good["result"]["b"]["p"]
    assert good["result"]["b"]["mean_diff"] == pytest.approx(
        frame[frame.policy == "b"].m.mean() - frame[frame.policy == "a"].m.mean()
    )
    bad = run_analysis(frame, spec | {"expect": {"b": "higher"}}, 0.05)
    assert [c["passed"] for c in bad["checks"]] == [False]
    assert verdict(good["checks"]) == "reproduced"
    assert verdict(good["checks"] + bad["checks"]) == "partly reproduced"
    assert verdict(bad["checks"]) == "not reproduced"
    assert verdict([]) == "descriptive"


def test_wilcoxon_pairs_matched_episodes_and_counts_signs() -> None:
    on = [3.0, 5.0, 4.0, 6.0, 2.0, 7.0, 5.0, 4.0]
    off = [1.0, 5.0, 2.0, 3.0, 1.0, 2.0, 4.0, 1.0]
    frame = frame_of({"on": on, "off": off}, "pheromone").sample(frac=1, random_state=1)
    spec = {"test": "wilcoxon", "metric": "m", "factor": "pheromone", "a": "on", "b": "off"}
    r = run_analysis(frame, spec | {"expect": "higher"}, 0.05)
    assert r["result"]["pairs"] == 8
    assert (r["result"]["positive"], r["result"]["negative"], r["result"]["ties"]) == (7, 0, 1)
    assert r["result"]["mean_diff"] == pytest.approx(np.mean(np.subtract(on, off)))
    assert r["checks"][0]["passed"]


def test_spearman_by_level_and_anova_expectation() -> None:
    frame = pd.DataFrame(
        [
            {"size": s, "pher": p, "m": s * (2 if p else 0.3) + e, "train_seed": 0, "episode": e}
            for s in (1, 2, 4, 8)
            for p in (True, False)
            for e in range(5)
        ]
    )
    r = run_analysis(
        frame,
        {"test": "spearman", "metric": "m", "x": "size", "by": "pher", "expect": "positive"},
        0.05,
    )
    assert set(r["result"]) == {"all", "pher=on", "pher=off"}
    assert r["result"]["pher=on"]["rho"] > r["result"]["pher=off"]["rho"]
    assert r["checks"][0]["passed"]
    a = run_analysis(
        frame,
        {"test": "anova1", "metric": "m", "factor": "pher", "expect": "not significant"},
        0.05,
    )
    assert not a["checks"][0]["passed"] and a["result"]["eta_squared"] > 0


# ----------------------------------------------------------------------------------- running
def test_local_run_writes_tidy_table_report_and_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    exp = parse(tiny_raw())
    real = run_mod.evaluate_cell
    calls: list[str] = []

    def interrupted(cell: Any, root: Any) -> Any:
        if calls:
            raise KeyboardInterrupt  # the machine goes down during the second cell
        calls.append(cell.cell_id)
        return real(cell, root)

    monkeypatch.setattr(run_mod, "evaluate_cell", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_experiment(exp, tmp_path, progress=False)
    assert len(list((tmp_path / "cells").glob("*.json"))) == 1  # the finished cell is kept

    def counting(cell: Any, root: Any) -> Any:
        calls.append(cell.cell_id)
        return real(cell, root)

    calls.clear()
    monkeypatch.setattr(run_mod, "evaluate_cell", counting)
    run_experiment(exp, tmp_path, progress=False)
    assert len(calls) == 2  # only the two missing cells ran

    table = pd.read_csv(tmp_path / "results.csv")
    assert len(table) == 4 * 3  # (2 + 2) study cells x 3 episodes
    assert {"study", "cell", "policy", "condition", "episode", "coverage", "food_delivered"} <= set(
        table.columns
    )
    shared = table.groupby("study").get_group("noise")
    rules = table[(table.study == "policies") & (table.policy == "rules")]
    nominal = shared[shared.condition == "nominal"]
    np.testing.assert_array_equal(rules.coverage.to_numpy(), nominal.coverage.to_numpy())

    report = (tmp_path / "report.md").read_text()
    assert "## policies" in report and "## noise" in report
    assert "welch" in report and "why:" in report and "Verdict" in report
    assert sorted(p.name for p in (tmp_path / "figures").glob("*.png")) == [
        "noise_0_paired.png",
        "policies_0_bars.png",
    ]
    # Nothing left to do: a third run evaluates no cell; a deleted cell is the only one redone.
    calls.clear()
    run_experiment(exp, tmp_path, progress=False, report=False)
    assert calls == []
    victim = next((tmp_path / "cells").glob("*.json"))
    victim.unlink()
    run_experiment(exp, tmp_path, progress=False, report=False)
    assert len(calls) == 1 and victim.is_file()


def test_ray_executor_gives_the_local_results(tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    raw = tiny_raw()
    raw["studies"] = raw["studies"][:1]
    raw["studies"][0]["factors"]["policy"] = ["random"]
    raw["studies"][0]["analyses"] = []
    exp = parse(raw)
    try:
        run_experiment(exp, tmp_path / "ray", executor="ray", progress=False, report=False)
    finally:
        ray.shutdown()
    run_experiment(exp, tmp_path / "local", progress=False, report=False)
    a = pd.read_csv(tmp_path / "ray" / "results.csv")
    b = pd.read_csv(tmp_path / "local" / "results.csv")
    assert len(a) == 3
    pd.testing.assert_frame_equal(a, b)


def test_cli_experiment_rejects_a_bad_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from stigmax.cli import main

    path = tmp_path / "bad.yaml"
    raw = tiny_raw()
    raw["studies"][0]["factors"]["swarm_sise"] = [2]
    path.write_text(yaml.safe_dump(raw))
    assert main(["experiment", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "swarm_sise" in capsys.readouterr().err
    assert main(["experiment", str(tmp_path / "missing.yaml")]) == 2


@pytest.mark.parametrize(
    "name", sorted(p.name for p in (ROOT / "configs/experiments").glob("*.yaml"))
)
def test_every_experiment_file_parses_in_full_and_quick(name: str) -> None:
    """Every shipped experiment file validates (each cell's env is built), in full and --quick.

    Running them end to end on a tiny budget is ``benchmarks/check_experiment_files.py`` (minutes
    per file: a compile per training and per static env config), not part of the suite.
    """
    path = ROOT / "configs/experiments" / name
    full, quick = load(path), load(path, quick=True)
    assert full.studies and quick.studies
    assert len(quick.study_cells()) <= len(full.study_cells())
    for exp in (full, quick):
        for t in exp.training.values():
            assert Path(t.config).is_file(), t.config
        for study in exp.studies:
            assert study.metrics, f"{name}: study {study.name} lists no metrics"
            for a in study.analyses:
                assert a["metric"] in study.metrics, (name, study.name, a["metric"])


def test_select_takes_level_lists_and_keeps_untrained_rows_for_train_seed() -> None:
    from stigmax.experiments.analysis import select

    frame = pd.DataFrame(
        {
            "policy": ["ppo", "ppo", "ppo", "rules"],
            "train_seed": [0, 1, 2, None],
            "pheromone": [True, False, True, True],
        }
    )
    kept = select(frame, {"train_seed": [0, 1]})
    assert list(kept.policy) == ["ppo", "ppo", "rules"]
    assert list(select(frame, {"pheromone": "on"}).train_seed.fillna(-1)) == [0, 2, -1]
    with pytest.raises(ValueError, match="bogus"):
        raw = tiny_raw()
        raw["studies"][0]["analyses"][0]["bogus"] = 1
        parse(raw)


def test_sensitivity_checks_are_reported_apart_from_the_verdict(tmp_path: Path) -> None:
    from stigmax.experiments.report import write_report

    raw = tiny_raw()
    raw["studies"] = raw["studies"][:1]
    spec = {"test": "welch", "metric": "coverage", "factor": "policy", "reference": "rules"}
    raw["studies"][0]["analyses"] = [
        spec | {"expect": {"random": "lower"}},
        spec | {"expect": {"random": "higher"}, "sensitivity": "a subset"},
    ]
    raw["studies"][0]["figures"] = []
    exp = parse(raw)
    cells = exp.study_cells()
    rng = np.random.default_rng(0)
    table = pd.DataFrame(
        [
            {"study": sc.study, "cell": sc.cell.cell_id, "policy": sc.labels["policy"]}
            | {
                "train_seed": None,
                "episode": i,
                "food_delivered": 0.0,
                "coverage": (1.0 if sc.labels["policy"] == "rules" else 0.0) + rng.normal(0, 0.1),
            }
            for sc in cells
            for i in range(10)
        ]
    )
    report = write_report(exp, tmp_path, table).read_text()
    assert "**Verdict: reproduced** (1 of 1 checks held)." in report
    assert "Sensitivity analysis (a subset): not reproduced (0 of 1 checks held)" in report
    assert "| policies | reproduced (1/1) | not reproduced (0/1) |" in report


def test_a_stored_run_matches_with_new_default_fields_and_not_with_other_settings(
    tmp_path: Path,
) -> None:
    """A run written before a config field existed is still the run the experiment asks for; a run
    with another setting is not (``ensure_trained`` refuses it instead of reusing it)."""
    from stigmax.experiments.spec import Training
    from stigmax.train import build, load_config

    training = Training("mappo", str(ROOT / "configs/train/foraging.yaml"), {}, (0,), {})
    resolved = build(load_config(training.config, training.overrides(0))).config
    old = copy.deepcopy(resolved)
    del old["algorithm"]  # the key and these fields came later; their defaults are what it ran
    del old["algo"]["encoder"], old["algo"]["cnn_channels"]
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(old))
    assert run_mod.stored_config_matches(training, 0, tmp_path)
    other = copy.deepcopy(resolved)
    other["algo"]["epochs"] = 9
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(other))
    assert not run_mod.stored_config_matches(training, 0, tmp_path)
    other = {**copy.deepcopy(resolved), "run": {**resolved["run"], "progress": False}}
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(other))
    assert run_mod.stored_config_matches(training, 0, tmp_path)  # run.progress is not training


def test_training_eval_mode_and_threshold_parse_and_reach_the_cells(tmp_path: Path) -> None:
    """``deterministic: false`` makes a trained policy's cells sample (a new cell id; greedy cells
    keep the ids they had before the field existed), bad values are named, and the report times
    each seed's first crossing of the training's ``threshold``."""
    from stigmax.experiments.report import first_crossing, threshold_rows, write_report
    from stigmax.runlog import MetricsLog

    config = str(ROOT / "configs/train/foraging.yaml")
    raw = tiny_raw(training={"t": {"config": config, "seeds": [0, 1], "threshold": 2.0}})
    raw["studies"] = raw["studies"][:1]
    raw["studies"][0]["factors"]["policy"] = ["t", "rules"]
    raw["training_report"] = {"threshold_metric": "episode/food_delivered"}
    greedy = parse(copy.deepcopy(raw))
    raw["training"]["t"]["deterministic"] = False
    sampled = parse(copy.deepcopy(raw))
    g = [c for c in greedy.cells() if c.policy == "t"]
    s = [c for c in sampled.cells() if c.policy == "t"]
    assert all(c.deterministic for c in g) and not any(c.deterministic for c in s)
    assert "deterministic" not in g[0].as_dict() and s[0].as_dict()["deterministic"] is False
    assert {c.cell_id for c in g}.isdisjoint(c.cell_id for c in s)
    rules = [c.cell_id for e in (greedy, sampled) for c in e.cells() if c.policy == "rules"]
    assert rules[0] == rules[1]  # scripted cells are untouched
    for key, value, message in (
        ("deterministic", "no", "training.t.deterministic must be true or false"),
        ("threshold", "high", "training.t.threshold must be a finite number"),
    ):
        bad = copy.deepcopy(raw)
        bad["training"]["t"][key] = value
        with pytest.raises(ValueError, match=message):
            parse(bad)

    assert first_crossing([0.5, float("nan"), 2.0, 3.0], [10, 20, 30, 40], 2.0) == 30
    assert first_crossing([0.5, 1.0], [10, 20], 2.0) is None
    for seed, series in ((0, [1.0, 2.5, 1.0]), (1, [0.0, 0.5, 1.5])):
        log = MetricsLog(sampled.training["t"].run_dir(tmp_path, seed) / "metrics.jsonl")
        for i, v in enumerate(series):
            log.write({"env_steps": 100 * (i + 1), "episode/food_delivered": v})
        log.close()
    (row,) = threshold_rows(sampled, tmp_path)
    assert row["steps"] == {0: 200, 1: None} and row["reached"] == 1 and row["mean_steps"] == 200
    table = pd.DataFrame(columns=["study"])
    report = write_report(sampled, tmp_path, table).read_text()
    assert "| t | 2 | 0: 200, 1: not reached | 1/2 | 200 |" in report
