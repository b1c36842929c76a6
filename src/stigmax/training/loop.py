"""The training loop behind ``stigmax train``: jitted chunks of updates, and between them (on the
host) the NaN guard, logs, greedy evaluation, checkpoints and curriculum phase switches.

A run directory holds the resolved ``config.yaml``, ``metrics.jsonl``, TensorBoard events under
``tb/`` and orbax checkpoints of the whole train state under ``checkpoints/``, so ``--resume``
continues exactly (``docs/training.md``).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from stigmax.training.config import (
    CHECKPOINT_DIR,
    CONFIG_FILE,
    apply_overrides,
    default_config,
    load_config,
)
from stigmax.training.setup import Setup, build, transfer


def _host_means(metrics: Mapping[str, Any]) -> dict[str, float]:
    """Means over a chunk's updates; NaN (no finished episode) entries are skipped."""
    out = {}
    for k, v in jax.device_get(metrics).items():
        arr = np.asarray(v, np.float64)
        finite = arr[np.isfinite(arr)]
        if k.startswith("episode/"):
            out[k] = float(finite.mean()) if finite.size else float("nan")
        else:
            out[k] = float(arr.mean())
    return out


@dataclasses.dataclass
class _Compiled:
    """One config's setup with its jitted programs, kept between :func:`train` calls.

    ``build`` makes new trainer objects on every call, and a fresh ``jax.jit`` of a new object's
    method traces and compiles again; reusing the objects of an identical config reuses the
    compiled chunks, the init and the evaluator (their JAX caches are keyed on these objects).
    """

    setup: Setup
    identity: tuple[Any, ...]  # the registry entries the setup was built from
    init: Callable[..., Any]
    runners: dict[int, Any] = dataclasses.field(default_factory=dict)
    evaluators: dict[tuple[int, bool], Any] = dataclasses.field(default_factory=dict)


_COMPILED: OrderedDict[str, _Compiled] = OrderedDict()
_COMPILED_MAX = 8  # config keys kept (up to two per setup; each holds compiled programs)


def _registry_identity(raw: Mapping[str, Any]) -> tuple[Any, ...]:
    """The env and algorithm registry entries ``raw`` resolves to (a re-registration misses)."""
    from stigmax.algos.base import get_algorithm
    from stigmax.core.registry import spec

    try:
        return (spec(raw.get("env")), get_algorithm(raw.get("algorithm", "mappo")))
    except (TypeError, ValueError):
        return ()  # build raises the proper error


def _compiled_setup(raw: Mapping[str, Any]) -> _Compiled:
    """``build(raw)`` with its jitted programs, reused when the same config was trained before."""
    try:
        key = json.dumps(raw, sort_keys=True)
    except (TypeError, ValueError):
        key = None  # not plain data: no reuse
    identity = _registry_identity(raw)
    hit = _COMPILED.get(key) if key is not None else None
    if hit is not None and len(hit.identity) == len(identity):
        if all(a is b for a, b in zip(hit.identity, identity, strict=True)):
            _COMPILED.move_to_end(key)
            return hit
    setup = build(raw)
    entry = _Compiled(setup, identity, jax.jit(setup.phases[0].trainer.init))
    if key is not None and identity:
        _COMPILED[key] = entry
        # A resumed run rebuilds from its written config.yaml: the same setup, under that key too.
        written = yaml.safe_load(yaml.safe_dump(setup.config, sort_keys=False))
        _COMPILED[json.dumps(written, sort_keys=True)] = entry
        while len(_COMPILED) > _COMPILED_MAX:
            _COMPILED.popitem(last=False)
    return entry


