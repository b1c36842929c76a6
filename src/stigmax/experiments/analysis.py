"""A study's analyses on the tidy table: the tests of :mod:`stats`, their numbers and their verdicts.

Each analysis in an experiment file names a test, a metric and the factors it is about, and may say
what the source document found (``expect``); :func:`run_analysis` returns the numbers plus one check per
expectation, which the report turns into "reproduced" or "not reproduced". Expectations:

* ``anova1``: ``significant`` or ``not significant`` (the F test at ``alpha``).
* ``anova2``: ``{term: significant | not significant}``, terms ``A``, ``B`` and ``A:B``.
* ``welch``: ``{level: higher | lower | same}``, each level against ``reference`` (Holm-adjusted p).
* ``wilcoxon``: ``higher | lower | same`` for ``a`` against ``b`` over matched episodes.
* ``spearman``: ``positive | negative | none``.
* ``iqm``: no test; IQM per level across training seeds with a stratified-bootstrap 95% CI.

A metric may be NaN in some episodes (the time of an event that did not happen): each test uses the
episodes where it has a value, and says how many it left out (``missing``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from stigmax.experiments import stats
from stigmax.experiments.design import level_label

#: Why each test is the right one, for the report.
WHY = {
    "anova1": (
        "one-way ANOVA: one categorical factor with independent episodes per level; η² is the "
        "share of the metric's variance the factor explains"
    ),
    "anova2": (
        "two-way ANOVA (type II): two crossed factors, so their main effects and interaction are "
        "tested together; partial η² per term"
    ),
    "welch": (
        "Welch's t-test: two independent groups whose variances differ (a saturated swarm has almost "
        "none), with Cohen's d; Holm–Bonferroni across the comparisons"
    ),
    "wilcoxon": (
        "paired Wilcoxon signed-rank: the same episodes (same key) under both conditions, so "
        "per-episode differences are tested without assuming they are normal"
    ),
    "spearman": (
        "Spearman's ρ on every episode: a monotone trend over an ordered factor, without assuming it "
        "is linear"
    ),
    "iqm": (
        "interquartile mean across training seeds with a stratified bootstrap (episodes resampled "
        "within each seed): robust to one outlying seed"
    ),
}


def select(frame: Any, where: Mapping[str, Any] | None) -> Any:
    """The rows whose factors have the given level, or one of a list of levels (compared as labels:
    on/off, 5 == 5.0). ``train_seed`` filters trained policies only: rows of scripted policies,
    which have no training seed, are kept."""
    for factor, level in (where or {}).items():
        wanted = [level_label(v) for v in (level if isinstance(level, list) else [level])]
        keep = frame[factor].map(level_label).isin(wanted)
        if factor == "train_seed":
            keep |= frame[factor].isna()
        frame = frame[keep]
    return frame


def matched_pairs(
    frame: Any, metric: str, factor: str, a: Any, b: Any, pair_on: Sequence[str]
) -> Any:
    """``metric`` under ``factor = a`` and ``= b`` side by side (columns ``a``, ``b``), one row per
    matched ``pair_on`` key (by default a training seed's episode, which has the same key in every
    cell); keys present under one level only, or without a value (NaN) under either, are dropped."""
    labels = frame[factor].map(level_label)
    left = frame[labels == level_label(a)].set_index(list(pair_on))[metric]
    right = frame[labels == level_label(b)].set_index(list(pair_on))[metric]
    return left.to_frame("a").join(right.to_frame("b"), how="inner").dropna()


def _groups(frame: Any, metric: str, factor: str) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for value, part in frame.groupby(frame[factor].map(level_label), sort=False):
        out[str(value)] = part[metric].to_numpy(np.float64)
    return out


def _effect_claim(term: str, want: str, metric: str) -> str:
    kind = "no significant" if want == "not significant" else "a significant"
    return f"{term} has {kind} effect on {metric}"


def _order_claim(metric: str, level: str, want: str, ref: str) -> str:
    relation = "does not differ from" if want == "same" else f"is {want} than"
    return f"{metric}: {level} {relation} {ref}"


def _sig(p: float, alpha: float) -> bool:
    return bool(np.isfinite(p) and p < alpha)


def _direction(diff: float, p: float, alpha: float) -> str:
    if not _sig(p, alpha):
        return "same"
    return "higher" if diff > 0 else "lower"


def fmt_p(p: float) -> str:
    """A p-value as a report prints it."""
    if not np.isfinite(p):
        return "n/a"
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


def _anova1(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``anova1`` test: ``(result, summary, checks)``."""
    checks: list[dict[str, Any]] = []
    groups = _groups(frame, metric, spec["factor"])
    r = stats.one_way_anova(groups)
    summary = (
        f"F({r['df_between']:.0f},{r['df_within']:.0f}) = {r['F']:.3g}, p = {fmt_p(r['p'])}, "
        f"η² = {r['eta_squared']:.3f}"
    )
    result = {**r, "means": {k: float(v.mean()) for k, v in groups.items()}}
    if expect is not None:
        want = str(expect) == "significant"
        got = _sig(r["p"], alpha)
        checks.append(
            {
                "claim": _effect_claim(spec["factor"], str(expect), metric),
                "passed": got == want,
            }
        )
    return result, summary, checks


