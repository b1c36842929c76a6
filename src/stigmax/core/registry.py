"""Versioned scenario ids: ``register``, ``make``, ``list_envs``.

A dict, not an if/elif chain: registering is one call in the scenario's module, and ``make`` forwards
keyword overrides to the scenario, which rejects unknown keys and out-of-range values.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from stigmax.core.env import MultiAgentEnv

_ID = re.compile(r"^[a-z][a-z0-9_-]*-v\d+$")


@dataclass(frozen=True)
class EnvSpec:
    """What the registry knows about one scenario id."""

    env_id: str
    entry_point: Callable[..., MultiAgentEnv]
    description: str


_REGISTRY: dict[str, EnvSpec] = {}

# Modules that register scenarios when imported; ``make`` imports them lazily so ``import stigmax``
# stays light and free of side effects beyond filling this table.
_SCENARIO_MODULES = (
    "stigmax.scenarios.foraging",
    "stigmax.scenarios.flocking",
    "stigmax.scenarios.search_track",
    "stigmax.scenarios.boxes",
    "stigmax.scenarios.urban",
)


def register(env_id: str, entry_point: Callable[..., MultiAgentEnv], description: str = "") -> None:
    """Adds a scenario under a versioned id such as ``"foraging-v0"``.

    Raises:
        ValueError: if the id is malformed or already taken by another entry point.
    """
    if not _ID.match(env_id):
        raise ValueError(f"env id {env_id!r} must look like 'name-v0' (lower case, versioned)")
    old = _REGISTRY.get(env_id)
    if old is not None and old.entry_point is not entry_point:
        raise ValueError(f"env id {env_id!r} is already registered to {old.entry_point!r}")
    _REGISTRY[env_id] = EnvSpec(env_id, entry_point, description)


def _load_all() -> None:
    for module in _SCENARIO_MODULES:
        importlib.import_module(module)


def list_envs() -> list[str]:
    """All registered scenario ids, sorted."""
    _load_all()
    return sorted(_REGISTRY)


def spec(env_id: str) -> EnvSpec:
    """The registry entry of ``env_id``; raises ``ValueError`` listing the known ids."""
    _load_all()
    if env_id not in _REGISTRY:
        raise ValueError(f"unknown env id {env_id!r}; registered: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[env_id]


def make(env_id: str, **overrides: Any) -> MultiAgentEnv:
    """Builds a registered scenario with config and param overrides.

    Example:
        >>> env = make("foraging-v0", num_agents=30, pheromone_enabled=False)

    Raises:
        ValueError: for an unknown id, an unknown override key or an out-of-range value.
    """
    return spec(env_id).entry_point(**overrides)
