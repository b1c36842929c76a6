"""Network building blocks for (recurrent) MAPPO: MLP, convolutional or graph (message-passing) torso,
GRU with resets, action and value heads.

Written once so every trainer shares the same recurrent cell, the same reset convention and the same
action distribution (JaxMARL copied its ``ScannedRNN`` into 14 files and a done-alignment fix reached one).
Defaults follow the MAPPO reference implementation (see ``shared/MAPPO_NOTES.md``): input LayerNorm,
Linear → ReLU → LayerNorm blocks of width 64, orthogonal init (ReLU gain), one GRU with orthogonal weights
and LayerNorm on its output, policy head gain 0.01, value head gain 1, invalid actions at logit −1e10.
Continuous (Box) action spaces get a diagonal Gaussian head (:class:`GaussianHead`): the same small-gain
linear mean, a state-independent learned log-std.

Call conventions, shared by every actor and critic here:

* Sequences are **time-major**: ``xs (T, B, F)``, ``resets (T, B)`` bool, where ``B`` is any flattened
  batch of (environment, agent) pairs.
* The carry is explicit: ``(carry (B, H), xs, resets) -> (carry, outputs)``. Feed-forward models take and
  return a ``(B, 0)`` carry untouched, so a trainer stores and chunks hidden states the same way for both.
* ``step(carry, x (B, F), reset (B,))`` is the one-step form used while acting; it uses the same
  parameters as the sequence form (``model.apply(params, ..., method="step")``).

# Important: the reset convention. ``resets[t]`` is True when ``xs[t]`` is the *first* observation of an
# episode, i.e. the ``done`` of the *previous* step (``info["episode_done"]`` at ``t - 1``, broadcast to the
# agents; for ``t = 0`` the last done of the previous rollout, True at the very start). Where it is True,
# the carry is replaced by zeros *before* the cell reads ``xs[t]``, so the output at ``t`` is independent of
# everything before ``t``. The ``done`` *after* a step masks the bootstrap in GAE instead
# (:func:`stigmax.algos.ppo_core.gae`). For chunked training store, at every step, the carry that was
# *passed into* ``step`` (before the reset is applied): a chunk started from it with the chunk's own
# ``resets`` reproduces the rollout exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from stigmax.nets.description import ActorDescription, NotExportable, box_bounds

Array = jax.Array
Initializer = Callable[..., Array]

RELU_GAIN = math.sqrt(2.0)
"""Orthogonal-init gain that keeps activations' scale through a ReLU layer."""
POLICY_GAIN = 0.01
"""Policy-head gain: near-uniform initial policies, so early updates do not collapse exploration."""
VALUE_GAIN = 1.0
"""Value-head gain."""
INVALID_LOGIT = -1e10
"""Logit given to invalid actions. Finite, unlike ``-inf``, so entropies and gradients stay finite."""
_PAD_LOGIT = -2e10
"""Logit of the padding slots of a sub-action with fewer choices than the largest one. Below
:data:`INVALID_LOGIT` so padding stays impossible even if every real choice of a sub-action is masked."""

_ACTIVATIONS: dict[str, tuple[Callable[[Array], Array], float]] = {
    "relu": (nn.relu, RELU_GAIN),
    "tanh": (nn.tanh, 5.0 / 3.0),
    "elu": (nn.elu, 1.0),
    "gelu": (nn.gelu, 1.0),
}


def orthogonal(gain: float = 1.0) -> Initializer:
    """Orthogonal kernel initializer scaled by ``gain``: ``W^T W = gain² I`` when ``in >= out``."""
    return nn.initializers.orthogonal(scale=gain)


def activation_by_name(name: str) -> tuple[Callable[[Array], Array], float]:
    """Returns ``(activation, orthogonal gain)`` for ``name``.

    Raises:
        ValueError: naming the allowed activations when ``name`` is unknown.
    """
    if name not in _ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; allowed: {', '.join(sorted(_ACTIVATIONS))}")
    return _ACTIVATIONS[name]


