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
* :func:`iqm` — interquartile mean (scipy's 25 % trimmed mean).
* :func:`interval_estimates`, :func:`probability_of_improvement`, :func:`performance_profiles` —
  rliable (Agarwal et al., 2021): aggregates over *runs* (training seeds) with stratified-bootstrap
  confidence intervals, P(X > Y), and score distributions.
* :func:`mixed_model` — episode-level data with the training seed as a random intercept
  (statsmodels MixedLM), so episodes are nested in seeds rather than counted as independent.
* :func:`power_two_sample`, :func:`min_p_wilcoxon`, :func:`min_p_spearman` — whether a test with
  this many units could have rejected at all (a claim it could not test is inconclusive).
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


def _runs(values: ArrayLike, name: str) -> np.ndarray:
    """Scores as rliable's ``(runs, tasks)`` matrix: a 1-D array is one task."""
    arr = np.asarray(values, np.float64)
    arr = arr.reshape(-1, 1) if arr.ndim <= 1 else arr
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise ValueError(f"'{name}': scores must be (runs,) or (runs, tasks), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"'{name}' holds non-finite values; drop or impute them first")
    return arr


class _Rliable(warnings.catch_warnings):
    """Around a call into rliable: its stratified bootstrap draws run indices from NumPy's *global*
    generator (``np.random.choice``, whatever ``random_state`` says), so the global state is seeded
    for the call and put back after it; and arch 7's warning that ``random_state`` is deprecated
    (given once per call) is silenced."""

    def __init__(self, seed: int) -> None:
        super().__init__()
        self._seed = seed

    def __enter__(self) -> None:
        super().__enter__()
        warnings.filterwarnings("ignore", category=FutureWarning, module="arch")
        self._state = np.random.get_state()  # noqa: NPY002 - rliable draws from it
        np.random.seed(self._seed)  # noqa: NPY002

    def __exit__(self, *exc: object) -> None:
        np.random.set_state(self._state)  # noqa: NPY002
        super().__exit__(*exc)


def _check_ci(reps: int, confidence: float) -> None:
    if not 0 < confidence < 1:
        raise ValueError(f"'confidence' = {confidence} must lie strictly between 0 and 1")
    if reps < 1:
        raise ValueError(f"'reps' = {reps} must be >= 1")


AGGREGATES = ("iqm", "mean", "median")
"""What :func:`interval_estimates` may aggregate (rliable's ``aggregate_*`` functions)."""


def interval_estimates(
    scores: Mapping[str, ArrayLike],
    *,
    aggregate: str = "iqm",
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """An aggregate of each condition's runs with rliable's stratified-bootstrap CI.

    ``scores`` maps each condition to its runs' scores, ``(runs,)`` or ``(runs, tasks)``: one row per
    training seed (a seed's mean over its evaluation episodes), never one per episode, so the
    interval shows the seed-to-seed spread. Each bootstrap replicate resamples runs with replacement
    within every task (percentile interval).

    Returns:
        ``{condition: {"estimate", "ci_low", "ci_high", "runs"}}``.
    """
    from rliable import library as rly
    from rliable import metrics

    _check_ci(reps, confidence)
    if aggregate not in AGGREGATES:
        raise ValueError(f"'aggregate' = {aggregate!r}; allowed: {', '.join(AGGREGATES)}")
    if not scores:
        raise ValueError("interval_estimates needs at least one condition")
    func = getattr(metrics, f"aggregate_{aggregate}")
    matrices = {k: _runs(v, k) for k, v in scores.items()}
    with _Rliable(seed):
        point, interval = rly.get_interval_estimates(
            matrices,
            lambda m: np.array([func(m)]),
            reps=reps,
            confidence_interval_size=confidence,
            random_state=np.random.RandomState(seed),
        )
    return {
        k: {
            "estimate": float(point[k][0]),
            "ci_low": float(interval[k][0, 0]),
            "ci_high": float(interval[k][1, 0]),
            "runs": float(matrices[k].shape[0]),
        }
        for k in matrices
    }


def probability_of_improvement(
    x: ArrayLike, y: ArrayLike, *, reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> dict[str, float]:
    """P(X > Y): the chance that a random run of ``x`` beats a random run of ``y`` on a task (ties
    count half; Mann-Whitney's U / (n·m), averaged over tasks), with rliable's stratified-bootstrap
    CI. Runs are training seeds (or, for a scripted policy, episodes)."""
    from rliable import library as rly
    from rliable import metrics

    _check_ci(reps, confidence)
    a, b = _runs(x, "x"), _runs(y, "y")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"probability_of_improvement: {a.shape[1]} tasks in x, {b.shape[1]} in y")
    with _Rliable(seed):
        point, interval = rly.get_interval_estimates(
            {"x,y": (a, b)},
            metrics.probability_of_improvement,
            reps=reps,
            confidence_interval_size=confidence,
            random_state=np.random.RandomState(seed),
        )
    return {
        "p_improve": float(np.asarray(point["x,y"]).reshape(-1)[0]),
        "ci_low": float(np.asarray(interval["x,y"]).reshape(-1)[0]),
        "ci_high": float(np.asarray(interval["x,y"]).reshape(-1)[-1]),
        "runs_x": float(a.shape[0]),
        "runs_y": float(b.shape[0]),
    }


def performance_profiles(
    scores: Mapping[str, ArrayLike],
    taus: ArrayLike,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, dict[str, np.ndarray]]:
    """Score distributions (rliable): for each condition and threshold τ, the fraction of runs
    scoring above τ, with a stratified-bootstrap band. Returns ``{condition: {"profile", "low",
    "high"}}``, arrays over ``taus``."""
    from rliable import library as rly

    _check_ci(reps, confidence)
    matrices = {k: _runs(v, k) for k, v in scores.items()}
    grid = np.asarray(taus, np.float64).reshape(-1)
    with _Rliable(seed):
        profiles, cis = rly.create_performance_profile(
            matrices, grid, reps=reps, confidence_interval_size=confidence
        )
    return {
        k: {"profile": np.asarray(profiles[k]), "low": cis[k][0], "high": cis[k][1]}
        for k in matrices
    }


def mixed_model(
    values: ArrayLike, levels: Sequence[Any], groups: Sequence[Any], reference: str
) -> dict[str, Any]:
    """Episode-level values with a fixed effect per level and a random intercept per group (the
    training seed): ``y ~ C(level, Treatment(reference)) + (1 | seed)``, statsmodels MixedLM (REML).

    Returns:
        ``{"effects": {level: {"coef", "se", "z", "p"}}, "group_var", "residual_var", "groups",
        "observations", "converged"}``; each level's coefficient is its difference from ``reference``.
    """
    import pandas as pd
    import statsmodels.formula.api as smf

    y = _clean(values, "values")
    if not (len(levels) == len(groups) == y.size):
        raise ValueError(
            f"mixed model: {y.size} values, {len(levels)} levels, {len(groups)} groups"
        )
    labels = [str(v) for v in levels]
    ref = str(reference)
    if ref not in labels:
        raise ValueError(f"mixed model: reference {ref!r} is not a level ({sorted(set(labels))})")
    if len(set(labels)) < 2:
        raise ValueError("mixed model: needs at least 2 levels")
    frame = pd.DataFrame({"y": y, "level": labels, "g": [str(g) for g in groups]})
    with warnings.catch_warnings():
        # Few groups or a variance on the boundary (0) warn; the result says whether it converged.
        warnings.filterwarnings("ignore")
        formula = f"y ~ C(level, Treatment(reference={ref!r}))"
        fit = smf.mixedlm(formula, frame, groups=frame["g"]).fit(reml=True)
    effects = {}
    for name in fit.params.index:
        if "[T." not in name:
            continue
        level = name.split("[T.", 1)[1].rstrip("]")
        effects[level] = {
            "coef": float(fit.params[name]),
            "se": float(fit.bse[name]),
            "z": float(fit.tvalues[name]),
            "p": float(fit.pvalues[name]),
        }
    return {
        "effects": effects,
        "group_var": float(np.asarray(fit.cov_re).reshape(-1)[0]),
        "residual_var": float(fit.scale),
        "groups": float(frame["g"].nunique()),
        "observations": float(y.size),
        "converged": bool(fit.converged),
    }


def power_two_sample(n_a: int, n_b: int, alpha: float, effect: float = 0.8) -> float:
    """Power of a two-sided two-sample t-test with ``n_a`` and ``n_b`` units to detect a
    standardised difference ``effect`` (Cohen's d; 0.8 is "large"); 0 when a group has < 2 units."""
    from statsmodels.stats.power import TTestIndPower

    if min(n_a, n_b) < 2:
        return 0.0
    return float(TTestIndPower().power(effect, nobs1=n_a, ratio=n_b / n_a, alpha=alpha))


def min_p_wilcoxon(n: int) -> float:
    """The smallest two-sided p the exact signed-rank test can give with ``n`` non-zero pairs."""
    return 1.0 if n < 1 else min(1.0, 2.0 / 2.0**n)


def min_p_spearman(n: int) -> float:
    """The smallest two-sided p of an exact rank correlation over ``n`` distinct points."""
    import math

    return 1.0 if n < 3 else min(1.0, 2.0 / math.factorial(n))
