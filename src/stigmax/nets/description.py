"""What an exported graph needs to know about an actor network: :class:`ActorDescription`.

Each exportable actor class builds its own description (``actor.describe(obs_dim, action_space)``),
so consumers such as :mod:`stigmax.export` read the network's shape without importing actor classes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from stigmax.core.spaces import Box

HEADS = ("categorical", "gaussian", "tanh")
"""The action heads a description names: ``categorical`` ((Multi)Discrete logits and their argmax),
``gaussian`` (a MAPPO/IPPO Box actor: the mean, clipped) and ``tanh`` (DDPG and SAC: ``center +
half · tanh(head)``, clipped)."""
DESCRIBED_ENCODERS = ("mlp", "gcn")
"""The trunk encoders a description covers (a ``cnn`` actor is not describable)."""

__all__ = [
    "DESCRIBED_ENCODERS",
    "HEADS",
    "ActorDescription",
    "NotExportable",
    "box_bounds",
    "tanh_mlp_description",
]


class NotExportable(ValueError):
    """An actor that cannot be described for export (a convolutional encoder, a graph layout that
    does not fit the observation width, a Gaussian head without its Box), with the reason."""


@dataclasses.dataclass(frozen=True)
class ActorDescription:
    """The shape of one actor network's step, as an exported graph needs it.

    Attributes:
        obs_dim: observation width.
        hidden: MLP width and GRU state size (the last MLP width for DDPG/SAC actors).
        mlp_layers: Dense blocks before the GRU (or the head); message rounds for ``gcn``.
        activation: ``relu``, ``tanh``, ``elu`` or ``gelu`` (flax's tanh approximation).
        layer_norm: LayerNorms on the input, after each block and on the GRU output.
        recurrent: whether a GRU follows the MLP.
        nvec: choices per sub-action (categorical head; empty for a continuous one).
        head: one of :data:`HEADS`.
        low, high: the Box's bounds, flattened, one per action dimension (continuous heads; may be
            infinite for ``gaussian``).
        action_shape: the Box's shape (continuous heads); ``prod`` of it is ``len(low)``.
        widths: the MLP's widths where they differ from ``(hidden,) * mlp_layers`` (DDPG/SAC).
        encoder: one of :data:`DESCRIBED_ENCODERS`: ``mlp`` (``mlp_layers`` Dense blocks) or
            ``gcn`` (a :class:`stigmax.nets.GraphEncoder` of ``mlp_layers`` message rounds of width
            ``hidden``).
        graph_layout: ``gcn`` only: ``(local_dim, msg_dim, N)`` with ``N`` the model's fixed swarm
            size; ``obs_dim`` must be ``local_dim + msg_dim + 3N``.

    Raises:
        ValueError: on construction, for fields that do not describe one network.
    """

    obs_dim: int
    hidden: int
    mlp_layers: int
    activation: str
    layer_norm: bool
    recurrent: bool
    nvec: tuple[int, ...] = ()
    head: str = "categorical"
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()
    action_shape: tuple[int, ...] = ()
    widths: tuple[int, ...] = ()
    encoder: str = "mlp"
    graph_layout: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise ValueError(f"unknown head {self.head!r}; allowed: {', '.join(HEADS)}")
        if self.encoder not in DESCRIBED_ENCODERS:
            allowed = ", ".join(DESCRIBED_ENCODERS)
            raise ValueError(f"unknown encoder {self.encoder!r}; allowed: {allowed}")
        if self.encoder == "gcn":
            self._check_graph()
        elif self.graph_layout:
            raise ValueError(f"graph_layout is for encoder 'gcn', not {self.encoder!r}")
        if self.continuous:
            if not self.low or len(self.low) != len(self.high):
                raise ValueError(
                    f"a {self.head} head needs low and high of one length, got "
                    f"{len(self.low)} and {len(self.high)}"
                )
            if not all(h >= lo for lo, h in zip(self.low, self.high, strict=True)):
                raise ValueError(f"Box bounds need high >= low, got {self.low} and {self.high}")
        elif not self.nvec:
            raise ValueError("a categorical head needs nvec")

    def _check_graph(self) -> None:
        layout = tuple(self.graph_layout)
        if len(layout) != 3 or any(int(s) < 1 for s in layout):
            raise ValueError(
                f"a gcn spec needs graph_layout (local_dim, msg_dim, N), three positive "
                f"sizes; got {layout!r}"
            )
        local_dim, msg_dim, n = layout
        if self.obs_dim != local_dim + msg_dim + 3 * n:
            raise ValueError(
                f"a gcn spec's obs_dim must be local_dim + msg_dim + 3N = {local_dim} + "
                f"{msg_dim} + 3*{n} = {local_dim + msg_dim + 3 * n}, got {self.obs_dim}"
            )
        if self.mlp_layers < 1:
            raise ValueError(f"a gcn spec needs >= 1 message round, got {self.mlp_layers}")

    @property
    def continuous(self) -> bool:
        """Whether the model outputs a Box action (``gaussian`` or ``tanh`` head)."""
        return self.head != "categorical"

    @property
    def num_agents(self) -> int | None:
        """The fixed swarm size ``N`` of a ``gcn`` model's rows; None (any batch) for an MLP."""
        return int(self.graph_layout[2]) if self.encoder == "gcn" else None

    @property
    def state_size(self) -> int:
        """Width of ``h_in``/``h_out``: ``hidden`` when recurrent, 0 when feed-forward."""
        return self.hidden if self.recurrent else 0

    @property
    def num_logits(self) -> int:
        """Width of the concatenated ``logits`` output (0 for a continuous head)."""
        return int(sum(self.nvec))

    @property
    def action_dim(self) -> int:
        """Width of the ``actions`` output: ``K`` sub-actions, or ``D`` Box dimensions."""
        return len(self.low) if self.continuous else len(self.nvec)

    @property
    def mlp_widths(self) -> tuple[int, ...]:
        """The MLP blocks' widths."""
        return self.widths or (self.hidden,) * self.mlp_layers


