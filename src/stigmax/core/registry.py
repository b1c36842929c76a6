"""Versioned scenario ids: ``register``, ``make``, ``list_envs``, and the discovery that fills them.

Registering is one call in the scenario's module; ``make`` forwards keyword overrides to the
scenario, which rejects unknown keys and out-of-range values. Scenarios are found, not listed: every
sub-package of :mod:`stigmax.scenarios`, then every module named in the ``stigmax.scenarios``
entry-point group of an installed distribution (see ``docs/extending.md``).
"""

from __future__ import annotations

import importlib
import importlib.util
import pkgutil
import re
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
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

ENTRY_POINT_GROUP = "stigmax.scenarios"
"""Entry-point group of scenarios in other packages: ``name = "my_package.my_scenario"`` names a
module that calls :func:`register` when imported."""

BUILTIN_PACKAGE = "stigmax.scenarios"
_loaded = False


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


def import_plugins(package: str, group: str, kind: str, packages_only: bool) -> None:
    """Imports the modules of the built-in ``package`` (its sub-packages only when
    ``packages_only``), then every module named in the entry-point ``group`` of the installed
    distributions. Found by name (``importlib``), not imported statically, so the caller stays
    below what it discovers.

    Raises:
        ImportError: an entry point failed to import; the message names it, its ``kind`` and group
            (nothing is hidden: a broken plugin must not silently vanish from ``stigmax list``).
    """
    spec_ = importlib.util.find_spec(package)
    assert spec_ is not None and spec_.submodule_search_locations is not None
    for info in sorted(pkgutil.iter_modules(spec_.submodule_search_locations)):
        if info.ispkg or not packages_only:
            importlib.import_module(f"{package}.{info.name}")
    for ep in sorted(entry_points(group=group), key=lambda e: e.name):
        try:
            ep.load()
        except Exception as e:
            raise ImportError(
                f"{kind} entry point {ep.name!r} = {ep.value!r} (group {group!r}) failed to "
                f"import: {type(e).__name__}: {e}"
            ) from e


def load_scenarios() -> None:
    """Imports every scenario once: the built-in packages, then the installed entry points.

    Raises:
        ImportError: a scenario module failed to import (named in the message).
    """
    global _loaded
    if _loaded:
        return
    _loaded = True  # first, so a scenario that calls list_envs() while importing does not recurse
    try:
        import_plugins(BUILTIN_PACKAGE, ENTRY_POINT_GROUP, "scenario", packages_only=True)
    except BaseException:
        _loaded = False  # the next call tries again and raises the same error
        raise


def list_envs() -> list[str]:
    """All registered scenario ids, sorted."""
    load_scenarios()
    return sorted(_REGISTRY)


def spec(env_id: str) -> EnvSpec:
    """The registry entry of ``env_id``; raises ``ValueError`` listing the known ids."""
    if not isinstance(env_id, str):
        raise TypeError(f"env id must be a string such as 'foraging-v0', got {env_id!r}")
    load_scenarios()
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
