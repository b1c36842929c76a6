"""Experiment files: parse and validate the YAML, expand every study into cells.

An experiment is a YAML mapping (``configs/experiments/*.yaml``)::

    name: stigmergic_foraging
    env: foraging-v0
    env_config: {items_per_source: 60}   # base overrides for every cell (static config or params)
    seed: 0                              # evaluation key: every cell plays the same episodes
    episodes: 20                         # per cell (per training seed for a trained policy)
    alpha: 0.05
    training:                            # policies the experiment trains (stigmax train runs)
      mappo:
        config: configs/train/foraging.yaml
        set: {algo.total_env_steps: 1024000}
        seeds: [0, 1, 2]
        factors: {train_pheromone: on, curriculum: off}   # columns the results table carries
        deterministic: true              # greedy at evaluation (false: sample, as in training)
        threshold: 40                    # report the env steps to reach it (training_report)
        env: {}                          # env overrides of its cells, over the study's (urban: comm_rounds)
    controllers:                         # composite policies: a registered factory and its modules
      ppo_ppo:
        policy: boxes_fsm                # registered: make_policy(policy, env, **built modules)
        modules: {search: ppo_search, transport: random}   # a training here or a registered policy
        factors: {search: ppo, transport: random}          # columns, like a training's factors
    training_report: {eval_metric: eval/food_delivered, threshold_metric: episode/food_delivered}
    quick: {...}                         # what --quick changes (see QUICK_KEYS)
    studies:
      - name: policies
        title: ...
        question: ...
        finding: ...                     # the source document's claim
        factors:                         # crossed: one cell per combination (x training seeds)
          policy: [mappo, rules, random]
          swarm_size: [5, 10]            # scalars: an alias or any env config/param name
          condition:                     # or named levels, each a dict of env overrides
            nominal: {}
            sensor noise: {sensor_noise: 0.1}
        fixed: {max_steps: 500}          # env overrides for this study only
        metrics: [food_delivered, pickups]
        analyses: [{test: anova1, metric: food_delivered, factor: policy, expect: significant}]
        figures: [{kind: bars, metrics: [food_delivered], x: policy}]
        # kind cumulative: mean count of events done by time t, from per-episode metrics
        # PREFIX_01, PREFIX_02, ... (the k-th event's time, NaN when it did not happen):
        #   {kind: cumulative, prefix: time_item, hue: policy, xlabel: "time (s)", ylabel: items}

A *cell* is one policy (one training seed of a trained one) under one set of env overrides, played for
``episodes`` episodes from the experiment's evaluation key.

A *controller* is a policy assembled from modules: its ``policy`` factory is called with one keyword
argument per module, each module built first (a training's run as a learned policy, a registered name
with ``make_policy``). Its name is a ``policy`` level like a training's. A controller that uses
trainings has one cell per training seed (its trainings must list the same seeds; seed k uses seed k
of every module); one without trainings has a single cell. Its cells carry the factory and the modules
(with their trainings' fingerprints), so retraining a module gives new cells. Cells are identified by the hash of what
they compute, so studies that share a cell (the 30-agent cells of the swarm-size study and the paired
30-agent study) compute it once, and a resumed experiment skips every cell already on disk.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from stigmax.core import params as P

#: Factor names that stand for an env key (anything else must be an env key or have dict levels).
ALIASES = {"swarm_size": "num_agents", "pheromone": "pheromone_enabled"}
TOP_KEYS = ("name", "description", "source", "env", "env_config", "seed", "episodes", "alpha")
TOP_KEYS += ("training", "controllers", "training_report", "quick", "studies")
TRAINING_REPORT_KEYS = ("eval_metric", "stability_metric", "drop_threshold", "threshold_metric")
TRAINING_KEYS = (
    "config",
    "set",
    "seeds",
    "factors",
    "description",
    "deterministic",
    "threshold",
    "env",
)
CONTROLLER_KEYS = ("policy", "modules", "factors", "description", "env")
STUDY_KEYS = ("name", "title", "question", "finding", "factors", "fixed", "metrics", "analyses")
STUDY_KEYS += ("figures", "episodes", "notes")
QUICK_KEYS = ("episodes", "training_seeds", "training_set", "levels", "studies")
TESTS = ("anova1", "anova2", "welch", "wilcoxon", "spearman", "iqm")
FIGURE_KINDS = ("bars", "lines", "paired", "training", "cumulative")
FIGURE_KEYS = ("kind", "metric", "metrics", "x", "hue", "factor", "a", "b", "where", "title")
FIGURE_KEYS += ("trainings", "prefix", "xlabel", "ylabel")
ANALYSIS_KEYS = ("test", "metric", "factor", "factors", "x", "by", "where", "reference", "a", "b")
ANALYSIS_KEYS += ("pair_on", "expect", "why", "sensitivity")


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
    or above each training's ``threshold`` (the env steps to reach it; None: no such table).
    """

    eval_metric: str = "eval/return"
    stability_metric: str | None = None
    drop_threshold: float = 0.1
    threshold_metric: str | None = None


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
    """Hash of the train config file and the overrides, so a cell of a retrained policy is new.
    Taken once, when the training is made: editing the file mid-run must not re-key the cells."""

    def __post_init__(self) -> None:
        if not self.fingerprint:
            text = Path(self.config).read_text() + json.dumps(self.set, sort_keys=True, default=str)
            object.__setattr__(self, "fingerprint", hashlib.sha256(text.encode()).hexdigest()[:16])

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

    @property
    def cell_id(self) -> str:
        payload = json.dumps(self.as_dict(), sort_keys=True, default=str)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]

    def as_dict(self) -> dict[str, Any]:
        """The fields that identify the cell. ``deterministic`` only when False, ``factory`` and
        ``modules`` only for a controller, so cells written before those fields existed keep their
        ids (and are not recomputed)."""
        out = dataclasses.asdict(self)
        if out["deterministic"]:
            del out["deterministic"]
        for key in ("factory", "modules"):
            if out[key] is None:
                del out[key]
        return out

    def trained_runs(self) -> list[tuple[str, int]]:
        """The (training name, seed) runs this cell evaluates: its own, or its modules'."""
        if self.train_seed is None:
            return []
        if self.modules is None:
            return [(self.policy, self.train_seed)]
        names = dict.fromkeys(m.source for m in self.modules.values() if m.fingerprint is not None)
        return [(n, self.train_seed) for n in names]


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
                for seed in seeds:
                    cell = Cell(
                        policy, seed, fp, self.env, overrides, study.episodes, self.seed, det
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
        return [
            Cell(
                name, seed, fp, self.env, overrides, episodes, self.seed, True, ctl.policy, modules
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
def _require(mapping: Any, where: str, kind: type | tuple[type, ...] = dict) -> Any:
    if not isinstance(mapping, kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise ValueError(f"{where} must be a {names}, got {type(mapping).__name__}: {mapping!r}")
    return mapping


def _check_keys(mapping: Mapping[str, Any], allowed: Sequence[str], where: str) -> None:
    for key in mapping:
        if key not in allowed:
            raise ValueError(P.unknown_key_message(where, str(key), allowed))


def _bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{where} must be true or false, got {value!r}")
    return value


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _seeds(value: Any, where: str) -> tuple[int, ...]:
    seeds = value if isinstance(value, list) else [value]
    if not seeds or not all(
        isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds
    ):
        raise ValueError(f"{where} must be a non-empty list of integers >= 0, got {value!r}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{where} repeats a seed: {value!r}")
    return tuple(seeds)


def _positive_int(value: Any, where: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{where} must be an integer >= 1, got {value!r}")
    return value


def apply_quick(raw: dict[str, Any]) -> dict[str, Any]:
    """The raw experiment with its ``quick`` section applied (what ``--quick`` runs).

    ``quick`` keys: ``episodes`` (per cell), ``training_seeds`` (the seeds every training keeps),
    ``training_set`` (train overrides added to every training, e.g. a smaller step budget),
    ``levels`` (factor -> the levels kept, for every study that has the factor) and ``studies``
    (the names of the studies kept).
    """
    out = copy.deepcopy(raw)
    quick = _require(out.pop("quick", None) or {}, "quick")
    _check_keys(quick, QUICK_KEYS, "quick")
    if "episodes" in quick:
        out["episodes"] = quick["episodes"]
        for study in out.get("studies") or []:
            study.pop("episodes", None)
    for t in (out.get("training") or {}).values():
        if "training_seeds" in quick:
            t["seeds"] = quick["training_seeds"]
        if "training_set" in quick:
            t["set"] = {
                **(t.get("set") or {}),
                **_require(quick["training_set"], "quick.training_set"),
            }
    levels = _require(quick.get("levels") or {}, "quick.levels")
    if "studies" in quick:
        keep = list(quick["studies"])
        known = [s.get("name") for s in out.get("studies") or []]
        for name in keep:
            if name not in known:
                raise ValueError(P.unknown_key_message("quick.studies", str(name), known))
        out["studies"] = [s for s in out.get("studies") or [] if s.get("name") in keep]
    for study in out.get("studies") or []:
        for factor, kept in levels.items():
            have = (study.get("factors") or {}).get(factor)
            if have is None:
                continue
            if isinstance(have, Mapping):
                study["factors"][factor] = {k: v for k, v in have.items() if k in kept}
            else:
                study["factors"][factor] = [v for v in have if v in kept]
            if not study["factors"][factor]:
                raise ValueError(
                    f"quick.levels.{factor} = {kept!r} keeps no level of study "
                    f"{study.get('name')!r} (its levels: {have!r})"
                )
    return out


def apply_overrides(raw: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``--set`` for experiments: ``episodes=2``, ``seed=3``, ``env_config.KEY=V``, ``train.SECTION.KEY=V``.

    ``train.*`` goes to every training's ``set`` (``train.algo.total_env_steps=2560`` shrinks every
    training run), ``env_config.*`` to the base env overrides of every cell.
    """
    out = copy.deepcopy(raw)
    for dotted, value in overrides.items():
        head, _, rest = dotted.partition(".")
        if head in ("episodes", "seed", "alpha") and not rest:
            out[head] = value
            if head == "episodes":
                for study in out.get("studies") or []:
                    study.pop("episodes", None)
        elif head == "env_config" and rest:
            out["env_config"] = {**(out.get("env_config") or {}), rest: value}
        elif head == "train" and rest:
            for t in (out.get("training") or {}).values():
                t["set"] = {**(t.get("set") or {}), rest: value}
        else:
            raise ValueError(
                f"experiment override {dotted!r}: allowed are episodes, seed, alpha, "
                "env_config.KEY and train.SECTION.KEY"
            )
    return out


def _levels(factor: str, levels: Any, where: str) -> dict[str, Any]:
    if isinstance(levels, Mapping):
        if factor == "policy":
            raise ValueError(f"{where}: policy levels are a list of names, got a mapping")
        out = {}
        for label, value in levels.items():
            _require(value if value is not None else {}, f"{where}.{label}")
            out[level_label(label)] = dict(value or {})
        if not out:
            raise ValueError(f"{where} has no levels")
        return out
    if not isinstance(levels, list) or not levels:
        raise ValueError(f"{where} must be a non-empty list of levels or a mapping, got {levels!r}")
    out = {}
    for value in levels:
        if isinstance(value, (Mapping, list)):
            raise ValueError(f"{where}: level {value!r} must be a scalar (or give named levels)")
        label = level_label(value)
        if label in out:
            raise ValueError(f"{where} repeats the level {value!r}")
        out[label] = value
    return out


def parse(
    raw: Mapping[str, Any], *, quick: bool = False, base_dir: Path | None = None
) -> Experiment:
    """Validates a raw experiment mapping (``quick`` applies its quick section first).

    Every env override a cell would use is checked by building that env, so a typo in a factor
    fails here, naming the key and the study, not an hour into the run.
    """
    from stigmax.core.registry import make
    from stigmax.policies import list_policies
    from stigmax.training import is_run_dir

    raw = copy.deepcopy(dict(_require(raw, "experiment")))
    if quick:
        raw = apply_quick(raw)
    raw.pop("quick", None)
    _check_keys(raw, TOP_KEYS, "experiment")
    for key in ("name", "env", "studies"):
        if key not in raw:
            raise ValueError(f"experiment: '{key}' is required")
    name = str(raw["name"])
    if not name or any(c in name for c in "/\\ "):
        raise ValueError(
            f"experiment 'name' must be a non-empty word (a folder name), got {name!r}"
        )
    env_id = str(raw["env"])
    env_config = dict(_require(raw.get("env_config") or {}, "env_config"))
    default_metric = make(env_id, **env_config).default_metric
    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"experiment 'seed' must be an integer >= 0, got {seed!r}")
    episodes = _positive_int(raw.get("episodes", 20), "experiment 'episodes'")
    alpha = float(raw.get("alpha", 0.05))
    if not 0 < alpha < 1:
        raise ValueError(f"experiment 'alpha' must lie in (0, 1), got {alpha}")

    training = {}
    for tname, t in _require(raw.get("training") or {}, "training").items():
        where = f"training.{tname}"
        _require(t, where)
        _check_keys(t, TRAINING_KEYS, where)
        if "config" not in t:
            raise ValueError(f"{where}: 'config' (a train YAML) is required")
        config = Path(t["config"])
        if base_dir is not None and not config.is_absolute() and not config.exists():
            config = base_dir / config
        if not config.is_file():
            raise ValueError(f"{where}.config: no file {t['config']!r}")
        training[str(tname)] = Training(
            str(tname),
            str(config),
            dict(_require(t.get("set") or {}, f"{where}.set")),
            _seeds(t.get("seeds", [0]), f"{where}.seeds"),
            {
                k: level_label(v)
                for k, v in _require(t.get("factors") or {}, f"{where}.factors").items()
            },
            _bool(t.get("deterministic", True), f"{where}.deterministic"),
            None if t.get("threshold") is None else _number(t["threshold"], f"{where}.threshold"),
            dict(_require(t.get("env") or {}, f"{where}.env")),
        )
    tr = dict(_require(raw.get("training_report") or {}, "training_report"))
    _check_keys(tr, TRAINING_REPORT_KEYS, "training_report")
    threshold = float(tr.get("drop_threshold", 0.1))
    if not 0 < threshold < 1:
        raise ValueError(
            f"training_report.drop_threshold must lie in (0, 1), got {tr['drop_threshold']!r}"
        )
    stability = tr.get("stability_metric")
    threshold_metric = tr.get("threshold_metric")
    training_report = TrainingReport(
        str(tr.get("eval_metric", f"eval/{default_metric}")),
        None if stability is None else str(stability),
        threshold,
        None if threshold_metric is None else str(threshold_metric),
    )
    registered = set(list_policies())
    for tname in training:
        if tname in registered:
            raise ValueError(f"training name {tname!r} is also a registered policy; rename it")
    controllers = _controllers(raw.get("controllers"), training, registered)

    studies = []
    names: set[str] = set()
    for i, s in enumerate(_require(raw["studies"], "studies", list)):
        where = f"studies[{i}]"
        _require(s, where)
        _check_keys(s, STUDY_KEYS, where)
        sname = s.get("name")
        if not sname or sname in names:
            raise ValueError(f"{where}: every study needs a unique 'name', got {sname!r}")
        names.add(sname)
        where = f"study {sname!r}"
        factors = {
            str(f): _levels(str(f), lv, f"{where}.factors.{f}")
            for f, lv in _require(s.get("factors") or {}, f"{where}.factors").items()
        }
        for p in (factors.get("policy") or {}).values():
            if p not in training and p not in controllers and p not in registered:
                if not is_run_dir(p):
                    raise ValueError(
                        f"{where}: policy {p!r} is neither a training of this experiment "
                        f"({', '.join(training) or 'none'}), a controller "
                        f"({', '.join(controllers) or 'none'}), a registered policy "
                        f"({', '.join(sorted(registered))}) nor a run directory"
                    )
        columns = set(factors) | {f for t in training.values() for f in t.factors}
        columns |= {f for c in controllers.values() for f in c.factors}
        analyses = tuple(
            _check_analysis(a, f"{where}.analyses[{j}]", columns)
            for j, a in enumerate(_require(s.get("analyses") or [], f"{where}.analyses", list))
        )
        figures = tuple(
            _check_figure(fg, f"{where}.figures[{j}]", columns, training)
            for j, fg in enumerate(_require(s.get("figures") or [], f"{where}.figures", list))
        )
        studies.append(
            Study(
                name=str(sname),
                title=str(s.get("title", sname)),
                question=str(s.get("question", "")).strip(),
                finding=str(s.get("finding", "")).strip(),
                factors=factors,
                fixed=dict(_require(s.get("fixed") or {}, f"{where}.fixed")),
                metrics=tuple(s.get("metrics") or (default_metric,)),
                analyses=analyses,
                figures=figures,
                episodes=_positive_int(s.get("episodes", episodes), f"{where}.episodes"),
                notes=str(s.get("notes", "")).strip(),
            )
        )
    exp = Experiment(
        name=name,
        description=str(raw.get("description", "")).strip(),
        source=str(raw.get("source", "")),
        env=env_id,
        env_config=env_config,
        seed=seed,
        episodes=episodes,
        alpha=alpha,
        training=training,
        studies=tuple(studies),
        raw=raw,
        quick=quick,
        training_report=training_report,
        controllers=controllers,
        default_metric=default_metric,
    )
    checked: set[str] = set()
    for sc in exp.study_cells():
        key = json.dumps(sc.cell.overrides, sort_keys=True, default=str)
        if key not in checked:
            checked.add(key)
            try:
                make(env_id, **sc.cell.overrides)
            except ValueError as err:
                raise ValueError(f"study {sc.study!r}: {err}") from None
    return exp


def _controllers(
    raw: Any, training: Mapping[str, Training], registered: set[str]
) -> dict[str, Controller]:
    """The top-level ``controllers`` section, validated against the trainings and registered
    policies (each error names the controller and the field)."""
    out = {}
    for cname, c in _require(raw or {}, "controllers").items():
        cname = str(cname)
        where = f"controllers.{cname}"
        _require(c, where)
        _check_keys(c, CONTROLLER_KEYS, where)
        if cname in training or cname in registered:
            kind = "a training" if cname in training else "a registered policy"
            raise ValueError(f"controller name {cname!r} is also {kind}; rename it")
        factory = c.get("policy")
        if factory not in registered:
            raise ValueError(
                f"{where}.policy = {factory!r} is not a registered policy factory "
                f"({', '.join(sorted(registered))})"
            )
        modules = _require(c.get("modules"), f"{where}.modules")
        if not modules:
            raise ValueError(f"{where}.modules is empty; name at least one module")
        for arg, source in modules.items():
            if not isinstance(source, str) or (source not in training and source not in registered):
                raise ValueError(
                    f"{where}.modules.{arg} = {source!r} is neither a training of this experiment "
                    f"({', '.join(training) or 'none'}) nor a registered policy "
                    f"({', '.join(sorted(registered))})"
                )
        ctl = Controller(
            cname,
            str(factory),
            {str(k): str(v) for k, v in modules.items()},
            {
                k: level_label(v)
                for k, v in _require(c.get("factors") or {}, f"{where}.factors").items()
            },
            str(c.get("description", "")).strip(),
            dict(_require(c.get("env") or {}, f"{where}.env")),
        )
        trained = ctl.trainings(training)
        for t in trained[1:]:
            if set(t.seeds) != set(trained[0].seeds):
                raise ValueError(
                    f"{where}.modules: trainings {trained[0].name!r} (seeds "
                    f"{list(trained[0].seeds)}) and {t.name!r} (seeds {list(t.seeds)}) must list "
                    "the same seeds: seed k of the controller uses seed k of every module"
                )
        out[cname] = ctl
    return out


def _check_analysis(a: Any, where: str, factors: set[str]) -> dict[str, Any]:
    _require(a, where)
    test = a.get("test")
    if test not in TESTS:
        raise ValueError(f"{where}.test = {test!r}; allowed: {', '.join(TESTS)}")
    _check_keys(a, ANALYSIS_KEYS, where)
    if "metric" not in a:
        raise ValueError(f"{where}: 'metric' is required")
    wanted = list(a.get("factors") or []) + [a[k] for k in ("factor", "x", "by") if k in a]
    wanted += list((a.get("where") or {}).keys())
    for f in wanted:
        if f not in factors and f != "train_seed":
            raise ValueError(
                f"{where}: {f!r} is not a factor of this study or its trainings "
                f"({', '.join(sorted(factors))})"
            )
    if test == "anova2" and len(a.get("factors") or []) != 2:
        raise ValueError(f"{where}: anova2 needs 'factors' with exactly two names")
    if test in ("anova1", "welch", "wilcoxon", "iqm") and "factor" not in a:
        raise ValueError(f"{where}: {test} needs 'factor'")
    if test == "spearman" and "x" not in a:
        raise ValueError(f"{where}: spearman needs 'x' (the numeric factor)")
    if test == "welch" and "reference" not in a:
        raise ValueError(
            f"{where}: welch needs 'reference' (the level every other is compared with)"
        )
    if test == "wilcoxon" and not ("a" in a and "b" in a):
        raise ValueError(f"{where}: wilcoxon needs levels 'a' and 'b' (tested: a - b)")
    return dict(a)


def _check_figure(
    fg: Any, where: str, factors: set[str], training: Mapping[str, Training]
) -> dict[str, Any]:
    _require(fg, where)
    kind = fg.get("kind")
    # A misspelt key (``training`` for ``trainings``) would otherwise be ignored without a word.
    _check_keys(fg, FIGURE_KEYS, where)
    if kind not in FIGURE_KINDS:
        raise ValueError(f"{where}.kind = {kind!r}; allowed: {', '.join(FIGURE_KINDS)}")
    if kind == "training":
        for t in fg.get("trainings") or []:
            if t not in training:
                raise ValueError(f"{where}: training {t!r} is not one of {', '.join(training)}")
        return dict(fg)
    named = [(k, fg[k]) for k in ("x", "hue", "factor") if k in fg]
    named += [("where", k) for k in fg.get("where") or {}]
    for key, value in named:
        if value not in factors:
            raise ValueError(
                f"{where}.{key}: {value!r} is not a factor ({', '.join(sorted(factors))})"
            )
    if kind in ("bars", "lines") and "x" not in fg:
        raise ValueError(f"{where}: a {kind} figure needs 'x' (the factor along the axis)")
    if kind == "paired" and not all(k in fg for k in ("factor", "a", "b")):
        raise ValueError(f"{where}: a paired figure needs 'factor', 'a' and 'b' (plotted: a - b)")
    if kind == "cumulative":
        # Which PREFIX_NN columns exist is known once cells ran (metrics are the env's, not the
        # study's list), so the figure checks the table; here only the spec's shape.
        prefix = fg.get("prefix")
        if not isinstance(prefix, str) or not prefix:
            raise ValueError(
                f"{where}: a cumulative figure needs 'prefix' (a word: its metrics are "
                f"PREFIX_01, PREFIX_02, ... the time of each event), got {prefix!r}"
            )
    return dict(fg)


def load(
    path: str | Path, *, quick: bool = False, overrides: Mapping[str, Any] | None = None
) -> Experiment:
    """Reads and validates an experiment file (relative train configs resolve from the cwd first)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"experiment file {str(path)!r} does not exist")
    raw = _require(yaml.safe_load(path.read_text()), str(path))
    if quick:
        raw = apply_quick(raw)
    raw = apply_overrides(raw, overrides or {})  # after --quick: what the user sets wins
    return dataclasses.replace(parse(raw, base_dir=path.parent), quick=quick)
