"""A study's analyses on the tidy table: the tests of :mod:`stats`, their numbers and their verdicts.

Each analysis in an experiment file names a test, a metric and the factors it is about, and may say
what the source document found (``expect``); :func:`run_analysis` returns the numbers plus one check per
expectation, which the report turns into "reproduced", "not reproduced" or "inconclusive".

**The unit of analysis.** A trained policy's unit is its *training seed*: every test first averages a
seed's episodes within each cell of the factors it compares (:func:`units`), so 20 episodes of one
seed count once, and a claim about training rests on as many values as there are seeds. A scripted
policy has no training seed; its unit is the episode, and the summary says so ("episode-level").
Expectations:

* ``anova1``: ``significant`` or ``not significant`` (the F test at ``alpha``).
* ``anova2``: ``{term: significant | not significant}``, terms ``A``, ``B`` and ``A:B``.
* ``welch``: ``{level: higher | lower | same}``, each level against ``reference`` (Holm-adjusted p).
* ``mixedlm``: as ``welch``, on every episode of trained levels with the seed as a random intercept.
* ``wilcoxon``: ``higher | lower | same`` for ``a`` against ``b`` over matched units (seeds of a
  trained policy, episodes of a scripted one).
* ``spearman``: ``positive | negative | none``.
* ``iqm``: no test; IQM per level across runs with rliable's stratified-bootstrap 95% CI, and with a
  ``reference``, the probability of improvement over it.

A check the data could not decide is **inconclusive**, not failed: a difference not found where the
test had under 80 % power to find a large one (d = 0.8; t and F tests), or where even a perfect
result could not reach ``alpha`` with this many units (rank tests); and "no difference" is only
accepted with that power.

A metric may be NaN in some episodes (the time of an event that did not happen): each test uses the
episodes where it has a value, and says how many it left out (``missing``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from stigmax.experiments import stats
from stigmax.experiments.design import level_label

#: A test's power to detect a large effect below which a non-difference decides nothing.
MIN_POWER = 0.8
#: The standardised effect (Cohen's d) that power is computed for: "large".
POWER_EFFECT = 0.8

#: Why each test is the right one, for the report.
WHY = {
    "anova1": (
        "one-way ANOVA on units (a trained policy's seed means, a scripted policy's episodes); η² "
        "is the share of the metric's variance the factor explains"
    ),
    "anova2": (
        "two-way ANOVA (type II) on units: two crossed factors, so their main effects and "
        "interaction are tested together; partial η² per term"
    ),
    "welch": (
        "Welch's t-test on units (seed means of a trained policy, episodes of a scripted one): two "
        "independent groups whose variances differ, with Cohen's d; Holm–Bonferroni across the "
        "comparisons"
    ),
    "mixedlm": (
        "linear mixed model (statsmodels MixedLM): every episode, with the training seed as a "
        "random intercept, so episodes are nested in seeds rather than counted as independent"
    ),
    "wilcoxon": (
        "paired Wilcoxon signed-rank over matched units (the same seed, or the same scripted "
        "episode key, under both conditions), without assuming the differences are normal"
    ),
    "spearman": (
        "Spearman's ρ over units (seed means per level, scripted episodes): a monotone trend over "
        "an ordered factor, without assuming it is linear"
    ),
    "iqm": (
        "interquartile mean across runs (training seeds; episodes for a scripted policy) with "
        "rliable's stratified bootstrap over runs (Agarwal et al., 2021): robust to one outlying "
        "seed, and its interval shows the seed-to-seed spread"
    ),
}


def trained_mask(frame: Any) -> Any:
    """Rows of trained policies: the ones with a training seed."""
    if "train_seed" not in frame.columns:
        return np.zeros(len(frame), bool)
    return frame["train_seed"].notna().to_numpy()


def units(frame: Any, metric: str, keys: Sequence[str]) -> Any:
    """One row per unit of analysis: a trained policy's training seed within each cell of ``keys``
    (``metric`` averaged over its episodes there), or a scripted policy's episode as it is.

    Columns: ``keys``, ``policy`` (where the table has it), ``train_seed``, ``metric``, ``unit``
    (``"seed"`` or ``"episode"``) and ``episodes`` (how many episodes the row averages).
    """
    import pandas as pd

    keys = list(dict.fromkeys(keys))
    mask = trained_mask(frame)
    by = keys + [c for c in ("policy",) if c in frame.columns and c not in keys] + ["train_seed"]
    trained = frame[mask]
    parts = []
    if len(trained):
        agg = trained.groupby(by, sort=False, dropna=False)[metric].agg(["mean", "size"])
        agg = agg.reset_index().rename(columns={"mean": metric, "size": "episodes"})
        parts.append(agg.assign(unit="seed"))
    scripted = frame[~mask]
    if len(scripted):
        cols = [c for c in by if c in scripted.columns]
        extra = [c for c in ("episode", "cell") if c in scripted.columns and c not in cols]
        parts.append(scripted[[*cols, *extra, metric]].assign(unit="episode", episodes=1))
    return pd.concat(parts, ignore_index=True) if parts else frame.iloc[0:0]


def describe_units(u: Any, factor: str) -> str:
    """``"mappo: 3 seeds; rules: 20 episodes (scripted)"``: what each level's n counts."""
    out = []
    for level, part in u.groupby(u[factor].map(level_label), sort=False):
        kinds = []
        for unit, p in part.groupby("unit", sort=False):
            if unit == "seed":
                kinds.append(f"{len(p)} seeds")
            else:
                kinds.append(f"{len(p)} episodes (scripted, episode-level)")
        out.append(f"{level}: {' + '.join(kinds)}")
    return "n = " + "; ".join(out)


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


