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
FLOAT_NODES = ("dense_0/MatMul", "head/MatMul")
"""MatMul nodes the int8 export keeps in float32 (see the module docstring for why)."""
FLOAT_TOLERANCE = 1e-4
"""Largest logit or state difference between the float ONNX model and the flax actor that export
accepts (float32 rounding is ~1e-6; anything near this bound is a bug, not rounding)."""

__all__ = [
    "FLOAT_NODES",
    "FLOAT_TOLERANCE",
    "MAX_ACTION_DISAGREEMENT",
    "MAX_LOGIT_ERROR",
    "OPSET",
    "ActorSpec",
    "ExportError",
    "ExportReport",
    "actor_spec",
    "build_onnx_model",
    "export_onnx",
    "greedy_actions",
    "main_export",
    "numpy_forward",
    "session",
    "time_per_robot",
]


class ExportError(RuntimeError):
    """An export that failed its checks (int8 too far from float, float ONNX not matching flax)."""


# ------------------------------------------------------------------------------------------ spec
@dataclasses.dataclass(frozen=True)
class ActorSpec:
    """What the exported graph needs to know about an :class:`stigmax.nets.Actor` module.

    Attributes:
        obs_dim: observation width.
        hidden: MLP width and GRU state size.
        mlp_layers: Dense blocks before the GRU.
        activation: ``relu``, ``tanh``, ``elu`` or ``gelu`` (flax's tanh approximation).
        layer_norm: LayerNorms on the input, after each block and on the GRU output.
        recurrent: whether a GRU follows the MLP.
        nvec: choices per sub-action.
    """

    obs_dim: int
    hidden: int
    mlp_layers: int
    activation: str
    layer_norm: bool
    recurrent: bool
    nvec: tuple[int, ...]

    @property
    def state_size(self) -> int:
        """Width of ``h_in``/``h_out``: ``hidden`` when recurrent, 0 when feed-forward."""
        return self.hidden if self.recurrent else 0

    @property
    def num_logits(self) -> int:
        """Width of the concatenated ``logits`` output."""
        return int(sum(self.nvec))


def actor_spec(actor: Any, obs_dim: int) -> ActorSpec:
    """The :class:`ActorSpec` of a flax :class:`stigmax.nets.Actor` for observations of ``obs_dim``.

    Raises:
        ExportError: for a convolutional actor (``encoder='cnn'``, not built by the graph writer),
            or a continuous-action (Gaussian-head) actor. The graph, its ``logits`` output,
            the greedy-action check and the robot runtime all assume categorical sub-actions; a Box
            policy is refused here, before anything is built or written, rather than failing later.
    """
    if getattr(actor, "continuous_dim", None) is not None:
        raise ExportError(
            "continuous-action policies are not exportable yet: this run's actor has a Gaussian "
            f"head over {actor.continuous_dim} action dimensions; ONNX export supports "
            "(Multi)Discrete actors only"
        )
    if getattr(actor, "encoder", "mlp") != "mlp":
        raise ExportError(
            f"convolutional policies are not exportable yet: this run's actor uses encoder "
            f"{actor.encoder!r}; ONNX export builds MLP (+ GRU) actors only"
        )
    return ActorSpec(
        obs_dim=int(obs_dim),
        hidden=int(actor.hidden),
        mlp_layers=int(actor.mlp_layers),
        activation=str(actor.activation),
        layer_norm=bool(actor.layer_norm),
        recurrent=bool(actor.recurrent),
        nvec=tuple(int(n) for n in actor.num_actions),
    )


