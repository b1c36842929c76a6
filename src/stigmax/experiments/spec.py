"""The experiment file: parse and validate the YAML, expand every study into cells.

The file's schema (trainings, controllers, studies, factors, analyses, figures, ``--quick``) is
documented in ``docs/experiments.md``; every error names the field, the value and what is allowed.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from stigmax.core import params as P
from stigmax.experiments.analysis import TESTS as ANALYSES
from stigmax.experiments.design import (
    ALIASES,
    Cell,
    Controller,
    Experiment,
    Module,
    Study,
    StudyCell,
    Training,
    TrainingReport,
    level_label,
    train_dir,
)

__all__ = [  # the design's types are re-exported: ``spec`` is where users look for them
    "ALIASES",
    "Cell",
    "Controller",
    "Experiment",
    "Module",
    "Study",
    "StudyCell",
    "Training",
    "TrainingReport",
    "apply_overrides",
    "apply_quick",
    "level_label",
    "load",
    "parse",
    "train_dir",
]

TOP_KEYS = ("name", "description", "source", "env", "env_config", "seed", "episodes", "alpha")
TOP_KEYS += ("training", "controllers", "training_report", "quick", "studies")
TRAINING_REPORT_KEYS = ("eval_metric", "stability_metric", "drop_threshold", "threshold_metric")
TRAINING_REPORT_KEYS += ("lower_is_better",)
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
TESTS = tuple(ANALYSES)  # what analyses[].test may name: the tests analysis implements
FIGURE_KINDS = ("bars", "lines", "paired", "training", "cumulative", "profiles")
FIGURE_KEYS = ("kind", "metric", "metrics", "x", "hue", "factor", "a", "b", "where", "title")
FIGURE_KEYS += ("trainings", "prefix", "xlabel", "ylabel")
ANALYSIS_KEYS = ("test", "metric", "factor", "factors", "x", "by", "where", "reference", "a", "b")
ANALYSIS_KEYS += ("pair_on", "expect", "why", "sensitivity")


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

    training = _trainings(raw, base_dir)
    training_report = _training_report(raw, default_metric)
    registered = set(list_policies())
    for tname in training:
        if tname in registered:
            raise ValueError(f"training name {tname!r} is also a registered policy; rename it")
    controllers = _controllers(raw.get("controllers"), training, registered)

    studies: list[Study] = []
    names: set[str] = set()
    for i, s in enumerate(_require(raw["studies"], "studies", list)):
        study = _study(i, s, names, training, controllers, registered, episodes, default_metric)
        studies.append(study)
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


def _trainings(raw: Mapping[str, Any], base_dir: Path | None) -> dict[str, Training]:
    """The ``training`` section: each training's config file found (relative to ``base_dir``
    when not here) and its fields validated."""
    training: dict[str, Training] = {}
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
    return training


def _training_report(raw: Mapping[str, Any], default_metric: str) -> TrainingReport:
    """The ``training_report`` section; its ``eval_metric`` defaults to the env's metric."""
    tr = dict(_require(raw.get("training_report") or {}, "training_report"))
    _check_keys(tr, TRAINING_REPORT_KEYS, "training_report")
    threshold = float(tr.get("drop_threshold", 0.1))
    if not 0 < threshold < 1:
        raise ValueError(
            f"training_report.drop_threshold must lie in (0, 1), got {tr['drop_threshold']!r}"
        )
    stability = tr.get("stability_metric")
    threshold_metric = tr.get("threshold_metric")
    lower = tr.get("lower_is_better") or []
    if not isinstance(lower, list) or not all(isinstance(m, str) for m in lower):
        raise ValueError(
            f"training_report.lower_is_better = {lower!r}; allowed: a list of metric names"
        )
    return TrainingReport(
        str(tr.get("eval_metric", f"eval/{default_metric}")),
        None if stability is None else str(stability),
        threshold,
        None if threshold_metric is None else str(threshold_metric),
        tuple(lower),
    )


def _study(
    i: int,
    s: Any,
    names: set[str],
    training: Mapping[str, Training],
    controllers: Mapping[str, Controller],
    registered: set[str],
    episodes: int,
    default_metric: str,
) -> Study:
    """Study ``i`` of the ``studies`` list, validated: a unique name, factors whose policy levels
    exist, analyses and figures over known columns; ``names`` collects the names seen."""
    from stigmax.training import is_run_dir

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
    return Study(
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
    if test in ("anova1", "welch", "mixedlm", "wilcoxon", "iqm") and "factor" not in a:
        raise ValueError(f"{where}: {test} needs 'factor'")
    if test == "spearman" and "x" not in a:
        raise ValueError(f"{where}: spearman needs 'x' (the numeric factor)")
    if test in ("welch", "mixedlm") and "reference" not in a:
        raise ValueError(
            f"{where}: {test} needs 'reference' (the level every other is compared with)"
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
    if kind == "profiles" and "factor" not in fg:
        raise ValueError(f"{where}: a profiles figure needs 'factor' (one profile per level)")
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
