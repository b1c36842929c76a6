"""Seeds as a batch: ``S`` seeds of one config trained in one compiled program (``vmap`` over seeds).

Every seed's train state is stacked on a leading axis; one jitted chunk runs ``log_every`` updates of
all of them, its per-update metrics reduced to per-seed chunk means on the device and fetched once per
chunk. Each seed still gets an ordinary run directory (``OUT/seed_<k>``: ``config.yaml`` with
``run.seed = k``, ``metrics.jsonl``, TensorBoard events, checkpoints), so ``load_run``, evaluation and
``stigmax train --resume OUT/seed_<k>`` treat it like a single-seed run. Seed ``k`` of a batch follows
the same trajectory as ``stigmax train`` with ``run.seed = k`` up to float round-off (vmapped kernels
may reduce in another order). See ``docs/training.md``.
"""

from __future__ import annotations

import contextlib
import re
import time
from collections.abc import Mapping, Sequence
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
from stigmax.training.loop import _compiled_setup, make_policy_evaluator

SEED_DIR = "seed_{seed}"

COLLAPSE_METRIC_MIN = 0.5
"""An evaluation whose lead metric (e.g. food delivered) stays below this counts as 'nothing done'."""


def parse_seeds(text: str | int | Sequence[int]) -> list[int]:
    """``"0-9"``, ``"0,3,7"``, ``"100-104,200"``, an int or a list -> sorted unique seeds.

    Raises:
        ValueError: naming the bad part and the allowed forms.
    """
    if isinstance(text, (int, np.integer)):
        parts: list[int] = [int(text)]
    elif isinstance(text, str):
        parts = []
        for chunk in text.replace(" ", "").split(","):
            m = re.fullmatch(r"(\d+)(?:-(\d+))?", chunk)
            if m is None:
                raise ValueError(
                    f"--seeds: '{chunk}' is not a seed or a range; allowed: N, A-B (A <= B), or a "
                    "comma-separated list of those, e.g. 0-9 or 0,3,100-104"
                )
            lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
            if hi < lo:
                raise ValueError(f"--seeds: range '{chunk}' is empty; write it as {hi}-{lo}")
            parts.extend(range(lo, hi + 1))
    else:
        parts = [int(s) for s in text]
    seeds = sorted(set(parts))
    if not seeds:
        raise ValueError("--seeds: no seeds given")
    bad = [s for s in seeds if not 0 <= s < 2**31]
    if bad:
        raise ValueError(f"--seeds: seed {bad[0]} is out of range; allowed: 0 <= seed < 2**31")
    return seeds


def _chunk_means(metrics: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    """Per-seed means over a chunk's updates ``(S, n) -> (S,)``; ``episode/*`` skip NaN entries."""
    out = {}
    for k, v in metrics.items():
        v = v.astype(jnp.float32)
        if k.startswith("episode/"):
            ok = jnp.isfinite(v)
            count = jnp.sum(ok, axis=1)
            total = jnp.sum(jnp.where(ok, v, 0.0), axis=1)
            out[k] = jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)
        else:
            out[k] = jnp.mean(v, axis=1)
    return out


def collapsed(evals: Sequence[float], min_metric: float = COLLAPSE_METRIC_MIN) -> bool:
    """A seed counts as collapsed when, after at least two evaluations, its latest evaluation's lead
    metric (e.g. items delivered) is below ``min_metric``: the swarm does nothing at all."""
    vals = [v for v in evals if np.isfinite(v)]
    if len(vals) < 2:
        return False
    return vals[-1] < min_metric


