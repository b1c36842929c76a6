"""``report.md`` beside the figures: per study the question, the design, the tests and why, the numbers,
and whether the source document's finding was reproduced.

The report is rebuilt from ``results.csv`` and the training runs every time an experiment finishes (or
is resumed), so it never describes cells that are not on disk.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stigmax.experiments import figures as F
from stigmax.experiments.analysis import WHY, count_text, run_analysis, select, tally, verdict
from stigmax.experiments.spec import Experiment, Study, Training, level_label

REPORT_FILE = "report.md"
ANALYSIS_FILE = "analysis.json"
FIGURES_DIR = "figures"


def _fmt(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.3g}" if abs(x) < 1000 else f"{x:,.0f}"


def _means_table(frame: Any, study: Study) -> list[str]:
    """Mean [95 % CI] of every study metric per combination of the varied factors, over units: a
    trained policy's seed means, a scripted policy's episodes (``n`` says which)."""
    from stigmax.evaluation.summary import summarize
    from stigmax.experiments.analysis import units

    factors = [f for f in study.factors if frame[f].nunique() > 1 or f == "policy"]
    metrics = list(study.metrics)
    head = "| " + " | ".join([*map(F._pretty, factors), "n", *map(F._pretty, metrics)]) + " |"
    lines = [head, "|" + "---|" * len(factors) + "---:|" * (1 + len(metrics))]
    keys = [frame[f].map(level_label) for f in factors]
    for combo, part in frame.groupby(keys, sort=False) if factors else [((), frame)]:
        combo = combo if isinstance(combo, tuple) else (combo,)
        cells, n = [], ""
        for m in metrics:
            u = units(part, m, factors)
            values = u[m].to_numpy(np.float64)
            s = summarize(values[np.isfinite(values)])  # NaN: no value in that episode
            cells.append(f"{_fmt(s['mean'])} [{_fmt(s['ci95_low'])}, {_fmt(s['ci95_high'])}]")
            seeds, episodes = int((u["unit"] == "seed").sum()), int((u["unit"] == "episode").sum())
            n = " + ".join([f"{seeds} seeds"] * bool(seeds) + [f"{episodes} ep."] * bool(episodes))
        lines.append("| " + " | ".join([*map(str, combo), n, *cells]) + " |")
    return lines


RANDOM_POLICY = "random"
"""The scripted level a trained seed must beat not to be flagged as having failed to learn."""


def seed_rows(exp: Experiment, study: Study, frame: Any) -> list[dict[str, Any]]:
    """One row per trained policy and training seed of a study: its episodes, its mean of each
    study metric over the study's cells, and whether it failed to learn.

    A seed *failed to learn* when, on the study's first metric, it does no better than the random
    policy over the same cells (where the study evaluates one), or when it lies more than three
    scaled MADs on the bad side of its training's median seed (an outlying seed, e.g. a swarm that
    collapsed to standing still while the others learned).
    """
    if "train_seed" not in frame.columns or "policy" not in frame.columns:
        return []
    metric = study.metrics[0]
    sign = -1.0 if metric in exp.training_report.lower_is_better else 1.0
    trained = frame[frame["train_seed"].notna()]
    random_rows = frame[(frame["policy"] == RANDOM_POLICY) & frame["train_seed"].isna()]
    rows: list[dict[str, Any]] = []
    for policy, part in trained.groupby("policy", sort=False):
        per_seed = part.groupby("train_seed", sort=True)
        goods = per_seed[metric].mean() * sign
        centre = float(goods.median())
        mad = 1.4826 * float(np.median(np.abs(goods - centre)))
        for seed, g in per_seed:
            row: dict[str, Any] = {"policy": policy, "seed": int(seed), "episodes": len(g)}
            row |= {m: float(np.nanmean(g[m].to_numpy(np.float64))) for m in study.metrics}
            reasons = []
            if len(random_rows):
                cells = random_rows[random_rows["cell"].isin(g["cell"])] if "cell" in g else []
                if len(cells):
                    rand = float(np.nanmean(cells[metric].to_numpy(np.float64)))
                    row["random"] = rand
                    if sign * row[metric] <= sign * rand:
                        reasons.append(f"no better than random ({_fmt(rand)})")
            if len(goods) >= 3 and sign * row[metric] < centre - 3 * max(mad, 1e-12):
                reasons.append(f"an outlier below the median seed ({_fmt(sign * centre)})")
            row["failed"] = "; ".join(reasons)
            rows.append(row)
    return rows


def _seed_lines(exp: Experiment, study: Study, rows: list[dict[str, Any]]) -> list[str]:
    if not rows:
        return []
    metrics = list(study.metrics)
    lines = [
        "Per training seed (the unit of every test on a trained policy; "
        f"means over the study's episodes; first metric `{metrics[0]}`"
        + (", lower is better" if metrics[0] in exp.training_report.lower_is_better else "")
        + "):",
        "",
        "| policy | seed | episodes | "
        + " | ".join(map(F._pretty, metrics))
        + " | failed to learn |",
        "|---|---:|---:|" + "---:|" * len(metrics) + "---|",
    ]
    for r in rows:
        cells = " | ".join(_fmt(r[m]) for m in metrics)
        flag = f"**yes**: {r['failed']}" if r["failed"] else "no"
        lines.append(f"| {r['policy']} | {r['seed']} | {r['episodes']} | {cells} | {flag} |")
    return [*lines, ""]


def _design(exp: Experiment, study: Study, frame: Any) -> str:
    parts = [f"{F._pretty(f)} ∈ {{{', '.join(levels)}}}" for f, levels in study.factors.items()]
    cells = frame["cell"].nunique()
    trained = []
    for p in study.factors.get("policy", {}).values():
        if p in exp.training:
            trained.append(exp.training[p])
        elif p in exp.controllers:  # a controller's cells follow its trainings' seeds
            trained += exp.controllers[p].trainings(exp.training)
    seeds = sorted({s for t in trained for s in t.seeds})
    fixed = {**exp.env_config, **study.fixed}
    text = (
        f"{' × '.join(parts) or 'one condition'}; {cells} cells of {study.episodes} episodes "
        f"(same evaluation key {exp.seed} in every cell, so episodes are matched across cells)"
    )
    if seeds:
        text += f"; trained policies once per training seed ({', '.join(map(str, seeds))})"
    if fixed:
        text += "; env overrides " + ", ".join(f"`{k}={v}`" for k, v in fixed.items())
    return text + f"; {len(frame)} episode rows."


def _figure(
    exp: Experiment, study: Study, fig: dict[str, Any], frame: Any, root: Path, i: int
) -> Path:
    out = root / FIGURES_DIR / f"{study.name}_{i}_{fig['kind']}.png"
    title = fig.get("title", "")
    frame = select(frame, fig.get("where"))
    metrics = list(fig.get("metrics") or [fig.get("metric", exp.default_metric)])
    if fig["kind"] == "bars":
        return F.bars(frame, metrics, fig["x"], out, fig.get("hue"), title)
    if fig["kind"] == "lines":
        return F.lines(frame, metrics, fig["x"], out, fig.get("hue"), title)
    if fig["kind"] == "paired":
        return F.paired(frame, metrics[0], fig["factor"], fig["a"], fig["b"], out, title=title)
    if fig["kind"] == "profiles":
        return F.profiles(frame, metrics[0], fig["factor"], out, title=title)
    if fig["kind"] == "cumulative":
        labels = {k: fig[k] for k in ("xlabel", "ylabel") if k in fig}
        return F.cumulative(frame, fig["prefix"], out, fig.get("hue"), title=title, **labels)
    runs = {
        t: [exp.training[t].run_dir(root, s) for s in exp.training[t].seeds]
        for t in fig.get("trainings") or list(exp.training)
    }
    return F.training_curves(runs, out, fig.get("metric", exp.training_report.eval_metric), title)


def _training_lines(exp: Experiment, root: Path) -> list[str]:
    from stigmax.training.runlog import MetricsLog

    if not exp.training:
        return []
    eval_key = exp.training_report.eval_metric
    lines = [
        "| training | config | overrides | seeds | env steps | agent steps | minutes (mean) | "
        f"final `{eval_key}` |",
        "|---|---|---|---|---:|---:|---:|---:|",
    ]
    for t in exp.training.values():
        steps, agent_steps, minutes, final = [], [], [], []
        for s in t.seeds:
            path = t.run_dir(root, s) / "metrics.jsonl"
            if not path.is_file():
                continue
            records = MetricsLog.read(path)
            train = [r for r in records if "seconds" in r]
            if not train:
                continue
            steps.append(train[-1]["env_steps"])
            agent_steps.append(
                sum(
                    r["agent_steps_per_s"] * r["seconds"] for r in train if "agent_steps_per_s" in r
                )
            )
            minutes.append(sum(r["seconds"] for r in train) / 60)
            evals = [r[eval_key] for r in records if eval_key in r]
            if evals:
                final.append(evals[-1])
        sets = ", ".join(f"`{k}={v}`" for k, v in t.set.items()) or "—"
        cols = [
            t.name,
            f"`{t.config}`",
            sets,
            f"{len(steps)}/{len(t.seeds)}",
            _fmt(float(np.mean(steps))) if steps else "—",
            _fmt(float(np.mean(agent_steps))) if agent_steps else "—",
            f"{np.mean(minutes):.1f}" if minutes else "—",
            ", ".join(_fmt(x) for x in final) if final else "—",
        ]
        lines.append("| " + " | ".join(cols) + " |")
    return lines


def logged_series(
    training: Training, seed: int, root: Path, key: str
) -> tuple[list[float], list[int]] | None:
    """``(values, env_steps)`` of ``key`` in one training seed's ``metrics.jsonl``, in log order
    (records without it skipped); None when the run has no metrics file yet."""
    from stigmax.training.runlog import MetricsLog

    path = training.run_dir(root, seed) / "metrics.jsonl"
    if not path.is_file():
        return None
    points = [r for r in MetricsLog.read(path) if key in r and "env_steps" in r]
    return [float(r[key]) for r in points], [int(r["env_steps"]) for r in points]


def stability_rows(exp: Experiment, root: Path) -> list[dict[str, Any]]:
    """One row per training seed: the section-6.3.2 stability figures of its training curve."""
    from stigmax.experiments.stability import stability_summary

    key = exp.training_report.stability_metric
    rows: list[dict[str, Any]] = []
    if key is None:
        return rows
    for t in exp.training.values():
        for s in t.seeds:
            series = logged_series(t, s, root, key)
            if not series or not series[0]:
                continue
            summary = stability_summary(*series, exp.training_report.drop_threshold)
            rows.append({"training": t.name, "seed": s, **summary})
    return rows


def _stability_lines(exp: Experiment, rows: list[dict[str, Any]]) -> list[str]:
    if not rows:
        return []
    pct = round(100 * exp.training_report.drop_threshold)
    lines = [
        f"Training stability (section 6.3.2) of `{exp.training_report.stability_metric}` per logged "
        f"chunk: a drop is a fall of {pct} % or more below the previous point; recovery is the env "
        "steps until the pre-drop value is reached again (unrecovered drops counted apart).",
        "",
        "| training | seed | points | reward std | drops | unrecovered | mean recovery (env steps) "
        "| mean drop | final mean (last 10 %) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        drop = r["mean_drop_magnitude"]
        lines.append(
            f"| {r['training']} | {r['seed']} | {r['points']} | {_fmt(r['reward_std'])} | "
            f"{r['drops']} | {r['unrecovered']} | {_fmt(r['mean_recovery_steps'])} | "
            f"{'n/a' if not np.isfinite(drop) else f'{100 * drop:.0f} %'} | "
            f"{_fmt(r['final_mean'])} |"
        )
    return lines


def first_crossing(values: Sequence[float], steps: Sequence[int], level: float) -> int | None:
    """The env steps of the first point with ``value >= level`` (None when none reaches it)."""
    for value, step in zip(values, steps, strict=True):
        if np.isfinite(value) and value >= level:
            return int(step)
    return None


def threshold_rows(exp: Experiment, root: Path) -> list[dict[str, Any]]:
    """One row per training with a ``threshold``: the env steps each seed took to reach it.

    The document's "steps to reach a reward threshold" (seeds/002, table 4), measured on
    ``training_report.threshold_metric``'s logged series.
    """
    key = exp.training_report.threshold_metric
    rows: list[dict[str, Any]] = []
    if key is None:
        return rows
    for t in exp.training.values():
        if t.threshold is None:
            continue
        steps: dict[int, int | None] = {}
        for s in t.seeds:
            series = logged_series(t, s, root, key)
            if series is not None:
                steps[s] = first_crossing(*series, t.threshold)
        if steps:
            reached = [v for v in steps.values() if v is not None]
            rows.append(
                {
                    "training": t.name,
                    **t.factors,
                    "threshold": t.threshold,
                    "steps": steps,
                    "reached": len(reached),
                    "seeds": len(steps),
                    "mean_steps": float(np.mean(reached)) if reached else None,
                }
            )
    return rows


def _threshold_lines(exp: Experiment, rows: list[dict[str, Any]]) -> list[str]:
    if not rows:
        return []
    lines = [
        f"Env steps until `{exp.training_report.threshold_metric}` first reached each training's "
        "threshold (a seed that never did is shown as 'not reached'; the mean is over the seeds "
        "that did).",
        "",
        "| training | threshold | steps per seed | reached | mean steps |",
        "|---|---:|---|---:|---:|",
    ]
    for r in rows:
        per_seed = ", ".join(
            f"{s}: {'not reached' if v is None else _fmt(v)}" for s, v in r["steps"].items()
        )
        mean = "—" if r["mean_steps"] is None else _fmt(r["mean_steps"])
        lines.append(
            f"| {r['training']} | {_fmt(r['threshold'])} | {per_seed} | "
            f"{r['reached']}/{r['seeds']} | {mean} |"
        )
    return lines


def _short_count(checks: Sequence[dict[str, Any]]) -> str:
    """``2/4`` or ``2/4, 1 inconclusive``: the summary table's count of a study's checks."""
    t = tally(checks)
    extra = f", {t['inconclusive']} inconclusive" if t["inconclusive"] else ""
    return f"{t['passed']}/{len(checks)}{extra}"


def write_report(exp: Experiment, root: Path, table: Any) -> Path:
    """Runs every study's analyses and figures; writes ``analysis.json`` and ``report.md``."""
    from stigmax.fileio import atomic_write_text

    root = Path(root)
    all_results: dict[str, Any] = {}
    sections: list[str] = []
    summary_rows = []
    for study in exp.studies:
        frame = table[table["study"] == study.name] if len(table) else table
        sec = [f"## {study.title}", ""]
        if study.question:
            sec += [f"**Question.** {study.question}", ""]
        if study.finding:
            sec += [f"**The document's finding.** {study.finding}", ""]
        if frame is None or len(frame) == 0:
            sec += ["_No finished cells yet._", ""]
            sections += sec
            summary_rows.append(f"| {study.title} | not run | — |")
            continue
        sec += [f"**Design.** {_design(exp, study, frame)}", ""]
        sec += [*_means_table(frame, study), ""]
        seeds = seed_rows(exp, study, frame)
        sec += _seed_lines(exp, study, seeds)
        results, checks, sensitivity = [], [], []
        for spec in study.analyses:
            try:
                r = run_analysis(frame, spec, exp.alpha)
            except ValueError as err:
                r = {"spec": dict(spec), "error": str(err), "checks": [], "summary": ""}
            results.append(r)
            (sensitivity if spec.get("sensitivity") else checks).extend(r["checks"])
            head = f"- **{spec['test']}** on `{spec['metric']}`"
            if spec.get("sensitivity"):
                head = f"- *sensitivity ({spec['sensitivity']})*: " + head[2:]
            if spec.get("where"):
                head += " where " + ", ".join(
                    f"{k} = {level_label(v)}" for k, v in spec["where"].items()
                )
            sec.append(f"{head}: {r['summary'] or r.get('error', '')}")
            sec.append(f"  - why: {spec.get('why', WHY[spec['test']])}")
            for c in r["checks"]:
                mark = {"passed": "✔", "failed": "✘", "inconclusive": "?"}[c.get("status", "")]
                why = f" (inconclusive: {c['why']})" if c.get("status") == "inconclusive" else ""
                sec.append(f"  - {mark} {c['claim']}{why}")
        sec.append("")
        for i, fig in enumerate(study.figures):
            try:
                path = _figure(exp, study, fig, frame, root, i)
                sec += [f"![{study.name} {fig['kind']}]({path.relative_to(root).as_posix()})", ""]
            except (ValueError, KeyError) as err:
                sec += [f"_Figure {i} ({fig['kind']}) failed: {err}_", ""]
        v = verdict(checks)
        sec += [f"**Verdict: {v}**" + (f" ({count_text(checks)})." if checks else "."), ""]
        if sensitivity:
            reason = next(a["sensitivity"] for a in study.analyses if a.get("sensitivity"))
            sec += [
                f"Sensitivity analysis ({reason}): {verdict(sensitivity)} "
                f"({count_text(sensitivity)}); the verdict above does not count it.",
                "",
            ]
        if study.notes:
            sec += [study.notes, ""]
        sections += sec
        all_results[study.name] = {
            "seeds": seeds,
            "verdict": v,
            "sensitivity_verdict": verdict(sensitivity) if sensitivity else None,
            "analyses": results,
        }
        extra = "—"
        if sensitivity:
            extra = f"{verdict(sensitivity)} ({_short_count(sensitivity)})"
        summary_rows.append(f"| {study.title} | {v} ({_short_count(checks)}) | {extra} |")

    head = [f"# Experiment `{exp.name}`" + (" (quick)" if exp.quick else ""), ""]
    if exp.description:
        head += [exp.description, ""]
    if exp.source:
        head += [f"Source document: `{exp.source}`.", ""]
    head += [
        f"Scenario `{exp.env}`"
        + (
            " with " + ", ".join(f"`{k}={v}`" for k, v in exp.env_config.items())
            if exp.env_config
            else ""
        )
        + f"; {exp.episodes} episodes per cell by default; tests at α = {exp.alpha}. "
        "Generated by `stigmax experiment`; every number below comes from `results.csv` "
        "(one row per episode).",
        "",
        "| study | verdict (checks held) | sensitivity analysis |",
        "|---|---|---|",
        *summary_rows,
        "",
    ]
    training = _training_lines(exp, root)
    if training:
        head += ["### Trained policies", "", *training, ""]
    thresholds = threshold_rows(exp, root)
    if thresholds:
        head += [*_threshold_lines(exp, thresholds), ""]
        all_results["steps_to_threshold"] = thresholds
    stability = stability_rows(exp, root)
    if stability:
        head += [*_stability_lines(exp, stability), ""]
        all_results["training_stability"] = stability
    atomic_write_text(root / ANALYSIS_FILE, json.dumps(all_results, indent=2, default=float))
    path = root / REPORT_FILE
    atomic_write_text(path, "\n".join(head + sections) + "\n")
    return path
