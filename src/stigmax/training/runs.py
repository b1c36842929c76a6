"""Run directories into objects: a run's setup and train state, its trained policy, and
:func:`make_policy`, which turns a registered name or a run directory into a policy."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import yaml

from stigmax.algos.base import TrainState
from stigmax.core.env import MultiAgentEnv
from stigmax.core.policy import Policy, list_policies
from stigmax.core.policy import make_policy as make_registered_policy
from stigmax.training.config import CHECKPOINT_DIR, CONFIG_FILE
from stigmax.training.setup import Setup, build


def load_run(run: str | Path, step: int | None = None) -> tuple[Setup, TrainState]:
    """The setup and the train state of a run's checkpoint (latest by default)."""
    from stigmax.training.checkpoint import Checkpointer

    run_dir = Path(run)
    if not (run_dir / CONFIG_FILE).is_file():
        raise ValueError(f"{run_dir}: no {CONFIG_FILE}; not a stigmax run directory")
    setup = build(yaml.safe_load((run_dir / CONFIG_FILE).read_text()))
    with Checkpointer(run_dir / CHECKPOINT_DIR) as ckpt:
        phase = int(ckpt.restore_metadata(step).get("phase", 0))
        template = jax.eval_shape(setup.phases[phase].trainer.init, jax.random.PRNGKey(0))
        ts, _ = ckpt.restore(template, step)
    return setup, ts


def load_policy(
    run: str | Path,
    env: MultiAgentEnv | None = None,
    step: int | None = None,
    deterministic: bool = True,
) -> Any:
    """A trained policy from a run directory, acting like the scripted baselines.

    Args:
        run: the run directory written by :func:`train` / ``stigmax train``.
        env: the env to act in (default: the run's env). Its observation width must match, or
            the training width must be one of its ``observation_prefixes()`` (read as a prefix).
        step: checkpoint update to load (default: the latest).
        deterministic: greedy actions (default) or samples from the policy.

    Returns:
        A :class:`stigmax.policies.learned.LearnedPolicy`.
    """
    from stigmax.policies.learned import LearnedPolicy, observation_width_for

    setup, ts = load_run(run, step)
    env = setup.env if env is None else env
    want = int(setup.env.observation_space().shape[-1])
    width = observation_width_for(env, want, f"policy from {run}", setup.trainer.actor)
    return LearnedPolicy(env, setup.trainer.actor, ts.actor_params, deterministic, width)


def is_run_dir(path: str | Path) -> bool:
    """Whether ``path`` looks like a run directory (it holds a ``config.yaml``)."""
    return (Path(path) / CONFIG_FILE).is_file()


def make_policy(name: str | Path, env: MultiAgentEnv, **kwargs: Any) -> Policy:
    """A registered policy (``random``, ``rules``, ``boxes_fsm`` …) or the trained policy of a run.

    ``name`` is a registered name or a ``stigmax train`` run directory (its latest checkpoint is
    loaded; ``kwargs`` then go to :func:`load_policy`, e.g. ``deterministic=False``). For a
    registered composite, keyword values that are run directories (``search=runs/x``) are loaded
    into policies first, so the composite receives :class:`~stigmax.core.policy.Policy` modules.

    Raises:
        ValueError: for a name that is neither registered nor a run directory, listing both kinds.
    """
    name = str(name)
    registered = set(list_policies())
    if name not in registered and is_run_dir(name):
        return load_policy(name, env, **kwargs)
    if name not in registered:
        raise ValueError(
            f"unknown policy {name!r}; available: {', '.join(sorted(registered))}, or the "
            f"directory of a trained run"
        )
    modules = {
        k: load_policy(v, env) if isinstance(v, (str, Path)) and is_run_dir(v) else v
        for k, v in kwargs.items()
    }
    return make_registered_policy(name, env, **modules)
