"""What a cell or a training computes, as a hash: the normalised configuration and the code.

A stored result is reused only when the same thing would be computed again: the same parsed config
(so a comment or a reordering in a YAML file reuses results, a changed value does not) and the same
source of the code that computes it (so a changed env, policy or trainer recomputes). The code of a
component is the bytes of every ``.py`` file of its package: a scenario's folder for an env and its
scripted policies, ``core`` and ``evaluation`` for every cell, and ``nets``, ``policies``, ``algos``
and ``training`` for anything trained.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import json
from pathlib import Path
from typing import Any

import stigmax

ROOT = Path(stigmax.__file__).resolve().parent
"""The ``stigmax`` package directory."""

EVERY_CELL = ("core", "evaluation", "wrappers")
"""Packages every evaluation runs (the env base class, the rollout, the wrappers)."""
TRAINED = ("nets", "policies", "algos", "training")
"""Packages that make and run a trained policy."""


def digest(payload: Any) -> str:
    """A short stable hash of a JSON-able payload (keys sorted)."""
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@functools.cache
def source_digest(path: str) -> str:
    """Hash of the ``.py`` files under ``path`` (a package folder) or of one file, by relative name
    and bytes. Cached per process: the source does not change while an experiment runs."""
    base = Path(path)
    files = sorted(base.rglob("*.py")) if base.is_dir() else [base]
    h = hashlib.sha256()
    for f in files:
        h.update(str(f.relative_to(base.parent)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def owner_path(obj: Any) -> str:
    """The code that defines ``obj``: its package folder when it lives in a package below
    ``stigmax`` (a scenario's folder), else its own file."""
    file = Path(inspect.getsourcefile(obj) or inspect.getfile(obj)).resolve()
    folder = file.parent
    if (folder / "__init__.py").is_file() and folder != ROOT:
        return str(folder)
    return str(file)


def packages_digest(names: tuple[str, ...]) -> str:
    """Hash of the given ``stigmax`` subpackages' source."""
    return digest({n: source_digest(str(ROOT / n)) for n in names})


@functools.cache
def env_code(env_id: str) -> str:
    """The code version of env ``env_id``: its defining package, plus what every cell runs."""
    from stigmax.core.registry import spec

    entry = spec(env_id).entry_point
    return digest({"env": source_digest(owner_path(entry)), "base": packages_digest(EVERY_CELL)})


@functools.cache
def policy_code(name: str) -> str:
    """The code version of a registered (scripted) policy: its factory's package."""
    from stigmax.core.policy import policy_factory

    return source_digest(owner_path(policy_factory(name)))


@functools.cache
def trained_code() -> str:
    """The code version of everything that trains and runs a trained policy."""
    return packages_digest(TRAINED)


def training_fingerprint(config: str, overrides: dict[str, Any]) -> str:
    """A training's identity: its merged, normalised config (the file parsed, the overrides
    applied, the display-only ``run.progress`` dropped) and the code of its env and trainer."""
    import yaml

    from stigmax.training import load_config

    merged = load_config(config, overrides)
    merged = yaml.safe_load(yaml.safe_dump(merged))  # tuples and lists alike
    run = {k: v for k, v in (merged.get("run") or {}).items() if k != "progress"}
    merged = {**merged, "run": run}
    return digest(
        {"config": merged, "env": env_code(str(merged["env"])), "trainer": trained_code()}
    )
