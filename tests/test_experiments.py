"""The experiment machinery: parsing, cells, analyses, the local and Ray executors, resume, the report."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
import yaml

from stigmax.core.policy import Policy
from stigmax.experiments import load, parse, run_experiment
from stigmax.experiments import run as run_mod
from stigmax.experiments.analysis import run_analysis, verdict
from stigmax.experiments.spec import apply_quick, level_label

# One worker runs the module: its cells share compiled evaluators (run._EVALUATORS, the disk cache).
pytestmark = pytest.mark.xdist_group("experiments")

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
    """Episodes of scripted policies (no training seed): every episode is a unit."""
    rows = [
        {factor: k, "train_seed": None, "episode": i, "m": v}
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
            {"size": s, "pher": p, "m": s * (2 if p else 0.3) + e, "train_seed": None, "episode": e}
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


def trained_frame(seed_means: dict[str, list[float]], episodes: int = 20) -> pd.DataFrame:
    """Episodes of trained policies: seed ``s`` of level ``k`` scores ``seed_means[k][s]`` + noise."""
    rng = np.random.default_rng(1)
    return pd.DataFrame(
        [
            {"policy": k, "train_seed": s, "episode": e, "cell": f"{k}", "m": mu + rng.normal()}
            for k, means in seed_means.items()
            for s, mu in enumerate(means)
            for e in range(episodes)
        ]
    )


def test_units_average_a_seed_and_keep_scripted_episodes() -> None:
    from stigmax.experiments.analysis import units

    frame = pd.concat(
        [trained_frame({"mappo": [10.0, 20.0]}, episodes=4), frame_of({"rules": [1.0, 2.0, 3.0]})]
    )
    u = units(frame, "m", ["policy"])
    seeds = u[u.unit == "seed"].sort_values("train_seed")
    assert list(seeds.episodes) == [4, 4]
    want = frame[frame.policy == "mappo"].groupby("train_seed").m.mean().to_numpy()
    np.testing.assert_allclose(seeds.m.to_numpy(), want)
    assert list(u[u.unit == "episode"].m) == [1.0, 2.0, 3.0]


def test_trained_levels_are_tested_on_seeds_not_episodes() -> None:
    # The foraging report's case: seeds 115, 95 and 0 (collapsed) against the rules' 92.8. Counted
    # per episode (60 rows) the learned swarm "differs"; per seed the three values decide nothing.
    rules = list(92.8 + np.random.default_rng(2).normal(0, 8, 20))
    frame = pd.concat([trained_frame({"mappo": [115.0, 95.0, 0.0]}), frame_of({"rules": rules})])
    spec = {"test": "welch", "metric": "m", "factor": "policy", "reference": "rules"}
    r = run_analysis(frame, spec | {"expect": {"mappo": "higher"}}, 0.05)
    assert r["result"]["mappo"]["n"] == 3 and r["result"]["reference"]["n"] == 20
    assert r["checks"][0]["status"] == "inconclusive" and not r["checks"][0]["passed"]
    assert "power" in r["checks"][0]["why"] and verdict(r["checks"]) == "inconclusive"
    assert "mappo: 3 seeds" in r["summary"] and "20 episodes (scripted" in r["summary"]
    naive = frame.assign(train_seed=None)  # every episode its own unit: the old analysis
    old = run_analysis(naive, spec | {"expect": {"mappo": "lower"}}, 0.05)
    assert old["checks"][0]["passed"]  # 60 episodes made it "significant"
    # Ten seeds that all beat the rules decide it.
    many = pd.concat(
        [trained_frame({"mappo": [110.0 + i for i in range(10)]}), frame_of({"rules": rules})]
    )
    good = run_analysis(many, spec | {"expect": {"mappo": "higher"}}, 0.05)
    assert good["checks"][0]["status"] == "passed" and verdict(good["checks"]) == "reproduced"
    bad = run_analysis(many, spec | {"expect": {"mappo": "lower"}}, 0.05)
    assert bad["checks"][0]["status"] == "failed" and verdict(bad["checks"]) == "not reproduced"


def test_mixedlm_and_paired_seeds_and_iqm_over_runs() -> None:
    frame = trained_frame({"on": [10.0, 12.0, 11.0, 13.0, 12.5, 11.5], "off": [1.0] * 6})
    frame = frame.rename(columns={"policy": "pheromone"}).assign(policy="mappo")
    spec = {"test": "mixedlm", "metric": "m", "factor": "pheromone", "reference": "off"}
    r = run_analysis(frame, spec | {"expect": {"on": "higher"}}, 0.05)
    assert r["checks"][0]["status"] == "passed"
    assert r["result"]["effects"]["on"]["coef"] == pytest.approx(
        frame[frame.pheromone == "on"].m.mean() - frame[frame.pheromone == "off"].m.mean()
    )
    scripted = frame_of({"on": [1.0, 2.0], "off": [0.0, 1.0]}, "pheromone")
    with pytest.raises(ValueError, match="trained policy"):
        run_analysis(scripted, spec, 0.05)
    # Paired over seeds: 6 seeds give p >= 1/32, 3 seeds cannot reach 0.05 at all.
    w = {"test": "wilcoxon", "metric": "m", "factor": "pheromone", "a": "on", "b": "off"}
    six = run_analysis(frame, w | {"expect": "higher"}, 0.05)
    assert six["result"]["pairs"] == 6 and six["result"]["unit"] == "seeds"
    assert six["checks"][0]["status"] == "passed"
    three = run_analysis(frame[frame.train_seed < 3], w | {"expect": "higher"}, 0.05)
    assert three["checks"][0]["status"] == "inconclusive"
    iqm = run_analysis(
        frame, {"test": "iqm", "metric": "m", "factor": "pheromone", "reference": "off"}, 0.05
    )
    on = iqm["result"]["on"]
    assert on["runs"] == 6 and on["unit"] == "seed" and len(on["seed_means"]) == 6
    assert on["p_improvement"]["p_improve"] == 1.0
    assert "over 6 seeds" in iqm["summary"]


def test_profiles_figure_counts_seeds_and_needs_a_factor(tmp_path: Path) -> None:
    from stigmax.experiments.figures import profiles

    frame = pd.concat([trained_frame({"mappo": [5.0, 6.0, 0.0]}), frame_of({"rules": [4.0, 5.0]})])
    out = profiles(frame, "m", "policy", tmp_path / "p.png")
    assert out.is_file() and out.stat().st_size > 1000
    raw = tiny_raw()
    raw["studies"][0]["figures"] = [{"kind": "profiles", "metric": "coverage"}]
    with pytest.raises(ValueError, match="profiles figure needs 'factor'"):
        parse(raw)


def test_report_flags_a_seed_that_failed_to_learn(tmp_path: Path) -> None:
    from stigmax.experiments.report import seed_rows

    raw = tiny_raw()
    raw["studies"] = raw["studies"][:1]
    exp = parse(raw)
    study = exp.studies[0]
    metric = study.metrics[0]
    rows = [
        {
            "policy": "ppo",
            "train_seed": s,
            "cell": "c",
            "episode": e,
            **{m: 0.0 for m in study.metrics},
        }
        | {metric: mu}
        for s, mu in enumerate([50.0, 55.0, 2.0])
        for e in range(3)
    ] + [
        {
            "policy": "random",
            "train_seed": None,
            "cell": "c",
            "episode": e,
            **{m: 0.0 for m in study.metrics},
        }
        | {metric: 3.0}
        for e in range(3)
    ]
    got = {r["seed"]: r["failed"] for r in seed_rows(exp, study, pd.DataFrame(rows))}
    assert got[0] == "" and got[1] == "" and "no better than random" in got[2]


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
    import ray  # a hard dependency: missing, the test fails instead of skipping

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
    from stigmax.training import build, load_config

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
    from stigmax.training.runlog import MetricsLog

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


# -------------------------------------------------------------------------------- controllers
#: The id of a plain cell (see the test below), as committed results (runs/experiments/*/cells)
#: name their files: the hash of the seven fields cells had before controllers existed.
PLAIN_CELL_ID = "74b0b40fcde7bd37"


class _Pick(Policy):
    """Even agents act with ``first``, odd ones with ``second``: a two-module test controller."""

    name = "test_pick"

    def __init__(self, env: Any, first: Policy, second: Policy):
        super().__init__(env)
        self.first, self.second = first, second

    def init_carry(self, num_agents: int) -> Any:
        return (self.first.init_carry(num_agents), self.second.init_carry(num_agents))

    def act(self, key: Any, obs: Any, carry: Any) -> tuple[Any, Any]:
        k1, k2 = jax.random.split(key)
        a1, c1 = self.first.act(k1, obs, carry[0])
        a2, c2 = self.second.act(k2, obs, carry[1])
        even = (jnp.arange(obs.shape[0]) % 2 == 0).reshape((-1,) + (1,) * (a1.ndim - 1))
        return jnp.where(even, a1, a2), (c1, c2)


@pytest.fixture
def pick_registered(register_policy: Any) -> str:
    return register_policy("test_pick", _Pick)


def controller_raw(**controllers: Any) -> dict[str, Any]:
    """Two trainings (same seeds) and the given controllers, one study over their names."""
    config = str(ROOT / "configs/train/foraging.yaml")
    raw = tiny_raw(
        training={
            "a": {"config": config, "seeds": [3, 5], "factors": {"train_pheromone": True}},
            "b": {"config": config, "seeds": [5, 3], "set": {"algo.epochs": 2}},
        },
        controllers=controllers,
    )
    raw["studies"] = raw["studies"][:1]
    raw["studies"][0]["factors"]["policy"] = [*controllers, "rules"]
    raw["studies"][0]["analyses"] = []
    return raw


@pytest.mark.parametrize(
    ("controller", "message"),
    [
        (
            {"policy": "test_pick", "modules": {"first": "a", "second": "nobody"}},
            r"controllers\.c\.modules\.second = 'nobody' is neither a training",
        ),
        (
            {"policy": "nofactory", "modules": {"first": "a"}},
            r"controllers\.c\.policy = 'nofactory'",
        ),
        ({"policy": "test_pick", "modules": {}}, r"controllers\.c\.modules is empty"),
        ({"policy": "test_pick", "modules": {"first": "a"}, "bogus": 1}, "bogus"),
    ],
)
def test_controller_errors_name_the_controller_and_field(
    pick_registered: str, controller: dict[str, Any], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        parse(controller_raw(c=controller))


def test_controller_names_must_be_new_and_its_trainings_share_seeds(pick_registered: str) -> None:
    spec = {"policy": "test_pick", "modules": {"first": "a", "second": "b"}}
    for name, kind in (("a", "a training"), ("random", "a registered policy")):
        raw = controller_raw(**{name: spec})
        raw["studies"][0]["factors"]["policy"] = ["rules"]
        with pytest.raises(ValueError, match=f"controller name '{name}' is also {kind}"):
            parse(raw)
    raw = controller_raw(c=spec)
    raw["training"]["b"]["seeds"] = [3]
    with pytest.raises(ValueError, match=r"controllers\.c\.modules: .*must list the same seeds"):
        parse(raw)
    raw = controller_raw()
    raw["studies"][0]["factors"]["policy"] = ["c"]
    with pytest.raises(ValueError, match="a controller"):
        parse(raw)


def test_controller_cells_follow_module_seeds_and_fingerprints(pick_registered: str) -> None:
    """One cell per shared training seed (one for a controller of registered policies), the
    module trainings are needed, a retrained module re-keys the controller's cells only, and a
    plain cell's identity has no controller fields (so committed cell ids stay)."""
    from stigmax.experiments.spec import Cell

    raw = controller_raw(
        ab={"policy": "test_pick", "modules": {"first": "a", "second": "b"}}
        | {"factors": {"search": "ppo", "transport": "ppo"}},
        rr={"policy": "test_pick", "modules": {"first": "rules", "second": "random"}},
    )
    exp = parse(copy.deepcopy(raw))
    ab = [c for c in exp.cells() if c.policy == "ab"]
    assert [c.train_seed for c in ab] == [3, 5]
    assert all(c.factory == "test_pick" and c.modules["second"].source == "b" for c in ab)
    assert ab[0].trained_runs() == [("a", 3), ("b", 3)]
    assert ab[0].modules["first"].fingerprint == exp.training["a"].fingerprint
    (rr,) = [c for c in exp.cells() if c.policy == "rr"]
    assert rr.train_seed is None and rr.training is not None and rr.trained_runs() == []
    needed = sorted((t.name, s) for t, s in exp.trainings_needed())
    assert needed == [("a", 3), ("a", 5), ("b", 3), ("b", 5)]  # no study evaluates a or b alone
    assert exp.controllers["ab"].factors == {"search": "ppo", "transport": "ppo"}

    raw["training"]["b"]["set"] = {"algo.epochs": 3}  # b retrained: ab's cells are new
    again = parse(raw)
    ab2 = [c for c in again.cells() if c.policy == "ab"]
    assert {c.cell_id for c in ab}.isdisjoint(c.cell_id for c in ab2)
    assert {c.training for c in ab}.isdisjoint(c.training for c in ab2)
    same = {c.cell_id for c in exp.cells() if c.policy in ("rr", "rules")}
    assert same == {c.cell_id for c in again.cells() if c.policy in ("rr", "rules")}

    rules = next(c for c in exp.cells() if c.policy == "rules")
    keys = {"policy", "train_seed", "training", "env", "overrides", "episodes", "seed", "code"}
    assert set(rules.as_dict()) == keys and {"factory", "modules"} <= set(ab[0].as_dict())
    # Pinned: the id of a plain cell, as committed results (runs/experiments/*/cells) name them.
    plain = Cell("rules", None, None, "foraging-v0", {"num_agents": 4}, 3, 0)
    assert plain.cell_id == PLAIN_CELL_ID


