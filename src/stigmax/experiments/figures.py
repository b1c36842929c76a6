"""Experiment figures (matplotlib, PNG): bars with CIs, metric vs an ordered factor, paired differences,
robustness panels (bars of several metrics side by side), cumulative events over time and training
curves.

Every function takes the tidy table (or run directories) and a path, writes the PNG atomically and
returns the path. Error bars are t-based 95% confidence intervals of the per-episode mean. A metric
may be NaN in some episodes (the time of an event that did not happen): means and intervals are
over the episodes that have a value.
"""

from __future__ import annotations

import io
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stigmax.experiments.analysis import matched_pairs, units
from stigmax.experiments.spec import level_label
from stigmax.fileio import atomic_write_bytes


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
    _plt().close(fig)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def _mean_ci(values: np.ndarray) -> tuple[float, float]:
    """Mean and CI half-width of the finite values (NaN: the episode has no value)."""
    from stigmax.evaluation.summary import summarize

    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return float("nan"), 0.0
    s = summarize(values)
    half = (s["ci95_high"] - s["ci95_low"]) / 2 if s["n"] > 1 else 0.0
    return s["mean"], half


def _pretty(name: str) -> str:
    return name.replace("_", " ")


def _label(ax: Any, x: str, metric: str, hue: str | None, grid: str) -> None:
    ax.set_xlabel(_pretty(x))
    ax.set_ylabel(_pretty(metric))
    ax.grid(axis=grid, alpha=0.3)
    if hue:
        ax.legend(fontsize=8)


def _finish(fig: Any, path: Path, title: str) -> Path:
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _levels(frame: Any, factor: str) -> list[str]:
    return list(dict.fromkeys(frame[factor].map(level_label)))


def _ticks(ax: Any, labels: Sequence[str]) -> None:
    """Category labels at 0, 1, …; many long ones overlap at a slant of 20°, so they stand at
    45°, anchored at their ends."""
    crowded = len(labels) * max(map(len, labels)) > 60
    rotation = 45 if crowded else 20 if max(map(len, labels)) > 8 else 0
    ha = "right" if crowded else "center"
    ax.set_xticks(np.arange(len(labels)), labels, rotation=rotation, ha=ha)


def bars(
    frame: Any, metrics: Sequence[str], x: str, path: Path, hue: str | None = None, title: str = ""
) -> Path:
    """Mean ± 95% CI of each metric per level of ``x`` (grouped by ``hue``), one panel per metric;
    the interval is over units (a trained policy's seed means, a scripted policy's episodes)."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.6), squeeze=False)
    xs = _levels(frame, x)
    hues = _levels(frame, hue) if hue else [None]
    width = 0.8 / len(hues)
    for ax, metric in zip(axes[0], metrics, strict=True):
        per_unit = units(frame, metric, [x] + ([hue] if hue else []))
        for j, h in enumerate(hues):
            part = per_unit if h is None else per_unit[per_unit[hue].map(level_label) == h]
            stats = [
                _mean_ci(part[part[x].map(level_label) == lv][metric].to_numpy(np.float64))
                if (part[x].map(level_label) == lv).any()
                else (np.nan, 0.0)
                for lv in xs
            ]
            pos = np.arange(len(xs)) + (j - (len(hues) - 1) / 2) * width
            ax.bar(
                pos,
                [s[0] for s in stats],
                width * 0.95,
                yerr=[s[1] for s in stats],
                capsize=3,
                label=None if h is None else f"{_pretty(hue)} {h}",
            )
        _ticks(ax, xs)
        _label(ax, x, metric, hue, grid="y")
    return _finish(fig, path, title)


def lines(
    frame: Any, metrics: Sequence[str], x: str, path: Path, hue: str | None = None, title: str = ""
) -> Path:
    """Mean ± 95% CI of each metric against a factor ``x``, one line per ``hue`` level; the
    interval is over units (a trained policy's seed means, a scripted policy's episodes).

    A numeric ``x`` is placed by value; named levels (e.g. channel conditions) evenly, in the
    experiment file's order."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.4 * len(metrics), 3.6), squeeze=False)
    hues = _levels(frame, hue) if hue else [None]
    numeric = np.issubdtype(np.asarray(frame[x]).dtype, np.number)
    order = None if numeric else _levels(frame, x)
    for ax, metric in zip(axes[0], metrics, strict=True):
        per_unit = units(frame, metric, [x] + ([hue] if hue else []))
        for h in hues:
            part = per_unit if h is None else per_unit[per_unit[hue].map(level_label) == h]
            if order is None:
                xs = sorted(part[x].unique())
                where = xs
            else:
                xs = [v for v in order if (part[x].map(level_label) == v).any()]
                where = [order.index(v) for v in xs]
            labels = part[x] if order is None else part[x].map(level_label)
            stats = [_mean_ci(part[labels == v][metric].to_numpy(np.float64)) for v in xs]
            mean = np.array([s[0] for s in stats])
            half = np.array([s[1] for s in stats])
            ax.plot(where, mean, marker="o", label=None if h is None else f"{_pretty(hue)} {h}")
            ax.fill_between(where, mean - half, mean + half, alpha=0.2)
        if order is not None:
            _ticks(ax, order)
        _label(ax, x, metric, hue, grid="both")
    return _finish(fig, path, title)