def train_seeds(
    config: str | Path | Mapping[str, Any] | None,
    seeds: str | Sequence[int],
    overrides: Mapping[str, Any] | None = None,
    out: str | Path | None = None,
    max_updates: int | None = None,
) -> list[Path]:
    """Trains every seed of ``seeds`` on ``config`` in one vmapped program; returns the run dirs.

    Args:
        config: a train YAML path, a raw config mapping, or None for the defaults.
        seeds: e.g. ``"0-9"`` or ``[0, 1, 2]`` (see :func:`parse_seeds`); ``run.seed`` is ignored.
        overrides: ``{"section.key": value}``.
        out: the batch directory (default ``runs/<env>-seeds-<timestamp>``); seed ``k`` goes to
            ``OUT/seed_<k>``, each of which must not hold a run yet.
        max_updates: stop after this many updates (the seed runs can be resumed one by one).

    Raises:
        ValueError: bad config or seeds, a multi-phase curriculum (its phase switches happen at
            different updates in different seeds: train those one seed at a time), or an existing run.
        stigmax.training.runlog.NonFiniteError: a seed's loss or parameters became NaN/inf.
    """
    import datetime as _dt

    from stigmax.fileio import atomic_write_text
    from stigmax.training.checkpoint import Checkpointer
    from stigmax.training.runlog import (
        MetricsLog,
        Progress,
        TensorBoardLog,
        check_finite,
    )

    seed_list = parse_seeds(seeds)
    overrides = dict(overrides or {})
    raw = (
        apply_overrides({**default_config(), **config}, overrides)
        if isinstance(config, Mapping)
        else load_config(config, overrides)
    )
    raw = apply_overrides(raw, {"run.seed": seed_list[0]})
    entry = _compiled_setup(raw)
    setup = entry.setup
    if len(setup.phases) > 1:
        raise ValueError(
            "--seeds: this curriculum has several phases (env_config or num_envs change between "
            "stages); a seed batch runs one phase; train such a config one seed at a time"
        )
    trainer, rc = setup.trainer, setup.run
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(out) if out is not None else Path("runs") / f"{setup.config['env']}-seeds-{stamp}"
    run_dirs = [base / SEED_DIR.format(seed=s) for s in seed_list]
    for d in run_dirs:
        if (d / CONFIG_FILE).exists():
            raise ValueError(f"{d} already holds a run; use a new --out")
    for s, d in zip(seed_list, run_dirs, strict=True):
        d.mkdir(parents=True, exist_ok=True)
        cfg = {**setup.config, "run": {**setup.config["run"], "seed": s}}
        atomic_write_text(d / CONFIG_FILE, yaml.safe_dump(cfg, sort_keys=False))

    eval_key = (rc.eval_episodes, rc.eval_deterministic)
    if eval_key not in entry.evaluators:
        entry.evaluators[eval_key] = make_policy_evaluator(setup, *eval_key)
    evaluate = jax.jit(jax.vmap(entry.evaluators[eval_key]))

    def chunk(ts: Any, n: int) -> tuple[Any, dict[str, jax.Array]]:
        ts, metrics = jax.vmap(trainer.run, in_axes=(0, None))(ts, n)
        return ts, _chunk_means(metrics)

    run = jax.jit(chunk, static_argnums=1)
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seed_list])
    eval_keys = jnp.stack([jax.random.PRNGKey(s + 1) for s in seed_list])
    lead = setup.env.default_metric
    ckpt_every = -(-rc.checkpoint_every // rc.log_every) * rc.log_every
    num = len(seed_list)
    evals: list[list[float]] = [[] for _ in seed_list]

    with contextlib.ExitStack() as stack:
        ckpts = [
            stack.enter_context(Checkpointer(d / CHECKPOINT_DIR, max_to_keep=rc.keep_checkpoints))
            for d in run_dirs
        ]
        logs = [stack.enter_context(MetricsLog(d / "metrics.jsonl")) for d in run_dirs]
        tbs = [stack.enter_context(TensorBoardLog(d / "tb")) for d in run_dirs]
        bar = stack.enter_context(
            Progress(
                setup.total_env_steps * num,
                enabled=rc.progress,
                unit="env-steps",
                keys=("return", lead, "collapsed"),
            )
        )
        # Each seed's initial state from the single-seed init program, stacked: the same states as a
        # single-seed run (and a jitted vmap of the foraging init hung on XLA:CPU, jax 0.8).
        ts = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *(entry.init(k) for k in keys))
        while True:
            done = int(ts.update[0])
            remaining = -(
                -(setup.total_env_steps - int(ts.env_steps[0])) // trainer.steps_per_update
            )
            if max_updates is not None:
                remaining = min(remaining, max_updates - done)
            if remaining <= 0:
                break
            n = min(rc.log_every, remaining)
            t0 = time.perf_counter()
            ts, means = run(ts, n)
            means = jax.device_get(means)  # the one fetch of the chunk's metrics
            seconds = time.perf_counter() - t0
            done = int(ts.update[0])
            env_steps = int(ts.env_steps[0])
            finished = env_steps >= setup.total_env_steps or (
                max_updates is not None and done >= max_updates
            )
            scores = None
            if (rc.eval_every and done % rc.eval_every < n) or finished:
                scores = jax.device_get(evaluate(ts.actor_params, eval_keys))
            env_rate = n * trainer.steps_per_update * num / seconds
            for i, s in enumerate(seed_list):
                seed_means = {k: float(v[i]) for k, v in means.items()}
                check_finite(
                    {k: v for k, v in seed_means.items() if not k.startswith("episode/")},
                    f"seed {s} update {done}",
                )
                record = {
                    "update": done,
                    "env_steps": env_steps,
                    "phase": 0,
                    "seed": s,
                    "seeds_in_batch": num,
                    "agent_steps_per_s": env_rate * trainer.num_agents,
                    "env_steps_per_s": env_rate,
                    "seconds": seconds,
                    **seed_means,
                }
                if scores is not None:
                    record.update({f"eval/{k}": float(np.mean(v[i])) for k, v in scores.items()})
                    evals[i].append(record.get(f"eval/{lead}", float("nan")))
                    record["collapsed"] = collapsed(evals[i])
                logs[i].write(record)
                tbs[i].scalars(done, {k: v for k, v in record.items() if k != "update"})
            params = {"actor": ts.actor_params, "critic": ts.critic_params}
            for i, s in enumerate(seed_list):
                check_finite(jax.tree_util.tree_map(lambda x, i=i: x[i], params), f"seed {s}")
            bar.update(
                env_steps * num,
                {
                    "rate": env_rate,
                    "return": float(np.nanmean(means.get("episode/return", [np.nan]))),
                    lead: float(np.nanmean(means.get(f"episode/{lead}", [np.nan]))),
                    "collapsed": float(sum(collapsed(e) for e in evals)),
                },
            )
            if done % ckpt_every == 0 or finished:
                meta = {"update": done, "env_steps": env_steps, "phase": 0}
                for i, c in enumerate(ckpts):
                    c.save(done, jax.tree_util.tree_map(lambda x, i=i: x[i], ts), meta)
    return run_dirs


__all__ = ["COLLAPSE_METRIC_MIN", "SEED_DIR", "collapsed", "parse_seeds", "train_seeds"]