def _inner(params: Mapping[str, Any]) -> Mapping[str, Any]:
    """The ``{"trunk": ..., "head": ...}`` level of flax params, with or without ``"params"``."""
    p = params.get("params", params)
    if "trunk" not in p or "head" not in p:
        raise ValueError(
            f"not Actor parameters: expected keys 'trunk' and 'head', got {sorted(p)} "
            "(pass train_state.actor_params)"
        )
    return p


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
    """
    p = _inner(params)
    trunk = p["trunk"]
    torso = trunk["torso"]
    x = np.asarray(obs, np.float64)
    x = _layer_norm(x, torso.get("input_norm"))
    i = 0
    while f"dense_{i}" in torso:
        d = torso[f"dense_{i}"]
        x = _activate(x @ _np(d["kernel"]) + _np(d["bias"]), activation)
        x = _layer_norm(x, torso.get(f"norm_{i}"))
        i += 1
    h = np.asarray(h, np.float64)
    h_next = h
    if "rnn" in trunk:
        g = trunk["rnn"]["cell"]["gru"]
        r = _sigmoid(x @ _np(g["ir"]["kernel"]) + _np(g["ir"]["bias"]) + h @ _np(g["hr"]["kernel"]))
        z = _sigmoid(x @ _np(g["iz"]["kernel"]) + _np(g["iz"]["bias"]) + h @ _np(g["hz"]["kernel"]))
        n = np.tanh(
            x @ _np(g["in"]["kernel"])
            + _np(g["in"]["bias"])
            + r * (h @ _np(g["hn"]["kernel"]) + _np(g["hn"]["bias"]))
        )
        h_next = (1.0 - z) * n + z * h
        x = _layer_norm(h_next, trunk["rnn"].get("norm"))
    head = p["head"]["Dense_0"]
    logits = x @ _np(head["kernel"]) + _np(head["bias"])
    return logits.astype(np.float32), h_next.astype(np.float32)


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


def build_onnx_model(
    spec: ActorSpec, params: Mapping[str, Any], metadata: Mapping[str, str] | None = None
) -> Any:
    """The ONNX ``ModelProto`` of one actor step (see the module docstring for the interface).

    The GRU's three input projections are one ``[F, 3H]`` MatMul and its three recurrent ones one
    ``[H, 3H]`` MatMul, split afterwards: fewer, larger matrix products run faster on small CPUs
    and quantize with one scale each.
    """
    from onnx import TensorProto, checker, helper

    p = _inner(params)
    trunk = p["trunk"]
    torso = trunk["torso"]
    g = _Graph()
    x = g.layer_norm("obs", torso.get("input_norm"), "input_norm")
    for i in range(spec.mlp_layers):
        d = torso[f"dense_{i}"]
        x = g.dense(x, d["kernel"], d["bias"], f"dense_{i}")
        x = g.activation(x, spec.activation, f"act_{i}")
        x = g.layer_norm(x, torso.get(f"norm_{i}"), f"norm_{i}")
    hid = spec.hidden
    if spec.recurrent:
        gru = trunk["rnn"]["cell"]["gru"]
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
        x = g.layer_norm(h_new, trunk["rnn"].get("norm"), "gru_norm")
    else:
        g.nodes.append(helper.make_node("Identity", ["h_in"], ["h_out"], name="h_out"))
    head = p["head"]["Dense_0"]
    flat = g.dense(x, head["kernel"], head["bias"], "head")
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

    f32 = TensorProto.FLOAT
    graph = helper.make_graph(
        g.nodes,
        "stigmax_actor_step",
        [
            helper.make_tensor_value_info("obs", f32, ["N", spec.obs_dim]),
            helper.make_tensor_value_info("h_in", f32, ["N", spec.state_size]),
        ],
        [
            helper.make_tensor_value_info("logits", f32, ["N", spec.num_logits]),
            helper.make_tensor_value_info("h_out", f32, ["N", spec.state_size]),
            helper.make_tensor_value_info("actions", TensorProto.INT64, ["N", len(spec.nvec)]),
        ],
        g.inits,
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="stigmax",
        doc_string="stigmax actor step: (obs, h_in) -> (logits, h_out, actions); see stigmax.export",
    )
    model.ir_version = (
        8  # not the newest IR: older onnxruntime builds refuse IR versions they predate
    )
    meta = {
        "obs_dim": str(spec.obs_dim),
        "hidden": str(spec.state_size),
        "recurrent": str(spec.recurrent).lower(),
        "activation": spec.activation,
        "layer_norm": str(spec.layer_norm).lower(),
        "action_nvec": ",".join(str(n) for n in spec.nvec),
        "logits_split": "concatenated per sub-action in action_nvec order",
        **dict(metadata or {}),
    }
    helper.set_model_props(model, meta)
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


def _run(sess: Any, obs: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    logits, h_out = sess.run(["logits", "h_out"], {"obs": obs, "h_in": h})
    return logits, h_out


def time_per_robot(sess: Any, obs_dim: int, hidden: int, repeats: int = 300) -> float:
    """Median seconds of one inference for one robot (``N = 1``), after a warm-up."""
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((1, obs_dim)).astype(np.float32)
    h = np.zeros((1, hidden), np.float32)
    for _ in range(20):
        _run(sess, obs, h)
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        _run(sess, obs, h)
        times[i] = time.perf_counter() - t0
    return float(np.median(times))


# ------------------------------------------------------------------------------------------ report
@dataclasses.dataclass
class ExportReport:
    """What an export wrote and how well the written model matches the trained actor.

    Attributes:
        path: the written model (the int8 one when ``int8``).
        int8: whether ``path`` holds the quantized model.
        spec: the exported actor's shape.
        float_bytes: size of the float32 model (written or not).
        float_us: float32 inference time per robot (one observation), µs, median, one thread.
        float_max_error: largest |ONNX float − flax| over logits and states on random inputs.
        int8_bytes, int8_us: the same for the int8 model (None without ``int8``).
        check_steps: rollout steps of the int8 check (0 without ``int8``).
        agent_steps: alive agent-steps compared.
        action_disagreement: share of them whose int8 greedy joint action differs from float's.
        max_logit_error: largest |int8 − float| logit over the rollout.
        logit_range: range (max − min) of the float logits over the rollout.
        relative_logit_error: ``max_logit_error / logit_range``, what the bound applies to.
        max_state_error: largest |int8 − float| hidden-state entry over the rollout.
        disagreement_bound, logit_error_bound: the bounds the check applied (the second relative).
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

    def format(self) -> str:
        """A human-readable summary, one fact per line."""
        s = self.spec
        lines = [
            f"wrote {self.path} ({'int8' if self.int8 else 'float32'})",
            f"actor: obs {s.obs_dim}, hidden {s.hidden}, {'GRU' if s.recurrent else 'feed-forward'}"
            f", actions {'x'.join(map(str, s.nvec))}",
            f"float32: {self.float_bytes} bytes, {self.float_us:.1f} us/robot, "
            f"max |onnx - flax| {self.float_max_error:.2e}",
        ]
        if self.int8:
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
def _flax_step(actor: Any, params: Any) -> Any:
    import jax
    import jax.numpy as jnp

    @jax.jit
    def step(obs: Any, h: Any) -> tuple[Any, Any]:
        no_reset = jnp.zeros((obs.shape[0],), bool)
        carry, dist = actor.apply(params, h, obs, no_reset, method="step")
        n = dist.logits.shape[0]
        flat = [dist.logits[:, k, :n_k] for k, n_k in enumerate(actor.num_actions)]
        return jnp.concatenate(flat, axis=-1).reshape(n, -1), carry

    return step


