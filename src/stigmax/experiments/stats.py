"""The statistics of swarm experiments, on top of scipy and statsmodels, each returning a plain dict.

Every function states its test, its effect size and its assumptions in one place, so a report can say
which test was chosen and why. Inputs are 1-D arrays of per-episode (or per-seed) values; outputs are
dicts of Python floats, ready for JSON and tables.

* :func:`one_way_anova` — F test of equal means across k groups, with η² (share of variance explained).
* :func:`two_way_anova` — two factors and their interaction (type II sums of squares), partial η².
* :func:`welch_t` — two groups, unequal variances, with Cohen's d (pooled SD).
* :func:`wilcoxon_signed_rank` — paired samples (matched episodes), with the mean difference.
* :func:`spearman` — monotone association (e.g. swarm size vs food delivered).
* :func:`holm` — Holm–Bonferroni adjustment of a family of p-values.
* :func:`iqm` / :func:`iqm_bootstrap_ci` — interquartile mean across seeds, with a stratified
  bootstrap confidence interval (resampling runs within each task, as in Agarwal et al., 2021).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy import stats

ArrayLike = Sequence[float] | np.ndarray


def _clean(x: ArrayLike, name: str) -> np.ndarray:
    arr = np.asarray(x, np.float64).reshape(-1)
    if arr.size == 0:
        raise ValueError(f"'{name}' is empty; every group needs at least one value")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"'{name}' holds non-finite values; drop or impute them first")
    return arr


def one_way_anova(groups: Mapping[str, ArrayLike]) -> dict[str, float]:
    """One-way ANOVA across ``groups`` (label -> values) with η² = SS_between / SS_total."""
    if len(groups) < 2:
        raise ValueError(f"one-way ANOVA needs at least 2 groups, got {len(groups)}")
    arrays = [_clean(v, k) for k, v in groups.items()]
    result = stats.f_oneway(*arrays)
    values = np.concatenate(arrays)
    grand = values.mean()
    ss_between = sum(a.size * (a.mean() - grand) ** 2 for a in arrays)
    ss_total = float(np.sum((values - grand) ** 2))
    return {
        "F": float(result.statistic),
        "p": float(result.pvalue),
        "df_between": float(len(arrays) - 1),
        "df_within": float(values.size - len(arrays)),
        "eta_squared": float(ss_between / ss_total) if ss_total > 0 else float("nan"),
    }


def two_way_anova(
    values: ArrayLike, factor_a: Sequence[Any], factor_b: Sequence[Any], names: tuple[str, str]
) -> dict[str, dict[str, float]]:
    """Two-way ANOVA with interaction (OLS, type II sums of squares) and partial η² per term.

    Args:
        values: the response, one per observation.
        factor_a, factor_b: the two factors' levels for each observation (treated as categorical).
        names: the factors' names, used as keys of the result (``a``, ``b`` and ``a:b``).

    Returns:
        ``{term: {"F", "p", "df", "partial_eta_squared"}}`` for both factors and their interaction.
    """
    import pandas as pd
    import statsmodels.api as sm
    from statsmodels.formula.api import ols

    y = _clean(values, "values")
    if not (len(factor_a) == len(factor_b) == y.size):
        raise ValueError(
            f"two-way ANOVA: {y.size} values but {len(factor_a)} and {len(factor_b)} factor levels"
        )
    a, b = names
    if np.ptp(y) == 0:
        # A constant response: every sum of squares is rounding noise, so no F means anything.
        nan = {"F": float("nan"), "p": float("nan"), "df": float("nan")}
        return {t: {**nan, "partial_eta_squared": float("nan")} for t in (a, b, f"{a}:{b}")}
    frame = pd.DataFrame({"y": y, "a": [str(v) for v in factor_a], "b": [str(v) for v in factor_b]})
    with warnings.catch_warnings():
        # A degenerate design (a constant response, no residual degrees of freedom) gives NaN
        # terms, which the result reports as NaN; statsmodels' warnings about it add nothing.
        warnings.filterwarnings(
            "ignore", message="covariance of constraints does not have full rank"
        )
        warnings.filterwarnings("ignore", category=RuntimeWarning)
        model = ols("y ~ C(a) * C(b)", data=frame).fit()
        table = sm.stats.anova_lm(model, typ=2)
    ss_resid = float(table.loc["Residual", "sum_sq"])
    out = {}
    for term, label in (("C(a)", a), ("C(b)", b), ("C(a):C(b)", f"{a}:{b}")):
        ss = float(table.loc[term, "sum_sq"])
        out[label] = {
            "F": float(table.loc[term, "F"]),
            "p": float(table.loc[term, "PR(>F)"]),
            "df": float(table.loc[term, "df"]),
            "partial_eta_squared": ss / (ss + ss_resid) if ss + ss_resid > 0 else float("nan"),
        }
    return out


def cohens_d(a: ArrayLike, b: ArrayLike) -> float:
    """Cohen's d of ``a - b`` with the pooled standard deviation (ddof = 1)."""
    x, y = _clean(a, "a"), _clean(b, "b")
    if x.size + y.size < 3:
        return float("nan")
    pooled = ((x.size - 1) * x.var(ddof=1) + (y.size - 1) * y.var(ddof=1)) / (x.size + y.size - 2)
    return float((x.mean() - y.mean()) / np.sqrt(pooled)) if pooled > 0 else float("nan")


