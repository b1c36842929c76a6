"""The exported actor's shape: :func:`actor_spec` asks the actor to describe itself, and the
parameter-tree helpers every other export module reads the weights with."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from stigmax.nets.description import (
    DESCRIBED_ENCODERS,
    HEADS,
    ActorDescription,
    NotExportable,
)

ActorSpec = ActorDescription
"""The old name of :class:`stigmax.nets.description.ActorDescription`, kept for callers."""
ENCODERS = DESCRIBED_ENCODERS
"""The trunk encoders export builds (``cnn`` is refused)."""

__all__ = ["ENCODERS", "HEADS", "ActorSpec", "ExportError", "actor_spec", "layers", "to_numpy"]


class ExportError(RuntimeError):
    """An export that failed its checks (int8 too far from float, float ONNX not matching flax)
    or an actor that is not exportable."""


def actor_spec(actor: Any, obs_dim: int, action_space: Any = None) -> ActorDescription:
    """The :class:`ActorDescription` of an actor module for observations of ``obs_dim``:
    ``actor.describe(obs_dim, action_space)``.

    Exportable actors are those with a ``describe`` method: :class:`stigmax.nets.Actor` (MLP or
    graph encoder, GRU or not; categorical, or Gaussian with ``action_space`` the env's Box for the
    bounds its mean is clipped to; a graph encoder's ``obs_dim`` fixes the model's swarm size ``N``,
    so pass another swarm's width to build its model), DDPG's ``DeterministicActor`` and SAC's
    ``SquashedGaussianActor`` (their own bounds).

    Raises:
        ExportError: for an actor without ``describe`` or one that is not exportable (a
            convolutional encoder, a graph-encoder ``obs_dim`` that is not ``local_dim + msg_dim +
            3N``, a Gaussian actor without a matching Box); before anything is built or written.
    """
    describe = getattr(actor, "describe", None)
    if not callable(describe):
        raise ExportError(
            f"actors of class {type(actor).__name__} are not exportable: ONNX export builds "
            "actors that describe themselves (describe(obs_dim, action_space)): "
            "stigmax.nets.Actor (MAPPO/IPPO), DDPG's DeterministicActor and SAC's "
            "SquashedGaussianActor"
        )
    try:
        spec = describe(int(obs_dim), action_space)
    except NotExportable as err:
        raise ExportError(str(err)) from err
    if not isinstance(spec, ActorDescription):
        raise ExportError(
            f"{type(actor).__name__}.describe returned {type(spec).__name__}, not an "
            "ActorDescription"
        )
    return spec


def layers(params: Mapping[str, Any]) -> tuple[Any, Any, Any]:
    """``(torso, rnn or None, head Dense)`` params of an exportable actor, with or without the
    ``"params"`` level: :class:`stigmax.nets.Actor` (``trunk``/``head``), DDPG's actor
    (``torso``/``head``) or SAC's (``torso``/``mean_head``)."""
    p = params.get("params", params)
    if "trunk" in p and "head" in p:
        return p["trunk"]["torso"], p["trunk"].get("rnn"), p["head"]["Dense_0"]
    if "torso" in p and "head" in p:
        return p["torso"], None, p["head"]
    if "torso" in p and "mean_head" in p:
        return p["torso"], None, p["mean_head"]
    raise ValueError(
        f"not actor parameters: expected keys 'trunk' and 'head' (Actor), 'torso' and 'head' "
        f"(DDPG) or 'torso' and 'mean_head' (SAC), got {sorted(p)} (pass train_state.actor_params)"
    )


def f32(x: Any) -> np.ndarray:
    """``x`` as a float32 numpy array."""
    return np.asarray(x, np.float32)


def to_numpy(params: Any) -> Any:
    """A parameter tree on the host as float32 numpy arrays."""
    import jax

    return jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), jax.device_get(params))
