"""Curricula: stages of env params promoted by a metric over a window or by a step budget.

Stages are traced param overrides stacked along a leading axis and indexed inside ``jit``, so the
whole curriculum runs in one compiled program and resumes exactly; consecutive stages with the same
static config form a *phase* (:func:`split_phases`), compiled once. Rules: ``docs/training.md``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from stigmax.core.env import MultiAgentEnv
from stigmax.core.params import unknown_key_message

Array = jax.Array

RETURN_METRIC = "return"
"""Name of the episode return (sum of rewards over agents and steps) among promotion metrics."""


@dataclasses.dataclass(frozen=True)
class Stage:
    """One curriculum stage.

    Attributes:
        name: label for logs.
        params: env param overrides of this stage (traced params only; static config is shared).
        metric: episode metric that promotes (an ``info["metrics"]`` key or ``"return"``), or None.
        threshold: promotion threshold of ``metric``'s windowed mean.
        budget: environment steps (summed over parallel envs) after which the stage promotes; 0 = none.
        env_config: static env overrides of this stage's phase (merged onto the run's env_config).
        num_envs: parallel environments of this stage's phase; 0 = the trainer's ``num_envs``.
    """

    name: str
    params: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    metric: str | None = None
    threshold: float | None = None
    budget: int = 0
    env_config: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    num_envs: int = 0

    @property
    def phase_key(self) -> tuple:
        """What a phase shares: the static env overrides and the number of environments."""
        return (tuple(sorted(self.env_config.items())), self.num_envs)

    def __post_init__(self) -> None:
        if (self.metric is None) != (self.threshold is None):
            raise ValueError(
                f"curriculum stage '{self.name}': 'metric' and 'threshold' go together, got "
                f"metric={self.metric!r}, threshold={self.threshold!r}"
            )
        if int(self.budget) < 0:
            raise ValueError(
                f"curriculum stage '{self.name}': 'budget' = {self.budget} must be >= 0"
            )
        if int(self.num_envs) < 0:
            raise ValueError(
                f"curriculum stage '{self.name}': 'num_envs' = {self.num_envs} must be >= 0"
            )


_STAGE_KEYS = ("name", "params", "metric", "threshold", "budget", "env_config", "num_envs")


@dataclasses.dataclass(frozen=True)
class Curriculum:
    """An ordered list of stages and the episode window their metric thresholds average over."""

    stages: tuple[Stage, ...]
    window: int = 20

    def __post_init__(self) -> None:
        if not self.stages:
            raise ValueError("curriculum: 'stages' must list at least one stage")
        if self.window < 1:
            raise ValueError(f"curriculum: 'window' = {self.window} must be >= 1")

    @classmethod
    def single(cls, params: Mapping[str, Any] | None = None) -> Curriculum:
        """A one-stage curriculum: plain training on one configuration."""
        return cls(stages=(Stage(name="main", params=dict(params or {})),), window=1)

    @classmethod
    def from_dict(cls, spec: Mapping[str, Any]) -> Curriculum:
        """Builds a curriculum from its YAML form ``{window: int, stages: [{name, params, ...}]}``."""
        allowed = ("window", "stages")
        for key in spec:
            if key not in allowed:
                raise ValueError(unknown_key_message("curriculum", key, allowed))
        raw = spec.get("stages")
        if not isinstance(raw, Sequence) or isinstance(raw, (str, bytes)) or not raw:
            raise ValueError(f"curriculum: 'stages' must be a non-empty list, got {raw!r}")
        stages = []
        for i, item in enumerate(raw):
            if not isinstance(item, Mapping):
                raise ValueError(f"curriculum: stage {i} must be a mapping, got {item!r}")
            for key in item:
                if key not in _STAGE_KEYS:
                    raise ValueError(unknown_key_message(f"curriculum stage {i}", key, _STAGE_KEYS))
            params = item.get("params") or {}
            env_config = item.get("env_config") or {}
            for field, value in (("params", params), ("env_config", env_config)):
                if not isinstance(value, Mapping):
                    raise ValueError(
                        f"curriculum stage {i}: '{field}' must be a mapping, got {value!r}"
                    )
            threshold = item.get("threshold")
            stages.append(
                Stage(
                    name=str(item.get("name", f"stage{i}")),
                    params=dict(params),
                    metric=item.get("metric"),
                    threshold=None if threshold is None else float(threshold),
                    budget=int(item.get("budget", 0)),
                    env_config=dict(env_config),
                    num_envs=int(item.get("num_envs", 0)),
                )
            )
        return cls(stages=tuple(stages), window=int(spec.get("window", 20)))

    def to_dict(self) -> dict[str, Any]:
        """The YAML form (inverse of :meth:`from_dict`)."""
        return {
            "window": self.window,
            "stages": [
                {
                    "name": s.name,
                    "params": dict(s.params),
                    "metric": s.metric,
                    "threshold": s.threshold,
                    "budget": s.budget,
                    "env_config": dict(s.env_config),
                    "num_envs": s.num_envs,
                }
                for s in self.stages
            ],
        }


def split_phases(curriculum: Curriculum) -> list[Curriculum]:
    """Cuts a curriculum into phases: runs of consecutive stages with the same static settings."""
    phases: list[list[Stage]] = []
    for stage in curriculum.stages:
        if phases and phases[-1][-1].phase_key == stage.phase_key:
            phases[-1].append(stage)
        else:
            phases.append([stage])
    return [Curriculum(stages=tuple(p), window=curriculum.window) for p in phases]


@struct.dataclass
class CurriculumTables:
    """The curriculum compiled against one env: stacked params and per-stage promotion rules."""

    params: Any  # env params pytree, every leaf (S, ...)
    metric_index: (
        Array  # (S,) int32 column of the promotion metric in the episode record, -1 = none
    )
    threshold: Array  # (S,) float32
    budget: Array  # (S,) int32 env steps, 0 = none
    window: int = struct.field(pytree_node=False)
    metric_names: tuple[str, ...] = struct.field(pytree_node=False)
    stage_names: tuple[str, ...] = struct.field(pytree_node=False)

    @property
    def num_stages(self) -> int:
        return len(self.stage_names)

    def stage_params(self, stage: Array) -> Any:
        """The env params of ``stage`` (a traced int), as a params pytree of scalars."""
        return jax.tree_util.tree_map(lambda x: x[stage], self.params)


def compile_curriculum(
    curriculum: Curriculum, env: MultiAgentEnv, metric_names: Sequence[str]
) -> CurriculumTables:
    """Validates every stage against ``env`` and stacks the stages' params.

    Args:
        curriculum: the stages.
        env: the env (its default params are the base each stage's overrides apply to).
        metric_names: the columns of the per-episode record the trainer keeps (env metrics plus
            ``"return"``), in order.

    Raises:
        ValueError: for an unknown param key or bad value (named, with the stage), or an unknown metric.
    """
    metric_names = tuple(metric_names)
    stage_params, index, thresholds, budgets = [], [], [], []
    for i, stage in enumerate(curriculum.stages):
        try:
            stage_params.append(env.replace_params(None, **dict(stage.params)))
        except ValueError as err:
            raise ValueError(f"curriculum stage {i} ('{stage.name}'): {err}") from None
        if stage.metric is not None and stage.metric not in metric_names:
            raise ValueError(
                f"curriculum stage {i} ('{stage.name}'): unknown metric '{stage.metric}'; allowed: "
                f"{', '.join(metric_names)}"
            )
        index.append(-1 if stage.metric is None else metric_names.index(stage.metric))
        thresholds.append(0.0 if stage.threshold is None else stage.threshold)
        budgets.append(stage.budget)
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack(xs)), *stage_params)
    return CurriculumTables(
        params=stacked,
        metric_index=jnp.asarray(index, jnp.int32),
        threshold=jnp.asarray(thresholds, jnp.float32),
        budget=jnp.asarray(budgets, jnp.int32),
        window=curriculum.window,
        metric_names=metric_names,
        stage_names=tuple(s.name for s in curriculum.stages),
    )


@struct.dataclass
class CurriculumState:
    """Where training is in the curriculum; part of the train state, so checkpoints carry it."""

    stage: Array  # () int32
    stage_steps: Array  # () int32 env steps run in this stage
    buffer: Array  # (W, M) float32 ring buffer of the last W finished episodes' records
    count: Array  # () int32 episodes finished in this stage (saturates at W for the mean)
    cursor: Array  # () int32 next ring-buffer row
    complete: Array  # () bool the last stage met its promotion rule: the phase is done


def init_curriculum_state(tables: CurriculumTables) -> CurriculumState:
    """Stage 0, empty window."""
    return CurriculumState(
        stage=jnp.zeros((), jnp.int32),
        stage_steps=jnp.zeros((), jnp.int32),
        buffer=jnp.zeros((tables.window, len(tables.metric_names)), jnp.float32),
        count=jnp.zeros((), jnp.int32),
        cursor=jnp.zeros((), jnp.int32),
        complete=jnp.zeros((), bool),
    )


def record_episodes(state: CurriculumState, records: Array, done: Array) -> CurriculumState:
    """Appends the rows of ``records (K, M)`` where ``done (K,)`` to the ring buffer, in order."""
    window = state.buffer.shape[0]
    done = done.astype(jnp.int32)
    offsets = jnp.cumsum(done) - done  # position among this batch's finished episodes
    rows = (state.cursor + offsets) % window
    # Unfinished rows are sent to an out-of-bounds index and dropped by the scatter.
    rows = jnp.where(done > 0, rows, window)
    buffer = state.buffer.at[rows].set(records, mode="drop")
    total = jnp.sum(done)
    return state.replace(
        buffer=buffer,
        count=jnp.minimum(state.count + total, window),
        cursor=(state.cursor + total) % window,
    )


def windowed_mean(state: CurriculumState, column: Array) -> Array:
    """Mean of one record column over the finished episodes in the window (NaN when none)."""
    window = state.buffer.shape[0]
    valid = jnp.arange(window) < state.count
    values = jnp.take(state.buffer, jnp.maximum(column, 0), axis=1)
    total = jnp.sum(jnp.where(valid, values, 0.0))
    return jnp.where(state.count > 0, total / jnp.maximum(state.count, 1), jnp.nan)


def stage_done(state: CurriculumState, tables: CurriculumTables) -> Array:
    """Whether the current stage met its promotion rule (see the module docstring)."""
    stage = state.stage
    column = tables.metric_index[stage]
    full = state.count >= tables.window
    by_metric = (column >= 0) & full & (windowed_mean(state, column) >= tables.threshold[stage])
    budget = tables.budget[stage]
    by_budget = (budget > 0) & (state.stage_steps >= budget)
    return by_metric | by_budget


def should_promote(state: CurriculumState, tables: CurriculumTables) -> Array:
    """Whether to move to the next stage: the stage is done and is not the phase's last."""
    return stage_done(state, tables) & (state.stage < tables.num_stages - 1)


def mark_complete(state: CurriculumState, tables: CurriculumTables) -> CurriculumState:
    """Sets ``complete`` once the last stage is done; the runner then starts the next phase."""
    last = state.stage >= tables.num_stages - 1
    return state.replace(complete=state.complete | (last & stage_done(state, tables)))


def advance(state: CurriculumState, promote: Array) -> CurriculumState:
    """Moves to the next stage where ``promote``, clearing the window and the step count."""
    return jax.tree_util.tree_map(
        lambda fresh, old: jnp.where(promote, fresh, old),
        state.replace(
            stage=state.stage + 1,
            stage_steps=jnp.zeros_like(state.stage_steps),
            buffer=jnp.zeros_like(state.buffer),
            count=jnp.zeros_like(state.count),
            cursor=jnp.zeros_like(state.cursor),
        ),
        state,
    )


def step_curriculum(
    state: CurriculumState, tables: CurriculumTables, records: Array, done: Array, steps: int
) -> tuple[CurriculumState, Array]:
    """One trainer update's bookkeeping: the finished episodes enter the window, the stage's step
    count grows by ``steps``, and the stage is promoted when due. Returns ``(state, promote)``;
    the trainer restarts its envs under the new stage's params where ``promote``."""
    state = record_episodes(state, records, done)
    state = state.replace(stage_steps=state.stage_steps + steps)
    promote = should_promote(state, tables)
    state = mark_complete(state, tables)
    return advance(state, promote), promote


def episode_records(names: Sequence[str], metrics: Mapping[str, Array], ep_return: Array) -> Array:
    """``(E, M)``: each env's episode metrics in ``names`` order, the return so far last (the
    :data:`RETURN_METRIC` that ``names`` ends with): what :func:`step_curriculum` and
    :func:`episode_means` read."""
    return jnp.stack([metrics[k] for k in names[:-1]] + [ep_return], axis=1)


def episode_means(names: Sequence[str], records: Array, done: Array) -> dict[str, Array]:
    """``episode/NAME``: the mean of each metric over the episodes that finished (NaN if none)."""
    n_done = jnp.sum(done)
    sums = jnp.sum(jnp.where(done[:, None], records, 0.0), axis=0)
    return {
        f"episode/{name}": jnp.where(n_done > 0, sums[i] / jnp.maximum(n_done, 1), jnp.nan)
        for i, name in enumerate(names)
    }
