"""The experiment's design as data: trainings, controllers, studies, cells and their ids.

:mod:`stigmax.experiments.spec` builds these from the YAML file; the runner, the analysis and the
report read them. A cell's id is the hash of what it computes, so studies share cells and a resumed
experiment skips every cell already on disk.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: Factor names that stand for an env key (anything else must be an env key or have dict levels).
ALIASES = {"swarm_size": "num_agents", "pheromone": "pheromone_enabled"}


def level_label(value: Any) -> str:
    """How a factor level reads in tables, figures and ``expect`` keys (booleans read on/off)."""
    if isinstance(value, (bool, np.bool_)):
        return "on" if value else "off"
    if isinstance(value, (float, np.floating)) and float(value).is_integer():
        return str(int(value))  # a table column with gaps turns swarm sizes into floats
    return str(value)


@dataclasses.dataclass(frozen=True)
class TrainingReport:
    """What the report's table of trained policies shows (top-level ``training_report``).

    ``eval_metric``: the metrics.jsonl key whose last value is the final evaluation (greedy unless
    the run sets ``run.eval_deterministic: false``);
    ``stability_metric``: a key whose series gets the training-stability figures of
    :mod:`stigmax.experiments.stability` (None: no stability table), drops counted at
    ``drop_threshold``; ``threshold_metric``: a key whose series is searched for the first point at
    or above each training's ``threshold`` (the env steps to reach it; None: no such table);
    ``lower_is_better``: metrics where less is better (a leader error, a time), so the per-seed
    table knows which way "failed to learn" points.
    """

    eval_metric: str = "eval/return"
    stability_metric: str | None = None
    drop_threshold: float = 0.1
    threshold_metric: str | None = None
    lower_is_better: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class Training:
    """A policy the experiment trains, once per seed, with ``stigmax train``."""

    name: str
    config: str
    set: dict[str, Any]
    seeds: tuple[int, ...]
    factors: dict[str, Any]
    deterministic: bool = True
    """Evaluate with the policy's mode (greedy) action; False samples, like training does."""
    threshold: float | None = None
    """Level of ``training_report.threshold_metric`` whose first crossing the report times."""
    env: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Env overrides of this policy's evaluation cells, over the study's (e.g. how many message
    rounds it uses, which the env's byte count reads)."""
    fingerprint: str = dataclasses.field(default="", compare=False)
    """What the training computes (:func:`identity.training_fingerprint`: the parsed config with
    the overrides, and the code of its env and trainer), so a cell of a retrained policy is new
    and a comment edit in the file is not. Taken once, when the training is made: editing the file
    mid-run must not re-key the cells."""

    def __post_init__(self) -> None:
        if not self.fingerprint:
            from stigmax.experiments.identity import training_fingerprint

            object.__setattr__(self, "fingerprint", training_fingerprint(self.config, self.set))

    def overrides(self, seed: int) -> dict[str, Any]:
        """The ``stigmax train --set`` overrides of one seed's run."""
        return {**self.set, "run.seed": int(seed), "run.progress": False}

    def run_dir(self, root: Path, seed: int) -> Path:
        return train_dir(root, self.name, seed)


def train_dir(root: str | Path, name: str, seed: int) -> Path:
    """Where an experiment in ``root`` keeps the run of training ``name`` with ``seed``."""
    return Path(root) / "train" / name / f"seed{seed}"


@dataclasses.dataclass(frozen=True)
class Controller:
    """A composite policy: ``make_policy(policy, env, **{arg: built module})`` (top-level
    ``controllers``). Each module is a training of the experiment or a registered policy name."""

    name: str
    policy: str  # the registered factory
    modules: dict[str, str]  # factory keyword -> training name or registered policy name
    factors: dict[str, Any]
    description: str = ""
    env: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Env overrides of this controller's evaluation cells, over the study's."""

    def trainings(self, training: Mapping[str, Training]) -> list[Training]:
        """The experiment's trainings among the modules, in module order (each once)."""
        names = dict.fromkeys(m for m in self.modules.values() if m in training)
        return [training[n] for n in names]


@dataclasses.dataclass(frozen=True)
class Module:
    """One module of a controller's cell: what evaluation needs to build it, and no more.

    ``fingerprint`` is the training's (None: ``source`` is a registered policy), so a retrained
    module changes the cell's id; the run is ``train_dir(root, source, cell.train_seed)``."""

    source: str  # a training name or a registered policy name
    fingerprint: str | None = None
    deterministic: bool = True  # a trained module acts greedily (False: samples its actions)


@dataclasses.dataclass(frozen=True)
class Study:
    name: str
    title: str
    question: str
    finding: str
    factors: dict[str, dict[str, Any]]  # factor -> {level label: level value or override dict}
    fixed: dict[str, Any]
    metrics: tuple[str, ...]
    analyses: tuple[dict[str, Any], ...]
    figures: tuple[dict[str, Any], ...]
    episodes: int
    notes: str


@dataclasses.dataclass(frozen=True)
class Cell:
    """One evaluation: a policy under env overrides, ``episodes`` episodes from key ``seed``."""

    policy: str  # a training name, a registered policy, or a run directory
    train_seed: int | None
    training: str | None  # the training's fingerprint, for a trained policy
    env: str
    overrides: dict[str, Any]
    episodes: int
    seed: int
    deterministic: bool = True  # a trained policy acts greedily (False: samples its actions)
    factory: str | None = None  # a controller's registered factory (``policy`` is its name)
    modules: dict[str, Module] | None = None  # a controller's modules, by factory keyword
    code: str = ""  # the code version of the env and the policy (identity.cell_code)

    @property
    def cell_id(self) -> str:
        payload = json.dumps(self.as_dict(), sort_keys=True, default=str)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]

    def as_dict(self) -> dict[str, Any]:
        """The fields that identify the cell: what it computes. A trained policy is its training's
        fingerprint, not its name (two trainings of one config share their cells);
        ``deterministic`` only when False, ``factory`` and ``modules`` only for a controller."""
        out = dataclasses.asdict(self)
        if out["deterministic"]:
            del out["deterministic"]
        for key in ("factory", "modules"):
            if out[key] is None:
                del out[key]
        if not out["code"]:  # a cell made by hand, without a code version
            del out["code"]
        if self.training is not None and self.modules is None:
            del out["policy"]
        return out

    def trained_runs(self) -> list[tuple[str, int]]:
        """The (training name, seed) runs this cell evaluates: its own, or its modules'."""
        if self.train_seed is None:
            return []
        if self.modules is None:
            return [(self.policy, self.train_seed)]
        names = dict.fromkeys(m.source for m in self.modules.values() if m.fingerprint is not None)
        return [(n, self.train_seed) for n in names]