def profiles(
    frame: Any, metric: str, factor: str, path: Path, title: str = "", points: int = 101
) -> Path:
    """Performance profiles (rliable): for each level of ``factor``, the fraction of runs (a
    trained policy's seeds, a scripted policy's episodes) scoring above τ, with a 95 % band, over
    the range of the metric. A failed seed shows as a step near the bottom, which a mean hides."""
    from stigmax.experiments import stats

    plt = _plt()
    per_unit = units(frame, metric, [factor])
    groups = {
        lv: per_unit[per_unit[factor].map(level_label) == lv][metric].to_numpy(np.float64)
        for lv in _levels(per_unit, factor)
    }
    groups = {k: v[np.isfinite(v)] for k, v in groups.items() if np.isfinite(v).any()}
    if not groups:
        raise ValueError(f"profiles: no finite values of {metric!r}")
    values = np.concatenate(list(groups.values()))
    taus = np.linspace(values.min(), values.max(), points)
    prof = stats.performance_profiles(groups, taus, reps=500)
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for lv, p in prof.items():
        kind = (
            "seeds"
            if (per_unit[per_unit[factor].map(level_label) == lv]["unit"] == "seed").all()
            else "episodes"
        )
        line = ax.plot(taus, p["profile"], label=f"{lv} ({len(groups[lv])} {kind})")[0]
        ax.fill_between(taus, p["low"], p["high"], alpha=0.2, color=line.get_color())
    ax.set_xlabel(f"{_pretty(metric)} τ")
    ax.set_ylabel("fraction of runs > τ")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _finish(fig, path, title)


def paired(
    frame: Any,
    metric: str,
    factor: str,
    a: Any,
    b: Any,
    path: Path,
    pair_on: Sequence[str] = ("train_seed", "episode"),
    title: str = "",
) -> Path:
    """Per-trial differences ``a − b`` over matched episodes, sorted, as bars (positive in green)."""
    plt = _plt()
    joined = matched_pairs(frame, metric, factor, a, b, pair_on)
    diff = np.sort((joined["a"] - joined["b"]).to_numpy(np.float64))[::-1]
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    colors = np.where(diff > 0, "tab:green", np.where(diff < 0, "tab:red", "tab:gray"))
    ax.bar(np.arange(diff.size), diff, color=colors)
    ax.axhline(0, color="black", lw=0.8)
    ax.axhline(
        float(diff.mean()) if diff.size else 0.0,
        color="tab:blue",
        ls="--",
        lw=1,
        label=f"mean Δ {diff.mean():+.2f}" if diff.size else "no pairs",
    )
    ax.set_xlabel("matched trial (sorted)")
    ax.set_ylabel(f"Δ {_pretty(metric)} ({level_label(a)} − {level_label(b)})")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def event_columns(frame: Any, prefix: str) -> list[str]:
    """The table's ``PREFIX_01, PREFIX_02, ...`` columns (the time of each event), in event order.

    Raises:
        ValueError: when no column matches, naming the prefix and the metric-like columns there are.
    """
    pattern = re.compile(rf"{re.escape(prefix)}_(\d+)")
    found = {c: int(m.group(1)) for c in map(str, frame.columns) if (m := pattern.fullmatch(c))}
    if not found:
        raise ValueError(
            f"cumulative figure: no metric {prefix}_01, {prefix}_02, ... in the results "
            f"(columns: {', '.join(map(str, frame.columns))})"
        )
    return sorted(found, key=found.__getitem__)


