"""stigmax: vectorized JAX swarm simulation and multi-agent RL for stigmergic robot swarms.

The top-level names are imported lazily: ``import stigmax.robot.runtime`` on a robot's Raspberry
Pi must not pull in JAX (hundreds of MB, seconds of start-up), and only the simulator needs it.
"""

from typing import TYPE_CHECKING, Any

__all__ = ["list_envs", "load_policy", "make", "register"]
__version__ = "0.1.0"

if TYPE_CHECKING:
    from stigmax.core.registry import list_envs, make, register


def load_policy(run: Any, *args: Any, **kwargs: Any) -> Any:
    """A trained policy from a run directory; see :func:`stigmax.training.load_policy`."""
    from stigmax.training import load_policy as _load

    return _load(run, *args, **kwargs)


def __getattr__(name: str) -> Any:
    """``make``, ``list_envs`` and ``register`` from :mod:`stigmax.core.registry`, on first use."""
    if name in ("list_envs", "make", "register"):
        from stigmax.core import registry

        return getattr(registry, name)
    raise AttributeError(f"module 'stigmax' has no attribute {name!r}")