# ------------------------------------------------------------------------------------------ torso
class MLP(nn.Module):
    """Optional input LayerNorm, then ``Dense → activation → LayerNorm`` blocks.

    The input LayerNorm stands in for observation normalisation (MAPPO's ``feature_norm``); the per-block
    LayerNorm keeps activations on one scale however the observation features are scaled.

    Attributes:
        hidden: width of each block, e.g. ``(64, 64)``.
        activation: one of ``relu``, ``tanh``, ``elu``, ``gelu``; sets the init gain too.
        layer_norm: LayerNorm after each block's activation.
        input_norm: LayerNorm on the raw input.
        kernel_init: ``orthogonal`` (with the activation's gain, the default) or ``uniform``
            (:func:`kernel_initializer`).
    """

    hidden: Sequence[int]
    activation: str = "relu"
    layer_norm: bool = True
    input_norm: bool = True
    kernel_init: str = "orthogonal"

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """``x (..., F) -> (..., hidden[-1])``; any leading axes."""
        act, gain = activation_by_name(self.activation)
        if self.input_norm:
            x = nn.LayerNorm(name="input_norm")(x)
        for i, width in enumerate(self.hidden):
            x = nn.Dense(
                width,
                kernel_init=kernel_initializer(self.kernel_init, gain),
                bias_init=nn.initializers.zeros,
                name=f"dense_{i}",
            )(x)
            x = act(x)
            if self.layer_norm:
                x = nn.LayerNorm(name=f"norm_{i}")(x)
        return x


def kernel_initializer(kind: str, gain: float) -> nn.initializers.Initializer:
    """Kernel initialiser by name: ``orthogonal`` (the stigmax convention, with ``gain``) or
    ``uniform``, ``U(±1/√fan_in)`` (PyTorch's ``nn.Linear`` default, what the common SAC
    implementations train with; ``gain`` is ignored). The orthogonal one costs about a second of
    XLA compile per layer shape on CPU (a QR decomposition each).

    Raises:
        ValueError: naming the allowed kinds.
    """
    if kind == "uniform":
        return nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
    if kind == "orthogonal":
        return orthogonal(gain)
    raise ValueError(f"unknown kernel_init {kind!r}; allowed: 'uniform', 'orthogonal'")


# ------------------------------------------------------------------------------------------ conv torso
ENCODERS = ("mlp", "cnn", "gcn")
"""The trunk encoders an :class:`Actor` / :class:`Critic` can use (``encoder``)."""
DEFAULT_CNN_CHANNELS = (16, 32, 32)
"""Default output channels of the three convolution stages of :class:`ConvEncoder`."""


def _three_sizes(values: Sequence[int], owner: str, field: str, form: str, why: str) -> tuple:
    """``values`` as a tuple of three positive ints, or a ValueError naming ``owner``, ``field``,
    the expected ``form`` and ``why`` (where the sizes come from, what needs them)."""
    sizes = tuple(int(s) for s in values)
    if len(sizes) != 3 or any(s < 1 for s in sizes):
        raise ValueError(
            f"{owner}: '{field}' = {tuple(values)!r} must be {form}, three positive sizes {why}"
        )
    return sizes


def _check_chw(obs_shape: Sequence[int], owner: str) -> tuple[int, int, int]:
    """``obs_shape`` as a validated ``(C, H, W)`` tuple of positive ints.

    Raises:
        ValueError: naming ``owner`` and ``obs_shape`` when it is not three positive sizes.
    """
    why = "(the env's obs_shape_chw or state_shape_chw), as encoder 'cnn' needs"
    return _three_sizes(obs_shape, owner, "obs_shape", "(C, H, W)", why)  # type: ignore[return-value]


# Why not nn.Conv and nn.max_pool: inside a ``lax.scan`` or ``while`` loop (PPO's epoch and update
# loops), XLA:CPU runs the weight-gradient convolution of ``lax.conv`` and the select-and-scatter of
# ``max_pool``'s gradient on a slow path (jax-ml/jax#12868): a 3-stage 32 x 32 encoder's gradient on
# 128 rows took 1,100 ms per loop iteration against 78 ms outside a loop. The VJP below computes the
# input gradient as a forward convolution and the weight gradient as one im2col matmul, and the
# pooling is a reshape and max. benchmarks/bench_grid_cnn.py (2-core Xeon, 2,048 rows, channels
# 16-32-32 on 32 x 32, in a scan): 72.5 s per gradient with nn.Conv + nn.max_pool, 1.08 s with these.
_NHWC = ("NHWC", "HWIO", "NHWC")