def events_done(times: Any, t: Any) -> np.ndarray:
    """How many events each episode had completed by time ``t``: per row of ``times``
    ``(episodes, events)``, the count of finite entries ``<= t`` (NaN: the event never happened).

    Returns ``(episodes,)`` for a scalar ``t``, ``(episodes, len(t))`` for a 1-D ``t``.
    """
    times = np.atleast_2d(np.asarray(times, np.float64))
    t = np.asarray(t, np.float64)
    if times.shape[0] == 0:
        return np.zeros((0, *t.shape))
    rows = [np.sort(row[np.isfinite(row)]) for row in times]
    return np.stack([np.searchsorted(row, t, side="right") for row in rows]).astype(np.float64)


def cumulative(
    frame: Any,
    prefix: str,
    path: Path,
    hue: str | None = None,
    xlabel: str = "time",
    ylabel: str = "events completed",
    title: str = "",
) -> Path:
    """Mean count of events completed by time t (a step curve, 95% CI band) per ``hue`` level.

    The events are the metrics ``PREFIX_01, PREFIX_02, ...``: per episode the time of the k-th event,
    NaN when it did not happen. Time runs from 0 to the largest finite time in the table.
    """
    from scipy import stats

    columns = event_columns(frame, prefix)
    if hue is not None and hue not in frame.columns:
        raise ValueError(
            f"cumulative figure: hue {hue!r} is not a column "
            f"(columns: {', '.join(map(str, frame.columns))})"
        )
    every = frame[columns].to_numpy(np.float64)
    finite = every[np.isfinite(every)]
    end = float(finite.max()) if finite.size else 1.0
    grid = np.unique(np.concatenate([[0.0], finite[finite >= 0], [end]]))
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    for h in _levels(frame, hue) if hue else [None]:
        part = frame if h is None else frame[frame[hue].map(level_label) == h]
        counts = events_done(part[columns].to_numpy(np.float64), grid)
        n = counts.shape[0]
        mean = counts.mean(0)
        half = (
            stats.t.ppf(0.975, n - 1) * counts.std(0, ddof=1) / np.sqrt(n)
            if n > 1
            else np.zeros_like(mean)
        )
        label = None if h is None else f"{_pretty(hue)} {h} (n = {n})"
        (line,) = ax.step(grid, mean, where="post", label=label)
        ax.fill_between(
            grid, mean - half, mean + half, step="post", alpha=0.2, color=line.get_color()
        )
    ax.set_xlim(0.0, end)
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if hue:
        ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def training_curves(
    runs: Mapping[str, Sequence[Path]],
    path: Path,
    metric: str = "eval/return",
    title: str = "",
) -> Path:
    """``metric`` from each run's ``metrics.jsonl`` against env steps: mean over seeds, min–max band."""
    from stigmax.training.runlog import MetricsLog

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    for name, dirs in runs.items():
        curves = []
        for d in dirs:
            records = [r for r in MetricsLog.read(Path(d) / "metrics.jsonl") if metric in r]
            if records:
                curves.append(
                    (
                        np.array([r["env_steps"] for r in records], np.float64),
                        np.array([r[metric] for r in records], np.float64),
                    )
                )
        if not curves:
            continue
        grid = np.unique(np.concatenate([c[0] for c in curves]))
        ys = np.stack([np.interp(grid, cx, cy) for cx, cy in curves])
        ax.plot(grid, ys.mean(0), label=f"{name} ({len(curves)} seeds)")
        ax.fill_between(grid, ys.min(0), ys.max(0), alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(_pretty(metric.split("/")[-1]) + (" (greedy eval)" if "eval/" in metric else ""))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)