def test_a_controller_of_a_training_and_a_registered_policy_runs_end_to_end(
    pick_registered: str, cue_env: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On the toy cue task: a tiny training (2 seeds), a controller of it and ``random``, and one of
    the training twice, which must play exactly like the training alone (greedy modules ignore the
    key). Seeds of a controller share one compiled evaluator; the pickled cell (what a Ray worker
    gets) evaluates alike."""
    import pickle

    config = tmp_path / "cue.yaml"
    algo = {"num_envs": 4, "rollout_len": 10, "chunk_len": 5, "epochs": 1, "hidden": 16}
    run = {"log_every": 1, "eval_every": 2, "eval_episodes": 2, "checkpoint_every": 2}
    config.write_text(
        yaml.safe_dump(
            {
                "env": "cuetest-v0",
                "env_config": {"num_agents": 2, "max_steps": 4},
                "algo": algo | {"layer_norm": False, "total_env_steps": 4 * 10 * 2},
                "run": run,
            }
        )
    )
    raw = {
        "name": "ctl",
        "env": "cuetest-v0",
        "env_config": {"num_agents": 2, "max_steps": 4},
        "episodes": 4,
        "training": {"cue": {"config": str(config), "seeds": [0, 1]}},
        "controllers": {
            "mix": {"policy": "test_pick", "modules": {"first": "cue", "second": "random"}}
            | {"factors": {"second_module": "random"}},
            "twice": {"policy": "test_pick", "modules": {"first": "cue", "second": "cue"}},
        },
        "studies": [
            {
                "name": "ctl",
                "factors": {"policy": ["mix", "twice", "cue"]},
                "metrics": ["hits"],
                "figures": [{"kind": "bars", "metrics": ["hits"], "x": "policy"}],
            }
        ],
    }
    exp = parse(raw)
    assert len(exp.cells()) == 2 + 2 + 2
    monkeypatch.setattr(run_mod, "_EVALUATORS", {})
    run_experiment(exp, tmp_path / "out", progress=False)
    assert sum(k[0] == "controller" for k in run_mod._EVALUATORS) == 2  # mix, twice: not per seed
    table = pd.read_csv(tmp_path / "out" / "results.csv")
    assert len(table) == 6 * 4
    mix = table[table.policy == "mix"]
    assert sorted(mix.train_seed.unique()) == [0, 1]
    assert (
        set(mix.second_module) == {"random"}
        and table[table.policy == "cue"].second_module.isna().all()
    )
    twice = table[table.policy == "twice"].sort_values(["train_seed", "episode"])
    cue = table[table.policy == "cue"].sort_values(["train_seed", "episode"])
    np.testing.assert_array_equal(twice.hits.to_numpy(), cue.hits.to_numpy())
    report = (tmp_path / "out" / "report.md").read_text()
    trained = report.split("### Trained policies")[1].split("\n\n")[1]  # controllers are not in it
    assert "| cue |" in trained and "mix" not in trained and "twice" not in trained

    cell = next(c for c in exp.cells() if c.policy == "mix" and c.train_seed == 1)
    result = run_mod.evaluate_cell(pickle.loads(pickle.dumps(cell)), tmp_path / "out")
    stored = run_mod.read_cell(tmp_path / "out", cell)
    assert stored is not None and result["metrics"] == stored["metrics"]
    assert result["cell"] == stored["cell"]


# ------------------------------------------------------------------- events over time, NaN metrics
def test_events_done_counts_finite_times_up_to_t() -> None:
    from stigmax.experiments.figures import event_columns, events_done

    times = [[1.0, 3.0, np.nan], [2.0, np.nan, np.nan]]
    assert events_done(times, 2.5).mean() == 1.0  # one event by 2.5 in each episode
    assert events_done(times, 3.0).mean() == 1.5  # the second event of episode 0 at exactly 3
    np.testing.assert_array_equal(events_done(times, [0.0, 1.0, 9.0]), [[0, 1, 2], [0, 0, 1]])
    frame = pd.DataFrame({"time_item_10": [1.0], "time_item_2": [1.0], "time_items": [0.0]})
    assert event_columns(frame, "time_item") == ["time_item_2", "time_item_10"]
    with pytest.raises(ValueError, match="no metric delivery_01"):
        event_columns(frame, "delivery")


def event_table() -> pd.DataFrame:
    """Two policies, 6 episodes each: the time of up to 3 events (NaN: it did not happen)."""
    rng = np.random.default_rng(0)
    rows = []
    for policy, rate in (("fast", 1.0), ("slow", 3.0)):
        for ep in range(6):
            t = np.cumsum(rng.exponential(rate, 3))
            t[t > 6.0] = np.nan  # events after the episode's end never happened
            rows.append(
                {"study": "s", "policy": policy, "train_seed": None, "episode": ep}
                | {f"time_item_{k + 1:02d}": t[k] for k in range(3)}
            )
    return pd.DataFrame(rows)


def test_cumulative_figure_parses_draws_and_names_bad_input(tmp_path: Path) -> None:
    from stigmax.experiments import figures as F

    frame = event_table()
    assert frame.time_item_03.isna().any() and frame.time_item_01.notna().any()
    path = F.cumulative(frame, "time_item", tmp_path / "c.png", "policy", "time (s)", "items")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="hue 'size' is not a column"):
        F.cumulative(frame, "time_item", tmp_path / "d.png", "size")
    figure = {"kind": "cumulative", "prefix": "time_item", "hue": "policy"}
    raw = tiny_raw()
    raw["studies"][0]["figures"] = [figure | {"xlabel": "time (s)", "ylabel": "items"}]
    assert parse(raw).studies[0].figures[0]["prefix"] == "time_item"
    for bad, message in (({"prefix": ""}, "needs 'prefix'"), ({"hue": "size"}, "'size' is not a")):
        raw["studies"][0]["figures"] = [figure | bad]
        with pytest.raises(ValueError, match=message):
            parse(raw)
    # A misspelt key is an error naming it, not silently ignored ('training' for 'trainings').
    raw["studies"][0]["figures"] = [{"kind": "training", "training": ["x"]}]
    with pytest.raises(ValueError, match=r"'training'.*trainings"):
        parse(raw)


def test_nan_metrics_survive_the_table_and_are_left_out_of_means_and_tests(tmp_path: Path) -> None:
    """A NaN metric (an event that did not happen) goes through the cell file and results.csv as NaN;
    bars, the means table and the tests use the episodes that have a value."""
    from stigmax.experiments.figures import _mean_ci, bars
    from stigmax.experiments.report import write_report

    raw = tiny_raw()
    raw["studies"] = raw["studies"][:1]
    raw["studies"][0]["metrics"] = ["time_item_01"]
    spec = {"test": "welch", "metric": "time_item_01", "factor": "policy", "reference": "rules"}
    raw["studies"][0]["analyses"] = [
        spec | {"expect": {"random": "higher"}},
        {"test": "anova1", "metric": "time_item_01", "factor": "policy"},
    ]
    raw["studies"][0]["figures"] = [
        {"kind": "bars", "metrics": ["time_item_01"], "x": "policy"},
        {"kind": "cumulative", "prefix": "time_item", "hue": "policy"},
    ]
    exp = parse(raw)
    values = {"rules": [1.0, 1.2, np.nan, 0.9, 1.1], "random": [4.0, np.nan, np.nan, 4.2, 3.9]}
    for cell in exp.cells():
        metrics = {"time_item_01": values[cell.policy], "coverage": [0.5] * 5}
        run_mod.write_cell(tmp_path, cell, {"cell": cell.as_dict(), "metrics": metrics})
    run_mod.write_table(run_mod.results_table(exp, tmp_path), tmp_path / "results.csv")
    table = pd.read_csv(tmp_path / "results.csv")
    assert table.time_item_01.isna().sum() == 3 and len(table) == 10

    mean, half = _mean_ci(table[table.policy == "rules"].time_item_01.to_numpy())
    assert mean == pytest.approx(1.05) and np.isfinite(half)
    assert bars(table, ["time_item_01"], "policy", tmp_path / "b.png").is_file()
    welch = run_analysis(table, raw["studies"][0]["analyses"][0], 0.05)
    assert welch["missing"] == 3 and "3 episodes without a value left out" in welch["summary"]
    assert welch["result"]["random"]["mean"] == pytest.approx(4.0333, abs=1e-3)
    assert welch["checks"][0]["passed"]
    dropped = table.dropna(subset=["time_item_01"])
    anova = run_analysis(table, raw["studies"][0]["analyses"][1], 0.05)
    assert anova["result"]["F"] == run_analysis(dropped, anova["spec"], 0.05)["result"]["F"]
    assert np.isfinite(anova["result"]["F"])
    report = write_report(exp, tmp_path, table).read_text()
    assert "| rules | 5 ep. | 1.05 [" in report and "failed" not in report
    assert (tmp_path / "figures" / "policies_1_cumulative.png").is_file()


def test_policy_env_overrides_apply_to_that_policys_cells_only(pick_registered: str) -> None:
    """A training's or controller's ``env`` joins its own cells' overrides (over the study's);
    other policies' cells and their ids are unchanged, and a bad value is refused by name."""
    plain_raw = controller_raw(ab={"policy": "test_pick", "modules": {"first": "a", "second": "b"}})
    plain_raw["studies"][0]["factors"]["policy"] = ["ab", "a", "rules"]
    raw = copy.deepcopy(plain_raw)
    raw["controllers"]["ab"]["env"] = {"num_agents": 3}
    raw["training"]["a"]["env"] = {"max_steps": 7}
    exp, plain = parse(copy.deepcopy(raw)), parse(copy.deepcopy(plain_raw))
    by_policy = {c.policy: c for c in exp.cells()}
    assert by_policy["ab"].overrides["num_agents"] == 3
    assert by_policy["a"].overrides["max_steps"] == 7
    assert by_policy["ab"].overrides["max_steps"] == plain.cells()[0].overrides["max_steps"] != 7
    assert exp.controllers["ab"].env == {"num_agents": 3}
    rules = {c.cell_id for c in exp.cells() if c.policy == "rules"}
    assert rules == {c.cell_id for c in plain.cells() if c.policy == "rules"}
    assert {c.cell_id for c in plain.cells() if c.policy == "a"}.isdisjoint(
        c.cell_id for c in exp.cells() if c.policy == "a"
    )
    raw["training"]["a"]["env"] = {"max_steps": -1}
    with pytest.raises(ValueError, match="max_steps"):
        parse(raw)


