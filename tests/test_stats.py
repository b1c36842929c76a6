"""Experiment statistics against values worked out by hand (and against statsmodels for Holm)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sps

from stigmax.experiments import stats


def test_one_way_anova_known_values():
    r = stats.one_way_anova({"a": [1, 2, 3], "b": [4, 5, 6], "c": [7, 8, 9]})
    # SS_between = 3 * (9 + 0 + 9) = 54, SS_within = 6: F = (54 / 2) / (6 / 6) = 27, eta² = 54 / 60.
    assert r["F"] == pytest.approx(27.0)
    assert r["eta_squared"] == pytest.approx(0.9)
    assert (r["df_between"], r["df_within"]) == (2, 6)
    assert r["p"] == pytest.approx(sps.f.sf(27.0, 2, 6))
    with pytest.raises(ValueError, match="at least 2 groups"):
        stats.one_way_anova({"a": [1, 2]})


def test_two_way_anova_balanced_2x2_known_sums_of_squares():
    # Cell means 2, 6, 4, 12 with deviations +-1: SS_A = 32, SS_B = 72, SS_AB = 8, SS_resid = 8 (df 4).
    y = [1, 3, 5, 7, 3, 5, 11, 13]
    a = ["a0"] * 4 + ["a1"] * 4
    b = ["b0", "b0", "b1", "b1"] * 2
    r = stats.two_way_anova(y, a, b, ("pheromone", "size"))
    assert r["pheromone"]["F"] == pytest.approx(16.0)
    assert r["size"]["F"] == pytest.approx(36.0)
    assert r["pheromone:size"]["F"] == pytest.approx(4.0)
    assert r["pheromone"]["partial_eta_squared"] == pytest.approx(32 / 40)
    assert r["size"]["p"] == pytest.approx(sps.f.sf(36.0, 1, 4))
    with pytest.raises(ValueError, match="8 values but 7 and 8"):
        stats.two_way_anova(y, a[:-1], b, ("x", "y"))


def test_welch_t_and_cohens_d_known_values():
    r = stats.welch_t([1, 2, 3, 4, 5], [3, 4, 5, 6, 7])
    # Equal variances 2.5: t = -2 / sqrt(0.5 + 0.5) = -2, Welch df = 8, d = -2 / sqrt(2.5).
    assert r["t"] == pytest.approx(-2.0)
    assert r["df"] == pytest.approx(8.0)
    assert r["mean_diff"] == pytest.approx(-2.0)
    assert r["cohens_d"] == pytest.approx(-2 / np.sqrt(2.5))
    assert r["p"] == pytest.approx(2 * sps.t.sf(2.0, 8))
    with pytest.raises(ValueError, match="non-finite"):
        stats.welch_t([1, np.nan], [1, 2])


def test_wilcoxon_signed_rank_known_values():
    a = np.array([2.0, 4, 6, 8, 10])
    r = stats.wilcoxon_signed_rank(a, a - np.array([1, 2, 3, 4, 5]))
    # Every difference positive: W = min(T+, T-) = 0, exact two-sided p = 2 / 2^5.
    assert r["W"] == 0.0 and r["p"] == pytest.approx(2 / 32)
    assert r["mean_diff"] == pytest.approx(3.0) and r["n"] == 5
    with pytest.raises(ValueError, match="5 values in 'a' but 4"):
        stats.wilcoxon_signed_rank(a, a[:4])


def test_spearman_known_value():
    # Rank differences -1, 1, -1, 1, 0: rho = 1 - 6 * 4 / (5 * 24) = 0.8.
    assert stats.spearman([1, 2, 3, 4, 5], [2, 1, 4, 3, 5])["rho"] == pytest.approx(0.8)
    assert stats.spearman([1, 2, 3], [9, 5, 1])["rho"] == pytest.approx(-1.0)


def test_holm_matches_hand_computation_and_statsmodels():
    from statsmodels.stats.multitest import multipletests

    p = {"a": 0.01, "b": 0.04, "c": 0.03, "d": 0.5}
    got = stats.holm(p)
    # Sorted 0.01, 0.03, 0.04, 0.5 times 4, 3, 2, 1 = 0.04, 0.09, 0.08 -> 0.09 (monotone), 0.5.
    assert got == pytest.approx({"a": 0.04, "c": 0.09, "b": 0.09, "d": 0.5})
    want = multipletests(list(p.values()), method="holm")[1]
    np.testing.assert_allclose(list(got.values()), want)
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\]"):
        stats.holm({"a": 1.5})


def test_iqm_and_rliable_intervals_resample_runs():
    assert stats.iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    # Constant runs: every replicate is the same, so the interval collapses onto the IQM.
    r = stats.interval_estimates({"a": [5, 5, 5, 5]}, reps=200)["a"]
    assert r["estimate"] == r["ci_low"] == r["ci_high"] == 5.0 and r["runs"] == 4
    scores = {"small": np.arange(10.0), "large": np.arange(10.0) + 20}
    r1 = stats.interval_estimates(scores, reps=500, seed=3)
    r2 = stats.interval_estimates(scores, reps=500, seed=3)
    assert r1 == r2  # seeded
    s = r1["small"]
    assert s["estimate"] == pytest.approx(stats.iqm(np.arange(10.0)))
    assert s["ci_low"] <= s["estimate"] <= s["ci_high"] and s["ci_high"] > s["ci_low"]
    assert r1["large"]["ci_low"] > s["ci_high"]
    # The foraging report's seeds (115, 95, 0): the run-level interval reaches the collapsed seed,
    # which the old episode-level bootstrap hid (it gave [76.7, 83.8]).
    seeds = stats.interval_estimates({"mappo": [115.0, 95.0, 0.0]}, reps=1000)["mappo"]
    assert seeds["ci_low"] == 0.0 and seeds["ci_high"] == 115.0
    assert stats.interval_estimates({"m": [1, 2, 3]}, aggregate="mean", reps=10)["m"][
        "estimate"
    ] == pytest.approx(2.0)
    with pytest.raises(ValueError, match=r"'confidence' = 1\.5"):
        stats.interval_estimates(scores, confidence=1.5)
    with pytest.raises(ValueError, match="'aggregate' = 'max'"):
        stats.interval_estimates(scores, aggregate="max")


def test_probability_of_improvement_and_profiles():
    r = stats.probability_of_improvement([3.0, 4.0, 5.0], [0.0, 1.0, 2.0], reps=200)
    assert r["p_improve"] == 1.0 and r["runs_x"] == 3
    half = stats.probability_of_improvement([1.0, 2.0], [1.0, 2.0], reps=200)
    assert half["p_improve"] == pytest.approx(0.5)  # ties count half
    assert half["ci_low"] <= 0.5 <= half["ci_high"]
    prof = stats.performance_profiles({"a": [1.0, 2.0, 3.0, 4.0]}, [0.5, 2.5, 5.0], reps=100)
    np.testing.assert_allclose(prof["a"]["profile"], [1.0, 0.5, 0.0])


def test_mixed_model_nests_episodes_in_seeds():
    rng = np.random.default_rng(0)
    seeds = np.repeat(np.arange(12), 30)
    level = np.where(seeds < 6, "base", "new")
    seed_effect = np.repeat(rng.normal(0, 0.2, 12), 30)
    y = 2.0 * (level == "new") + seed_effect + rng.normal(0, 1, seeds.size)
    r = stats.mixed_model(y, list(level), list(seeds), "base")
    assert r["effects"]["new"]["coef"] == pytest.approx(2.0, abs=0.4)
    assert r["effects"]["new"]["p"] < 1e-6 and r["groups"] == 12 and r["converged"]
    # Seeds that differ a lot and no effect: the model's standard error is the seeds' (about
    # sqrt(30) times the episodes'), so 30 episodes per seed do not make noise "significant".
    big = np.repeat(rng.normal(0, 5, 12), 30) + rng.normal(0, 0.1, seeds.size)
    loose = stats.mixed_model(big, list(level), list(seeds), "base")
    naive = stats.welch_t(big[level == "new"], big[level == "base"])
    assert naive["p"] < 1e-6  # the episode-level test is fooled
    assert loose["effects"]["new"]["se"] > 4 * abs(naive["mean_diff"] / naive["t"])
    assert loose["effects"]["new"]["p"] > 0.05
    with pytest.raises(ValueError, match="reference 'x'"):
        stats.mixed_model(y, list(level), list(seeds), "x")


def test_power_and_smallest_attainable_p():
    assert stats.power_two_sample(3, 3, 0.05) < 0.2  # three seeds a side: no power
    assert stats.power_two_sample(30, 30, 0.05) > 0.8
    assert stats.power_two_sample(1, 20, 0.05) == 0.0
    assert stats.min_p_wilcoxon(5) == pytest.approx(0.0625)  # five seeds can never reach 0.05
    assert stats.min_p_wilcoxon(6) == pytest.approx(0.03125)
    assert stats.min_p_spearman(4) == pytest.approx(2 / 24)


def test_two_way_anova_of_a_constant_response_is_nan_not_noise() -> None:
    out = stats.two_way_anova([3.0] * 8, [0, 0, 1, 1] * 2, [0, 1, 0, 1] * 2, ("a", "b"))
    assert all(np.isnan(v["p"]) and np.isnan(v["partial_eta_squared"]) for v in out.values())
