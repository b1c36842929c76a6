"""The training-stability figures (flocking document, section 6.3.2) against the document's own code,
its negative-reward fix, and their place in the experiment report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stigmax.experiments.stability import performance_drops, recovery_times, stability_summary


def _doc_drops(reward_series, threshold=0.10):  # appendix I.2, verbatim
    drops = []
    for i in range(1, len(reward_series)):
        if reward_series[i] < (1 - threshold) * reward_series[i - 1]:
            drops.append(i)
    return drops


def _doc_recovery(
    reward_series, drop_indices
):  # appendix I.2, verbatim (without the unused window)
    recovery_times = []
    for idx in drop_indices:
        ref = reward_series[idx - 1]
        for j in range(idx + 1, len(reward_series)):
            if reward_series[j] >= ref:
                recovery_times.append(j - idx)
                break
    return recovery_times


def test_positive_series_match_the_documents_code():
    rng = np.random.default_rng(0)
    for _ in range(50):
        series = np.cumsum(rng.normal(1.0, 3.0, 80)) + 200.0  # positive, noisy, rising
        assert np.all(series > 0)
        drops = performance_drops(series, 0.1)
        assert drops.tolist() == _doc_drops(series, 0.1)
        rec = recovery_times(series, drops)
        assert [r for r in rec if r is not None] == _doc_recovery(series, drops)


def test_a_hand_made_series():
    r = [100.0, 120.0, 100.0, 130.0, 90.0, 95.0, 80.0]
    steps = [0, 10, 20, 30, 40, 50, 60]
    # 120 -> 100 is a 16.7 % fall, 130 -> 90 31 %, 95 -> 80 15.8 %; 100 -> 130 and 90 -> 95 are rises.
    assert performance_drops(r).tolist() == [2, 4, 6]
    # The drop at 2 (from 120) recovers at point 3 (130 >= 120): 10 env steps; the other two never do.
    assert recovery_times(r, [2, 4, 6], steps) == [10.0, None, None]
    s = stability_summary(r, steps)
    assert s["drops"] == 3 and s["unrecovered"] == 2 and s["mean_recovery_steps"] == 10.0
    assert s["reward_std"] == pytest.approx(np.std(r))
    expected = np.mean([20 / 120, 40 / 130, 15 / 95])
    assert s["mean_drop_magnitude"] == pytest.approx(expected)
    assert s["final_mean"] == 80.0 and s["points"] == 7  # last 10 % of 7 points = 1 point
    # A 20 % threshold keeps only the 31 % fall.
    assert performance_drops(r, 0.2).tolist() == [4]


def test_negative_rewards_count_falls_not_rises():
    r = [-100.0, -95.0, -80.0, -120.0]
    # The document's test r[i] < 0.9 r[i-1] calls the rise from -100 to -95 a drop.
    assert _doc_drops(r) == [1, 3]
    assert performance_drops(r).tolist() == [3]  # only -80 -> -120: 50 % of |-80| down
    assert performance_drops([-100.0, -105.0]).tolist() == []  # a 5 % fall is not 10 %


def test_nan_points_are_skipped_and_bad_input_is_refused():
    r = [10.0, np.nan, 5.0, 12.0]
    s = stability_summary(r, [0, 1, 2, 3])
    assert s["points"] == 3 and s["drops"] == 1 and s["mean_recovery_steps"] == 1.0
    empty = stability_summary([np.nan])
    assert empty["points"] == 0 and np.isnan(empty["reward_std"])
    with pytest.raises(ValueError, match=r"'threshold' must lie in \(0, 1\), got 1.5"):
        performance_drops(r, 1.5)
    with pytest.raises(ValueError, match="steps \\(2,\\) and values \\(4,\\) differ"):
        stability_summary(r, [0, 1])
    with pytest.raises(ValueError, match="drop index 0 outside"):
        recovery_times(r, [0])


def test_the_report_tabulates_every_training_seed(tmp_path):
    """A stability_metric in the experiment file adds a stability table built from metrics.jsonl."""
    import pandas as pd

    from stigmax.experiments import spec as S
    from stigmax.experiments.report import write_report

    raw = {
        "name": "t",
        "env": "foraging-v0",
        "training": {"a": {"config": "configs/train/foraging.yaml", "seeds": [0, 1]}},
        "training_report": {
            "eval_metric": "eval/return",
            "stability_metric": "episode/return",
            "drop_threshold": 0.2,
        },
        "studies": [{"name": "s", "factors": {"policy": ["rules"]}, "metrics": ["food_delivered"]}],
    }
    with pytest.raises(ValueError, match=r"training_report.*unknown key 'metric'"):
        S.parse({**raw, "training_report": {"metric": "x"}})
    with pytest.raises(ValueError, match=r"drop_threshold must lie in \(0, 1\), got 0"):
        S.parse({**raw, "training_report": {"drop_threshold": 0}})
    exp = S.parse(raw)
    curves = {0: [10.0, 5.0, 12.0, 13.0], 1: [1.0, 2.0, 3.0, 4.0]}
    for seed, values in curves.items():
        run = exp.training["a"].run_dir(tmp_path, seed)
        run.mkdir(parents=True)
        lines = [
            {"update": i, "env_steps": 100 * (i + 1), "seconds": 1.0, "episode/return": v}
            for i, v in enumerate(values)
        ]
        lines[-1]["eval/return"] = values[-1]
        (run / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    table = pd.DataFrame(
        {
            "study": ["s"] * 4,
            "cell": ["c"] * 4,
            "policy": ["rules"] * 4,
            "food_delivered": [1.0] * 4,
        }
    )
    report = write_report(exp, tmp_path, table).read_text()
    assert "final `eval/return`" in report and "| 13, 4 |" in report
    assert "a fall of 20 % or more" in report
    rows = json.loads((tmp_path / "analysis.json").read_text())["training_stability"]
    assert (rows[0]["seed"], rows[0]["drops"], rows[0]["mean_recovery_steps"]) == (0, 1, 100.0)
    assert rows[1]["drops"] == 0 and rows[1]["final_mean"] == 4.0
