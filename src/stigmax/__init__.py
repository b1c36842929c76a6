"""stigmax: vectorized JAX swarm simulation and multi-agent RL for stigmergic robot swarms."""

from typing import Any

from stigmax.core.registry import list_envs, make, register

__all__ = ["list_envs", "load_policy", "make", "register"]


def load_policy(run: Any, *args: Any, **kwargs: Any) -> Any:
    """A trained policy from a run directory; see :func:`stigmax.train.load_policy`."""
    from stigmax.train import load_policy as _load

    return _load(run, *args, **kwargs)


__version__ = "0.1.0"