def check(claim: str, want: str, got: str, can_decide: bool, power_note: str) -> dict[str, Any]:
    """One expectation's outcome. ``want``/``got`` are ``higher|lower|same`` (or ``significant`` /
    ``not significant``); ``can_decide`` is whether the test had the power (or could reach
    ``alpha`` at all) to tell. A found difference decides either way; a non-difference decides only
    with power, else the check is inconclusive."""
    null = ("same", "not significant")
    if got == want and (got not in null or can_decide):
        status = "passed"
    elif got in null and not can_decide:
        status = "inconclusive"
    else:
        status = "failed"
    out = {"claim": claim, "passed": status == "passed", "status": status}
    if status == "inconclusive":
        out["why"] = power_note
    return out


def _power_note(n_a: int, n_b: int, alpha: float) -> tuple[bool, str]:
    power = stats.power_two_sample(n_a, n_b, alpha, POWER_EFFECT)
    note = (
        f"power {power:.2f} to detect a large effect (d = {POWER_EFFECT}) with {n_a} and {n_b} "
        f"units at α = {alpha}"
    )
    return power >= MIN_POWER, note


def fmt_p(p: float) -> str:
    """A p-value as a report prints it."""
    if not np.isfinite(p):
        return "n/a"
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


def _anova1(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``anova1`` test on units: ``(result, summary, checks)``."""
    checks: list[dict[str, Any]] = []
    factor = spec["factor"]
    u = units(frame, metric, [factor])
    groups = _groups(u, metric, factor)
    r = stats.one_way_anova(groups)
    summary = (
        f"F({r['df_between']:.0f},{r['df_within']:.0f}) = {r['F']:.3g}, p = {fmt_p(r['p'])}, "
        f"η² = {r['eta_squared']:.3f} ({describe_units(u, factor)})"
    )
    result = {**r, "means": {k: float(v.mean()) for k, v in groups.items()}}
    if expect is not None:
        sizes = sorted(v.size for v in groups.values())
        ok, note = _power_note(sizes[0], sizes[1], alpha)
        got = "significant" if _sig(r["p"], alpha) else "not significant"
        checks.append(check(_effect_claim(factor, str(expect), metric), str(expect), got, ok, note))
    return result, summary, checks


def _anova2(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``anova2`` test on units: ``(result, summary, checks)``."""
    checks: list[dict[str, Any]] = []
    a, b = spec["factors"]
    u = units(frame, metric, [a, b])
    r2 = stats.two_way_anova(
        u[metric].to_numpy(np.float64),
        list(u[a].map(level_label)),
        list(u[b].map(level_label)),
        (a, b),
    )
    result = r2
    cell_sizes = u.groupby([u[a].map(level_label), u[b].map(level_label)]).size()
    summary = (
        "; ".join(
            f"{term}: F({v['df']:.0f}) = {v['F']:.3g}, p = {fmt_p(v['p'])}, "
            f"partial η² = {v['partial_eta_squared']:.3f}"
            for term, v in r2.items()
        )
        + f" ({int(cell_sizes.min())}–{int(cell_sizes.max())} units per cell; {describe_units(u, a)})"
    )
    n = int(cell_sizes.min()) if len(cell_sizes) else 0
    ok, note = _power_note(n, n, alpha)
    for term, want in (expect or {}).items():
        if term not in r2:
            raise ValueError(f"anova2 expect: term {term!r} is not one of {', '.join(r2)}")
        got = "significant" if _sig(r2[term]["p"], alpha) else "not significant"
        checks.append(check(_effect_claim(term, str(want), metric), str(want), got, ok, note))
    return result, summary, checks


def _welch(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``welch`` test on units: ``(result, summary, checks)``."""
    checks: list[dict[str, Any]] = []
    factor = spec["factor"]
    u = units(frame, metric, [factor])
    groups = _groups(u, metric, factor)
    ref = level_label(spec["reference"])
    if ref not in groups:
        raise ValueError(f"welch: reference {ref!r} is not a level ({', '.join(groups)})")
    raw = {
        k: stats.welch_t(v, groups[ref])
        if min(v.size, groups[ref].size) >= 2
        else {
            "t": float("nan"),
            "p": float("nan"),
            "df": float("nan"),
            "mean_diff": float(v.mean() - groups[ref].mean()),
            "cohens_d": float("nan"),
        }
        for k, v in groups.items()
        if k != ref
    }
    # Two identical constant samples give t = 0/0: no evidence of a difference, so p = 1.
    pvals = {k: v["p"] if np.isfinite(v["p"]) else 1.0 for k, v in raw.items()}
    adjusted = stats.holm(pvals) if raw else {}
    result: dict[str, Any] = {
        k: {**v, "p_holm": adjusted[k], "mean": float(groups[k].mean()), "n": groups[k].size}
        for k, v in raw.items()
    }
    result["reference"] = {"level": ref, "mean": float(groups[ref].mean()), "n": groups[ref].size}
    summary = (
        "; ".join(
            f"{k} − {ref}: Δ = {v['mean_diff']:+.3g}, t = {v['t']:.3g}, p(Holm) = "
            f"{fmt_p(v['p_holm'])}, d = {v['cohens_d']:.2f}"
            for k, v in result.items()
            if k != "reference"
        )
        + f" ({describe_units(u, factor)})"
    )
    for level, want in (expect or {}).items():
        level = level_label(level)
        if level not in raw:
            raise ValueError(f"welch expect: {level!r} is not a compared level ({', '.join(raw)})")
        got = _direction(raw[level]["mean_diff"], adjusted[level], alpha)
        ok, note = _power_note(groups[level].size, groups[ref].size, alpha)
        checks.append(check(_order_claim(metric, level, str(want), ref), str(want), got, ok, note))
    return result, summary, checks


def _mixedlm(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``mixedlm`` test: every episode of trained levels, seed as a random intercept."""
    checks: list[dict[str, Any]] = []
    factor = spec["factor"]
    if not trained_mask(frame).all():
        raise ValueError(
            f"mixedlm: every row must come from a trained policy (a training seed); "
            f"use welch for scripted policies (levels of {factor!r} with scripted rows: "
            f"{sorted(set(frame[~trained_mask(frame)][factor].map(level_label)))})"
        )
    ref = level_label(spec["reference"])
    policy = frame["policy"].astype(str) if "policy" in frame.columns else ""
    groups = policy + "/" + frame["train_seed"].astype(str)
    labels = list(frame[factor].map(level_label))
    r = stats.mixed_model(frame[metric].to_numpy(np.float64), labels, list(groups), ref)
    levels = [k for k in dict.fromkeys(labels) if k != ref]
    p_holm = stats.holm({k: r["effects"][k]["p"] for k in levels if k in r["effects"]})
    for k in r["effects"]:
        r["effects"][k]["p_holm"] = p_holm.get(k, float("nan"))
    seeds = {k: int(groups[np.asarray(labels) == k].nunique()) for k in dict.fromkeys(labels)}
    summary = "; ".join(
        f"{k} − {ref}: Δ = {v['coef']:+.3g} ± {v['se']:.2g}, z = {v['z']:.3g}, "
        f"p(Holm) = {fmt_p(v['p_holm'])}"
        for k, v in r["effects"].items()
    ) + (
        f" (seed variance {r['group_var']:.3g}, residual {r['residual_var']:.3g}; "
        + "; ".join(f"{k}: {n} seeds" for k, n in seeds.items())
        + ("" if r["converged"] else "; did not converge")
        + ")"
    )
    for level, want in (expect or {}).items():
        level = level_label(level)
        if level not in r["effects"]:
            raise ValueError(f"mixedlm expect: {level!r} is not a compared level ({levels})")
        e = r["effects"][level]
        got = _direction(e["coef"], e["p_holm"], alpha)
        ok, note = _power_note(seeds[level], seeds[ref], alpha)
        checks.append(check(_order_claim(metric, level, str(want), ref), str(want), got, ok, note))
    return r, summary, checks


def _wilcoxon(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``wilcoxon`` test over matched units: ``(result, summary, checks)``."""
    checks: list[dict[str, Any]] = []
    factor = spec["factor"]
    la, lb = level_label(spec["a"]), level_label(spec["b"])
    mask = trained_mask(frame)
    if mask.any() and not mask.all():
        raise ValueError(
            "wilcoxon: mixes trained and scripted rows; pair either seeds of a trained policy "
            "or episodes of a scripted one (narrow it with 'where')"
        )
    if mask.all():
        u = units(frame, metric, [factor])
        on = [c for c in ("policy", "train_seed") if c in u.columns]
        unit = "seeds"
    else:
        u = frame
        on = list(spec.get("pair_on") or ["episode"])
        unit = "episodes (scripted, episode-level)"
    joined = matched_pairs(u, metric, factor, la, lb, on)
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
        "unit": unit,
    }
    summary = (
        f"{la} − {lb} over {diff.size} matched {unit}: mean Δ = {r['mean_diff']:+.3g}, "
        f"W = {r['W']:.4g}, p = {fmt_p(r['p'])} ({result['positive']} positive, "
        f"{result['negative']} negative, {result['ties']} ties)"
    )
    if expect is not None:
        got = _direction(r["mean_diff"], r["p"], alpha)
        floor = stats.min_p_wilcoxon(diff.size)
        note = f"{diff.size} pairs: the smallest p the test can give is {fmt_p(floor)}"
        checks.append(
            check(
                _order_claim(metric, la, str(expect), lb) + " (paired)",
                str(expect),
                got,
                floor < alpha,
                note,
            )
        )
    return result, summary, checks


def _spearman(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``spearman`` test over units: ``(result, summary, checks)``."""
    checks: list[dict[str, Any]] = []
    x = spec["x"]
    u = units(frame, metric, [x] + ([spec["by"]] if "by" in spec else []))
    parts = {"all": u}
    if "by" in spec:
        parts.update({f"{spec['by']}={k}": v for k, v in u.groupby(u[spec["by"]].map(level_label))})
    result = {
        k: stats.spearman(v[x].to_numpy(np.float64), v[metric].to_numpy(np.float64))
        for k, v in parts.items()
    }
    kinds = ", ".join(f"{n} {k}s" for k, n in u["unit"].value_counts().items())
    summary = (
        "; ".join(
            f"{k}: ρ = {v['rho']:.3f}, p = {fmt_p(v['p'])} (n = {v['n']:.0f})"
            for k, v in result.items()
        )
        + f" (units: {kinds})"
    )
    if expect is not None:
        r = result["all"]
        got = "none" if not _sig(r["p"], alpha) else ("positive" if r["rho"] > 0 else "negative")
        distinct = int(u[x].nunique())
        floor = stats.min_p_spearman(min(int(r["n"]), distinct))
        note = f"{distinct} levels of {x}: a perfect trend gives p = {fmt_p(floor)} at best"
        claim = (
            f"{metric} rises monotonically with {x}"
            if expect == "positive"
            else f"{metric} vs {x}: {expect} monotone relation"
        )
        want = "same" if str(expect) == "none" else str(expect)
        checks.append(check(claim, want, "same" if got == "none" else got, floor < alpha, note))
    return result, summary, checks


def _iqm(
    frame: Any, metric: str, spec: Mapping[str, Any], alpha: float, expect: Any
) -> tuple[dict[str, Any], str, list[dict[str, Any]]]:
    """The ``iqm`` summary over runs (rliable), with P(level > reference) when one is given."""
    checks: list[dict[str, Any]] = []
    factor = spec["factor"]
    u = units(frame, metric, [factor])
    groups = _groups(u, metric, factor)
    est = stats.interval_estimates(groups, aggregate="iqm")
    result: dict[str, Any] = {}
    for level, values in groups.items():
        part = u[u[factor].map(level_label) == level]
        result[level] = {
            "iqm": est[level]["estimate"],
            "ci_low": est[level]["ci_low"],
            "ci_high": est[level]["ci_high"],
            "runs": int(values.size),
            "unit": "seed" if (part["unit"] == "seed").all() else "episode",
        }
        if result[level]["unit"] == "seed":
            result[level]["seed_means"] = {
                str(s): float(m) for s, m in zip(part["train_seed"], part[metric], strict=True)
            }
    ref = level_label(spec["reference"]) if spec.get("reference") is not None else None
    if ref is not None:
        if ref not in groups:
            raise ValueError(f"iqm: reference {ref!r} is not a level ({', '.join(groups)})")
        for level, values in groups.items():
            if level != ref:
                result[level]["p_improvement"] = stats.probability_of_improvement(
                    values, groups[ref]
                )

    def line(k: str, v: dict[str, Any]) -> str:
        text = f"{k}: IQM {v['iqm']:.3g} [{v['ci_low']:.3g}, {v['ci_high']:.3g}]"
        if "seed_means" in v:
            text += f" over {v['runs']} seeds ({', '.join(f'{m:.3g}' for m in v['seed_means'].values())})"
        else:
            text += f" over {v['runs']} episodes (scripted)"
        if "p_improvement" in v:
            pi = v["p_improvement"]
            text += f", P({k} > {ref}) = {pi['p_improve']:.2f} [{pi['ci_low']:.2f}, {pi['ci_high']:.2f}]"
        return text

    summary = "; ".join(line(k, v) for k, v in result.items())
    return result, summary, checks


TESTS: dict[str, Any] = {
    "anova1": _anova1,
    "anova2": _anova2,
    "welch": _welch,
    "mixedlm": _mixedlm,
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


def tally(checks: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """How many checks held, failed and were inconclusive."""
    status = [c.get("status", "passed" if c["passed"] else "failed") for c in checks]
    return {k: status.count(k) for k in ("passed", "failed", "inconclusive")}


def verdict(checks: Sequence[Mapping[str, Any]]) -> str:
    """``reproduced`` if every expectation held, ``partly reproduced`` if some held and some did
    not, ``not reproduced`` if none held and at least one was contradicted, ``inconclusive`` if
    the data decided none, or ``descriptive`` when the study states no expectation."""
    if not checks:
        return "descriptive"
    t = tally(checks)
    if t["passed"] == len(checks):
        return "reproduced"
    if t["passed"] == 0:
        return "inconclusive" if t["failed"] == 0 else "not reproduced"
    return "partly reproduced"


def count_text(checks: Sequence[Mapping[str, Any]]) -> str:
    """``"2 of 4 checks held, 1 inconclusive"``."""
    t = tally(checks)
    text = f"{t['passed']} of {len(checks)} checks held"
    return text + (f", {t['inconclusive']} inconclusive" if t["inconclusive"] else "")