def make_policy_evaluator(setup: Setup, episodes: int, deterministic: bool) -> Any:
    """``fn(actor_params, key) -> metrics``: the actor on the curriculum's last stage, compiled once.

    The actor parameters are a traced argument, so evaluating every ``eval_every`` updates reuses one
    compiled program instead of compiling the rollout again for each new set of weights.
    """
    from stigmax.evaluation.rollout import make_evaluate
    from stigmax.policies.learned import LearnedPolicy

    trainer = setup.trainer
    last = jnp.asarray(trainer.tables.num_stages - 1, jnp.int32)
    env_params = jax.tree_util.tree_map(np.asarray, trainer.stage_params(last))
    horizon = int(env_params.max_steps)

    @jax.jit
    def evaluate(actor_params: Any, key: jax.Array) -> dict[str, jax.Array]:
        policy = LearnedPolicy(setup.env, trainer.actor, actor_params, deterministic)
        return make_evaluate(setup.env, policy, episodes, horizon)(key, env_params)

    return evaluate


def _logged_evals(path: Path, key: str) -> list[float]:
    """The ``key`` values of the evaluations already in a run's ``metrics.jsonl``."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if key in rec:
            out.append(float(rec[key]))
    return out


def _check_no_resume_overrides(overrides: Mapping[str, Any]) -> None:
    bad = [k for k in overrides if not k.startswith("run.progress")]
    if bad:
        raise ValueError(
            f"--resume continues a run exactly and takes no overrides except run.progress; got "
            f"{', '.join(bad)}. Start a new run to change settings."
        )


def _open_run(
    config: str | Path | Mapping[str, Any] | None,
    overrides: Mapping[str, Any] | None,
    out: str | Path | None,
    resume: str | Path | None,
) -> tuple[_Compiled, Path]:
    """The validated setup (with its compiled programs) and the run directory: a resumed run's own,
    or a new one with its resolved ``config.yaml`` written (refusing a directory that already holds
    a run)."""
    from stigmax.fileio import atomic_write_text

    overrides = dict(overrides or {})
    if resume is not None:
        if config is not None:
            raise ValueError("give either a config or --resume RUN, not both")
        _check_no_resume_overrides(overrides)
        run_dir = Path(resume)
        if not (run_dir / CONFIG_FILE).is_file():
            raise ValueError(f"--resume {run_dir}: no {CONFIG_FILE} there; not a stigmax run")
        raw = yaml.safe_load((run_dir / CONFIG_FILE).read_text())
        return _compiled_setup(apply_overrides(raw, overrides)), run_dir
    raw = (
        apply_overrides({**default_config(), **config}, overrides)
        if isinstance(config, Mapping)
        else load_config(config, overrides)
    )
    entry = _compiled_setup(raw)
    setup = entry.setup
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    run_dir = Path(out) if out is not None else Path("runs") / f"{setup.config['env']}-{stamp}"
    if (run_dir / CONFIG_FILE).exists():
        raise ValueError(f"{run_dir} already holds a run; use --resume {run_dir} or a new --out")
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / CONFIG_FILE, yaml.safe_dump(setup.config, sort_keys=False))
    return entry, run_dir


def train(
    config: str | Path | Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | None = None,
    out: str | Path | None = None,
    resume: str | Path | None = None,
    max_updates: int | None = None,
) -> Path:
    """Trains from a config (path or mapping), or resumes ``resume``; returns the run directory.

    Args:
        config: a train YAML path, a raw config mapping, or None for the defaults.
        overrides: ``{"section.key": value}``.
        out: the run directory (default ``runs/<env>-<timestamp>``); must not hold another run.
        resume: a run directory to continue from its latest checkpoint (``config`` must be None).
        max_updates: stop after this many updates in total (for tests and time-boxed runs); the run
            can be resumed later.

    Raises:
        ValueError: bad config, or an ``out`` that already holds a run.
        stigmax.training.runlog.NonFiniteError: a loss or parameter became NaN/inf (nothing is checkpointed).
    """
    from stigmax.training.checkpoint import Checkpointer
    from stigmax.training.runlog import MetricsLog, Progress, TensorBoardLog, check_finite
    from stigmax.training.seeds import collapsed

    entry, run_dir = _open_run(config, overrides, out, resume)
    setup = entry.setup
    trainer, rc = setup.trainer, setup.run
    eval_key = (rc.eval_episodes, rc.eval_deterministic)
    if eval_key not in entry.evaluators:
        entry.evaluators[eval_key] = make_policy_evaluator(setup, *eval_key)
    evaluate = entry.evaluators[eval_key]
    runners = entry.runners
    lead = setup.env.default_metric  # shown beside the return on the progress bar
    chunk = rc.log_every
    ckpt_every = -(-rc.checkpoint_every // chunk) * chunk
    key = jax.random.PRNGKey(rc.seed)

    with Checkpointer(run_dir / CHECKPOINT_DIR, max_to_keep=rc.keep_checkpoints) as ckpt:
        start = ckpt.latest_step() if resume is not None else None
        phase = 0
        if start is None:
            ts = entry.init(key)
        else:
            phase = int(ckpt.restore_metadata(start).get("phase", 0))
            template = jax.eval_shape(setup.phases[phase].trainer.init, key)
            ts, _ = ckpt.restore(template, start)
        log = MetricsLog(run_dir / "metrics.jsonl")
        if start is not None:
            log.truncate_after(start)
        # The lead metric of every evaluation so far (a resumed run reads the earlier ones back):
        # the collapse guard flags a run whose latest evaluation does nothing at all.
        evals = _logged_evals(run_dir / "metrics.jsonl", f"eval/{lead}")
        with (
            log,
            TensorBoardLog(run_dir / "tb") as tb,
            Progress(
                setup.total_env_steps,
                initial=int(ts.env_steps),
                enabled=rc.progress,
                unit="env-steps",
                keys=("return", lead, "stage"),
            ) as bar,
        ):
            while True:
                trainer = setup.phases[phase].trainer
                done = int(ts.update)
                remaining = -(
                    -(setup.total_env_steps - int(ts.env_steps)) // trainer.steps_per_update
                )
                if max_updates is not None:
                    remaining = min(remaining, max_updates - done)
                if remaining <= 0:
                    break
                n = min(chunk, remaining)
                if phase not in runners:
                    runners[phase] = jax.jit(trainer.run, static_argnums=1)
                t0 = time.perf_counter()
                ts, metrics = runners[phase](ts, n)
                jax.block_until_ready(ts)
                seconds = time.perf_counter() - t0
                done = int(ts.update)
                means = _host_means(metrics)
                check_finite(
                    {k: v for k, v in means.items() if not k.startswith("episode/")},
                    f"update {done}",
                )
                check_finite(
                    {"actor": ts.actor_params, "critic": ts.critic_params}, f"update {done}"
                )
                env_rate = n * trainer.steps_per_update / seconds
                finished = int(ts.env_steps) >= setup.total_env_steps or (
                    max_updates is not None and done >= max_updates
                )
                record = {
                    "update": done,
                    "env_steps": int(ts.env_steps),
                    "phase": phase,
                    "agent_steps_per_s": env_rate * trainer.num_agents,
                    "env_steps_per_s": env_rate,
                    "seconds": seconds,
                    **means,
                }
                if (rc.eval_every and done % rc.eval_every < n) or finished:
                    scores = jax.device_get(
                        evaluate(ts.actor_params, jax.random.PRNGKey(rc.seed + 1))
                    )
                    record.update({f"eval/{k}": float(np.mean(v)) for k, v in scores.items()})
                    evals.append(record.get(f"eval/{lead}", float("nan")))
                    record["collapsed"] = collapsed(evals)
                log.write(record)
                tb.scalars(done, {k: v for k, v in record.items() if k != "update"})
                bar.update(
                    int(ts.env_steps),
                    {
                        "rate": env_rate,
                        "return": means.get("episode/return", float("nan")),
                        lead: means.get(f"episode/{lead}", float("nan")),
                        "stage": means["stage"],
                    },
                )
                switched = bool(ts.curriculum.complete) and phase < len(setup.phases) - 1
                if switched:
                    phase += 1
                    ts = transfer(ts, setup.phases[phase].trainer)
                if done % ckpt_every == 0 or finished or switched:
                    meta = {"update": done, "env_steps": int(ts.env_steps), "phase": phase}
                    ckpt.save(done, ts, meta)
    return run_dir
