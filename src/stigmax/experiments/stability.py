"""Training-stability figures of a reward curve: the flocking document's section 6.3.2.

The document (``shared/seeds/003_...``, section 6.3.2 and appendix I.2) measures how stable a
training run is from its reward series:

* **reward standard deviation** over the whole run (``np.std``);
* **performance drops**: points whose reward falls 10 % or more below the *previous* point (its
  ``detect_performance_drops``; the prose says "from previous maxima", the code compares with the
  previous point, and we follow the code);
* **recovery time**: from a drop to the first later point at or above the pre-drop value (its
  ``compute_recovery_times``), in environment steps; drops never recovered are counted apart
  rather than silently left out;
* **drop magnitude**: the mean relative decline of the drops;
* **convergence quality**: the mean reward at the end of training (last 10 % of points).

One change: the document's test ``r[i] < (1 − θ)·r[i−1]`` breaks for negative rewards (after
−100 every value below −90 is a "drop", so a rise to −95 counts and so does a 5 % fall), so the
fall is measured against ``|r[i−1]|``: a drop is ``r[i] < r[i−1] − θ·|r[i−1]|``. For positive
rewards this is the document's test exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def _series(values: Sequence[float]) -> np.ndarray:
    arr = np.asarray(values, np.float64)
    if arr.ndim != 1:
        raise ValueError(f"stability: a reward series must be 1-D, got shape {arr.shape}")
    return arr


def performance_drops(values: Sequence[float], threshold: float = 0.1) -> np.ndarray:
    """Indices ``i ≥ 1`` where ``r[i] < r[i−1] − threshold·|r[i−1]|`` (NaN points never drop)."""
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"stability: 'threshold' must lie in (0, 1), got {threshold!r}")
    r = _series(values)
    if r.size < 2:
        return np.zeros((0,), np.int64)
    prev, cur = r[:-1], r[1:]
    with np.errstate(invalid="ignore"):
        drop = cur < prev - threshold * np.abs(prev)
    return np.flatnonzero(drop) + 1


def recovery_times(
    values: Sequence[float], drops: Sequence[int], steps: Sequence[float] | None = None
) -> list[float | None]:
    """For each drop, the distance (in ``steps``, default point indices) to the first later point at
    or above the pre-drop value; None for a drop the run never recovers from."""
    r = _series(values)
    x = np.arange(r.size, dtype=np.float64) if steps is None else _series(steps)
    if x.shape != r.shape:
        raise ValueError(f"stability: steps {x.shape} and values {r.shape} differ in length")
    out: list[float | None] = []
    for i in drops:
        i = int(i)
        if not 1 <= i < r.size:
            raise ValueError(f"stability: drop index {i} outside 1..{r.size - 1}")
        later = np.flatnonzero(r[i + 1 :] >= r[i - 1])
        out.append(float(x[i + 1 + later[0]] - x[i]) if later.size else None)
    return out


def stability_summary(
    values: Sequence[float],
    steps: Sequence[float] | None = None,
    threshold: float = 0.1,
    final_share: float = 0.1,
) -> dict[str, Any]:
    """Every figure of section 6.3.2 for one reward series (NaN points, e.g. chunks in which no
    episode ended, are dropped first, with their steps)."""
    r = _series(values)
    x = np.arange(r.size, dtype=np.float64) if steps is None else _series(steps)
    if x.shape != r.shape:
        raise ValueError(f"stability: steps {x.shape} and values {r.shape} differ in length")
    keep = np.isfinite(r)
    r, x = r[keep], x[keep]
    if r.size == 0:
        nan = float("nan")
        return {
            "points": 0,
            "reward_std": nan,
            "drops": 0,
            "unrecovered": 0,
            "mean_recovery_steps": nan,
            "mean_drop_magnitude": nan,
            "final_mean": nan,
        }
    drops = performance_drops(r, threshold)
    rec = recovery_times(r, drops, x)
    done = [t for t in rec if t is not None]
    prev = r[drops - 1]
    magnitude = (prev - r[drops]) / np.maximum(np.abs(prev), 1e-12)
    tail = max(1, int(np.ceil(final_share * r.size)))
    return {
        "points": int(r.size),
        "reward_std": float(np.std(r)),
        "drops": int(drops.size),
        "unrecovered": int(sum(t is None for t in rec)),
        "mean_recovery_steps": float(np.mean(done)) if done else float("nan"),
        "mean_drop_magnitude": float(np.mean(magnitude)) if drops.size else float("nan"),
        "final_mean": float(np.mean(r[-tail:])),
    }
