"""The trainer interface every algorithm implements, and the algorithm registry.

A new algorithm is one module that defines a trainer class and its config builder and calls
:func:`register_algorithm` once; ``stigmax train`` (``algorithm: NAME``), experiments and export
then find it. Built-in algorithms are the modules of :mod:`stigmax.algos`; other installed packages
add theirs through the ``stigmax.algorithms`` entry-point group (see ``docs/extending.md``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import jax

from stigmax.core.env import MultiAgentEnv
from stigmax.core.registry import import_plugins

Array = jax.Array

ENTRY_POINT_GROUP = "stigmax.algorithms"
BUILTIN_PACKAGE = "stigmax.algos"


@runtime_checkable
class TrainState(Protocol):
    """What the training loop reads of a trainer's state (a ``flax.struct`` dataclass)."""

    update: Array  # () int: updates done
    env_steps: Array  # () int: env steps collected
    key: Array  # PRNG key of the next update
    actor_params: Any
    critic_params: Any
    curriculum: Any  # the curriculum position; ``.complete`` once the phase's last stage promotes

    def replace(self, **changes: Any) -> TrainState:
        """A copy with ``changes`` applied."""
        ...


@runtime_checkable
class Trainer(Protocol):
    """A jittable trainer for one env, config and curriculum phase.

    The training loop (:func:`stigmax.training`) calls ``init`` once, then ``run`` in chunks
    of updates between which it logs, evaluates ``actor`` with ``actor_params`` and checkpoints the
    whole state; at a curriculum phase switch it carries ``CARRIED_FIELDS`` into the next phase's
    trainer. Export asks ``actor.describe(obs_dim, action_space)`` for the network's description.
    """

    CARRIED_FIELDS: tuple[str, ...]
    """State fields a phase switch keeps (parameters, optimiser and normaliser states, buffers)."""
    actor: Any  # the flax actor module (its ``describe`` method feeds export)
    num_agents: int
    steps_per_update: int  # env steps one update collects (over all envs)
    tables: Any  # the compiled curriculum (``num_stages``)

    def init(self, key: Array) -> TrainState:
        """The first train state."""
        ...

    def run(self, state: TrainState, num_updates: int) -> tuple[TrainState, dict[str, Array]]:
        """``num_updates`` updates (a ``lax.scan``); metrics stacked per update."""
        ...

    def stage_params(self, stage: Array) -> Any:
        """The env params of curriculum stage ``stage`` (evaluation uses the last one)."""
        ...


@dataclass(frozen=True)
class Algorithm:
    """A registered algorithm: its trainer class and how its config is built from overrides."""

    name: str
    trainer: Callable[..., Trainer]
    """``trainer(env, config, curriculum_phase)``: the trainer of one phase."""
    make_config: Callable[[Mapping[str, Any]], Any]
    """``make_config(overrides)``: the validated config (unknown keys and bad values raise)."""
    description: str = ""


_ALGORITHMS: dict[str, Algorithm] = {}
_loaded = False


def register_algorithm(
    name: str,
    trainer: Callable[..., Trainer],
    make_config: Callable[[Mapping[str, Any]], Any],
    description: str = "",
) -> None:
    """Makes ``algorithm: name`` in a train config build ``trainer`` with ``make_config``.

    Raises:
        ValueError: for an empty name or one already registered to another trainer.
    """
    if not name or not name.isidentifier() or name != name.lower():
        raise ValueError(f"algorithm name {name!r} must be a lower-case identifier")
    old = _ALGORITHMS.get(name)
    if old is not None and old.trainer is not trainer:
        raise ValueError(f"algorithm {name!r} is already registered to {old.trainer!r}")
    _ALGORITHMS[name] = Algorithm(name, trainer, make_config, description)


def load_algorithms() -> None:
    """Imports the built-in algorithm modules and the installed entry points, once.

    Raises:
        ImportError: an algorithm module failed to import (named in the message).
    """
    global _loaded
    if _loaded:
        return
    _loaded = True
    try:
        import_plugins(BUILTIN_PACKAGE, ENTRY_POINT_GROUP, "algorithm", packages_only=False)
    except BaseException:
        _loaded = False
        raise


def get_algorithm(name: str) -> Algorithm:
    """The registered algorithm ``name``.

    Raises:
        ValueError: for an unknown name, listing the registered ones.
    """
    load_algorithms()
    if name not in _ALGORITHMS:
        raise ValueError(
            f"train config: 'algorithm' = {name!r} is not one of {', '.join(sorted(_ALGORITHMS))}"
        )
    return _ALGORITHMS[name]


def list_algorithms() -> list[str]:
    """The registered algorithm names, sorted."""
    load_algorithms()
    return sorted(_ALGORITHMS)


def build_trainer(algorithm: Algorithm, env: MultiAgentEnv, config: Any, phase: Any) -> Trainer:
    """``algorithm.trainer(env, config, phase)``, checked against the :class:`Trainer` protocol.

    Raises:
        TypeError: naming the missing members when the trainer does not implement the protocol.
    """
    trainer = algorithm.trainer(env, config, phase)
    members = ("CARRIED_FIELDS", "actor", "num_agents", "steps_per_update", "tables")
    missing = [m for m in (*members, "init", "run", "stage_params") if not hasattr(trainer, m)]
    if missing:
        raise TypeError(
            f"algorithm {algorithm.name!r}: its trainer {type(trainer).__name__} lacks "
            f"{', '.join(missing)} of the stigmax.algos.base.Trainer protocol"
        )
    return trainer