def box_bounds(
    space: Any, dim: int
) -> tuple[tuple[float, ...], tuple[float, ...], tuple[int, ...]]:
    """Flattened ``(low, high, shape)`` of a Box ``space`` with ``dim`` entries.

    Raises:
        NotExportable: if ``space`` is not a Box of ``dim`` entries.
    """
    if not isinstance(space, Box):
        raise NotExportable(
            f"a Gaussian actor over {dim} action dimensions needs the env's Box action space for "
            f"its bounds; got {space!r} (pass action_space=env.action_space())"
        )
    shape = tuple(int(n) for n in space.shape)
    low = np.broadcast_to(np.asarray(space.low, np.float32), shape).reshape(-1)
    high = np.broadcast_to(np.asarray(space.high, np.float32), shape).reshape(-1)
    if low.size != dim:
        raise NotExportable(
            f"the actor's Gaussian head has {dim} action dimensions but the Box {shape} has "
            f"{low.size}"
        )
    return tuple(float(x) for x in low), tuple(float(x) for x in high), shape


def tanh_mlp_description(
    owner: str,
    obs_dim: int,
    hidden: Sequence[int],
    activation: str,
    layer_norm: bool,
    low: Sequence[float],
    high: Sequence[float],
) -> ActorDescription:
    """The description of a feed-forward MLP actor with a ``tanh`` head rescaled onto its own Box
    ``[low, high]`` (DDPG's and SAC's actors; ``owner`` names the class in errors).

    Raises:
        NotExportable: for an MLP without hidden layers.
    """
    widths = tuple(int(w) for w in hidden)
    if not widths:
        raise NotExportable(f"{owner} without hidden layers is not exportable")
    low = tuple(float(x) for x in low)
    return ActorDescription(
        obs_dim=int(obs_dim),
        hidden=widths[-1],
        mlp_layers=len(widths),
        activation=str(activation),
        layer_norm=bool(layer_norm),
        recurrent=False,
        head="tanh",
        low=low,
        high=tuple(float(x) for x in high),
        action_shape=(len(low),),
        widths=widths,
    )
