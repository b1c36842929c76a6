"""Export a trained actor to ONNX (float32 or int8) for robots: ``stigmax export RUN --onnx FILE``.

Why ONNX with an explicit hidden state: a robot runs one policy step per control tick with
onnxruntime (no JAX needed on the Raspberry Pi), and the GRU state must survive between
ticks and be zeroed at a new episode. Making it a plain input/output keeps the runtime stateless and
lets one model serve one robot (``N = 1``) or a whole simulated swarm (``N`` agents) alike.

The graph is written directly with :mod:`onnx.helper` from the flax parameters rather than traced
with ``jax2onnx``: jax2onnx 0.17 pins ``orbax-checkpoint < 0.11.37`` (installing it downgrades the
checkpointing library stigmax uses), and a hand-written graph of plain ``MatMul``/``Add``/
``Sigmoid``/``Tanh`` nodes, one per layer, with named weights, is small, easy to audit and quantizes
predictably. :func:`numpy_forward` is the independent reference both are tested against.

Model interface (opset 17, dynamic batch ``N``)::

    inputs   obs      float32 [N, obs_dim]   the 23 foraging-v0 features (or the env's)
             h_in     float32 [N, hidden]    GRU state; zeros at a new episode ([N, 0] feed-forward)
    outputs  logits   float32 [N, sum(nvec)] the sub-actions' logits concatenated, split by
                                             ``nvec`` (metadata ``action_nvec``, "5,2" for foraging:
                                             columns 0-4 movement, 5-6 deposit)
             h_out    float32 [N, hidden]    the state to feed back as ``h_in`` next step
             actions  int64   [N, K]         greedy actions: argmax of each sub-action's logits

A continuous-action (Box) actor has no logits; its model outputs the env action itself::

    outputs  actions  float32 [N, D]         the greedy action, clipped to the Box (metadata
                                             ``action_low``/``action_high``, ``action_shape``)
             h_out    float32 [N, hidden]    as above ([N, 0] for the feed-forward off-policy actors)

It is what the evaluation policy (:class:`stigmax.policies.learned.LearnedPolicy`, deterministic)
sends the env: for a MAPPO/IPPO Gaussian head (metadata ``action_head: gaussian``) the mean, for a
DDPG actor (``tanh``) ``center + half · tanh(head)`` with ``center, half = (high ± low) / 2``, and for
a SAC actor (``tanh`` too) the same of its mean head (its log-std head is not exported); clipped to
``[low, high]`` either way (``Min``/``Max`` nodes), so the output always lies in the Box. DDPG's and
SAC's MLPs (``torso``: optional input LayerNorm, ``Dense → activation [→ LayerNorm]`` with widths
of their own, metadata ``mlp_widths``) are the same blocks as the Actor's.

A graph-encoder actor (``encoder: gcn``, :class:`stigmax.nets.GraphEncoder`) reads the whole
swarm: its rows are ``[local | msg | received (N) | link_quality (N) | proximity (N)]``, so the
width ``F = local_dim + msg_dim + 3N`` fixes ``N``, and its model's batch axis is not free::

    inputs   obs      float32 [N, F]         one swarm's rows, in agent order (N fixed at export:
                                             the training env's num_agents, metadata num_agents)
             h_in     float32 [N, hidden]    as above ([N, 0] feed-forward)
    outputs  logits, h_out, actions          as above (or actions, h_out for a Gaussian head)

It is the per-robot computation of every robot at once: on hardware robot ``i`` computes its own
row from the messages it received (one exchange per round, see :class:`stigmax.nets.GraphEncoder`),
and row ``i`` of the model's outputs is exactly that robot's result, because nothing that was not
delivered to ``i`` reaches row ``i``. :func:`time_per_robot` reports the swarm's time divided by
``N``. The graph: ``Slice`` the blocks, the row-normalized adjacency ``received / max(1, Σ_j
received)``, the two embeddings, then per round the edge gate ``Sigmoid(MatMul([N, N, 2] edges,
[2, H]))``, ``Mul``/``ReduceSum`` over ``j`` for the gated mean, the update Dense, activation and
LayerNorm. The int8 model keeps the embeddings (raw features, as ``dense_0``), the edge gates
(two inputs each) and the head in float32 (:data:`GCN_FLOAT_NODES`); its check runs the whole swarm
per call, as the model must (activation scales are then the swarm's, not one robot's).

The network is the :class:`stigmax.nets.Actor` step: optional input LayerNorm, ``Dense → activation
[→ LayerNorm]`` blocks, a flax ``GRUCell`` (``r = σ(W_ir x + b_ir + W_hr h)``, ``z`` likewise,
``n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))``, ``h' = (1 − z) n + z h``) with optional LayerNorm
on its output (the carry stays the raw state), then the linear policy head. Action masks are not
exported (foraging-v0 has none).

int8: dynamic quantization (``onnxruntime.quantization.quantize_dynamic``: int8 weights, per
output channel; uint8 activations with a per-tensor scale computed at run time, so no calibration
set can go stale). Two layers stay float32, chosen by measurement on a trained foraging policy
(the actor of ``runs/demo``, hidden 32, 16 agents, 200-step rollouts): the first Dense, which reads the raw
sensor features (quantizing it alone flipped 3.3% of greedy actions: pheromone readings near the
0.02 trail level and small speed features lose their resolution), and the policy head (the
smallest layer, whose rounding flips near-tied actions). Quantizing everything else gave 1.0-1.3%
disagreement and logit errors of 0.23-0.25 on a logit range of ~20.5 (1.1-1.2%), over three seeds;
static (calibrated QDQ) quantization was worse (3.5-5% disagreement). At hidden 32 the int8 file is
about half the float one (19 vs 36 KB); at hidden 8 it is larger (quantization parameters dominate).
On a desktop CPU it is not faster (quantize/dequantize overhead dominates matrices this small), so
export int8 for size or for accelerators that want it, not for speed.

An int8 model is accepted only if, over a ``check_steps``-step greedy rollout of the run's env
driven by the float model (both models see the same observations, each carrying its own hidden
state, both zeroed at episode ends; the int8 model runs one agent per call, ``N = 1``, as on a
robot, because its activation scales depend on the batch), at most :data:`MAX_ACTION_DISAGREEMENT`
of the alive agent-steps get a different greedy joint action, and the largest logit error is at
most :data:`MAX_LOGIT_ERROR` of the float logits' range over the rollout. Otherwise
:class:`ExportError` is raised and nothing is written.

For a continuous actor the same rollout (driven by the float model's actions) bounds the largest
``|int8 − float|`` action entry over the alive agent-steps, relative to the Box's width ``high −
low`` of its dimension (the float actions' range over the rollout where the Box is unbounded), by
:data:`MAX_ACTION_ERROR`. Measured on small, briefly trained runs (100-step checks), the error
was 0.15-0.28% of the width for DDPG (hidden 16-16 and 32-32) and 0.15% for SAC (32-32) on the
reach test task, 0.06-0.16% for Gaussian MAPPO there (GRU 16, feed-forward 32), 0.05% for it on
flocking-v0 (GRU 32), and 0 for a DDPG actor on flocking-v0 whose actions sat at the bounds; the 2%
default leaves room for larger networks.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stigmax.fileio import atomic_write_bytes

OPSET = 17
"""ONNX opset of exported models: the first with ``LayerNormalization`` (tested with onnxruntime
1.32)."""
LAYER_NORM_EPS = 1e-6
"""flax ``nn.LayerNorm``'s default epsilon, which every LayerNorm in :mod:`stigmax.nets` uses."""
MAX_ACTION_DISAGREEMENT = 0.02
"""Default bound on the share of alive agent-steps whose int8 greedy joint action differs from the
float model's over the check rollout: 2%, one agent-step in fifty."""
MAX_LOGIT_ERROR = 0.05
"""Default bound on the largest absolute int8 − float logit difference over the check rollout,
relative to the range (max − min) of the float logits there: 5%. Relative because logit scales
differ by orders of magnitude between runs (an untrained head spans ~0.01, a trained one ~20);
the measured trained policy reached 1.1-1.2%."""
MAX_ACTION_ERROR = 0.02
"""Default bound on the largest absolute int8 − float action entry of a continuous actor over the
check rollout, relative to the Box's width in that dimension: 2%."""
FLOAT_NODES = ("dense_0/MatMul", "head/MatMul")
"""MatMul nodes the int8 export keeps in float32 (see the module docstring for why)."""
GCN_FLOAT_NODES = ("embed_local/MatMul", "embed_msg/MatMul", "gate_*/MatMul", "head/MatMul")
"""The same for a graph-encoder actor (``gate_*``: every round's edge gate)."""
ENCODERS = ("mlp", "gcn")
"""The trunk encoders export builds (``cnn`` is refused)."""
FLOAT_TOLERANCE = 1e-4
"""Largest logit or state difference between the float ONNX model and the flax actor that export
accepts (float32 rounding is ~1e-6; anything near this bound is a bug, not rounding)."""

