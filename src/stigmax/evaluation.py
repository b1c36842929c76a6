"""Comparing swarms: the same episode keys for every controller, confidence intervals, Welch's t-test.

Used by the demo (``stigmax demo``) and the learning benchmark, so both report one way. Each entry is a
policy plus the env params it runs under (e.g. the rules with the pheromone switched off); every entry
plays the same episodes (same reset keys), so differences come from the controllers, not the draws.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
from scipy import stats

from stigmax.cli import summarize
from stigmax.core.env import MultiAgentEnv
from stigmax.policies.base import Policy
from stigmax.rollout import make_evaluate


def evaluate_entries(
    env: MultiAgentEnv,
    entries: Mapping[str, tuple[Policy, Any]],
    key: jax.Array,
    episodes: int,
) -> dict[str, dict[str, np.ndarray]]:
    """Runs every ``label -> (policy, env params)`` entry on the same ``episodes`` episode keys."""
    out = {}
    for label, (policy, params) in entries.items():
        params = env.default_params if params is None else params
        metrics = make_evaluate(env, policy, episodes, int(params.max_steps))(key, params)
        out[label] = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
    return out


def welch(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Welch's two-sided t-test of ``mean(a) != mean(b)``, with the difference of means.

    A swarm that scores the same in every episode (e.g. all items delivered) has zero variance;
    the test is then the one-sample t-test of the other group against that constant, which is
    still valid, so SciPy's precision warning for constant samples is silenced.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message="Precision loss occurred", category=RuntimeWarning
        )
        t = stats.ttest_ind(np.asarray(a, np.float64), np.asarray(b, np.float64), equal_var=False)
    return {
        "t": float(t.statistic),
        "p": float(t.pvalue),
        "mean_diff": float(np.mean(a) - np.mean(b)),
    }


def comparison_table(
    results: Mapping[str, Mapping[str, np.ndarray]],
    metric: str = "food_delivered",
    reference: str | None = None,
) -> str:
    """Markdown table of ``metric`` per entry: mean, 95% CI, n, and Welch's p against ``reference``."""
    lines = [
        f"| swarm | {metric.replace('_', ' ')} per episode (mean, 95% CI) | n | "
        + (f"difference vs {reference} | Welch p |" if reference else ""),
        "|---|---:|---:|" + ("---:|---:|" if reference else ""),
    ]
    for label, metrics in results.items():
        s = summarize(metrics[metric])
        row = (
            f"| {label} | {s['mean']:.2f} [{s['ci95_low']:.2f}, {s['ci95_high']:.2f}] | {s['n']} |"
        )
        if reference:
            if label == reference:
                row += " — | — |"
            else:
                w = welch(metrics[metric], results[reference][metric])
                row += f" {w['mean_diff']:+.2f} | {w['p']:.1e} |"
        lines.append(row)
    return "\n".join(lines)
