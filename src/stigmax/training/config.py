"""The train config: its sections, the runner settings (:class:`RunConfig`), defaults and overrides.

The schema of a train YAML file is documented in ``docs/training.md``; :func:`stigmax.training.build`
validates a merged config and turns it into objects.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from stigmax.core import params as P

CONFIG_FILE = "config.yaml"
CHECKPOINT_DIR = "checkpoints"
SECTIONS = ("env", "algorithm", "env_config", "algo", "curriculum", "run")
VALUE_SECTIONS = ("env", "algorithm")  # top-level keys that take a plain value, not a mapping


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Runner settings: what happens between jitted chunks of updates."""

    seed: int = P.param(0, lo=0, hi=2**31 - 1, doc="Training seed.")
    log_every: int = P.param(10, lo=1, hi=1_000_000, doc="Updates per jitted chunk and log line.")
    eval_every: int = P.param(
        50, lo=0, hi=1_000_000, doc="Updates between greedy evaluations; 0 = only at the end."
    )
    eval_episodes: int = P.param(16, lo=1, hi=100_000, doc="Episodes per evaluation.")
    eval_deterministic: bool = P.param(True, doc="Evaluate the greedy (mode) policy.")
    checkpoint_every: int = P.param(
        50, lo=1, hi=1_000_000, doc="Updates between checkpoints (rounded up to log_every)."
    )
    keep_checkpoints: int = P.param(3, lo=1, hi=1000, doc="Checkpoints kept on disk.")
    progress: bool = P.param(True, doc="Progress bar on a terminal.")


def default_config() -> dict[str, Any]:
    """The config every file is merged onto."""
    return {
        "env": "foraging-v0",
        "algorithm": "mappo",
        "env_config": {},
        "algo": {},
        "curriculum": None,
        "run": {},
    }


def apply_overrides(config: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Applies ``{"section.key": value}`` overrides (``env``, ``algorithm`` take a plain value)."""
    out = copy.deepcopy(config)
    for dotted, value in overrides.items():
        section, _, key = dotted.partition(".")
        if section not in SECTIONS:
            raise ValueError(P.unknown_key_message("train config", section, SECTIONS))
        if section in VALUE_SECTIONS:
            if key:
                raise ValueError(
                    f"train config: '{section}' takes a value, not keys; got '{dotted}'"
                )
            out[section] = value
            continue
        if not key:
            raise ValueError(
                f"train config: override '{dotted}' needs a key, e.g. '{section}.<key>=value'"
            )
        if section == "curriculum":
            spec = dict(out.get("curriculum") or {"stages": [{"name": "main"}]})
            if key != "window":
                raise ValueError(
                    "train config: only 'curriculum.window' can be set from the command line; "
                    "edit the stages in the YAML file"
                )
            spec["window"] = value
            out["curriculum"] = spec
            continue
        out[section] = {**(out.get(section) or {}), key: value}
    return out


def load_config(
    path: str | Path | None, overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Reads a train config file (or the defaults when ``path`` is None) and applies overrides.

    Returns the raw, merged config; :func:`build` validates it.
    """
    config = default_config()
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"train config: no such file: {path}")
        raw = yaml.safe_load(path.read_text()) or {}
        if not isinstance(raw, Mapping):
            raise ValueError(f"train config {path}: expected a mapping at the top, got {raw!r}")
        for key in raw:
            if key not in SECTIONS:
                raise ValueError(P.unknown_key_message(f"train config {path}", key, SECTIONS))
        for section in ("env_config", "algo", "run"):
            if raw.get(section) is not None and not isinstance(raw[section], Mapping):
                raise ValueError(
                    f"train config {path}: '{section}' must be a mapping, got {raw[section]!r}"
                )
        config.update({k: v for k, v in raw.items() if v is not None or k == "curriculum"})
    return apply_overrides(config, overrides or {})
