"""The training runner behind ``stigmax train``: config → run directory → checkpoints → policy.

A train config is a YAML mapping, every key validated::

    env: foraging-v0            # registered env id
    algorithm: mappo            # mappo (MAPPO/IPPO, stigmax.algos.mappo), sac (stigmax.algos.sac)
                                #   or ddpg (stigmax.algos.ddpg)
    env_config: {...}           # make(env, **env_config): static config and default params
    algo: {...}                 # the algorithm's config overrides (MAPPOConfig, SACConfig, DDPGConfig)
    curriculum: {window, stages: [{name, params, metric, threshold, budget}, ...]}   # optional
    run: {...}                  # RunConfig below: seed, logging, evaluation, checkpoints

``--set section.key=value`` overrides any entry (``--set algo.actor_lr=1e-3``; ``--set algorithm=sac``
takes a plain value, like ``env``). A run directory holds the
resolved ``config.yaml``, ``metrics.jsonl`` (one line per logged chunk of updates, plus evaluation
lines), TensorBoard events under ``tb/`` and orbax checkpoints under ``checkpoints/``. Checkpoints hold
the algorithm's whole train state (:class:`stigmax.algos.mappo.TrainState`: params, optimiser states,
value-normaliser moments, env states, hidden states, PRNG key, counters, curriculum position;
:class:`stigmax.algos.sac.TrainState` adds target critics, the temperature and the replay buffer,
:class:`stigmax.algos.ddpg.TrainState` target actor and critic and the buffer), so
``--resume`` continues exactly:
``N`` updates straight and ``N/2`` + resume + ``N/2`` give bit-identical parameters.

Training runs in jitted chunks of ``log_every`` updates; between chunks the host logs, checks for NaN
(stopping before any checkpoint is written), evaluates the greedy policy and checkpoints.
"""

from __future__ import annotations

import copy
import dataclasses
import datetime as _dt
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from stigmax.algos import curriculum as cur
from stigmax.algos import ddpg, mappo, sac
from stigmax.core import params as P
from stigmax.core.env import MultiAgentEnv
from stigmax.core.registry import make

CONFIG_FILE = "config.yaml"
CHECKPOINT_DIR = "checkpoints"
SECTIONS = ("env", "algorithm", "env_config", "algo", "curriculum", "run")
VALUE_SECTIONS = ("env", "algorithm")  # top-level keys that take a plain value, not a mapping

Trainer = mappo.MAPPO | sac.SAC | ddpg.DDPG
TrainState = mappo.TrainState | sac.TrainState | ddpg.TrainState
ALGORITHMS: dict[str, tuple[type, Any]] = {
    "mappo": (mappo.MAPPO, mappo.make_config),
    "sac": (sac.SAC, sac.make_config),
    "ddpg": (ddpg.DDPG, ddpg.make_config),
}
"""``algorithm`` name -> (trainer class, config builder from overrides)."""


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


# ------------------------------------------------------------------------------------------ config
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


@dataclasses.dataclass
class Phase:
    """One phase of a curriculum: its env (static config), trainer and stages."""

    name: str
    env: MultiAgentEnv
    trainer: Trainer


@dataclasses.dataclass
class Setup:
    """A validated config turned into objects: one env and trainer per curriculum phase."""

    config: dict[str, Any]
    phases: list[Phase]
    run: RunConfig
    total_env_steps: int

    @property
    def env(self) -> MultiAgentEnv:
        """The target env: the last phase's (what evaluation and ``load_policy`` use)."""
        return self.phases[-1].env

    @property
    def trainer(self) -> Trainer:
        """The last phase's trainer (its actor is the trained policy's network)."""
        return self.phases[-1].trainer


