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


def test_iqm_and_stratified_bootstrap():
    assert stats.iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    # Constant tasks: every replicate is the same, so the interval collapses onto the IQM.
    r = stats.iqm_bootstrap_ci({"a": [5, 5, 5, 5], "b": [5, 5]}, reps=200)
    assert r["iqm"] == r["ci_low"] == r["ci_high"] == 5.0
    scores = {"small": np.arange(10.0), "large": np.arange(10.0) + 20}
    r1 = stats.iqm_bootstrap_ci(scores, reps=500, seed=3)
    r2 = stats.iqm_bootstrap_ci(scores, reps=500, seed=3)
    assert r1 == r2  # seeded
    assert r1["ci_low"] <= r1["iqm"] <= r1["ci_high"] and r1["ci_high"] - r1["ci_low"] > 0
    with pytest.raises(ValueError, match=r"'confidence' = 1\.5"):
        stats.iqm_bootstrap_ci(scores, confidence=1.5)


def test_two_way_anova_of_a_constant_response_is_nan_not_noise() -> None:
    out = stats.two_way_anova([3.0] * 8, [0, 0, 1, 1] * 2, [0, 1, 0, 1] * 2, ("a", "b"))
    assert all(np.isnan(v["p"]) and np.isnan(v["partial_eta_squared"]) for v in out.values())
