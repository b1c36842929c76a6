"""Comparing swarms: the same episode keys for every controller, confidence intervals, Welch's t-test.

Used by the demo (``stigmax demo``) and the learning benchmark, so both report one way. Each entry is a
policy plus the env params it runs under (e.g. the rules with the pheromone switched off); every entry
plays the same episodes (same reset keys), so differences come from the controllers, not the draws.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from stigmax.cli import summarize
from stigmax.core.env import MultiAgentEnv
from stigmax.experiments.stats import welch_t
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
                w = welch_t(metrics[metric], results[reference][metric])
                row += f" {w['mean_diff']:+.2f} | {w['p']:.1e} |"
        lines.append(row)
    return "\n".join(lines)