def welch_t(a: ArrayLike, b: ArrayLike) -> dict[str, float]:
    """Welch's two-sided t-test (unequal variances) with the mean difference and Cohen's d.

    A swarm that scores the same in every episode (e.g. all items delivered) has zero variance; the
    test is then the one-sample t-test of the other group against that constant, which is still
    valid, so SciPy's precision warning for constant samples is silenced.
    """
    x, y = _clean(a, "a"), _clean(b, "b")
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message="Precision loss occurred", category=RuntimeWarning
        )
        result = stats.ttest_ind(x, y, equal_var=False)
    return {
        "t": float(result.statistic),
        "p": float(result.pvalue),
        "df": float(result.df),
        "mean_diff": float(x.mean() - y.mean()),
        "cohens_d": cohens_d(x, y),
    }


def wilcoxon_signed_rank(a: ArrayLike, b: ArrayLike) -> dict[str, float]:
    """Paired Wilcoxon signed-rank test of ``a - b`` (matched episodes), with the mean difference.

    Zero differences are dropped (Wilcoxon's convention). Raises if the pairs do not line up.
    """
    x, y = _clean(a, "a"), _clean(b, "b")
    if x.size != y.size:
        raise ValueError(f"paired test: {x.size} values in 'a' but {y.size} in 'b'")
    result = stats.wilcoxon(x, y, zero_method="wilcox", alternative="two-sided")
    return {
        "W": float(result.statistic),
        "p": float(result.pvalue),
        "n": float(np.count_nonzero(x - y)),
        "mean_diff": float(np.mean(x - y)),
    }


def spearman(x: ArrayLike, y: ArrayLike) -> dict[str, float]:
    """Spearman's rank correlation ρ with its two-sided p-value."""
    a, b = _clean(x, "x"), _clean(y, "y")
    if a.size != b.size:
        raise ValueError(f"Spearman: {a.size} values in 'x' but {b.size} in 'y'")
    with warnings.catch_warnings():
        # A constant input has no ranks to correlate: rho and p come back NaN, and say so.
        warnings.filterwarnings("ignore", category=stats.ConstantInputWarning)
        result = stats.spearmanr(a, b)
    return {"rho": float(result.statistic), "p": float(result.pvalue), "n": float(a.size)}


def holm(pvalues: Mapping[str, float]) -> dict[str, float]:
    """Holm–Bonferroni adjusted p-values of a family of tests (label -> p), capped at 1.

    Step-down: sort ascending, multiply the i-th smallest (0-based) by ``m - i``, then make the
    sequence non-decreasing.
    """
    labels = list(pvalues)
    p = np.asarray([pvalues[k] for k in labels], np.float64)
    if np.any((p < 0) | (p > 1) | ~np.isfinite(p)):
        raise ValueError(f"p-values must lie in [0, 1], got {dict(pvalues)}")
    order = np.argsort(p, kind="stable")
    m = p.size
    adjusted = np.empty(m)
    running = 0.0
    for rank, idx in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[idx]))
        adjusted[idx] = running
    return {k: float(v) for k, v in zip(labels, adjusted, strict=True)}


def iqm(values: ArrayLike) -> float:
    """Interquartile mean: the mean of the middle 50 % (scipy's 25 % trimmed mean)."""
    return float(stats.trim_mean(_clean(values, "values"), 0.25))


def iqm_bootstrap_ci(
    scores: Mapping[str, ArrayLike],
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, float]:
    """IQM of all runs with a stratified bootstrap confidence interval.

    ``scores`` maps each task (or condition) to its per-run scores (e.g. one per training seed). Each
    bootstrap replicate resamples runs with replacement *within* every task, pools them and takes the
    IQM; the interval is the percentile interval of the replicates.
    """
    if not 0 < confidence < 1:
        raise ValueError(f"'confidence' = {confidence} must lie strictly between 0 and 1")
    if reps < 1:
        raise ValueError(f"'reps' = {reps} must be >= 1")
    tasks = {k: _clean(v, k) for k, v in scores.items()}
    if not tasks:
        raise ValueError("iqm_bootstrap_ci needs at least one task")
    rng = np.random.default_rng(seed)
    point = iqm(np.concatenate(list(tasks.values())))
    reps_iqm = np.empty(reps)
    for r in range(reps):
        pooled = [v[rng.integers(0, v.size, v.size)] for v in tasks.values()]
        reps_iqm[r] = stats.trim_mean(np.concatenate(pooled), 0.25)
    alpha = (1 - confidence) / 2
    low, high = np.quantile(reps_iqm, [alpha, 1 - alpha])
    return {"iqm": point, "ci_low": float(low), "ci_high": float(high), "reps": float(reps)}