def _same_padding(kh: int, kw: int) -> list[tuple[int, int]]:
    return [((kh - 1) // 2, kh // 2), ((kw - 1) // 2, kw // 2)]


@jax.custom_vjp
def conv2d_same(x: Array, kernel: Array) -> Array:
    """Stride-1 SAME 2-D correlation ``x (N, H, W, C) ⊛ kernel (kh, kw, C, O) -> (N, H, W, O)``.

    Equal to ``lax.conv_general_dilated(..., "SAME")`` (and ``nn.Conv``), with a VJP that stays
    fast inside loops on the CPU (see above).
    """
    kh, kw = kernel.shape[:2]
    return jax.lax.conv_general_dilated(
        x, kernel, (1, 1), _same_padding(kh, kw), dimension_numbers=_NHWC
    )


def _conv2d_same_fwd(x: Array, kernel: Array) -> tuple[Array, tuple[Array, Array]]:
    return conv2d_same(x, kernel), (x, kernel)


def _conv2d_same_bwd(res: tuple[Array, Array], g: Array) -> tuple[Array, Array]:
    x, kernel = res
    kh, kw = kernel.shape[:2]
    (top, _), (left, _) = _same_padding(kh, kw)
    # d/dx: the output gradient correlated with the flipped kernel, input and output swapped.
    flipped = jnp.flip(kernel, (0, 1)).transpose(0, 1, 3, 2)
    pad = [(kh - 1 - top, top), (kw - 1 - left, left)]
    dx = jax.lax.conv_general_dilated(g, flipped, (1, 1), pad, dimension_numbers=_NHWC)
    # d/dkernel = im2col(x)ᵀ g: the kh·kw shifted copies of the padded input side by side, one matmul.
    _, h, w, c = x.shape
    xp = jnp.pad(x, ((0, 0), (top, kh - 1 - top), (left, kw - 1 - left), (0, 0)))
    cols = jnp.concatenate(
        [xp[:, i : i + h, j : j + w] for i in range(kh) for j in range(kw)], axis=-1
    )  # (N, H, W, kh·kw·C), tap-major like the kernel's (kh, kw, C) layout
    dk = cols.reshape(-1, kh * kw * c).T @ g.reshape(-1, g.shape[-1])
    return dx, dk.reshape(kernel.shape).astype(kernel.dtype)


conv2d_same.defvjp(_conv2d_same_fwd, _conv2d_same_bwd)


def max_pool_2x2(x: Array) -> Array:
    """2 × 2 max-pooling with stride 2 of ``(N, H, W, C)``, SAME (odd sizes padded at the end with
    −inf, as ``nn.max_pool(x, (2, 2), (2, 2), "SAME")``), by a reshape and a max."""
    n, h, w, c = x.shape
    x = jnp.pad(x, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), constant_values=-jnp.inf)
    return x.reshape(n, (h + 1) // 2, 2, (w + 1) // 2, 2, c).max(axis=(2, 4))


class Conv3x3(nn.Module):
    """A 3 × 3 SAME convolution with bias, parameters named and shaped as ``nn.Conv``'s
    (``kernel (3, 3, C, O)``, ``bias (O,)``), computed by :func:`conv2d_same`."""

    features: int
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, x: Array) -> Array:
        kernel = self.param("kernel", self.kernel_init, (3, 3, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        return conv2d_same(x, kernel) + bias


class ConvEncoder(nn.Module):
    """Convolution stages over a channel-major grid observation, then Dense blocks.

    The IPPO networks of the search-and-track study (``shared/seeds/002_*``) use three stages of
    convolution, max-pooling and ReLU, then two hidden layers: convolutions keep the spatial layout of
    the grid maps that an MLP would have to relearn from a flat vector. Each stage here is
    ``Conv(c, 3x3, SAME) → max_pool(2x2, stride 2, SAME) → activation``; the SAME pooling rounds the
    grid up (8 → 4 → 2 → 1), so grids down to 1x1 pass all three stages. The Dense part is an
    :class:`MLP` without input LayerNorm (the convolutions see the raw [0, 1] maps), with LayerNorm
    after each block when ``layer_norm`` (the stigmax trunk convention; the paper has none).

    Observations come flattened channel-major (``C*H*W``, as ``env.obs_shape_chw`` documents) and flax
    convolutions are NHWC, so the input is reshaped to ``(C, H, W)`` and transposed to ``(H, W, C)``.

    Attributes:
        obs_shape: ``(C, H, W)`` of one flattened input row.
        channels: output channels of each convolution stage (three by default; any number >= 1).
        hidden: widths of the Dense blocks after the flattened convolution output.
        activation: activation name after each pooling and each Dense layer; sets the init gain.
        layer_norm: LayerNorm after each Dense block.
        kernel_init: ``orthogonal`` or ``uniform`` (:func:`kernel_initializer`), convs and Dense alike.
    """

    obs_shape: Sequence[int]
    channels: Sequence[int] = DEFAULT_CNN_CHANNELS
    hidden: Sequence[int] = (64, 64)
    activation: str = "relu"
    layer_norm: bool = True
    kernel_init: str = "orthogonal"

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """``x (..., C*H*W) -> (..., hidden[-1])``; any leading axes (e.g. ``(T, B)``).

        Raises:
            ValueError: if ``obs_shape`` is not ``(C, H, W)``, ``channels`` is empty or not positive,
                or ``x``'s last axis is not ``C*H*W``.
        """
        c, h, w = _check_chw(self.obs_shape, "ConvEncoder")
        channels = tuple(int(k) for k in self.channels)
        if not channels or any(k < 1 for k in channels):
            raise ValueError(
                f"ConvEncoder: 'channels' = {tuple(self.channels)!r} must be one or more positive "
                f"channel counts, e.g. {DEFAULT_CNN_CHANNELS}"
            )
        if x.shape[-1] != c * h * w:
            raise ValueError(
                f"ConvEncoder: input has {x.shape[-1]} features but obs_shape {(c, h, w)} "
                f"needs C*H*W = {c * h * w}"
            )
        act, gain = activation_by_name(self.activation)
        lead = x.shape[:-1]
        # Channel-major rows → NHWC images; leading axes folded into one batch axis for conv/pool.
        y = jnp.transpose(x.reshape((-1, c, h, w)), (0, 2, 3, 1))  # (N, H, W, C)
        for i, feats in enumerate(channels):
            y = Conv3x3(
                feats, kernel_init=kernel_initializer(self.kernel_init, gain), name=f"conv_{i}"
            )(y)
            y = act(max_pool_2x2(y))
        y = y.reshape((y.shape[0], -1))  # (N, h' * w' * channels[-1]), NHWC order
        y = MLP(
            tuple(self.hidden),
            activation=self.activation,
            layer_norm=self.layer_norm,
            input_norm=False,
            kernel_init=self.kernel_init,
            name="mlp",
        )(y)
        return y.reshape((*lead, y.shape[-1]))


# ------------------------------------------------------------------------------------------ graph torso
def _check_graph_layout(graph_layout: Sequence[int], owner: str) -> tuple[int, int, int]:
    """``graph_layout`` as a validated ``(local_dim, msg_dim, num_agents)`` tuple of positive ints.

    Raises:
        ValueError: naming ``owner`` and ``graph_layout`` when it is not three positive sizes.
    """
    return _three_sizes(  # type: ignore[return-value]
        graph_layout,
        owner,
        "graph_layout",
        "(local_dim, msg_dim, num_agents)",
        "(the env's graph_layout), as encoder 'gcn' needs",
    )


class GraphEncoder(nn.Module):
    """Message-passing rounds over the step's delivered communication graph: a decentralized embedding.

    Input contract (the env's ``graph_layout = (local_dim, msg_dim, N)``): each agent's flat row is
    ``[local (local_dim) | msg (msg_dim) | received (N) | link_quality (N) | proximity (N)]``, where in
    agent ``i``'s row ``received[j]`` is 1 iff ``i`` received ``j``'s message this step (0 on the
    diagonal and for dead agents), ``link_quality[j]`` and ``proximity[j]`` are edge features in
    [0, 1] (meaningful only where received), and the ``msg`` block of row ``j`` is what ``j`` broadcast
    (what its receivers got; the env has already applied the latency). The rows of one swarm are
    contiguous and in agent order, so an input ``(..., B, F)`` with ``B = G·N`` holds ``G`` swarms.

    The computation, per swarm (``r`` = received, ``e_ij = [quality_ij, proximity_ij]``)::

        h_i = Dense(local_i)                  # the agent's own state
        m_j = Dense(msg_j)                    # round 1: the content j's receivers actually got
        for l in 1..layers:
            gate_ij = sigmoid(w_l · e_ij + b_l)  # one scalar per link: how much it carries
            agg_i   = Σ_j r_ij · gate_ij · W_l m_j / max(1, Σ_j r_ij)
            h_i     = act(U_l h_i + agg_i)    (+ LayerNorm when layer_norm)
            m_j     = h_j                     # next round: the neighbours' current embeddings

    Why this shape: agent ``i``'s output depends only on its own row and on what reached it over
    delivered links, from agents at most ``layers`` delivered hops away. Nothing is read from a
    neighbour's row that was not delivered to ``i`` (a non-received ``j`` has ``r_ij = 0``, so its
    message, its local state and the features of that edge have no effect). The embedding can thus
    be computed on board at execution, one message exchange per layer: the policy stays decentralized
    although it is trained on the whole swarm's batch. The mean over received messages (not the sum)
    keeps the scale independent of the number of neighbours, and an agent that received nothing still
    acts on its own state.

    What the rounds mean: each layer is one message round over *this step's* delivered links. The
    first round's content is the delivered ``msg`` block, to which the env has applied the link
    latency. Later rounds send the neighbours' embeddings again over the *same* link realization,
    without further latency or losses: a stated simplification (on hardware those rounds would run
    within the step, over links that may drop independently).

    Attributes:
        graph_layout: ``(local_dim, msg_dim, num_agents)``, the env's ``graph_layout``. The swarm
            size of an input is read from its width, so the encoder runs on any ``num_agents``.
        hidden: width of the embeddings and messages (the output width).
        layers: number of message rounds (``>= 1``).
        activation: activation name after each round; sets the orthogonal init gain.
        layer_norm: LayerNorm after each round's activation. The raw blocks are embedded without an
            input LayerNorm (a block of one or two features would be normalized to a constant).
        kernel_init: ``orthogonal`` or ``uniform`` (:func:`kernel_initializer`).
    """

    graph_layout: Sequence[int]
    hidden: int = 64
    layers: int = 3
    activation: str = "relu"
    layer_norm: bool = True
    kernel_init: str = "orthogonal"

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """``x (..., B, F) -> (..., B, hidden)``, ``B`` a multiple of ``N``; any leading axes.

        Raises:
            ValueError: if ``graph_layout`` is not three positive sizes, ``layers < 1``, the feature
                width is not ``local_dim + msg_dim + 3 N``, or ``B`` is not a multiple of ``N``.
        """
        local_dim, msg_dim, _ = _check_graph_layout(self.graph_layout, "GraphEncoder")
        if int(self.layers) < 1:
            raise ValueError(f"GraphEncoder: 'layers' = {self.layers} must be >= 1")
        # The swarm size is read from the width, not fixed by the layout: the weights act per agent
        # and per link, so a policy trained on 20 robots runs unchanged on 50 or 100.
        extra = x.shape[-1] - local_dim - msg_dim if x.ndim else -1
        n = extra // 3
        width = local_dim + msg_dim + 3 * n
        if x.ndim < 2 or extra < 3 or extra % 3:
            raise ValueError(
                f"GraphEncoder: input of shape {x.shape} has {x.shape[-1] if x.ndim else 0} "
                f"features but graph_layout (local_dim={local_dim}, msg_dim={msg_dim}) needs "
                f"(..., B, local_dim + msg_dim + 3 * num_agents) with num_agents >= 1"
            )
        rows = x.shape[-2]
        if rows % n != 0:
            raise ValueError(
                f"GraphEncoder: {rows} rows (axis -2) are not a multiple of num_agents = {n}; "
                f"the rows must be whole swarms of {n} agents, contiguous and in agent order"
            )
        act, gain = activation_by_name(self.activation)

        def dense(features: int, name: str, g: float = gain) -> nn.Dense:
            return nn.Dense(
                features,
                kernel_init=kernel_initializer(self.kernel_init, g),
                bias_init=nn.initializers.zeros,
                name=name,
            )

        lead = x.shape[:-2]
        x = x.reshape((*lead, rows // n, n, width))  # (..., G, N, F)
        o = local_dim + msg_dim
        local, msg = x[..., :local_dim], x[..., local_dim:o]
        received = x[..., o : o + n]  # (..., G, N_i, N_j)
        edges = jnp.stack([x[..., o + n : o + 2 * n], x[..., o + 2 * n : o + 3 * n]], axis=-1)
        # Row-normalised adjacency: the mean over the messages i received (0 when it received none).
        weights = received / jnp.maximum(1.0, jnp.sum(received, axis=-1, keepdims=True))

        h = dense(self.hidden, "embed_local")(local)  # (..., G, N, H)
        m = dense(self.hidden, "embed_msg")(msg)  # (..., G, N, H): what j's receivers got
        for layer in range(int(self.layers)):
            # One gate per link (not per feature): an (N, N, H) gate tensor made the encoder's
            # gradient 20x slower on CPU for no gain we could measure on urban-v0.
            gate = nn.sigmoid(dense(1, f"gate_{layer}", 1.0)(edges))[..., 0]  # (..., G, Ni, Nj)
            sent = dense(self.hidden, f"message_{layer}")(m)  # (..., G, Nj, H)
            agg = jnp.einsum("...ij,...jh->...ih", weights * gate, sent)
            h = act(dense(self.hidden, f"update_{layer}")(h) + agg)
            if self.layer_norm:
                h = nn.LayerNorm(name=f"norm_{layer}")(h)
            m = h  # the next round resends the current embeddings over the same delivered links
        return h.reshape((*lead, rows, self.hidden))


# ------------------------------------------------------------------------------------------ GRU
class _ResetGRUCell(nn.Module):
    """One GRU step that first zeroes the carry where ``reset`` is set (see the module docstring)."""

    hidden: int

    @nn.compact
    def __call__(self, carry: Array, inputs: tuple[Array, Array]) -> tuple[Array, Array]:
        x, reset = inputs  # (B, F), (B,) bool
        carry = jnp.where(reset[..., None], jnp.zeros_like(carry), carry)  # (B, H)
        carry, _ = nn.GRUCell(
            features=self.hidden,
            kernel_init=orthogonal(1.0),
            recurrent_kernel_init=orthogonal(1.0),
            bias_init=nn.initializers.zeros,
            name="gru",
        )(carry, x)
        return carry, carry  # the raw hidden state is both the next carry and the output


class ResetGRU(nn.Module):
    """A GRU scanned over time that resets its carry at episode starts; LayerNorm on its output.

    The carry stays the raw GRU state (LayerNorm is applied to the outputs only, as in the MAPPO
    reference), so a stored carry resumes the sequence exactly.

    Attributes:
        hidden: size ``H`` of the hidden state.
        layer_norm: LayerNorm on the outputs.
        unroll: time steps unrolled per loop iteration of the scan; unrolling the (short) training
            chunks lets XLA fuse across steps (about 12% faster backward on CPU at 10-step chunks).
    """

    hidden: int
    layer_norm: bool = True
    unroll: int = 16

    def setup(self) -> None:
        self.cell = _ResetGRUCell(self.hidden)
        self.norm = nn.LayerNorm() if self.layer_norm else (lambda h: h)

    def __call__(self, carry: Array, xs: Array, resets: Array) -> tuple[Array, Array]:
        """Runs the cell over a sequence.

        Args:
            carry: ``(B, H)`` hidden state before ``xs[0]`` (before its reset is applied).
            xs: ``(T, B, F)`` inputs.
            resets: ``(T, B)`` bool, True where ``xs[t]`` starts an episode: the carry is zeroed before
                the cell reads ``xs[t]``.

        Returns:
            ``(carry (B, H), ys (T, B, H))``: the carry after the last step and the normalised outputs.
        """

        def body(cell: _ResetGRUCell, c: Array, inp: tuple[Array, Array]) -> tuple[Array, Array]:
            return cell(c, inp)

        # Lifted scan over the shared submodule: one set of parameters for every step and for `step`.
        scan = nn.scan(
            body, variable_broadcast="params", split_rngs={"params": False}, unroll=self.unroll
        )
        carry, hs = scan(self.cell, carry, (xs, resets))  # (B, H), (T, B, H)
        return carry, self.norm(hs)

    def step(self, carry: Array, x: Array, reset: Array) -> tuple[Array, Array]:
        """One step for acting: ``carry (B, H), x (B, F), reset (B,) -> (carry (B, H), y (B, H))``."""
        carry, h = self.cell(carry, (x, reset))
        return carry, self.norm(h)

    @staticmethod
    def initialize_carry(batch: int, hidden: int) -> Array:
        """Zero hidden state ``(batch, hidden)`` float32, the state a reset restores."""
        return jnp.zeros((batch, hidden), jnp.float32)


# ------------------------------------------------------------------------------------------ heads
@struct.dataclass
class MultiCategorical:
    """Independent categoricals, one per sub-action of a MultiDiscrete space, in one padded array.

    Written here instead of wrapping distrax so that one array holds all sub-actions (one
    ``log_softmax`` for all, any leading axes, a plain pytree that leaves ``jit``), and no dependency
    beyond flax is needed. Sub-actions with fewer choices than the largest are padded with
    impossible logits, so padding is never sampled and adds nothing to the entropy.
    """

    logits: Array  # (..., K, max_n) float32, invalid and padding entries very negative

    @property
    def log_probs(self) -> Array:
        """Normalised log-probabilities ``(..., K, max_n)``."""
        return jax.nn.log_softmax(self.logits, axis=-1)

    def sample(self, key: Array) -> Array:
        """Draws actions ``(..., K)`` int32."""
        return jax.random.categorical(key, self.logits, axis=-1).astype(jnp.int32)

    def log_prob(self, actions: Array) -> Array:
        """Joint log-probability ``(...)`` of ``actions (..., K)``: the sum over sub-actions."""
        picked = jnp.take_along_axis(
            self.log_probs, actions[..., None].astype(jnp.int32), axis=-1
        )  # (..., K, 1)
        return jnp.sum(picked[..., 0], axis=-1)

    def entropy(self) -> Array:
        """Joint entropy ``(...)``: the sum of the sub-actions' entropies (they are independent)."""
        logp = self.log_probs
        # exp(−1e10) is exactly 0, so invalid and padding entries contribute 0 · (−1e10) = 0, not NaN.
        return -jnp.sum(jnp.exp(logp) * logp, axis=(-2, -1))

    def mode(self) -> Array:
        """Most likely actions ``(..., K)`` int32 (greedy evaluation)."""
        return jnp.argmax(self.logits, axis=-1).astype(jnp.int32)


class CategoricalHead(nn.Module):
    """Linear head to a :class:`MultiCategorical` over a MultiDiscrete action space.

    Attributes:
        num_actions: choices per sub-action, ``nvec`` of the space; ``(n,)`` for a Discrete space, whose
            actions then have shape ``(..., 1)``.
    """

    num_actions: Sequence[int]

    @nn.compact
    def __call__(self, x: Array, action_mask: Array | None = None) -> MultiCategorical:
        """Builds the distribution.

        Args:
            x: ``(..., F)`` features.
            action_mask: optional ``(..., sum(num_actions))`` bool, the sub-actions' choices concatenated
                (as a MultiDiscrete mask usually comes); False marks an invalid choice, whose logit
                becomes :data:`INVALID_LOGIT`.

        Returns:
            A :class:`MultiCategorical` with logits ``(..., K, max(num_actions))``.
        """
        nvec = tuple(int(n) for n in self.num_actions)
        flat = nn.Dense(
            sum(nvec), kernel_init=orthogonal(POLICY_GAIN), bias_init=nn.initializers.zeros
        )(x)  # (..., sum(nvec))
        if action_mask is not None:
            flat = jnp.where(action_mask, flat, INVALID_LOGIT)
        width = max(nvec)
        groups, start = [], 0
        for n in nvec:
            part = flat[..., start : start + n]
            pad = [(0, 0)] * (part.ndim - 1) + [(0, width - n)]
            groups.append(jnp.pad(part, pad, constant_values=_PAD_LOGIT))
            start += n
        return MultiCategorical(logits=jnp.stack(groups, axis=-2))  # (..., K, max_n)


LOG_STD_MIN = -5.0
"""Smallest log-std a :class:`GaussianHead` uses (std ≈ 0.0067): keeps log-probs and ratios finite
once the policy has become nearly deterministic."""
LOG_STD_MAX = 2.0
"""Largest log-std a :class:`GaussianHead` uses (std ≈ 7.4): beyond it samples of a [-1, 1] action
are almost all clipped by the env, and exploring further tells the policy nothing."""
LOG_STD_INIT = -0.5
"""Default initial log-std (std ≈ 0.61): explores most of a [-1, 1] action range from the start."""
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@struct.dataclass
class DiagGaussian:
    """Independent normals, one per action dimension: the continuous counterpart of
    :class:`MultiCategorical`, with the same interface (``sample``, ``log_prob``, ``entropy``, ``mode``).

    Samples are *unbounded*: a trainer clips them to the action space's bounds only on the way to the
    env, and stores and evaluates the log-probability of the unclipped sample (why: see
    :mod:`stigmax.algos.mappo`). ``log_std`` usually has shape ``(D,)`` (state-independent) and
    broadcasts against ``mean``.
    """

    mean: Array  # (..., D) float32
    log_std: Array  # (D,) or (..., D) float32, already clipped to [LOG_STD_MIN, LOG_STD_MAX]

    @property
    def std(self) -> Array:
        """Standard deviations, broadcast to ``mean``'s shape ``(..., D)``."""
        return jnp.broadcast_to(jnp.exp(self.log_std), self.mean.shape)

    def sample(self, key: Array) -> Array:
        """Draws actions ``(..., D)`` float32: ``mean + std * ε``, ``ε ~ N(0, I)``."""
        eps = jax.random.normal(key, self.mean.shape, jnp.float32)
        return self.mean + self.std * eps

    def log_prob(self, actions: Array) -> Array:
        """Joint log-density ``(...)`` of ``actions (..., D)``: the sum over dimensions."""
        z = (actions - self.mean) / self.std
        log_std = jnp.broadcast_to(self.log_std, self.mean.shape)
        return jnp.sum(-0.5 * jnp.square(z) - log_std - _LOG_SQRT_2PI, axis=-1)

    def entropy(self) -> Array:
        """Joint differential entropy ``(...)``: ``Σ_d (½ log(2πe) + log σ_d)``."""
        log_std = jnp.broadcast_to(self.log_std, self.mean.shape)
        return jnp.sum(0.5 + _LOG_SQRT_2PI + log_std, axis=-1)

    def mode(self) -> Array:
        """The mean ``(..., D)`` (greedy evaluation; the caller clips it to the bounds)."""
        return self.mean


class GaussianHead(nn.Module):
    """Linear mean and a learned, state-independent log-std: a :class:`DiagGaussian` over ``R^D``.

    The mean layer gets the categorical head's small gain (:data:`POLICY_GAIN`), so the initial policy
    is centred on 0 for every observation and explores by its std alone. The log-std is one parameter
    per dimension rather than an output of the network, as in PPO's reference continuous-control
    setups: it cannot collapse on a few states, and the entropy bonus acts on it directly. It is
    clipped to ``[log_std_min, log_std_max]`` where it is used (the parameter itself is free).

    Attributes:
        action_dim: ``D``, the number of action dimensions (``prod(shape)`` of the Box).
        log_std_init: initial log-std of every dimension.
        log_std_min: lower clip of the log-std.
        log_std_max: upper clip of the log-std.
    """

    action_dim: int
    log_std_init: float = LOG_STD_INIT
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX

    @nn.compact
    def __call__(self, x: Array, action_mask: Array | None = None) -> DiagGaussian:
        """``x (..., F) -> DiagGaussian`` with mean ``(..., D)``.

        Raises:
            ValueError: if an ``action_mask`` is given; a continuous action has no choices to mask.
        """
        if action_mask is not None:
            raise ValueError("a continuous (Gaussian) action head takes no action_mask")
        mean = nn.Dense(
            self.action_dim,
            kernel_init=orthogonal(POLICY_GAIN),
            bias_init=nn.initializers.zeros,
        )(x)
        log_std = self.param(
            "log_std", nn.initializers.constant(self.log_std_init), (self.action_dim,), jnp.float32
        )
        return DiagGaussian(
            mean=mean, log_std=jnp.clip(log_std, self.log_std_min, self.log_std_max)
        )


class ValueHead(nn.Module):
    """Linear value head with gain 1: ``(..., F) -> (...)``."""

    @nn.compact
    def __call__(self, x: Array) -> Array:
        v = nn.Dense(1, kernel_init=orthogonal(VALUE_GAIN), bias_init=nn.initializers.zeros)(x)
        return v[..., 0]


# ------------------------------------------------------------------------------------------ models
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
