"""stigmax: vectorized JAX swarm simulation and multi-agent RL for stigmergic robot swarms."""

from stigmax.core.registry import list_envs, make, register

__all__ = ["list_envs", "make", "register"]
__version__ = "0.1.0"
