"""Running an experiment: trainings, then cells, on this machine or over a Ray cluster; resumable.

The run folder::

    OUT/experiment.yaml         the resolved experiment (after --quick and --set)
    OUT/train/NAME/seedK/       one ``stigmax train`` run per training and seed (resumed if cut off)
    OUT/cells/ID.json           one finished cell: its spec, per-episode metrics, seconds
    OUT/results.csv             the tidy table: one row per (study, episode), every factor and metric
    OUT/analysis.json           every analysis's numbers and verdicts
    OUT/figures/*.png, OUT/report.md

A cell file is written atomically once the cell is done, so an interrupted experiment loses at most the
cells in flight; run it again and finished cells are read back, not recomputed. Cells are keyed by the
hash of what they compute, so editing a study reruns only the cells that changed.

Executors:
    ``local`` runs everything in this process, sharing compiled evaluators between cells that differ
    only in traced values (env params, a trained policy's or a controller's trained modules'
    weights).
    ``ray`` sends trainings and cells to Ray workers (``ray.init(address)``: a cluster, or a local
    instance when ``address`` is None). Workers write training runs into OUT, so on a cluster OUT
    must be on a filesystem every node sees; cell results come back to this process, which writes them.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from stigmax.experiments.spec import Cell, Experiment, Training, train_dir

CELLS_DIR = "cells"
RESULTS_FILE = "results.csv"
SPEC_FILE = "experiment.yaml"
EXECUTORS = ("local", "ray")

# ------------------------------------------------------------------------------------ training
_IGNORED_RUN_KEYS = ("progress",)


def _comparable(config: dict[str, Any]) -> dict[str, Any]:
    run = {k: v for k, v in (config.get("run") or {}).items() if k not in _IGNORED_RUN_KEYS}
    return {**config, "run": run}


def stored_config_matches(training: Training, seed: int, run_dir: Path) -> bool:
    """Whether the run in ``run_dir`` was trained with the config ``training`` asks for ``seed``.

    Both sides go through :func:`stigmax.training.build` (the stored one too), so a run written before
    a config field was added compares with its default filled in (what the run did), and through
    YAML, so tuples and lists compare equal.
    """
    from stigmax.training import build, load_config

    def resolved(config: dict[str, Any]) -> dict[str, Any]:
        return _comparable(yaml.safe_load(yaml.safe_dump(build(config).config)))

    want = resolved(load_config(training.config, training.overrides(seed)))
    have = resolved(yaml.safe_load((Path(run_dir) / "config.yaml").read_text()))
    return want == have


def ensure_trained(training: Training, seed: int, root: str | Path) -> str:
    """Trains (or finishes, or just finds) one seed's run of ``training``; returns its directory.

    A run directory that exists but was trained with a different config is an error, not silently
    reused: the experiment's results would otherwise describe a policy it did not specify.
    """
    from stigmax.training import is_run_dir, train

    run_dir = training.run_dir(Path(root), seed)
    overrides = training.overrides(seed)
    if is_run_dir(run_dir):
        if not stored_config_matches(training, seed, run_dir):
            raise ValueError(
                f"{run_dir} holds a run trained with another config than training "
                f"{training.name!r} (seed {seed}) asks for; remove it or use another --out"
            )
        train(None, {"run.progress": False}, resume=run_dir)
    else:
        train(training.config, overrides, out=run_dir)
    return str(run_dir)


# ----------------------------------------------------------------------------------- evaluation
_EVALUATORS: dict[Any, Callable[..., Any]] = {}
_RUNS: dict[str, Any] = {}


def _load_run(run_dir: str) -> Any:
    from stigmax.training import load_run

    if run_dir not in _RUNS:
        _RUNS[run_dir] = load_run(run_dir)
    return _RUNS[run_dir]


def _trained_module(env: Any, run_dir: str, owner: str) -> tuple[Any, Any, int | None]:
    """``(actor, actor_params, obs_width)`` of a training run, to act in ``env``."""
    from stigmax.policies.learned import observation_width_for

    setup, ts = _load_run(run_dir)
    want = int(setup.env.observation_space().shape[-1])
    actor = setup.trainer.actor
    return actor, ts.actor_params, observation_width_for(env, want, owner, actor)


def _evaluate_controller(cell: Cell, root: str | Path, env: Any, key: Any, params: Any) -> Any:
    """Plays a controller's cell: each module built (a training's run as a :class:`LearnedPolicy`, a
    registered name with ``make_policy``), then ``make_policy(cell.factory, env, **modules)``.

    The trained modules' weights are traced arguments, like the learned branch's, so every training
    seed of a controller shares one program. The key holds the env overrides (scripted modules and
    the factory may read env params when built, as in the scripted branch) and each trained module's
    architecture and observation width, not which training it came from.
    """
    import jax

    from stigmax.evaluation.rollout import make_evaluate
    from stigmax.policies.learned import LearnedPolicy
    from stigmax.training import make_policy

    assert cell.factory is not None and cell.modules is not None
    horizon = int(params.max_steps)
    trained: dict[str, tuple[Any, int | None, bool]] = {}  # arg -> (actor, width, deterministic)
    weights: dict[str, Any] = {}
    for arg, module in cell.modules.items():
        if module.fingerprint is not None:
            assert cell.train_seed is not None
            run_dir = str(train_dir(root, module.source, cell.train_seed))
            owner = f"module {arg!r} ({module.source!r}) of controller {cell.policy!r}"
            actor, weights[arg], width = _trained_module(env, run_dir, owner)
            trained[arg] = (actor, width, module.deterministic)
    shape = tuple(
        (arg, m.source)
        if arg not in trained
        else (arg, repr(trained[arg][0]), trained[arg][1], trained[arg][2])
        for arg, m in cell.modules.items()
    )
    ckey = ("controller", cell.factory, shape, env.config, cell.episodes, horizon)
    ckey += (json.dumps(cell.overrides, sort_keys=True, default=str),)
    if ckey not in _EVALUATORS:
        # Bound now: a later cell with this key differs only in the (traced) weights.
        modules, factory, episodes = dict(cell.modules), cell.factory, cell.episodes

        def run(module_params: dict[str, Any], k: Any, p: Any) -> Any:
            built = {}
            for arg, module in modules.items():
                if arg in trained:
                    actor, width, det = trained[arg]
                    built[arg] = LearnedPolicy(
                        env, actor, module_params[arg], deterministic=det, obs_width=width
                    )
                else:
                    built[arg] = make_policy(module.source, env)
            policy = make_policy(factory, env, **built)
            return make_evaluate(env, policy, episodes, horizon)(k, p)

        _EVALUATORS[ckey] = jax.jit(run)
    return _EVALUATORS[ckey](weights, key, params)


def evaluate_cell(cell: Cell, root: str | Path) -> dict[str, Any]:
    """Plays one cell's episodes; returns ``{"cell", "metrics": {name: [per episode]}, "seconds"}``.

    Compiled evaluators are cached per process: every seed of a trained policy or of a controller
    (weights traced) and every env-param condition (params traced) with the same static env config
    share one program. The cell holds all evaluation needs (a controller's factory and modules too),
    so it is all a Ray worker is sent.
    """
    import jax

    from stigmax.core.registry import make
    from stigmax.evaluation.rollout import make_evaluate
    from stigmax.policies.learned import LearnedPolicy
    from stigmax.training import is_run_dir, make_policy

    t0 = time.perf_counter()
    env = make(cell.env, **cell.overrides)
    params = env.default_params
    horizon = int(params.max_steps)
    key = jax.random.PRNGKey(cell.seed)
    run_dir = None
    if cell.factory is None and cell.train_seed is not None:
        run_dir = str(train_dir(root, cell.policy, cell.train_seed))
    elif cell.factory is None and is_run_dir(cell.policy):
        run_dir = cell.policy
    if cell.factory is not None:
        metrics = _evaluate_controller(cell, root, env, key, params)
    elif run_dir is not None:
        actor, actor_params, width = _trained_module(env, run_dir, f"policy {cell.policy!r}")
        # Keyed by the actor's architecture (its repr lists every field), not the training:
        # policies trained differently but shaped alike share one program.
        det = cell.deterministic
        ckey = ("learned", repr(actor), env.config, width, cell.episodes, horizon, det)
        if ckey not in _EVALUATORS:

            def run(
                actor_params: Any,
                k: Any,
                p: Any,
                env: Any = env,
                actor: Any = actor,
                w: int | None = width,
                det: bool = det,
            ) -> Any:
                policy = LearnedPolicy(env, actor, actor_params, deterministic=det, obs_width=w)
                return make_evaluate(env, policy, cell.episodes, horizon)(k, p)

            _EVALUATORS[ckey] = jax.jit(run)
        metrics = _EVALUATORS[ckey](actor_params, key, params)
    else:
        # Scripted policies may read env params when built, so the key holds every override.
        ckey = ("scripted", cell.policy, json.dumps(cell.overrides, sort_keys=True, default=str))
        ckey += (cell.episodes, horizon)
        if ckey not in _EVALUATORS:
            _EVALUATORS[ckey] = make_evaluate(env, make_policy(cell.policy, env), cell.episodes)
        metrics = _EVALUATORS[ckey](key, params)
    metrics = {k: np.asarray(v).tolist() for k, v in jax.device_get(metrics).items()}
    return {"cell": cell.as_dict(), "metrics": metrics, "seconds": time.perf_counter() - t0}


# ------------------------------------------------------------------------------------- storage
def cell_path(root: Path, cell: Cell) -> Path:
    return root / CELLS_DIR / f"{cell.cell_id}.json"


def write_cell(root: Path, cell: Cell, result: dict[str, Any]) -> None:
    from stigmax.fileio import atomic_write_text

    atomic_write_text(cell_path(root, cell), json.dumps(result))


def read_cell(root: Path, cell: Cell) -> dict[str, Any] | None:
    """A finished cell's result, or None (a missing or unreadable file means: run it again)."""
    path = cell_path(root, cell)
    try:
        result = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return result if result.get("cell") == json.loads(json.dumps(cell.as_dict())) else None


def results_table(exp: Experiment, root: Path) -> Any:
    """The tidy table (pandas DataFrame) of every finished cell: one row per study and episode."""
    import pandas as pd

    rows = []
    factor_names: list[str] = []
    for sc in exp.study_cells():
        for f in sc.labels:
            if f not in factor_names:
                factor_names.append(f)
    tagged = [*exp.training.values(), *exp.controllers.values()]
    for f in (f for t in tagged for f in t.factors):
        if f not in factor_names:
            factor_names.append(f)
    cache: dict[str, dict[str, Any] | None] = {}
    for sc in exp.study_cells():
        cid = sc.cell.cell_id
        if cid not in cache:
            cache[cid] = read_cell(root, sc.cell)
        result = cache[cid]
        if result is None:
            continue
        owner = exp.training.get(sc.cell.policy) or exp.controllers.get(sc.cell.policy)
        tags = owner.factors if owner is not None else {}
        metrics = result["metrics"]
        n = len(next(iter(metrics.values())))
        for ep in range(n):
            row: dict[str, Any] = {"study": sc.study, "cell": cid}
            row.update({f: sc.labels.get(f, tags.get(f)) for f in factor_names})
            row["policy"] = sc.labels.get("policy", sc.cell.policy)
            row["train_seed"] = sc.cell.train_seed
            row["episode"] = ep
            row.update({k: v[ep] for k, v in metrics.items()})
            rows.append(row)
    return pd.DataFrame(rows)


def write_table(frame: Any, path: Path) -> None:
    from stigmax.fileio import atomic_write_text

    atomic_write_text(path, frame.to_csv(index=False))


# ----------------------------------------------------------------------------------- executors
def _progress(total: int, done: int, enabled: bool, what: str) -> Any:
    from stigmax.training.runlog import Progress

    return Progress(total, initial=done, enabled=enabled, description=what, unit=what)


def _run_local(
    root: Path, todo: list[Cell], trainings: list[tuple[Training, int]]
) -> Iterable[tuple[Cell, dict[str, Any]]]:
    for training, seed in trainings:
        ensure_trained(training, seed, root)
    for cell in todo:
        yield cell, evaluate_cell(cell, root)


def _on_worker(fn: Callable[..., Any], *args: Any) -> Any:
    """Runs ``fn`` on a Ray worker with the persistent compilation cache on, like the CLI."""
    from stigmax.jaxcache import enable_compilation_cache

    enable_compilation_cache()
    return fn(*args)


def _run_ray(
    root: Path,
    todo: list[Cell],
    trainings: list[tuple[Training, int]],
    address: str | None,
) -> Iterable[tuple[Cell, dict[str, Any]]]:
    import ray

    if not ray.is_initialized():
        with warnings.catch_warnings():
            # Ray starts its processes with fork+exec; nothing runs between the two, so JAX's
            # warning about forking a multithreaded process does not apply.
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                # Ray renices its workers to 15; where this process also computes they starve (a
                # 20 s compile took minutes). Workers of a local instance run at normal priority.
                os.environ.setdefault("RAY_worker_niceness", "0")
                ray.init(include_dashboard=False, log_to_driver=False)
    task = ray.remote(_on_worker)
    ray.get([task.remote(ensure_trained, t, s, str(root)) for t, s in trainings])
    pending = {task.remote(evaluate_cell, c, str(root)): c for c in todo}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            cell = pending.pop(ref)
            yield cell, ray.get(ref)


def run_experiment(
    exp: Experiment,
    out: str | Path,
    *,
    executor: str = "local",
    address: str | None = None,
    progress: bool = True,
    report: bool = True,
) -> Path:
    """Runs every missing training and cell of ``exp`` into ``out``, then analyses and reports.

    Returns the run folder. Finished cells in ``out`` are reused; a half-trained run is resumed.
    """
    from stigmax.fileio import atomic_write_text

    if executor not in EXECUTORS:
        raise ValueError(f"executor {executor!r}; allowed: {', '.join(EXECUTORS)}")
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / SPEC_FILE, yaml.safe_dump(exp.raw, sort_keys=False))
    cells = exp.cells()
    todo = [c for c in cells if read_cell(root, c) is None]
    trainings = [
        (t, s)
        for t, s in exp.trainings_needed()
        if any((t.name, s) in c.trained_runs() for c in todo)
    ]
    print(
        f"experiment {exp.name}: {len(cells)} cells ({len(cells) - len(todo)} already done), "
        f"{len(trainings)} training runs to check, executor {executor}"
    )
    with _progress(len(cells), len(cells) - len(todo), progress, "cells") as bar:
        if executor == "local":
            stream = _run_local(root, todo, trainings)
        else:
            stream = _run_ray(root, todo, trainings, address)
        done = len(cells) - len(todo)
        for cell, result in stream:
            write_cell(root, cell, result)
            done += 1
            bar.update(done)
    table = results_table(exp, root)
    write_table(table, root / RESULTS_FILE)
    if report:
        from stigmax.experiments.report import write_report

        write_report(exp, root, table)
    return root