def cell_code(env: str, policy: str | None, modules: tuple[str, ...] = ()) -> str:
    """The code version of a cell: the env's, and a scripted policy's (or a controller factory's
    and its scripted modules'); a trained policy's code is in its training's fingerprint. A policy
    that is a run directory rather than a registered name counts as trained code."""
    from stigmax.core.policy import list_policies
    from stigmax.experiments import identity

    names = [n for n in (policy, *modules) if n is not None]
    known = set(list_policies())
    parts = {n: identity.policy_code(n) if n in known else identity.trained_code() for n in names}
    return identity.digest({"env": identity.env_code(env), "policy": parts})


@dataclasses.dataclass(frozen=True)
class StudyCell:
    """A cell as one study sees it: the cell plus the factor labels of its row in that study."""

    study: str
    cell: Cell
    labels: dict[str, Any]  # factor -> level (value for scalar factors, label for named levels)


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    description: str
    source: str
    env: str
    env_config: dict[str, Any]
    seed: int
    episodes: int
    alpha: float
    training: dict[str, Training]
    studies: tuple[Study, ...]
    raw: dict[str, Any]
    quick: bool = False
    training_report: TrainingReport = dataclasses.field(default_factory=lambda: TrainingReport())
    controllers: dict[str, Controller] = dataclasses.field(default_factory=dict)
    default_metric: str = "return"
    """The env's :attr:`~stigmax.core.env.MultiAgentEnv.default_metric`: what a study without
    ``metrics``, a figure without ``metric`` and the training report lead with."""

    # -------------------------------------------------------------------------------- expansion
    def study_cells(self) -> list[StudyCell]:
        """Every (study, cell) pair, studies in file order, levels in the order given."""
        out = []
        for study in self.studies:
            names = list(study.factors)
            for combo in itertools.product(*(study.factors[n].items() for n in names)):
                overrides = {**self.env_config, **study.fixed}
                labels: dict[str, Any] = {}
                policy = None
                for name, (label, value) in zip(names, combo, strict=True):
                    if name == "policy":
                        policy = value
                        labels[name] = label
                    elif isinstance(value, Mapping):
                        overrides.update(value)
                        labels[name] = label
                    else:
                        overrides[ALIASES.get(name, name)] = value
                        labels[name] = value
                policy = "rules" if policy is None else policy
                owner = self.controllers.get(policy) or self.training.get(policy)
                if owner is not None and owner.env:
                    overrides = {**overrides, **owner.env}
                if policy in self.controllers:
                    out.extend(
                        StudyCell(study.name, cell, labels)
                        for cell in self._controller_cells(policy, overrides, study.episodes)
                    )
                    continue
                training = self.training.get(policy)
                seeds: Sequence[int | None] = training.seeds if training else (None,)
                fp = training.fingerprint if training else None
                det = training.deterministic if training else True
                code = cell_code(self.env, None if training else policy)
                for seed in seeds:
                    cell = Cell(
                        policy,
                        seed,
                        fp,
                        self.env,
                        overrides,
                        study.episodes,
                        self.seed,
                        det,
                        code=code,
                    )
                    out.append(StudyCell(study.name, cell, labels))
        return out

    def _controller_cells(self, name: str, overrides: dict[str, Any], episodes: int) -> list[Cell]:
        """A controller's cells: one per seed its trainings share (one cell when it has none).

        The cell's ``training`` is a hash of the factory and every module with its training's
        fingerprint: the controller's counterpart of a training's fingerprint."""
        ctl = self.controllers[name]
        modules = {}
        for arg, source in ctl.modules.items():
            t = self.training.get(source)
            modules[arg] = Module(source, t.fingerprint, t.deterministic) if t else Module(source)
        definition = {
            "policy": ctl.policy,
            "modules": {k: dataclasses.asdict(v) for k, v in modules.items()},
        }
        text = json.dumps(definition, sort_keys=True)
        fp = hashlib.sha256(text.encode()).hexdigest()[:16]
        trainings = ctl.trainings(self.training)
        seeds: Sequence[int | None] = trainings[0].seeds if trainings else (None,)
        code = cell_code(
            self.env,
            ctl.policy,
            tuple(m.source for m in modules.values() if m.fingerprint is None),
        )
        return [
            Cell(
                name,
                seed,
                fp,
                self.env,
                overrides,
                episodes,
                self.seed,
                True,
                ctl.policy,
                modules,
                code,
            )
            for seed in seeds
        ]

    def cells(self) -> list[Cell]:
        """The distinct cells, first appearance first."""
        seen: dict[str, Cell] = {}
        for sc in self.study_cells():
            seen.setdefault(sc.cell.cell_id, sc.cell)
        return list(seen.values())

    def trainings_needed(self) -> list[tuple[Training, int]]:
        """The (training, seed) runs some cell evaluates."""
        used = {run for c in self.cells() for run in c.trained_runs()}
        return [(t, s) for t in self.training.values() for s in t.seeds if (t.name, s) in used]

    def study(self, name: str) -> Study:
        for s in self.studies:
            if s.name == name:
                return s
        raise KeyError(name)


# ------------------------------------------------------------------------------------- parsing