def _anova2(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``anova2`` test: ``(result, summary, checks)``."""
    checks: list[dict[str, Any]] = []
    a, b = spec["factors"]
    r2 = stats.two_way_anova(
        frame[metric].to_numpy(np.float64),
        list(frame[a].map(level_label)),
        list(frame[b].map(level_label)),
        (a, b),
    )
    result = r2
    summary = "; ".join(
        f"{term}: F({v['df']:.0f}) = {v['F']:.3g}, p = {fmt_p(v['p'])}, "
        f"partial η² = {v['partial_eta_squared']:.3f}"
        for term, v in r2.items()
    )
    for term, want in (expect or {}).items():
        if term not in r2:
            raise ValueError(f"anova2 expect: term {term!r} is not one of {', '.join(r2)}")
        got = _sig(r2[term]["p"], alpha)
        checks.append(
            {
                "claim": _effect_claim(term, str(want), metric),
                "passed": got == (str(want) == "significant"),
            }
        )
    return result, summary, checks


def _welch(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``welch`` test: ``(result, summary, checks)``."""
    checks: list[dict[str, Any]] = []
    groups = _groups(frame, metric, spec["factor"])
    ref = level_label(spec["reference"])
    if ref not in groups:
        raise ValueError(f"welch: reference {ref!r} is not a level ({', '.join(groups)})")
    raw = {k: stats.welch_t(v, groups[ref]) for k, v in groups.items() if k != ref}
    # Two identical constant samples give t = 0/0: no evidence of a difference, so p = 1.
    pvals = {k: v["p"] if np.isfinite(v["p"]) else 1.0 for k, v in raw.items()}
    adjusted = stats.holm(pvals) if raw else {}
    result = {
        k: {**v, "p_holm": adjusted[k], "mean": float(groups[k].mean())} for k, v in raw.items()
    }
    result["reference"] = {"level": ref, "mean": float(groups[ref].mean())}
    summary = "; ".join(
        f"{k} − {ref}: Δ = {v['mean_diff']:+.3g}, t = {v['t']:.3g}, p(Holm) = "
        f"{fmt_p(v['p_holm'])}, d = {v['cohens_d']:.2f}"
        for k, v in result.items()
        if k != "reference"
    )
    for level, want in (expect or {}).items():
        level = level_label(level)
        if level not in raw:
            raise ValueError(f"welch expect: {level!r} is not a compared level ({', '.join(raw)})")
        got = _direction(raw[level]["mean_diff"], adjusted[level], alpha)
        checks.append(
            {"claim": _order_claim(metric, level, str(want), ref), "passed": got == str(want)}
        )
    return result, summary, checks


def _wilcoxon(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``wilcoxon`` test: ``(result, summary, checks)``."""
    checks: list[dict[str, Any]] = []
    factor = spec["factor"]
    on = list(spec.get("pair_on") or ["train_seed", "episode"])
    la, lb = level_label(spec["a"]), level_label(spec["b"])
    joined = matched_pairs(frame, metric, factor, la, lb, on)
    if joined.empty:
        raise ValueError(f"wilcoxon: no matched pairs of {factor}={la} and {factor}={lb} on {on}")
    diff = joined["a"].to_numpy(np.float64) - joined["b"].to_numpy(np.float64)
    if np.count_nonzero(diff) == 0:
        r = {"W": float("nan"), "p": 1.0, "n": 0.0, "mean_diff": 0.0}
    else:
        r = stats.wilcoxon_signed_rank(joined["a"], joined["b"])
    result = {
        **r,
        "pairs": int(diff.size),
        "positive": int(np.sum(diff > 0)),
        "negative": int(np.sum(diff < 0)),
        "ties": int(np.sum(diff == 0)),
    }
    summary = (
        f"{la} − {lb} over {diff.size} matched episodes: mean Δ = {r['mean_diff']:+.3g}, "
        f"W = {r['W']:.4g}, p = {fmt_p(r['p'])} ({result['positive']} positive, "
        f"{result['negative']} negative, {result['ties']} ties)"
    )
    if expect is not None:
        got = _direction(r["mean_diff"], r["p"], alpha)
        checks.append(
            {
                "claim": _order_claim(metric, la, str(expect), lb) + " (paired)",
                "passed": got == str(expect),
            }
        )
    return result, summary, checks


def _spearman(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``spearman`` test: ``(result, summary, checks)``."""
    checks: list[dict[str, Any]] = []
    x = spec["x"]
    parts = {"all": frame}
    if "by" in spec:
        parts.update(
            {f"{spec['by']}={k}": v for k, v in frame.groupby(frame[spec["by"]].map(level_label))}
        )
    result = {
        k: stats.spearman(v[x].to_numpy(np.float64), v[metric].to_numpy(np.float64))
        for k, v in parts.items()
    }
    summary = "; ".join(
        f"{k}: ρ = {v['rho']:.3f}, p = {fmt_p(v['p'])} (n = {v['n']:.0f})"
        for k, v in result.items()
    )
    if expect is not None:
        r = result["all"]
        got = "none" if not _sig(r["p"], alpha) else ("positive" if r["rho"] > 0 else "negative")
        checks.append(
            {
                "claim": f"{metric} rises monotonically with {x}"
                if expect == "positive"
                else f"{metric} vs {x}: {expect} monotone relation",
                "passed": got == str(expect),
            }
        )
    return result, summary, checks


def _iqm(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``iqm`` test: ``(result, summary, checks)``."""
    checks: list[dict[str, Any]] = []
    result = {}
    for level, part in frame.groupby(frame[spec["factor"]].map(level_label), sort=False):
        seeds = part["train_seed"].fillna(-1)
        scores = {str(s): g[metric].to_numpy(np.float64) for s, g in part.groupby(seeds)}
        result[str(level)] = {
            **stats.iqm_bootstrap_ci(scores),
            "seeds": len(scores),
            "seed_means": {k: float(v.mean()) for k, v in scores.items()},
        }
    summary = "; ".join(
        f"{k}: IQM {v['iqm']:.3g} [{v['ci_low']:.3g}, {v['ci_high']:.3g}]"
        + (
            f" (seed means {', '.join(f'{m:.3g}' for m in v['seed_means'].values())})"
            if v["seeds"] > 1
            else ""
        )
        for k, v in result.items()
    )
    return result, summary, checks


TESTS: dict[str, Any] = {
    "anova1": _anova1,
    "anova2": _anova2,
    "welch": _welch,
    "wilcoxon": _wilcoxon,
    "spearman": _spearman,
    "iqm": _iqm,
}
"""Test name -> its function: what ``analyses[].test`` may name."""


def run_analysis(frame: Any, spec: Mapping[str, Any], alpha: float) -> dict[str, Any]:
    """Runs one analysis on a study's rows; returns ``{"spec", "result", "checks", "summary"}``."""
    test, metric = spec["test"], spec["metric"]
    frame = select(frame, spec.get("where"))
    if frame.empty:
        raise ValueError(f"analysis {dict(spec)}: no rows match 'where' {spec.get('where')}")
    if metric not in frame.columns:
        raise ValueError(f"analysis {test}: metric {metric!r} is not a column of the results")
    # A metric may have no value in some episodes (NaN: the time of an event that did not happen);
    # the test is on the episodes that have one, and the summary says how many were left out.
    finite = np.isfinite(frame[metric].to_numpy(np.float64))
    missing = int(np.sum(~finite))
    frame = frame[finite]
    if frame.empty:
        raise ValueError(f"analysis {test}: metric {metric!r} has no finite value in these rows")
    expect = spec.get("expect")
    if test not in TESTS:  # pragma: no cover - the spec parser rejects unknown tests
        raise ValueError(f"unknown test {test!r}")
    result, summary, checks = TESTS[test](frame, metric, spec, alpha, expect)
    if missing:
        summary += f" ({missing} episodes without a value left out)"
    out = {"spec": dict(spec), "result": result, "checks": checks, "summary": summary}
    return {**out, "missing": missing}


def verdict(checks: list[dict[str, Any]]) -> str:
    """``reproduced`` if every expectation held, ``partly reproduced``, ``not reproduced``, or
    ``descriptive`` when the study states no expectation."""
    if not checks:
        return "descriptive"
    passed = sum(bool(c["passed"]) for c in checks)
    if passed == len(checks):
        return "reproduced"
    return "partly reproduced" if passed else "not reproduced"
