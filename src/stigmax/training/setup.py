"""A validated train config turned into objects: one env and trainer per curriculum phase."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax

from stigmax.algos import curriculum as cur
from stigmax.algos.base import Trainer, TrainState, build_trainer, get_algorithm
from stigmax.core import params as P
from stigmax.core.env import MultiAgentEnv
from stigmax.core.registry import make
from stigmax.training.config import RunConfig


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
    if not isinstance(algorithm, str):
        raise ValueError(f"train config: 'algorithm' must be a name string, got {algorithm!r}")
    algo_entry = get_algorithm(algorithm)
    make_config = algo_entry.make_config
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
            trainer = build_trainer(algo_entry, env, phase_algo, part)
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
