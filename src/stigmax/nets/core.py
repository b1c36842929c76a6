"""Actors and critics: torso (MLP, CNN or graph) → optional GRU → head, in the call convention every
trainer uses (time-major sequences, an explicit carry, ``step`` for acting; ``docs/training.md``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from stigmax.nets.conv import (  # re-exported: the building blocks
    DEFAULT_CNN_CHANNELS,
    ENCODERS,
    Conv3x3,
    ConvEncoder,
    _check_chw,
    conv2d_same,
    max_pool_2x2,
)
from stigmax.nets.description import ActorDescription, NotExportable, box_bounds
from stigmax.nets.graph import (
    GraphEncoder,
    _check_graph_layout,
)
from stigmax.nets.heads import (  # re-exported: the building blocks
    LOG_STD_INIT,
    LOG_STD_MAX,
    LOG_STD_MIN,
    CategoricalHead,
    DiagGaussian,
    GaussianHead,
    MultiCategorical,
    ValueHead,
)
from stigmax.nets.layers import (  # re-exported: the building blocks
    INVALID_LOGIT,
    MLP,
    POLICY_GAIN,
    RELU_GAIN,
    VALUE_GAIN,
    activation_by_name,
    kernel_initializer,
    orthogonal,
)
from stigmax.nets.recurrent import (
    ResetGRU,
)

Array = jax.Array
Initializer = Callable[..., Array]


def _no_carry(batch: int) -> Array:
    return jnp.zeros((batch, 0), jnp.float32)


def initial_carry(batch: int, hidden: int, recurrent: bool) -> Array:
    """The carry a :class:`Trunk` starts from: zeros ``(batch, hidden)``, or ``(batch, 0)``."""
    return ResetGRU.initialize_carry(batch, hidden) if recurrent else _no_carry(batch)


class Trunk(nn.Module):
    """MLP, then a :class:`ResetGRU` when ``recurrent``: the body every actor and critic shares.

    Feed-forward trunks keep the recurrent call convention with an empty ``(B, 0)`` carry, so the
    trainer stores, chunks and resets hidden states the same way for both.

    Attributes:
        hidden: width of the MLP blocks and of the GRU state.
        mlp_layers: number of MLP blocks before the GRU (the reference's ``fc1`` plus ``layer_N = 1``).
        activation: MLP activation name.
        recurrent: whether a GRU follows the MLP.
        layer_norm: LayerNorm on the input, after each MLP block and on the GRU output (the
            reference's). Off, training runs about 3x faster on CPU, where XLA's LayerNorm backward
            costs several times the Dense layers around it; inputs must then be on a unit scale.
        encoder: ``mlp`` (the default), ``cnn``: a :class:`ConvEncoder` (convolution stages, then
            ``mlp_layers`` Dense blocks of width ``hidden``) in place of the MLP, for grid inputs, or
            ``gcn``: a :class:`GraphEncoder` (``mlp_layers`` message rounds of width ``hidden`` over
            the delivered communication graph), for graph envs; its rows must be whole swarms.
        obs_shape: ``(C, H, W)`` of the flattened input; required by ``cnn``, ignored otherwise.
        cnn_channels: output channels of the convolution stages (``cnn`` only).
        graph_layout: ``(local_dim, msg_dim, num_agents)`` of the rows; required by ``gcn`` only.
    """

    hidden: int = 64
    mlp_layers: int = 2
    activation: str = "relu"
    recurrent: bool = True
    layer_norm: bool = True
    encoder: str = "mlp"
    obs_shape: Sequence[int] = ()
    cnn_channels: Sequence[int] = DEFAULT_CNN_CHANNELS
    graph_layout: Sequence[int] = ()

    def setup(self) -> None:
        # The torso keeps the name `torso` for every encoder, so MLP parameter trees are unchanged.
        if self.encoder == "cnn":
            self.torso = ConvEncoder(
                _check_chw(self.obs_shape, "Trunk"),
                channels=tuple(self.cnn_channels),
                hidden=(self.hidden,) * self.mlp_layers,
                activation=self.activation,
                layer_norm=self.layer_norm,
            )
        elif self.encoder == "gcn":
            self.torso = GraphEncoder(
                _check_graph_layout(self.graph_layout, "Trunk"),
                hidden=self.hidden,
                layers=self.mlp_layers,
                activation=self.activation,
                layer_norm=self.layer_norm,
            )
        elif self.encoder == "mlp":
            self.torso = MLP(
                (self.hidden,) * self.mlp_layers,
                activation=self.activation,
                layer_norm=self.layer_norm,
                input_norm=self.layer_norm,
            )
        else:
            raise ValueError(
                f"Trunk: unknown encoder {self.encoder!r}; allowed: {', '.join(ENCODERS)}"
            )
        if self.recurrent:
            self.rnn = ResetGRU(self.hidden, layer_norm=self.layer_norm)

    def __call__(self, carry: Array, xs: Array, resets: Array) -> tuple[Array, Array]:
        """``carry (B, H), xs (T, B, F), resets (T, B) -> (carry, features (T, B, H))``."""
        h = self.torso(xs)
        if not self.recurrent:
            return carry, h
        return self.rnn(carry, h, resets)

    def step(self, carry: Array, x: Array, reset: Array) -> tuple[Array, Array]:
        """``carry (B, H), x (B, F), reset (B,) -> (carry, features (B, H))``."""
        h = self.torso(x)
        if not self.recurrent:
            return carry, h
        return self.rnn.step(carry, h, reset)

    def initialize_carry(self, batch: int) -> Array:
        """Zero carry ``(batch, hidden)``, or the empty ``(batch, 0)`` when feed-forward."""
        return initial_carry(batch, self.hidden, self.recurrent)


ActionDist = MultiCategorical | DiagGaussian
"""The action distributions an :class:`Actor` returns."""


def _trunk_of(module: nn.Module) -> Trunk:
    """The :class:`Trunk` an :class:`Actor` or :class:`Critic` builds from its own trunk fields."""
    return Trunk(
        module.hidden,
        module.mlp_layers,
        module.activation,
        module.recurrent,
        module.layer_norm,
        encoder=module.encoder,
        obs_shape=tuple(module.obs_shape),
        cnn_channels=tuple(module.cnn_channels),
        graph_layout=tuple(getattr(module, "graph_layout", ())),
    )


class Actor(nn.Module):
    """:class:`Trunk` → action head; one network shared by all agents.

    The head follows the action space: :class:`CategoricalHead` for a (Multi)Discrete one
    (``num_actions``), :class:`GaussianHead` for a Box (``continuous_dim``). ``continuous_dim`` is an
    added optional field, so actors built before it existed (``Actor(num_actions=...)``, their
    checkpoints and their export) are unchanged; the categorical parameter tree is the same as before.

    Attributes:
        num_actions: ``nvec`` of the (Multi)Discrete action space; empty for a continuous actor.
        hidden: width of the MLP blocks and of the GRU state.
        mlp_layers: number of MLP blocks before the GRU.
        activation: MLP activation name.
        recurrent: MLP → GRU → head when True, MLP → head when False.
        layer_norm: LayerNorms in the trunk (see :class:`Trunk`).
        continuous_dim: ``D`` of a Box action space (``prod(shape)``): a Gaussian head instead.
        log_std_init: the Gaussian head's initial log-std (ignored for a categorical head).
        encoder: ``mlp`` (default), ``cnn`` or ``gcn``, the trunk's encoder (see :class:`Trunk`).
        obs_shape: ``(C, H, W)`` of the flattened input, for ``cnn``.
        cnn_channels: channels of the convolution stages, for ``cnn``.
        graph_layout: ``(local_dim, msg_dim, num_agents)`` of the rows, for ``gcn``.
    """

    num_actions: Sequence[int] = ()
    hidden: int = 64
    mlp_layers: int = 2
    activation: str = "relu"
    recurrent: bool = True
    layer_norm: bool = True
    continuous_dim: int | None = None
    log_std_init: float = LOG_STD_INIT
    encoder: str = "mlp"
    obs_shape: Sequence[int] = ()
    cnn_channels: Sequence[int] = DEFAULT_CNN_CHANNELS
    graph_layout: Sequence[int] = ()

    @property
    def continuous(self) -> bool:
        """Whether this actor has a Gaussian head (a Box action space)."""
        return self.continuous_dim is not None

    def setup(self) -> None:
        self.trunk = _trunk_of(self)
        if self.continuous_dim is not None:
            if tuple(self.num_actions):
                raise ValueError(
                    "Actor: give either num_actions (discrete) or continuous_dim (Box), not both"
                )
            if int(self.continuous_dim) < 1:
                raise ValueError(f"Actor: continuous_dim must be >= 1, got {self.continuous_dim}")
            self.head = GaussianHead(int(self.continuous_dim), self.log_std_init)
        else:
            if not tuple(self.num_actions):
                raise ValueError("Actor: needs num_actions (discrete) or continuous_dim (Box)")
            self.head = CategoricalHead(self.num_actions)

    def __call__(
        self, carry: Array, obs: Array, resets: Array, action_mask: Array | None = None
    ) -> tuple[Array, ActionDist]:
        """``carry (B, H), obs (T, B, F), resets (T, B)[, mask (T, B, sum(n))] -> (carry, dist (T, B))``."""
        carry, h = self.trunk(carry, obs, resets)
        return carry, self.head(h, action_mask)

    def step(
        self, carry: Array, obs: Array, reset: Array, action_mask: Array | None = None
    ) -> tuple[Array, ActionDist]:
        """``carry (B, H), obs (B, F), reset (B,)[, mask (B, sum(n))] -> (carry, dist (B,))``."""
        carry, h = self.trunk.step(carry, obs, reset)
        return carry, self.head(h, action_mask)

    def initialize_carry(self, batch: int) -> Array:
        """The trunk's initial carry for ``batch`` rows."""
        return initial_carry(batch, self.hidden, self.recurrent)

    def describe(self, obs_dim: int, action_space: Any = None) -> ActorDescription:
        """This actor's :class:`~stigmax.nets.description.ActorDescription` for rows of ``obs_dim``.

        A Gaussian head needs ``action_space``, the env's Box, for the bounds its mean is clipped
        to. For ``gcn`` the width fixes the described swarm size ``N = (obs_dim - local_dim -
        msg_dim) / 3`` (the weights run on any ``N``).

        Raises:
            NotExportable: for a ``cnn`` encoder, a ``gcn`` layout that does not fit ``obs_dim``,
                or a Gaussian head without a matching Box.
        """
        graph: dict[str, Any] = {}
        if self.encoder == "gcn":
            layout = tuple(int(s) for s in self.graph_layout)
            if len(layout) != 3:
                raise NotExportable(
                    "a gcn actor needs graph_layout (local_dim, msg_dim, num_agents), "
                    f"got {layout!r}"
                )
            local_dim, msg_dim, _ = layout
            extra = int(obs_dim) - local_dim - msg_dim
            if extra < 3 or extra % 3:
                raise NotExportable(
                    f"a gcn actor with local_dim {local_dim} and msg_dim {msg_dim} needs "
                    "observations of width local_dim + msg_dim + 3N (N >= 1 agents), "
                    f"got {obs_dim}"
                )
            graph = dict(encoder="gcn", graph_layout=(local_dim, msg_dim, extra // 3))
        elif self.encoder != "mlp":
            kind = "convolutional" if self.encoder == "cnn" else f"{self.encoder!r}-encoder"
            raise NotExportable(
                f"{kind} policies are not exportable yet: this run's actor uses encoder "
                f"{self.encoder!r}; ONNX export builds MLP and graph-encoder (gcn) actors, with "
                "or without a GRU, only"
            )
        common = dict(
            obs_dim=int(obs_dim),
            hidden=int(self.hidden),
            mlp_layers=int(self.mlp_layers),
            activation=str(self.activation),
            layer_norm=bool(self.layer_norm),
            recurrent=bool(self.recurrent),
            **graph,
        )
        if self.continuous_dim is not None:
            low, high, shape = box_bounds(action_space, int(self.continuous_dim))
            return ActorDescription(
                **common, head="gaussian", low=low, high=high, action_shape=shape
            )
        return ActorDescription(**common, nvec=tuple(int(n) for n in self.num_actions))


class Critic(nn.Module):
    """:class:`Trunk` → :class:`ValueHead`, on (agent-specific) global state.

    A separate network from the actor, on purpose: JaxMARL's MAPPO critic once applied the actor.

    Attributes:
        hidden: width of the MLP blocks and of the GRU state.
        mlp_layers: number of MLP blocks before the GRU.
        activation: MLP activation name.
        recurrent: MLP → GRU → value when True, MLP → value when False.
        layer_norm: LayerNorms in the trunk (see :class:`Trunk`).
        encoder: ``mlp`` (default), ``cnn`` or ``gcn``, the trunk's encoder (see :class:`Trunk`).
        obs_shape: ``(C, H, W)`` of the flattened input, for ``cnn``.
        cnn_channels: channels of the convolution stages, for ``cnn``.
        graph_layout: ``(local_dim, msg_dim, num_agents)`` of the rows, for ``gcn``.
    """

    hidden: int = 64
    mlp_layers: int = 2
    activation: str = "relu"
    recurrent: bool = True
    layer_norm: bool = True
    encoder: str = "mlp"
    obs_shape: Sequence[int] = ()
    cnn_channels: Sequence[int] = DEFAULT_CNN_CHANNELS
    graph_layout: Sequence[int] = ()

    def setup(self) -> None:
        self.trunk = _trunk_of(self)
        self.head = ValueHead()

    def __call__(self, carry: Array, state: Array, resets: Array) -> tuple[Array, Array]:
        """``carry (B, H), state (T, B, F), resets (T, B) -> (carry (B, H), values (T, B))``."""
        carry, h = self.trunk(carry, state, resets)
        return carry, self.head(h)

    def step(self, carry: Array, state: Array, reset: Array) -> tuple[Array, Array]:
        """``carry (B, H), state (B, F), reset (B,) -> (carry (B, H), values (B,))``."""
        carry, h = self.trunk.step(carry, state, reset)
        return carry, self.head(h)

    def initialize_carry(self, batch: int) -> Array:
        """The trunk's initial carry for ``batch`` rows."""
        return initial_carry(batch, self.hidden, self.recurrent)


class RecurrentActor(Actor):
    """MLP → :class:`ResetGRU` → :class:`CategoricalHead` (an :class:`Actor` with ``recurrent=True``)."""

    recurrent: bool = True


class FeedForwardActor(Actor):
    """MLP → :class:`CategoricalHead` with a ``(B, 0)`` carry (an :class:`Actor`, ``recurrent=False``)."""

    recurrent: bool = False


class RecurrentCritic(Critic):
    """MLP → :class:`ResetGRU` → :class:`ValueHead` (a :class:`Critic` with ``recurrent=True``)."""

    recurrent: bool = True


class FeedForwardCritic(Critic):
    """MLP → :class:`ValueHead` with a ``(B, 0)`` carry (a :class:`Critic`, ``recurrent=False``)."""

    recurrent: bool = False


__all__ = [
    "DEFAULT_CNN_CHANNELS",
    "ENCODERS",
    "INVALID_LOGIT",
    "LOG_STD_INIT",
    "LOG_STD_MAX",
    "LOG_STD_MIN",
    "MLP",
    "POLICY_GAIN",
    "RELU_GAIN",
    "VALUE_GAIN",
    "ActionDist",
    "Actor",
    "CategoricalHead",
    "Conv3x3",
    "ConvEncoder",
    "Critic",
    "DiagGaussian",
    "FeedForwardActor",
    "FeedForwardCritic",
    "GaussianHead",
    "GraphEncoder",
    "MultiCategorical",
    "RecurrentActor",
    "RecurrentCritic",
    "ResetGRU",
    "Trunk",
    "ValueHead",
    "activation_by_name",
    "conv2d_same",
    "initial_carry",
    "kernel_initializer",
    "max_pool_2x2",
    "orthogonal",
]
