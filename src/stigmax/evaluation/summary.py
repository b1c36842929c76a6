"""Per-metric summaries of episode metrics: mean, standard deviation and a t-based 95% CI."""

from __future__ import annotations

import numpy as np


def summarize(values: np.ndarray) -> dict[str, float]:
    """Mean, standard deviation and a t-based 95% confidence interval of one metric."""
    from scipy import stats

    values = np.asarray(values, np.float64)
    n = values.size
    mean = float(values.mean()) if n else float("nan")
    std = float(values.std(ddof=1)) if n > 1 else 0.0
    half = float(stats.t.ppf(0.975, n - 1) * std / np.sqrt(n)) if n > 1 else float("nan")
    return {"mean": mean, "std": std, "ci95_low": mean - half, "ci95_high": mean + half, "n": n}