def build(config: Mapping[str, Any]) -> Setup:
    """Validates a merged config and builds the env, curriculum phases and trainers.

    Raises:
        ValueError: naming the section, key and allowed values of the first bad entry.
    """
    config = dict(config)
    env_id = config.get("env")
    if not isinstance(env_id, str):
        raise ValueError(f"train config: 'env' must be an env id string, got {env_id!r}")
    algorithm = config.get("algorithm", "mappo")
    if algorithm not in ALGORITHMS:
        raise ValueError(
            f"train config: 'algorithm' = {algorithm!r} is not one of {', '.join(ALGORITHMS)}"
        )
    trainer_cls, make_config = ALGORITHMS[algorithm]
    env_config = dict(config.get("env_config") or {})
    algo_over = dict(config.get("algo") or {})
    algo = make_config(algo_over)
    run = P.apply(RunConfig(), dict(config.get("run") or {}), "run")
    spec = config.get("curriculum")
    curriculum = cur.Curriculum.from_dict(spec) if spec else cur.Curriculum.single()
    phases = []
    for part in cur.split_phases(curriculum):
        first = part.stages[0]
        label = f"phase of stage '{first.name}'"
        try:
            env = make(env_id, **{**env_config, **dict(first.env_config)})
            phase_algo = algo
            if first.num_envs:
                phase_algo = make_config({**algo_over, "num_envs": first.num_envs})
            trainer = trainer_cls(env, phase_algo, part)
        except ValueError as err:
            if len(curriculum.stages) == 1:
                raise
            raise ValueError(f"curriculum {label}: {err}") from None
        phases.append(Phase(first.name, env, trainer))
    widths = {p.env.observation_space().shape for p in phases}
    if len(widths) > 1:
        raise ValueError(
            f"curriculum: every phase must give the same observation shape, got {sorted(widths)}"
        )
    _check_carry_shapes(phases)
    resolved = {
        "env": env_id,
        "algorithm": algorithm,
        "env_config": env_config,
        "algo": dataclasses.asdict(algo),
        "curriculum": curriculum.to_dict(),
        "run": dataclasses.asdict(run),
    }
    return Setup(resolved, phases, run, algo.total_env_steps)


def _check_carry_shapes(phases: list[Phase]) -> None:
    """Every phase switch carries the learning state over, so its shapes must agree between phases.

    Observation widths are checked above; what else can differ is the critic's input (a global
    state that grows with the agent slots) and, for SAC and DDPG, the replay buffer's rows.
    """
    if len(phases) < 2:
        return
    key = jax.random.PRNGKey(0)
    shapes = []
    for p in phases:
        state = jax.eval_shape(p.trainer.init, key)
        carried = {f: getattr(state, f) for f in p.trainer.CARRIED_FIELDS}
        shapes.append(jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), carried))
    for p, s in zip(phases[1:], shapes[1:], strict=True):
        if s != shapes[0]:
            raise ValueError(
                f"curriculum: phase of stage '{p.name}' changes the shape of the learning state "
                f"carried between phases ({', '.join(p.trainer.CARRIED_FIELDS)}); with a global "
                "critic the state's width follows num_agents: use a local critic input, or keep "
                "num_agents the same and vary the active agents (a traced param) instead"
            )


def transfer(old: TrainState, trainer: Trainer) -> TrainState:
    """The first state of a new phase: fresh envs and hidden states, the old phase's learning state.

    The trainer's ``CARRIED_FIELDS`` (parameters, optimiser states, value-normaliser moments; for SAC
    also target critics, temperature and the replay buffer; for DDPG target actor and critic and
    the buffer) and the counters carry over; the
    curriculum restarts at the phase's first stage. Deterministic in ``old`` (its key seeds the new
    environments), so a resumed run switches phases exactly as a straight one.
    """
    k_init, k_next = jax.random.split(old.key)
    fresh = jax.jit(trainer.init)(k_init)
    return fresh.replace(
        **{f: getattr(old, f) for f in trainer.CARRIED_FIELDS},
        key=k_next,
        update=old.update,
        env_steps=old.env_steps,
    )


# ------------------------------------------------------------------------------------------ running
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


def make_policy_evaluator(setup: Setup, episodes: int, deterministic: bool) -> Any:
    """``fn(actor_params, key) -> metrics``: the actor on the curriculum's last stage, compiled once.

    The actor parameters are a traced argument, so evaluating every ``eval_every`` updates reuses one
    compiled program instead of compiling the rollout again for each new set of weights.
    """
    from stigmax.policies.learned import LearnedPolicy
    from stigmax.rollout import make_evaluate

    trainer = setup.trainer
    last = jnp.asarray(trainer.tables.num_stages - 1, jnp.int32)
    env_params = jax.tree_util.tree_map(np.asarray, trainer.stage_params(last))
    horizon = int(env_params.max_steps)

    @jax.jit
    def evaluate(actor_params: Any, key: jax.Array) -> dict[str, jax.Array]:
        policy = LearnedPolicy(setup.env, trainer.actor, actor_params, deterministic)
        return make_evaluate(setup.env, policy, episodes, horizon)(key, env_params)

    return evaluate


