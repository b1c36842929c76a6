"""Comparing swarms on the same episode keys, for scripts that hold policies in memory.

Used by the learning benchmark, which trains several seeds in one vmapped program and so has the
policies as arrays rather than run directories (experiments, :mod:`stigmax.experiments`, evaluate
run directories and scripted policies by name). Each entry is a policy plus the env params it runs
under (e.g. the rules with the pheromone switched off); every entry plays the same episodes (same
reset keys), so differences come from the controllers, not the draws.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from stigmax.core.env import MultiAgentEnv
from stigmax.core.policy import Policy
from stigmax.evaluation.rollout import make_evaluate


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