def _check_float(sess: Any, spec: ActorSpec, actor: Any, params: Any, seed: int) -> float:
    """Largest |ONNX − flax| over logits and states: random batch, then a 20-step recurrence."""
    step = _flax_step(actor, params)
    rng = np.random.default_rng(seed)
    n = 16
    err = 0.0
    h_o = np.zeros((n, spec.state_size), np.float32)
    h_f = h_o.copy()
    for _ in range(20):
        obs = rng.standard_normal((n, spec.obs_dim)).astype(np.float32)
        lo, h_o = _run(sess, obs, h_o)
        lf, h_f = (np.asarray(a) for a in step(obs, h_f))
        err = max(err, float(np.abs(lo - lf).max()), float(np.abs(h_o - h_f).max(initial=0.0)))
    return err


def _quantize(src: Path, dst: Path) -> None:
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
            nodes_to_exclude=list(FLOAT_NODES),
            per_channel=True,
            extra_options={"MatMulConstBOnly": True},
        )
    finally:
        root.setLevel(level)


def _compare_rollout(
    setup: Any, sess_f: Any, sess_q: Any, spec: ActorSpec, steps: int, seed: int
) -> dict[str, float]:
    """Drives the run's env (last curriculum stage) with the float model's greedy actions and feeds
    the same observations to the int8 model, one agent per call; each keeps its own hidden state."""
    import jax
    import jax.numpy as jnp

    env = setup.env
    trainer = setup.trainer
    last = jnp.asarray(trainer.tables.num_stages - 1, jnp.int32)
    env_params = jax.tree_util.tree_map(np.asarray, trainer.stage_params(last))
    reset = jax.jit(env.reset)
    step = jax.jit(env.step)
    key = jax.random.PRNGKey(seed)
    key, k0 = jax.random.split(key)
    obs, state = reset(k0, env_params)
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
        rows = [_run(sess_q, obs_np[i : i + 1], h_q[i : i + 1]) for i in range(n)]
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
) -> ExportReport:
    """Exports the latest checkpoint of a run's actor to ONNX at ``path``.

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

    Returns:
        An :class:`ExportReport`.

    Raises:
        ExportError: the float model does not match flax, or the int8 model exceeds a bound;
            nothing is written then.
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
    spec = actor_spec(actor, obs_dim)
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
        _quantize(src, dst)
        q_model = onnx.load(str(dst))
    q_meta = {p.key: p.value for p in q_model.metadata_props}
    sess_q = session(q_model)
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
    q_meta.update(
        quantization="dynamic int8 (onnxruntime), float32: " + ", ".join(FLOAT_NODES),
        int8_action_disagreement=f"{stats['disagreement']:.6f}",
        int8_max_logit_error=f"{stats['logit_error']:.6f}",
        int8_check_steps=str(check_steps),
    )
    onnx.helper.set_model_props(q_model, q_meta)
    q_bytes = q_model.SerializeToString()
    report.int8_bytes = len(q_bytes)
    atomic_write_bytes(path, q_bytes)
    return report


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
        )
    except (ExportError, ValueError) as err:
        print(f"stigmax export: {err}", file=sys.stderr)
        return 1
    print(report.format())
    return 0