def test_lines_over_named_levels_keep_the_file_order(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Named levels (channel conditions) are placed evenly in the file's order, not sorted, with
    their names as ticks; a numeric factor is still placed by value."""
    from stigmax.experiments import figures as F

    plotted: list[Any] = []
    order = ["ideal", "loss 30%", "latency 100 ms"]
    frame = pd.DataFrame(
        {
            "channel": [lv for lv in order for _ in range(3)],
            "size": [s for s in (20, 100, 50) for _ in range(3)],
            "policy": ["a"] * 9,
            "m": [1.0, 1.1, 0.9, 3.0, 3.1, 2.9, 2.0, 2.1, 1.9],
        }
    )
    real_subplots = F._plt().subplots

    def spy(*args: Any, **kwargs: Any) -> Any:
        fig, axes = real_subplots(*args, **kwargs)
        plotted.append(axes[0][0])
        return fig, axes

    monkeypatch.setattr(F._plt(), "subplots", spy)
    F.lines(frame, ["m"], "channel", tmp_path / "c.png", hue="policy")
    ax = plotted[-1]
    xs, ys = ax.lines[0].get_data()
    assert list(xs) == [0, 1, 2] and np.allclose(ys, [1.0, 3.0, 2.0])
    assert [t.get_text() for t in ax.get_xticklabels()] == order
    F.lines(frame, ["m"], "size", tmp_path / "s.png")
    xs, ys = plotted[-1].lines[0].get_data()
    assert list(xs) == [20, 50, 100] and np.allclose(ys, [1.0, 2.0, 3.0])