def _check_no_resume_overrides(overrides: Mapping[str, Any]) -> None:
    bad = [k for k in overrides if not k.startswith("run.progress")]
    if bad:
        raise ValueError(
            f"--resume continues a run exactly and takes no overrides except run.progress; got "
            f"{', '.join(bad)}. Start a new run to change settings."
        )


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
        stigmax.runlog.NonFiniteError: a loss or parameter became NaN/inf (nothing is checkpointed).
    """
    from stigmax.checkpoint import Checkpointer
    from stigmax.fileio import atomic_write_text
    from stigmax.runlog import MetricsLog, Progress, TensorBoardLog, check_finite

    overrides = dict(overrides or {})
    if resume is not None:
        if config is not None:
            raise ValueError("give either a config or --resume RUN, not both")
        _check_no_resume_overrides(overrides)
        run_dir = Path(resume)
        if not (run_dir / CONFIG_FILE).is_file():
            raise ValueError(f"--resume {run_dir}: no {CONFIG_FILE} there; not a stigmax run")
        raw = yaml.safe_load((run_dir / CONFIG_FILE).read_text())
        raw = apply_overrides(raw, overrides)
    else:
        raw = (
            apply_overrides({**default_config(), **config}, overrides)
            if isinstance(config, Mapping)
            else load_config(config, overrides)
        )
        run_dir = None
    setup = build(raw)
    trainer, rc = setup.trainer, setup.run
    if run_dir is None:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = Path(out) if out is not None else Path("runs") / f"{setup.config['env']}-{stamp}"
        if (run_dir / CONFIG_FILE).exists():
            raise ValueError(
                f"{run_dir} already holds a run; use --resume {run_dir} or a new --out"
            )
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_dir / CONFIG_FILE, yaml.safe_dump(setup.config, sort_keys=False))

    evaluate = make_policy_evaluator(setup, rc.eval_episodes, rc.eval_deterministic)
    chunk = rc.log_every
    ckpt_every = -(-rc.checkpoint_every // chunk) * chunk
    runners: dict[int, Any] = {}
    key = jax.random.PRNGKey(rc.seed)

    with Checkpointer(run_dir / CHECKPOINT_DIR, max_to_keep=rc.keep_checkpoints) as ckpt:
        start = ckpt.latest_step() if resume is not None else None
        phase = 0
        if start is None:
            ts = jax.jit(setup.phases[0].trainer.init)(key)
        else:
            phase = int(ckpt.restore_metadata(start).get("phase", 0))
            template = jax.eval_shape(setup.phases[phase].trainer.init, key)
            ts, _ = ckpt.restore(template, start)
        log = MetricsLog(run_dir / "metrics.jsonl")
        if start is not None:
            log.truncate_after(start)
        with (
            log,
            TensorBoardLog(run_dir / "tb") as tb,
            Progress(
                setup.total_env_steps,
                initial=int(ts.env_steps),
                enabled=rc.progress,
                unit="env-steps",
                keys=("return", "food", "stage"),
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
                log.write(record)
                tb.scalars(done, {k: v for k, v in record.items() if k != "update"})
                bar.update(
                    int(ts.env_steps),
                    {
                        "rate": env_rate,
                        "return": means.get("episode/return", float("nan")),
                        "food": means.get("episode/food_delivered", float("nan")),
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


# ------------------------------------------------------------------------------------------ loading
def load_run(run: str | Path, step: int | None = None) -> tuple[Setup, TrainState]:
    """The setup and the train state of a run's checkpoint (latest by default)."""
    from stigmax.checkpoint import Checkpointer

    run_dir = Path(run)
    if not (run_dir / CONFIG_FILE).is_file():
        raise ValueError(f"{run_dir}: no {CONFIG_FILE}; not a stigmax run directory")
    setup = build(yaml.safe_load((run_dir / CONFIG_FILE).read_text()))
    with Checkpointer(run_dir / CHECKPOINT_DIR) as ckpt:
        phase = int(ckpt.restore_metadata(step).get("phase", 0))
        template = jax.eval_shape(setup.phases[phase].trainer.init, jax.random.PRNGKey(0))
        ts, _ = ckpt.restore(template, step)
    return setup, ts


def load_policy(
    run: str | Path,
    env: MultiAgentEnv | None = None,
    step: int | None = None,
    deterministic: bool = True,
) -> Any:
    """A trained policy from a run directory, acting like the scripted baselines.

    Args:
        run: the run directory written by :func:`train` / ``stigmax train``.
        env: the env to act in (default: the run's env). Its observation width must match, or
            the training width must be one of its ``observation_prefixes()`` (read as a prefix).
        step: checkpoint update to load (default: the latest).
        deterministic: greedy actions (default) or samples from the policy.

    Returns:
        A :class:`stigmax.policies.learned.LearnedPolicy`.
    """
    from stigmax.policies.learned import LearnedPolicy, observation_width_for

    setup, ts = load_run(run, step)
    env = setup.env if env is None else env
    want = int(setup.env.observation_space().shape[-1])
    width = observation_width_for(env, want, f"policy from {run}", setup.trainer.actor)
    return LearnedPolicy(env, setup.trainer.actor, ts.actor_params, deterministic, width)


def is_run_dir(path: str | Path) -> bool:
    """Whether ``path`` looks like a run directory (it holds a ``config.yaml``)."""
    return (Path(path) / CONFIG_FILE).is_file()