__all__ = [
    "ENCODERS",
    "FLOAT_NODES",
    "FLOAT_TOLERANCE",
    "GCN_FLOAT_NODES",
    "HEADS",
    "MAX_ACTION_DISAGREEMENT",
    "MAX_ACTION_ERROR",
    "MAX_LOGIT_ERROR",
    "OPSET",
    "ActorSpec",
    "ExportError",
    "ExportReport",
    "actor_spec",
    "build_onnx_model",
    "export_onnx",
    "float_nodes",
    "greedy_actions",
    "main_export",
    "numpy_action",
    "numpy_forward",
    "session",
    "time_per_robot",
]


class ExportError(RuntimeError):
    """An export that failed its checks (int8 too far from float, float ONNX not matching flax)."""


# ------------------------------------------------------------------------------------------ spec
HEADS = ("categorical", "gaussian", "tanh")
"""The action heads export builds: ``categorical`` ((Multi)Discrete logits and their argmax),
``gaussian`` (a MAPPO/IPPO Box actor: the mean, clipped) and ``tanh`` (DDPG and SAC: ``center +
half · tanh(head)``, clipped)."""


@dataclasses.dataclass(frozen=True)
class ActorSpec:
    """What the exported graph needs to know about an actor module.

    Attributes:
        obs_dim: observation width.
        hidden: MLP width and GRU state size (the last MLP width for DDPG/SAC actors).
        mlp_layers: Dense blocks before the GRU (or the head).
        activation: ``relu``, ``tanh``, ``elu`` or ``gelu`` (flax's tanh approximation).
        layer_norm: LayerNorms on the input, after each block and on the GRU output.
        recurrent: whether a GRU follows the MLP.
        nvec: choices per sub-action (categorical head; empty for a continuous one).
        head: one of :data:`HEADS`.
        low, high: the Box's bounds, flattened, one per action dimension (continuous heads; may be
            infinite for ``gaussian``).
        action_shape: the Box's shape (continuous heads); ``prod`` of it is ``len(low)``.
        widths: the MLP's widths where they differ from ``(hidden,) * mlp_layers`` (DDPG/SAC).
        encoder: one of :data:`ENCODERS`: ``mlp`` (``mlp_layers`` Dense blocks) or ``gcn`` (a
            :class:`stigmax.nets.GraphEncoder` of ``mlp_layers`` message rounds of width
            ``hidden``).
        graph_layout: ``gcn`` only: ``(local_dim, msg_dim, N)`` with ``N`` the model's fixed swarm
            size; ``obs_dim`` must be ``local_dim + msg_dim + 3N``.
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
        if self.encoder not in ENCODERS:
            raise ValueError(f"unknown encoder {self.encoder!r}; allowed: {', '.join(ENCODERS)}")
        if self.encoder == "gcn":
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


def _box_bounds(
    space: Any, dim: int
) -> tuple[tuple[float, ...], tuple[float, ...], tuple[int, ...]]:
    """Flattened ``(low, high, shape)`` of a Box ``space`` with ``dim`` entries.

    Raises:
        ExportError: if ``space`` is not a Box of ``dim`` entries.
    """
    from stigmax.core.spaces import Box

    if not isinstance(space, Box):
        raise ExportError(
            f"a Gaussian actor over {dim} action dimensions needs the env's Box action space for "
            f"its bounds; got {space!r} (pass action_space=env.action_space())"
        )
    shape = tuple(int(n) for n in space.shape)
    low = np.broadcast_to(np.asarray(space.low, np.float32), shape).reshape(-1)
    high = np.broadcast_to(np.asarray(space.high, np.float32), shape).reshape(-1)
    if low.size != dim:
        raise ExportError(
            f"the actor's Gaussian head has {dim} action dimensions but the Box {shape} has "
            f"{low.size}"
        )
    return tuple(float(x) for x in low), tuple(float(x) for x in high), shape


def actor_spec(actor: Any, obs_dim: int, action_space: Any = None) -> ActorSpec:
    """The :class:`ActorSpec` of an actor module for observations of ``obs_dim``.

    Exportable actors: a :class:`stigmax.nets.Actor` (MLP or graph encoder, GRU or not) with a
    categorical head, or with a Gaussian head (then ``action_space``, the env's Box, gives the bounds the mean
    is clipped to, as the evaluation policy does); for a graph encoder (``gcn``) ``obs_dim`` also
    fixes the model's swarm size ``N = (obs_dim - local_dim - msg_dim) / 3`` (the weights run on
    any ``N``: pass another swarm's width to build its model); DDPG's
    :class:`stigmax.algos.ddpg.DeterministicActor` and SAC's
    :class:`stigmax.algos.sac.SquashedGaussianActor` (their own bounds; ``action_space`` is not
    needed).

    Raises:
        ExportError: for a convolutional actor (``encoder='cnn'``, not built by the graph writer),
            a graph-encoder actor whose ``obs_dim`` is not ``local_dim + msg_dim + 3N``, a Gaussian
            actor without a matching Box ``action_space``, or an actor class export does
            not know; before anything is built or written.
    """
    from stigmax.algos.ddpg import DeterministicActor
    from stigmax.algos.sac import SquashedGaussianActor
    from stigmax.nets import Actor

    if isinstance(actor, (DeterministicActor, SquashedGaussianActor)):
        widths = tuple(int(w) for w in actor.hidden)
        if not widths:
            raise ExportError(f"{type(actor).__name__} without hidden layers is not exportable")
        low = tuple(float(x) for x in actor.low)
        high = tuple(float(x) for x in actor.high)
        return ActorSpec(
            obs_dim=int(obs_dim),
            hidden=widths[-1],
            mlp_layers=len(widths),
            activation=str(actor.activation),
            layer_norm=bool(actor.layer_norm),
            recurrent=False,
            head="tanh",
            low=low,
            high=high,
            action_shape=(len(low),),
            widths=widths,
        )
    if not isinstance(actor, Actor):
        raise ExportError(
            f"actors of class {type(actor).__name__} are not exportable: ONNX export builds "
            "stigmax.nets.Actor (MAPPO/IPPO), DDPG's DeterministicActor and SAC's "
            "SquashedGaussianActor"
        )
    encoder = getattr(actor, "encoder", "mlp")
    if encoder not in ENCODERS:
        kind = "convolutional policies" if encoder == "cnn" else f"{encoder!r}-encoder policies"
        raise ExportError(
            f"{kind} are not exportable yet: this run's actor uses encoder {encoder!r}; ONNX "
            "export builds MLP and graph-encoder (gcn) actors, with or without a GRU, only"
        )
    graph: dict[str, Any] = {}
    if encoder == "gcn":
        layout = tuple(int(s) for s in getattr(actor, "graph_layout", ()))
        if len(layout) != 3:
            raise ExportError(
                f"a gcn actor needs graph_layout (local_dim, msg_dim, num_agents), got {layout!r}"
            )
        local_dim, msg_dim, _ = layout
        extra = int(obs_dim) - local_dim - msg_dim
        if extra < 3 or extra % 3:
            raise ExportError(
                f"a gcn actor with local_dim {local_dim} and msg_dim {msg_dim} needs observations "
                f"of width local_dim + msg_dim + 3N (N >= 1 agents), got {obs_dim}"
            )
        graph = dict(encoder="gcn", graph_layout=(local_dim, msg_dim, extra // 3))
    common = dict(
        obs_dim=int(obs_dim),
        hidden=int(actor.hidden),
        mlp_layers=int(actor.mlp_layers),
        activation=str(actor.activation),
        layer_norm=bool(actor.layer_norm),
        recurrent=bool(actor.recurrent),
        **graph,
    )
    if actor.continuous_dim is not None:
        low, high, shape = _box_bounds(action_space, int(actor.continuous_dim))
        return ActorSpec(**common, head="gaussian", low=low, high=high, action_shape=shape)
    return ActorSpec(**common, nvec=tuple(int(n) for n in actor.num_actions))


def _layers(params: Mapping[str, Any]) -> tuple[Any, Any, Any]:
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


def _np(x: Any) -> np.ndarray:
    return np.asarray(x, np.float32)


# ------------------------------------------------------------------------------------------ numpy
def _layer_norm(x: np.ndarray, p: Mapping[str, Any] | None) -> np.ndarray:
    if p is None:
        return x
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + LAYER_NORM_EPS) * _np(p["scale"]) + _np(p["bias"])


def _activate(x: np.ndarray, name: str) -> np.ndarray:
    if name == "relu":
        return np.maximum(x, 0.0)
    if name == "tanh":
        return np.tanh(x)
    if name == "elu":
        return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))
    if name == "gelu":  # jax.nn.gelu(approximate=True), flax's nn.gelu
        return 0.5 * x * (1.0 + np.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * x**3)))
    raise ValueError(f"unknown activation {name!r}; allowed: elu, gelu, relu, tanh")


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # no overflow warning for large |x|


def _numpy_gcn(torso: Mapping[str, Any], x: np.ndarray, activation: str) -> np.ndarray:
    """The :class:`stigmax.nets.GraphEncoder` in numpy: ``x [G*N, F] -> [G*N, H]`` (float64),
    ``local_dim`` and ``msg_dim`` read from the embeddings' kernels, ``N`` from the width."""
    local_dim = _np(torso["embed_local"]["kernel"]).shape[0]
    msg_dim = _np(torso["embed_msg"]["kernel"]).shape[0]
    rows, width = x.shape
    extra = width - local_dim - msg_dim
    n = extra // 3
    if extra < 3 or extra % 3 or rows % n:
        raise ValueError(
            f"graph-encoder input {x.shape} is not whole swarms of rows local_dim + msg_dim + 3N "
            f"wide (local_dim {local_dim}, msg_dim {msg_dim})"
        )
    x = x.reshape(rows // n, n, width)
    o = local_dim + msg_dim
    received = x[..., o : o + n]
    edges = np.stack([x[..., o + n : o + 2 * n], x[..., o + 2 * n : o + 3 * n]], axis=-1)
    weights = received / np.maximum(1.0, received.sum(-1, keepdims=True))

    def dense(name: str, v: np.ndarray) -> np.ndarray:
        return v @ _np(torso[name]["kernel"]) + _np(torso[name]["bias"])

    h = dense("embed_local", x[..., :local_dim])
    m = dense("embed_msg", x[..., local_dim:o])
    layer = 0
    while f"update_{layer}" in torso:
        gate = _sigmoid(dense(f"gate_{layer}", edges))  # [G, Ni, Nj, H]
        sent = dense(f"message_{layer}", m)  # [G, Nj, H]
        agg = np.einsum("gij,gijh,gjh->gih", weights, gate, sent)
        h = _activate(dense(f"update_{layer}", h) + agg, activation)
        h = _layer_norm(h, torso.get(f"norm_{layer}"))
        m = h
        layer += 1
    return h.reshape(rows, -1)


def numpy_forward(
    params: Mapping[str, Any],
    obs: np.ndarray,
    h: np.ndarray,
    *,
    activation: str = "relu",
) -> tuple[np.ndarray, np.ndarray]:
    """One actor step in plain numpy: ``(logits [N, sum(nvec)], h_next [N, H])``.

    The reference the ONNX graph and the flax module are both tested against, written from the
    network's definition rather than from either. Structure (LayerNorms, number of blocks, GRU or
    not) is read from the parameter tree; the activation is not stored there, so pass it. Computed
    in float64, returned as float32. ``h`` is ``[N, 0]`` (or ignored) for a feed-forward actor, and
    returned unchanged.

    For a continuous actor the first output is the head's linear output: a Gaussian actor's mean,
    the pre-``tanh`` output of a DDPG actor, a SAC actor's mean head (see :func:`numpy_action`).

    A graph-encoder trunk (``embed_local`` in its parameters) needs whole swarms: ``obs [G·N, F]``,
    ``G`` swarms of ``N`` rows, ``F = local_dim + msg_dim + 3N`` (see
    :class:`stigmax.nets.GraphEncoder`); the embedding is computed per swarm.
    """
    torso, rnn, head = _layers(params)
    x = np.asarray(obs, np.float64)
    if "embed_local" in torso:
        x = _numpy_gcn(torso, x, activation)
    else:
        x = _layer_norm(x, torso.get("input_norm"))
        i = 0
        while f"dense_{i}" in torso:
            d = torso[f"dense_{i}"]
            x = _activate(x @ _np(d["kernel"]) + _np(d["bias"]), activation)
            x = _layer_norm(x, torso.get(f"norm_{i}"))
            i += 1
    h = np.asarray(h, np.float64)
    h_next = h
    if rnn is not None:
        g = rnn["cell"]["gru"]
        r = _sigmoid(x @ _np(g["ir"]["kernel"]) + _np(g["ir"]["bias"]) + h @ _np(g["hr"]["kernel"]))
        z = _sigmoid(x @ _np(g["iz"]["kernel"]) + _np(g["iz"]["bias"]) + h @ _np(g["hz"]["kernel"]))
        n = np.tanh(
            x @ _np(g["in"]["kernel"])
            + _np(g["in"]["bias"])
            + r * (h @ _np(g["hn"]["kernel"]) + _np(g["hn"]["bias"]))
        )
        h_next = (1.0 - z) * n + z * h
        x = _layer_norm(h_next, rnn.get("norm"))
    logits = x @ _np(head["kernel"]) + _np(head["bias"])
    return logits.astype(np.float32), h_next.astype(np.float32)


def _box_action(spec: ActorSpec, out: np.ndarray) -> np.ndarray:
    """The env action ``[N, D]`` of a continuous head's linear output, clipped to the Box."""
    low = np.asarray(spec.low, np.float32)
    high = np.asarray(spec.high, np.float32)
    x = np.asarray(out, np.float64)
    if spec.head == "tanh":
        x = 0.5 * (high + low) + 0.5 * (high - low) * np.tanh(x)
    return np.clip(x, low, high).astype(np.float32)


def numpy_action(
    spec: ActorSpec, params: Mapping[str, Any], obs: np.ndarray, h: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One actor step's greedy action in plain numpy: ``(actions [N, K or D], h_next [N, H])``.

    What the exported model's ``actions`` output is: the argmax per sub-action (int64) for a
    categorical head; for a continuous one (float32) the Gaussian's mean, or ``center + half ·
    tanh(head)`` for a ``tanh`` head, clipped to ``[spec.low, spec.high]``: the deterministic
    evaluation policy's action (:class:`stigmax.policies.learned.LearnedPolicy`), flattened.
    """
    out, h_next = numpy_forward(params, obs, h, activation=spec.activation)
    if not spec.continuous:
        return greedy_actions(out, spec.nvec), h_next
    return _box_action(spec, out), h_next


def greedy_actions(logits: np.ndarray, nvec: Sequence[int]) -> np.ndarray:
    """Greedy actions ``[N, K]`` int64 from concatenated logits ``[N, sum(nvec)]``.

    Ties go to the lowest index, as in ``MultiCategorical.mode`` and ONNX ``ArgMax``.
    """
    out, start = [], 0
    for n in nvec:
        out.append(np.argmax(logits[..., start : start + n], axis=-1))
        start += int(n)
    return np.stack(out, axis=-1).astype(np.int64)


# ------------------------------------------------------------------------------------------ graph
class _Graph:
    """Accumulates nodes and initializers with unique names."""

    def __init__(self) -> None:
        self.nodes: list[Any] = []
        self.inits: list[Any] = []

    def const(self, name: str, value: np.ndarray) -> str:
        from onnx import numpy_helper

        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(value), name))
        return name

    def op(self, op_type: str, inputs: Sequence[str], name: str, **attrs: Any) -> str:
        from onnx import helper

        out = f"{name}_out"
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], name=name, **attrs))
        return out

    def dense(self, x: str, kernel: np.ndarray, bias: np.ndarray | None, name: str) -> str:
        y = self.op("MatMul", [x, self.const(f"{name}.kernel", _np(kernel))], f"{name}/MatMul")
        if bias is None:
            return y
        return self.op("Add", [y, self.const(f"{name}.bias", _np(bias))], f"{name}/Add")

    def layer_norm(self, x: str, p: Mapping[str, Any] | None, name: str) -> str:
        if p is None:
            return x
        scale = self.const(f"{name}.scale", _np(p["scale"]))
        bias = self.const(f"{name}.bias", _np(p["bias"]))
        return self.op(
            "LayerNormalization", [x, scale, bias], name, axis=-1, epsilon=LAYER_NORM_EPS
        )

    def activation(self, x: str, kind: str, name: str) -> str:
        if kind == "relu":
            return self.op("Relu", [x], name)
        if kind == "tanh":
            return self.op("Tanh", [x], name)
        if kind == "elu":
            return self.op("Elu", [x], name, alpha=1.0)
        if kind == "gelu":  # the tanh approximation, written out (ONNX Gelu needs opset 20)
            c = self.const(f"{name}.c", np.array(0.044715, np.float32))
            k = self.const(f"{name}.k", np.array(np.sqrt(2.0 / np.pi), np.float32))
            half = self.const(f"{name}.half", np.array(0.5, np.float32))
            one = self.const(f"{name}.one", np.array(1.0, np.float32))
            x3 = self.op("Mul", [self.op("Mul", [x, x], f"{name}/x2"), x], f"{name}/x3")
            inner = self.op("Add", [x, self.op("Mul", [x3, c], f"{name}/cx3")], f"{name}/inner")
            t = self.op("Tanh", [self.op("Mul", [inner, k], f"{name}/scaled")], f"{name}/tanh")
            hx = self.op("Mul", [x, half], f"{name}/halfx")
            return self.op("Mul", [hx, self.op("Add", [t, one], f"{name}/onep")], name)
        raise ValueError(f"unknown activation {kind!r}; allowed: elu, gelu, relu, tanh")


def _gcn_graph(g: _Graph, spec: ActorSpec, torso: Mapping[str, Any]) -> str:
    """The :class:`stigmax.nets.GraphEncoder` nodes on ``obs [N, F]``; returns ``[N, hidden]``."""
    local_dim, msg_dim, n = (int(s) for s in spec.graph_layout)
    o = local_dim + msg_dim
    axis1 = g.const("gcn.axis1", np.array([1], np.int64))
    axis2 = g.const("gcn.axis2", np.array([2], np.int64))

    def cols(lo: int, hi: int, name: str) -> str:
        start = g.const(f"{name}.start", np.array([lo], np.int64))
        end = g.const(f"{name}.end", np.array([hi], np.int64))
        return g.op("Slice", ["obs", start, end, axis1], f"{name}/Slice")

    local = cols(0, local_dim, "local")
    msg = cols(local_dim, o, "msg")
    received = cols(o, o + n, "received")  # [N_i, N_j]
    quality = g.op("Unsqueeze", [cols(o + n, o + 2 * n, "quality"), axis2], "quality/Unsqueeze")
    proximity = g.op(
        "Unsqueeze", [cols(o + 2 * n, o + 3 * n, "proximity"), axis2], "proximity/Unsqueeze"
    )
    edges = g.op("Concat", [quality, proximity], "edges", axis=2)  # [N_i, N_j, 2]
    degree = g.op("ReduceSum", [received, axis1], "degree", keepdims=1)
    one = g.const("gcn.one", np.array(1.0, np.float32))
    denom = g.op("Max", [degree, one], "degree/Max")
    weights = g.op("Div", [received, denom], "weights")  # the mean over received messages
    weights = g.op("Unsqueeze", [weights, axis2], "weights/Unsqueeze")  # [N_i, N_j, 1]

    def dense(x: str, name: str) -> str:
        return g.dense(x, torso[name]["kernel"], torso[name]["bias"], name)

    h = dense(local, "embed_local")
    m = dense(msg, "embed_msg")
    for layer in range(spec.mlp_layers):
        gate = g.op("Sigmoid", [dense(edges, f"gate_{layer}")], f"gate_{layer}/Sigmoid")
        sent = dense(m, f"message_{layer}")  # [N_j, H], broadcast over i
        gated = g.op("Mul", [gate, weights], f"agg_{layer}/weights")
        terms = g.op("Mul", [gated, sent], f"agg_{layer}/sent")
        agg = g.op("ReduceSum", [terms, axis1], f"agg_{layer}", keepdims=0)  # [N_i, H]
        pre = g.op("Add", [dense(h, f"update_{layer}"), agg], f"round_{layer}/Add")
        h = g.activation(pre, spec.activation, f"round_{layer}/act")
        h = g.layer_norm(h, torso.get(f"norm_{layer}"), f"norm_{layer}")
        m = h
    return h


def build_onnx_model(
    spec: ActorSpec, params: Mapping[str, Any], metadata: Mapping[str, str] | None = None
) -> Any:
    """The ONNX ``ModelProto`` of one actor step (see the module docstring for the interface).

    The GRU's three input projections are one ``[F, 3H]`` MatMul and its three recurrent ones one
    ``[H, 3H]`` MatMul, split afterwards: fewer, larger matrix products run faster on small CPUs
    and quantize with one scale each. A continuous head (``spec.continuous``) ends in the Box
    action instead of logits (``tanh`` and rescaling for a ``tanh`` head, then ``Min``/``Max`` with
    the bounds). A ``gcn`` spec's batch axis is its fixed swarm size ``N`` (module docstring).
    """
    from onnx import TensorProto, helper

    torso, rnn, head = _layers(params)
    g = _Graph()
    if spec.encoder == "gcn":
        if "embed_local" not in torso:
            raise ValueError("a gcn spec needs GraphEncoder parameters (trunk/torso/embed_local)")
        x = _gcn_graph(g, spec, torso)
    else:
        x = g.layer_norm("obs", torso.get("input_norm"), "input_norm")
    for i in range(spec.mlp_layers if spec.encoder == "mlp" else 0):
        d = torso[f"dense_{i}"]
        x = g.dense(x, d["kernel"], d["bias"], f"dense_{i}")
        x = g.activation(x, spec.activation, f"act_{i}")
        x = g.layer_norm(x, torso.get(f"norm_{i}"), f"norm_{i}")
    hid = spec.hidden
    if spec.recurrent:
        if rnn is None:
            raise ValueError("a recurrent spec needs GRU parameters (trunk/rnn); got none")
        gru = rnn["cell"]["gru"]
        w_x = np.concatenate([_np(gru[k]["kernel"]) for k in ("ir", "iz", "in")], axis=1)
        b_x = np.concatenate([_np(gru[k]["bias"]) for k in ("ir", "iz", "in")])
        w_h = np.concatenate([_np(gru[k]["kernel"]) for k in ("hr", "hz", "hn")], axis=1)
        b_h = np.concatenate([np.zeros(2 * hid, np.float32), _np(gru["hn"]["bias"])])
        gx = g.dense(x, w_x, b_x, "gru_x")  # [N, 3H]: W_ir x + b_ir | W_iz x + b_iz | W_in x + b_in
        gh = g.dense("h_in", w_h, b_h, "gru_h")  # [N, 3H]: W_hr h | W_hz h | W_hn h + b_hn
        sizes = g.const("gru.split", np.array([hid, hid, hid], np.int64))
        names_x = [f"gru_x/{k}" for k in "rzn"]
        names_h = [f"gru_h/{k}" for k in "rzn"]
        g.nodes.append(helper.make_node("Split", [gx, sizes], names_x, name="gru_x/Split", axis=1))
        g.nodes.append(helper.make_node("Split", [gh, sizes], names_h, name="gru_h/Split", axis=1))
        r = g.op("Sigmoid", [g.op("Add", [names_x[0], names_h[0]], "gru/r_pre")], "gru/r")
        z = g.op("Sigmoid", [g.op("Add", [names_x[1], names_h[1]], "gru/z_pre")], "gru/z")
        rn = g.op("Mul", [r, names_h[2]], "gru/r_hn")
        n = g.op("Tanh", [g.op("Add", [names_x[2], rn], "gru/n_pre")], "gru/n")
        # h' = (1 - z) n + z h = n + z (h - n): one fewer constant, the same value.
        diff = g.op("Sub", ["h_in", n], "gru/h_minus_n")
        h_new = g.op("Add", [n, g.op("Mul", [z, diff], "gru/z_diff")], "gru/h_new")
        g.nodes.append(helper.make_node("Identity", [h_new], ["h_out"], name="h_out"))
        x = g.layer_norm(h_new, rnn.get("norm"), "gru_norm")
    else:
        g.nodes.append(helper.make_node("Identity", ["h_in"], ["h_out"], name="h_out"))
    flat = g.dense(x, head["kernel"], head["bias"], "head")
    f32 = TensorProto.FLOAT
    rows: int | str = spec.num_agents or "N"
    inputs = [
        helper.make_tensor_value_info("obs", f32, [rows, spec.obs_dim]),
        helper.make_tensor_value_info("h_in", f32, [rows, spec.state_size]),
    ]
    meta = {
        "obs_dim": str(spec.obs_dim),
        "hidden": str(spec.state_size),
        "recurrent": str(spec.recurrent).lower(),
        "activation": spec.activation,
        "layer_norm": str(spec.layer_norm).lower(),
        "encoder": spec.encoder,
    }
    if spec.encoder == "gcn":
        meta.update(
            graph_layout=",".join(str(s) for s in spec.graph_layout),
            num_agents=str(spec.num_agents),
            gcn_rounds=str(spec.mlp_layers),
            rows="one swarm of num_agents robots in agent order: row i is robot i's step",
        )
    if spec.continuous:
        low, high = np.asarray(spec.low, np.float32), np.asarray(spec.high, np.float32)
        act = flat
        if spec.head == "tanh":
            t = g.op("Tanh", [flat], "squash/Tanh")
            half = g.const("squash.half", (0.5 * (high - low)).astype(np.float32))
            center = g.const("squash.center", (0.5 * (high + low)).astype(np.float32))
            act = g.op("Add", [g.op("Mul", [t, half], "squash/Mul"), center], "squash/Add")
        act = g.op("Min", [act, g.const("clip.high", high)], "clip/Min")
        act = g.op("Max", [act, g.const("clip.low", low)], "clip/Max")
        g.nodes.append(helper.make_node("Identity", [act], ["actions"], name="actions"))
        outputs = [
            helper.make_tensor_value_info("actions", f32, [rows, spec.action_dim]),
            helper.make_tensor_value_info("h_out", f32, [rows, spec.state_size]),
        ]
        meta.update(
            action_head=spec.head,
            action_dim=str(spec.action_dim),
            action_shape=",".join(str(n) for n in spec.action_shape),
            action_low=",".join(repr(float(x)) for x in low),
            action_high=",".join(repr(float(x)) for x in high),
            mlp_widths=",".join(str(w) for w in spec.mlp_widths),
        )
        doc = "stigmax actor step: (obs, h_in) -> (actions, h_out); see stigmax.export"
        return _finish_model(g, inputs, outputs, doc, meta, metadata)
    g.nodes.append(helper.make_node("Identity", [flat], ["logits"], name="logits"))
    parts, start = [], 0
    for k, n_k in enumerate(spec.nvec):
        lo = g.const(f"slice{k}.start", np.array([start], np.int64))
        hi = g.const(f"slice{k}.end", np.array([start + n_k], np.int64))
        ax = g.const(f"slice{k}.axis", np.array([1], np.int64))
        part = g.op("Slice", [flat, lo, hi, ax], f"action{k}/Slice")
        parts.append(g.op("ArgMax", [part], f"action{k}/ArgMax", axis=1, keepdims=1))
        start += n_k
    g.nodes.append(helper.make_node("Concat", parts, ["actions"], name="actions", axis=1))
    outputs = [
        helper.make_tensor_value_info("logits", f32, [rows, spec.num_logits]),
        helper.make_tensor_value_info("h_out", f32, [rows, spec.state_size]),
        helper.make_tensor_value_info("actions", TensorProto.INT64, [rows, len(spec.nvec)]),
    ]
    meta.update(
        action_nvec=",".join(str(n) for n in spec.nvec),
        logits_split="concatenated per sub-action in action_nvec order",
    )
    doc = "stigmax actor step: (obs, h_in) -> (logits, h_out, actions); see stigmax.export"
    return _finish_model(g, inputs, outputs, doc, meta, metadata)


def _finish_model(
    g: _Graph,
    inputs: list[Any],
    outputs: list[Any],
    doc: str,
    meta: dict[str, str],
    metadata: Mapping[str, str] | None,
) -> Any:
    """The checked ``ModelProto`` of ``g`` with its interface and metadata (``metadata`` last)."""
    from onnx import checker, helper

    graph = helper.make_graph(g.nodes, "stigmax_actor_step", inputs, outputs, g.inits)
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="stigmax",
        doc_string=doc,
    )
    model.ir_version = (
        8  # not the newest IR: older onnxruntime builds refuse IR versions they predate
    )
    helper.set_model_props(model, {**meta, **dict(metadata or {})})
    checker.check_model(model)
    return model


# ------------------------------------------------------------------------------------------ runtime
def session(model: Any, threads: int = 1) -> Any:
    """An onnxruntime CPU session for a model (path, bytes or ``ModelProto``).

    One thread by default: what one robot's control loop gets, and what the timings report.
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    if not isinstance(model, (str, bytes, os.PathLike)):
        model = model.SerializeToString()
    return ort.InferenceSession(
        model if isinstance(model, bytes) else str(model), opts, providers=["CPUExecutionProvider"]
    )


def _run(
    sess: Any, obs: np.ndarray, h: np.ndarray, out: str = "logits"
) -> tuple[np.ndarray, np.ndarray]:
    """``(out, h_out)`` of one call: ``out`` is ``logits`` (categorical) or ``actions`` (Box)."""
    y, h_out = sess.run([out, "h_out"], {"obs": obs, "h_in": h})
    return y, h_out


def _main_output(sess: Any) -> str:
    """``logits`` for a categorical model, ``actions`` for a continuous one (no logits)."""
    names = {o.name for o in sess.get_outputs()}
    return "logits" if "logits" in names else "actions"


def _random_obs(
    rng: np.random.Generator, rows: int, obs_dim: int, layout: Sequence[int] = ()
) -> np.ndarray:
    """Random float32 observations ``[rows, obs_dim]``; with a graph ``layout`` ``(local_dim,
    msg_dim, N)`` and ``rows`` a multiple of ``N``, valid swarm rows: normal local and msg blocks, a
    0/1 ``received`` block with an empty diagonal (every fourth row received nothing), link quality
    and proximity in [0, 1]."""
    obs = rng.standard_normal((rows, obs_dim)).astype(np.float32)
    if not layout:
        return obs
    local_dim, msg_dim, n = (int(s) for s in layout)
    o = local_dim + msg_dim
    received = (rng.random((rows // n, n, n)) < 0.5).astype(np.float32)
    received[:, np.arange(n), np.arange(n)] = 0.0
    received[:, ::4] = 0.0
    obs[:, o : o + n] = received.reshape(rows, n)
    obs[:, o + n : o + 3 * n] = rng.random((rows, 2 * n), np.float32)
    return obs


def time_per_robot(sess: Any, obs_dim: int, hidden: int, repeats: int = 300) -> float:
    """Median seconds of one inference per robot, after a warm-up.

    An MLP model is timed on one robot's row (``N = 1``), as a robot runs it. A graph-encoder
    model (fixed batch axis ``N``, metadata ``graph_layout``) is timed on a whole swarm's rows (the
    only input it takes; valid random graphs) and the swarm's median time divided by ``N`` is
    returned: what each robot's own row costs when all ``N`` are computed at once.

    Times what a robot fetches: ``logits`` and ``h_out`` of a categorical model, ``actions`` and
    ``h_out`` of a continuous one.
    """
    out = _main_output(sess)
    rows = sess.get_inputs()[0].shape[0]
    rows = rows if isinstance(rows, int) and rows > 0 else 1
    raw = sess.get_modelmeta().custom_metadata_map.get("graph_layout", "")
    layout = tuple(int(s) for s in raw.split(",")) if raw and rows > 1 else ()
    rng = np.random.default_rng(0)
    obs = _random_obs(rng, rows, obs_dim, layout)
    h = np.zeros((rows, hidden), np.float32)
    for _ in range(20):
        _run(sess, obs, h, out)
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        _run(sess, obs, h, out)
        times[i] = time.perf_counter() - t0
    return float(np.median(times)) / rows


# ------------------------------------------------------------------------------------------ report
@dataclasses.dataclass
class ExportReport:
    """What an export wrote and how well the written model matches the trained actor.

    Attributes:
        path: the written model (the int8 one when ``int8``).
        int8: whether ``path`` holds the quantized model.
        spec: the exported actor's shape.
        float_bytes: size of the float32 model (written or not).
        float_us: float32 inference time per robot (one observation; a graph-encoder model's
            swarm time / N), µs, median, one thread.
        float_max_error: largest |ONNX float − flax| over logits (the actions of a continuous
            actor) and states on random inputs.
        int8_bytes, int8_us: the same for the int8 model (None without ``int8``).
        check_steps: rollout steps of the int8 check (0 without ``int8``).
        agent_steps: alive agent-steps compared.
        action_disagreement: share of them whose int8 greedy joint action differs from float's.
        max_logit_error: largest |int8 − float| logit over the rollout.
        logit_range: range (max − min) of the float logits over the rollout.
        relative_logit_error: ``max_logit_error / logit_range``, what the bound applies to.
        max_state_error: largest |int8 − float| hidden-state entry over the rollout.
        disagreement_bound, logit_error_bound: the bounds the check applied (the second relative).
        max_action_error: continuous actors: largest |int8 − float| action entry over the rollout
            (the four logit and disagreement fields stay None for them).
        relative_action_error: the largest such error relative to its dimension's Box width (the
            float actions' range where the Box is unbounded), what the bound applies to.
        action_error_bound: the bound the check applied to it.
    """

    path: Path
    int8: bool
    spec: ActorSpec
    float_bytes: int
    float_us: float
    float_max_error: float
    int8_bytes: int | None = None
    int8_us: float | None = None
    check_steps: int = 0
    agent_steps: int = 0
    action_disagreement: float | None = None
    max_logit_error: float | None = None
    logit_range: float | None = None
    relative_logit_error: float | None = None
    max_state_error: float | None = None
    disagreement_bound: float | None = None
    logit_error_bound: float | None = None
    max_action_error: float | None = None
    relative_action_error: float | None = None
    action_error_bound: float | None = None

    def format(self) -> str:
        """A human-readable summary, one fact per line."""
        s = self.spec
        if s.continuous:
            shape = "x".join(map(str, s.action_shape))
            actions = f"{s.head} Box {shape} in [{min(s.low):g}, {max(s.high):g}]"
        else:
            actions = "x".join(map(str, s.nvec))
        hidden = f"hidden {s.hidden}" if not s.widths else f"mlp {'-'.join(map(str, s.widths))}"
        if s.encoder == "gcn":
            hidden += f", gcn {s.mlp_layers} rounds over a swarm of {s.num_agents}"
        lines = [
            f"wrote {self.path} ({'int8' if self.int8 else 'float32'})",
            f"actor: obs {s.obs_dim}, {hidden}, {'GRU' if s.recurrent else 'feed-forward'}"
            f", actions {actions}",
            f"float32: {self.float_bytes} bytes, {self.float_us:.1f} us/robot, "
            f"max |onnx - flax| {self.float_max_error:.2e}",
        ]
        if self.int8 and s.continuous:
            lines += [
                f"int8:    {self.int8_bytes} bytes, {self.int8_us:.1f} us/robot",
                f"check:   {self.check_steps} steps, {self.agent_steps} agent-steps, "
                f"max action error {self.max_action_error:.4f} = "
                f"{100 * (self.relative_action_error or 0):.2f}% of the Box width "
                f"(bound {100 * (self.action_error_bound or 0):.2f}%), "
                f"max state error {self.max_state_error:.4f}",
            ]
        elif self.int8:
            lines += [
                f"int8:    {self.int8_bytes} bytes, {self.int8_us:.1f} us/robot",
                f"check:   {self.check_steps} steps, {self.agent_steps} agent-steps, "
                f"action disagreement {100 * (self.action_disagreement or 0):.2f}% "
                f"(bound {100 * (self.disagreement_bound or 0):.2f}%), "
                f"max logit error {self.max_logit_error:.4f} = "
                f"{100 * (self.relative_logit_error or 0):.2f}% of the logit range "
                f"{self.logit_range:.4f} (bound {100 * (self.logit_error_bound or 0):.2f}%), "
                f"max state error {self.max_state_error:.4f}",
            ]
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------ checks
def _flax_step(actor: Any, params: Any, spec: ActorSpec | None = None) -> Any:
    """Jitted ``(obs, h) -> (logits, carry)``; for a continuous ``spec`` ``(actions, carry)``, the
    deterministic evaluation action (``dist.mode()``) clipped to the Box."""
    import jax
    import jax.numpy as jnp

    if spec is not None and spec.continuous:
        low = jnp.asarray(spec.low, jnp.float32)
        high = jnp.asarray(spec.high, jnp.float32)

        @jax.jit
        def box_step(obs: Any, h: Any) -> tuple[Any, Any]:
            no_reset = jnp.zeros((obs.shape[0],), bool)
            carry, dist = actor.apply(params, h, obs, no_reset, method="step")
            return jnp.clip(dist.mode().reshape(obs.shape[0], -1), low, high), carry

        return box_step

    @jax.jit
    def step(obs: Any, h: Any) -> tuple[Any, Any]:
        no_reset = jnp.zeros((obs.shape[0],), bool)
        carry, dist = actor.apply(params, h, obs, no_reset, method="step")
        n = dist.logits.shape[0]
        flat = [dist.logits[:, k, :n_k] for k, n_k in enumerate(actor.num_actions)]
        return jnp.concatenate(flat, axis=-1).reshape(n, -1), carry

    return step


def _check_float(sess: Any, spec: ActorSpec, actor: Any, params: Any, seed: int) -> float:
    """Largest |ONNX − flax| over logits (a continuous actor's actions) and states: random batch,
    then a 20-step recurrence (one swarm of random graphs for a gcn actor)."""
    step = _flax_step(actor, params, spec)
    out = "actions" if spec.continuous else "logits"
    rng = np.random.default_rng(seed)
    n = spec.num_agents or 16  # a gcn model takes exactly one swarm
    err = 0.0
    h_o = np.zeros((n, spec.state_size), np.float32)
    h_f = h_o.copy()
    for _ in range(20):
        obs = _random_obs(rng, n, spec.obs_dim, spec.graph_layout)
        lo, h_o = _run(sess, obs, h_o, out)
        lf, h_f = (np.asarray(a) for a in step(obs, h_f))
        err = max(err, float(np.abs(lo - lf).max()), float(np.abs(h_o - h_f).max(initial=0.0)))
    return err


def float_nodes(spec: ActorSpec) -> tuple[str, ...]:
    """The MatMul nodes of ``spec``'s graph that the int8 export keeps in float32."""
    if spec.encoder != "gcn":
        return FLOAT_NODES
    names = []
    for pattern in GCN_FLOAT_NODES:
        if "*" in pattern:
            names += [pattern.replace("*", str(k)) for k in range(spec.mlp_layers)]
        else:
            names.append(pattern)
    return tuple(names)


def _quantize(src: Path, dst: Path, keep_float: Sequence[str] = FLOAT_NODES) -> None:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    # onnxruntime logs a generic "consider pre-processing" warning on the root logger; the graph
    # is already in the form pre-processing would produce, so keep it out of the report.
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        quantize_dynamic(
            str(src),
            str(dst),
            weight_type=QuantType.QInt8,
            op_types_to_quantize=["MatMul"],
            nodes_to_exclude=list(keep_float),
            per_channel=True,
            extra_options={"MatMulConstBOnly": True},
        )
    finally:
        root.setLevel(level)


def _rows_q(
    sess: Any, spec: ActorSpec, obs: np.ndarray, h: np.ndarray, out: str
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The int8 model's outputs for a swarm's rows: one robot per call (an MLP model, as on a
    robot), or the whole swarm in one call (a gcn model, which takes only that)."""
    if spec.num_agents is not None:
        return [_run(sess, obs, h, out)]
    return [_run(sess, obs[i : i + 1], h[i : i + 1], out) for i in range(obs.shape[0])]


def _check_rollout_start(setup: Any, seed: int) -> tuple[Any, Any, Any, Any, Any, Any]:
    """The int8 check rollout's start: ``(env, env_params, jitted step, key, obs, state)`` of the
    run's env under its last curriculum stage, reset from ``seed``."""
    import jax
    import jax.numpy as jnp

    env = setup.env
    trainer = setup.trainer
    last = jnp.asarray(trainer.tables.num_stages - 1, jnp.int32)
    env_params = jax.tree_util.tree_map(np.asarray, trainer.stage_params(last))
    key, k0 = jax.random.split(jax.random.PRNGKey(seed))
    obs, state = jax.jit(env.reset)(k0, env_params)
    return env, env_params, jax.jit(env.step), key, obs, state


def _compare_rollout(
    setup: Any, sess_f: Any, sess_q: Any, spec: ActorSpec, steps: int, seed: int
) -> dict[str, float]:
    """Drives the run's env (last curriculum stage) with the float model's greedy actions and feeds
    the same observations to the int8 model, one agent per call (the whole swarm for a gcn
    model); each keeps its own hidden state."""
    import jax
    import jax.numpy as jnp

    env, env_params, step, key, obs, state = _check_rollout_start(setup, seed)
    n = env.num_agents
    h_f = np.zeros((n, spec.state_size), np.float32)
    h_q = h_f.copy()
    differ = total = 0
    logit_err = state_err = 0.0
    lo, hi = np.inf, -np.inf
    for _ in range(steps):
        alive = np.asarray(env.alive_of(state))
        obs_np = np.asarray(obs, np.float32)
        lf, h_f = _run(sess_f, obs_np, h_f)
        rows = _rows_q(sess_q, spec, obs_np, h_q, "logits")
        lq = np.concatenate([r[0] for r in rows])
        h_q = np.concatenate([r[1] for r in rows])
        act_f = greedy_actions(lf, spec.nvec)
        act_q = greedy_actions(lq, spec.nvec)
        differ += int(np.sum(np.any(act_f != act_q, axis=-1) & alive))
        total += int(alive.sum())
        if alive.any():
            logit_err = max(logit_err, float(np.abs(lf - lq)[alive].max()))
            lo, hi = min(lo, float(lf[alive].min())), max(hi, float(lf[alive].max()))
            if spec.state_size:
                state_err = max(state_err, float(np.abs(h_f - h_q)[alive].max()))
        key, k = jax.random.split(key)
        obs, state, _, _, _, info = step(k, state, jnp.asarray(act_f, jnp.int32), env_params)
        if bool(info["episode_done"]):
            h_f = np.zeros_like(h_f)
            h_q = np.zeros_like(h_q)
    logit_range = max(hi - lo, 0.0) if total else 0.0
    return {
        "agent_steps": total,
        "disagreement": differ / max(total, 1),
        "logit_error": logit_err,
        "logit_range": logit_range,
        "relative_logit_error": logit_err / logit_range if logit_range > 0 else 0.0,
        "state_error": state_err,
    }


def _compare_rollout_box(
    setup: Any, sess_f: Any, sess_q: Any, spec: ActorSpec, steps: int, seed: int
) -> dict[str, float]:
    """:func:`_compare_rollout` for a continuous actor: the env is driven by the float model's
    actions; the largest |int8 − float| action entry, absolute and relative to its dimension's Box
    width (the float actions' range over the rollout where the Box is unbounded)."""
    import jax
    import jax.numpy as jnp

    env, env_params, step, key, obs, state = _check_rollout_start(setup, seed)
    n = env.num_agents
    d = spec.action_dim
    h_f = np.zeros((n, spec.state_size), np.float32)
    h_q = h_f.copy()
    total = 0
    state_err = 0.0
    err = np.zeros(d)  # largest |int8 - float| per action dimension
    lo, hi = np.full(d, np.inf), np.full(d, -np.inf)
    for _ in range(steps):
        alive = np.asarray(env.alive_of(state))
        obs_np = np.asarray(obs, np.float32)
        af, h_f = _run(sess_f, obs_np, h_f, "actions")
        rows = _rows_q(sess_q, spec, obs_np, h_q, "actions")
        aq = np.concatenate([r[0] for r in rows])
        h_q = np.concatenate([r[1] for r in rows])
        total += int(alive.sum())
        if alive.any():
            err = np.maximum(err, np.abs(af - aq)[alive].max(axis=0))
            lo, hi = np.minimum(lo, af[alive].min(axis=0)), np.maximum(hi, af[alive].max(axis=0))
            if spec.state_size:
                state_err = max(state_err, float(np.abs(h_f - h_q)[alive].max()))
        key, k = jax.random.split(key)
        actions = jnp.asarray(af.reshape((n, *spec.action_shape)), jnp.float32)
        obs, state, _, _, _, info = step(k, state, actions, env_params)
        if bool(info["episode_done"]):
            h_f = np.zeros_like(h_f)
            h_q = np.zeros_like(h_q)
    width = np.asarray(spec.high, np.float64) - np.asarray(spec.low, np.float64)
    seen = np.where(hi >= lo, hi - lo, 0.0)
    scale = np.where(np.isfinite(width), width, seen)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(scale > 0, err / scale, np.where(err > 0, np.inf, 0.0))
    return {
        "agent_steps": total,
        "action_error": float(err.max(initial=0.0)),
        "relative_action_error": float(rel.max(initial=0.0)),
        "state_error": state_err,
    }


# ------------------------------------------------------------------------------------------ export
def export_onnx(
    run_dir: str | Path,
    path: str | Path,
    *,
    int8: bool = False,
    check_steps: int = 200,
    seed: int = 0,
    max_disagreement: float = MAX_ACTION_DISAGREEMENT,
    max_logit_error: float = MAX_LOGIT_ERROR,
    max_action_error: float = MAX_ACTION_ERROR,
) -> ExportReport:
    """Exports the latest checkpoint of a run's actor to ONNX at ``path``.

    Categorical MAPPO/IPPO actors export logits and greedy actions; Box actors (MAPPO/IPPO's
    Gaussian head, DDPG, SAC) their deterministic evaluation action (see the module docstring).

    The float model is always built and checked against the flax actor (random inputs and a
    20-step recurrence, within :data:`FLOAT_TOLERANCE`). With ``int8`` the dynamically quantized
    model is checked over a ``check_steps``-step rollout (see the module docstring) and written to
    ``path`` instead of the float one if it passes. The write is atomic (a temporary file in the
    same directory, then ``os.replace``): ``path`` holds the old file or the complete new one.

    Args:
        run_dir: a ``stigmax train`` run directory.
        path: the ``.onnx`` file to write.
        int8: write the int8 model (after its check) instead of the float32 one.
        check_steps: rollout steps of the int8 check (>= 1 when ``int8``).
        seed: seeds the float check's random inputs and the check rollout.
        max_disagreement: largest accepted share of differing greedy joint actions.
        max_logit_error: largest accepted logit difference, as a share of the float logits'
            range over the check rollout.
        max_action_error: continuous actors: largest accepted action difference, as a share of
            the Box's width in that dimension.

    Returns:
        An :class:`ExportReport`.

    Raises:
        ExportError: the actor is not exportable (see :func:`actor_spec`), the float model does not
            match flax, or the int8 model exceeds a bound; nothing is written then.
        ValueError: not a run directory, or ``check_steps < 1`` with ``int8``.
    """
    import onnx

    from stigmax.train import load_run

    if int8 and check_steps < 1:
        raise ValueError(f"check_steps must be >= 1 to check an int8 export, got {check_steps}")
    run_dir, path = Path(run_dir), Path(path)
    setup, ts = load_run(run_dir)
    actor, params = setup.trainer.actor, ts.actor_params
    obs_dim = int(setup.env.observation_space().shape[-1])
    spec = actor_spec(actor, obs_dim, setup.env.action_space())
    params_np = _to_numpy(params)
    meta = {"env": str(setup.config["env"]), "source_run": str(run_dir.resolve())}
    meta.update(_sim_params_meta(setup.env))
    model = build_onnx_model(spec, params_np, meta)
    float_bytes = model.SerializeToString()
    sess_f = session(float_bytes)
    float_err = _check_float(sess_f, spec, actor, params, seed)
    if not float_err <= FLOAT_TOLERANCE:
        raise ExportError(
            f"float ONNX model differs from the flax actor by {float_err:.3g} (allowed "
            f"{FLOAT_TOLERANCE}); nothing written"
        )
    report = ExportReport(
        path=path,
        int8=int8,
        spec=spec,
        float_bytes=len(float_bytes),
        float_us=1e6 * time_per_robot(sess_f, spec.obs_dim, spec.state_size),
        float_max_error=float_err,
    )
    if not int8:
        atomic_write_bytes(path, float_bytes)
        return report

    with tempfile.TemporaryDirectory(prefix="stigmax-export-") as tmp:
        src, dst = Path(tmp) / "float.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(float_bytes)
        _quantize(src, dst, float_nodes(spec))
        q_model = onnx.load(str(dst))
    q_meta = {p.key: p.value for p in q_model.metadata_props}
    sess_q = session(q_model)
    if spec.continuous:
        return _accept_box_int8(
            report, setup, sess_f, sess_q, q_model, q_meta, check_steps, seed, max_action_error
        )
    stats = _compare_rollout(setup, sess_f, sess_q, spec, check_steps, seed)
    report.int8_us = 1e6 * time_per_robot(sess_q, spec.obs_dim, spec.state_size)
    report.check_steps = check_steps
    report.agent_steps = int(stats["agent_steps"])
    report.action_disagreement = stats["disagreement"]
    report.max_logit_error = stats["logit_error"]
    report.logit_range = stats["logit_range"]
    report.relative_logit_error = stats["relative_logit_error"]
    report.max_state_error = stats["state_error"]
    report.disagreement_bound = max_disagreement
    report.logit_error_bound = max_logit_error
    problems = []
    if not stats["disagreement"] <= max_disagreement:
        problems.append(
            f"greedy actions differ on {100 * stats['disagreement']:.2f}% of "
            f"{report.agent_steps} agent-steps (allowed {100 * max_disagreement:.2f}%)"
        )
    if not stats["relative_logit_error"] <= max_logit_error:
        problems.append(
            f"max logit error {stats['logit_error']:.4g} is "
            f"{100 * stats['relative_logit_error']:.2f}% of the float logits' range "
            f"{stats['logit_range']:.4g} (allowed {100 * max_logit_error:.2f}%)"
        )
    if problems:
        raise ExportError(
            "int8 model refused, nothing written: "
            + "; ".join(problems)
            + ". Export the float32 model instead (drop --int8)."
        )
    return _write_int8(
        report,
        q_model,
        q_meta,
        spec,
        check_steps,
        int8_action_disagreement=f"{stats['disagreement']:.6f}",
        int8_max_logit_error=f"{stats['logit_error']:.6f}",
    )


def _write_int8(
    report: ExportReport,
    q_model: Any,
    q_meta: dict[str, str],
    spec: ActorSpec,
    check_steps: int,
    **checked: str,
) -> ExportReport:
    """Writes an accepted int8 model atomically to ``report.path``, with the quantization and the
    check's measured errors (``checked``) in its metadata."""
    import onnx

    q_meta.update(
        quantization="dynamic int8 (onnxruntime), float32: " + ", ".join(float_nodes(spec)),
        **checked,
        int8_check_steps=str(check_steps),
    )
    onnx.helper.set_model_props(q_model, q_meta)
    q_bytes = q_model.SerializeToString()
    report.int8_bytes = len(q_bytes)
    atomic_write_bytes(report.path, q_bytes)
    return report


def _accept_box_int8(
    report: ExportReport,
    setup: Any,
    sess_f: Any,
    sess_q: Any,
    q_model: Any,
    q_meta: dict[str, str],
    check_steps: int,
    seed: int,
    max_action_error: float,
) -> ExportReport:
    """The int8 check of a continuous actor (:func:`_compare_rollout_box`); writes the model to
    ``report.path`` if it passes, else raises :class:`ExportError`."""

    spec = report.spec
    stats = _compare_rollout_box(setup, sess_f, sess_q, spec, check_steps, seed)
    report.int8_us = 1e6 * time_per_robot(sess_q, spec.obs_dim, spec.state_size)
    report.check_steps = check_steps
    report.agent_steps = int(stats["agent_steps"])
    report.max_action_error = stats["action_error"]
    report.relative_action_error = stats["relative_action_error"]
    report.max_state_error = stats["state_error"]
    report.action_error_bound = max_action_error
    if not stats["relative_action_error"] <= max_action_error:
        raise ExportError(
            "int8 model refused, nothing written: "
            f"max action error {stats['action_error']:.4g} is "
            f"{100 * stats['relative_action_error']:.2f}% of the Box width over "
            f"{report.agent_steps} agent-steps (allowed {100 * max_action_error:.2f}%). "
            "Export the float32 model instead (drop --int8)."
        )
    return _write_int8(
        report,
        q_model,
        q_meta,
        spec,
        check_steps,
        int8_max_action_error=f"{stats['action_error']:.6f}",
        int8_relative_action_error=f"{stats['relative_action_error']:.6f}",
    )


def _sim_params_meta(env: Any) -> dict[str, str]:
    """``{"sim_params": JSON}`` of a foraging env, so the robot runtime builds the observation
    with the constants the policy was trained with; empty for other envs."""
    from stigmax.robot.runtime import SimParams

    unwrapped = getattr(env, "unwrapped", env)
    if getattr(unwrapped, "env_id", None) != "foraging-v0":
        return {}
    return {"sim_params": json.dumps(SimParams.from_env(unwrapped).to_dict())}


def _to_numpy(params: Any) -> Any:
    import jax

    return jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), jax.device_get(params))


# ------------------------------------------------------------------------------------------ CLI
def main_export(argv: Sequence[str] | None = None) -> int:
    """``stigmax export RUN --onnx FILE [--int8]``: exports, prints the report; exit status 1 if
    the export was refused."""
    parser = argparse.ArgumentParser(
        prog="stigmax export",
        description="Export a trained actor to ONNX (hidden state as explicit input/output).",
    )
    parser.add_argument("run", help="run directory written by 'stigmax train'")
    parser.add_argument("--onnx", required=True, metavar="FILE", help="the .onnx file to write")
    parser.add_argument(
        "--int8", action="store_true", help="write the dynamically quantized int8 model"
    )
    parser.add_argument(
        "--check-steps", type=int, default=200, help="rollout steps of the int8 check"
    )
    parser.add_argument(
        "--max-disagreement",
        type=float,
        default=MAX_ACTION_DISAGREEMENT,
        help="largest accepted share of differing greedy actions (default %(default)s)",
    )
    parser.add_argument(
        "--max-logit-error",
        type=float,
        default=MAX_LOGIT_ERROR,
        help="largest accepted logit difference as a share of the float logit range "
        "(default %(default)s)",
    )
    parser.add_argument(
        "--max-action-error",
        type=float,
        default=MAX_ACTION_ERROR,
        help="continuous actors: largest accepted int8 action difference as a share of the "
        "Box width (default %(default)s)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the checks")
    args = parser.parse_args(list(argv) if argv is not None else None)
    try:
        report = export_onnx(
            args.run,
            args.onnx,
            int8=args.int8,
            check_steps=args.check_steps,
            seed=args.seed,
            max_disagreement=args.max_disagreement,
            max_logit_error=args.max_logit_error,
            max_action_error=args.max_action_error,
        )
    except (ExportError, ValueError) as err:
        print(f"stigmax export: {err}", file=sys.stderr)
        return 1
    print(report.format())
    return 0
