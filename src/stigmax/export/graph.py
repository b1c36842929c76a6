"""The ONNX graph of one actor step, written node by node with :mod:`onnx.helper` from the flax
parameters (see ``docs/export.md`` for the interface and why it is hand-written)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from stigmax.export.describe import f32, layers
from stigmax.export.reference import LAYER_NORM_EPS
from stigmax.nets.description import ActorDescription

OPSET = 17
"""ONNX opset of exported models: the first with ``LayerNormalization`` (tested with onnxruntime
1.32)."""
IR_VERSION = 8
"""ONNX IR version of exported models: not the newest, since older onnxruntime builds refuse IR
versions they predate."""

__all__ = ["IR_VERSION", "OPSET", "build_onnx_model"]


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

    def identity(self, x: str, out: str) -> None:
        """Names ``x`` as the graph output ``out``."""
        from onnx import helper

        self.nodes.append(helper.make_node("Identity", [x], [out], name=out))

    def dense(self, x: str, kernel: np.ndarray, bias: np.ndarray | None, name: str) -> str:
        y = self.op("MatMul", [x, self.const(f"{name}.kernel", f32(kernel))], f"{name}/MatMul")
        if bias is None:
            return y
        return self.op("Add", [y, self.const(f"{name}.bias", f32(bias))], f"{name}/Add")

    def layer_norm(self, x: str, p: Mapping[str, Any] | None, name: str) -> str:
        if p is None:
            return x
        scale = self.const(f"{name}.scale", f32(p["scale"]))
        bias = self.const(f"{name}.bias", f32(p["bias"]))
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


def _gcn_graph(g: _Graph, spec: ActorDescription, torso: Mapping[str, Any]) -> str:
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
    spec: ActorDescription, params: Mapping[str, Any], metadata: Mapping[str, str] | None = None
) -> Any:
    """The ONNX ``ModelProto`` of one actor step (interface: ``docs/export.md``).

    Inputs ``obs [N, obs_dim]`` and ``h_in [N, state_size]``; outputs ``logits``, ``h_out`` and
    greedy ``actions`` for a categorical head, ``actions`` (the Box action) and ``h_out`` for a
    continuous one (``tanh`` and rescaling for a ``tanh`` head, then ``Min``/``Max`` with the
    bounds). A ``gcn`` spec's batch axis is its fixed swarm size ``N``. ``metadata`` is added to
    (and overrides) the model's own metadata.
    """
    torso, rnn, head = layers(params)
    g = _Graph()
    if spec.encoder == "gcn":
        if "embed_local" not in torso:
            raise ValueError("a gcn spec needs GraphEncoder parameters (trunk/torso/embed_local)")
        x = _gcn_graph(g, spec, torso)
    else:
        x = _mlp_graph(g, spec, torso)
    if spec.recurrent:
        if rnn is None:
            raise ValueError("a recurrent spec needs GRU parameters (trunk/rnn); got none")
        x = _gru_graph(g, spec, rnn, x)
    else:
        g.identity("h_in", "h_out")
    flat = g.dense(x, head["kernel"], head["bias"], "head")
    if spec.continuous:
        outputs, meta = _box_outputs(g, spec, flat)
        doc = "stigmax actor step: (obs, h_in) -> (actions, h_out); see stigmax.export"
    else:
        outputs, meta = _categorical_outputs(g, spec, flat)
        doc = "stigmax actor step: (obs, h_in) -> (logits, h_out, actions); see stigmax.export"
    from onnx import TensorProto, helper

    inputs = [
        helper.make_tensor_value_info("obs", TensorProto.FLOAT, [_rows(spec), spec.obs_dim]),
        helper.make_tensor_value_info("h_in", TensorProto.FLOAT, [_rows(spec), spec.state_size]),
    ]
    return _finish_model(g, inputs, outputs, doc, {**_base_meta(spec), **meta}, metadata)


def _rows(spec: ActorDescription) -> int | str:
    """The batch axis: a ``gcn`` model's fixed swarm size, else the free ``N``."""
    return spec.num_agents or "N"


def _mlp_graph(g: _Graph, spec: ActorDescription, torso: Mapping[str, Any]) -> str:
    """Optional input LayerNorm, then ``Dense → activation [→ LayerNorm]`` blocks on ``obs``."""
    x = g.layer_norm("obs", torso.get("input_norm"), "input_norm")
    for i in range(spec.mlp_layers):
        d = torso[f"dense_{i}"]
        x = g.dense(x, d["kernel"], d["bias"], f"dense_{i}")
        x = g.activation(x, spec.activation, f"act_{i}")
        x = g.layer_norm(x, torso.get(f"norm_{i}"), f"norm_{i}")
    return x


def _gru_graph(g: _Graph, spec: ActorDescription, rnn: Mapping[str, Any], x: str) -> str:
    """The flax ``GRUCell`` on ``x`` and ``h_in``; writes ``h_out`` and returns the (normed)
    output.

    The three input projections are one ``[F, 3H]`` MatMul and the three recurrent ones one
    ``[H, 3H]`` MatMul, split afterwards: fewer, larger matrix products run faster on small CPUs
    and quantize with one scale each.
    """
    from onnx import helper

    hid = spec.hidden
    gru = rnn["cell"]["gru"]
    w_x = np.concatenate([f32(gru[k]["kernel"]) for k in ("ir", "iz", "in")], axis=1)
    b_x = np.concatenate([f32(gru[k]["bias"]) for k in ("ir", "iz", "in")])
    w_h = np.concatenate([f32(gru[k]["kernel"]) for k in ("hr", "hz", "hn")], axis=1)
    b_h = np.concatenate([np.zeros(2 * hid, np.float32), f32(gru["hn"]["bias"])])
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
    g.identity(h_new, "h_out")
    return g.layer_norm(h_new, rnn.get("norm"), "gru_norm")


def _base_meta(spec: ActorDescription) -> dict[str, str]:
    """The metadata every exported model carries: its input shape and network."""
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
    return meta


def _box_outputs(g: _Graph, spec: ActorDescription, flat: str) -> tuple[list[Any], dict[str, str]]:
    """The Box action of a continuous head's linear output ``flat``: ``center + half ·
    tanh(flat)`` for a ``tanh`` head, then clipped; the outputs and their metadata."""
    from onnx import TensorProto, helper

    low, high = np.asarray(spec.low, np.float32), np.asarray(spec.high, np.float32)
    act = flat
    if spec.head == "tanh":
        t = g.op("Tanh", [flat], "squash/Tanh")
        half = g.const("squash.half", (0.5 * (high - low)).astype(np.float32))
        center = g.const("squash.center", (0.5 * (high + low)).astype(np.float32))
        act = g.op("Add", [g.op("Mul", [t, half], "squash/Mul"), center], "squash/Add")
    act = g.op("Min", [act, g.const("clip.high", high)], "clip/Min")
    act = g.op("Max", [act, g.const("clip.low", low)], "clip/Max")
    g.identity(act, "actions")
    f = TensorProto.FLOAT
    outputs = [
        helper.make_tensor_value_info("actions", f, [_rows(spec), spec.action_dim]),
        helper.make_tensor_value_info("h_out", f, [_rows(spec), spec.state_size]),
    ]
    meta = {
        "action_head": spec.head,
        "action_dim": str(spec.action_dim),
        "action_shape": ",".join(str(n) for n in spec.action_shape),
        "action_low": ",".join(repr(float(x)) for x in low),
        "action_high": ",".join(repr(float(x)) for x in high),
        "mlp_widths": ",".join(str(w) for w in spec.mlp_widths),
    }
    return outputs, meta


def _categorical_outputs(
    g: _Graph, spec: ActorDescription, flat: str
) -> tuple[list[Any], dict[str, str]]:
    """``logits`` (``flat``) and the greedy ``actions``, one ``ArgMax`` per sub-action; the
    outputs and their metadata."""
    from onnx import TensorProto, helper

    g.identity(flat, "logits")
    parts, start = [], 0
    for k, n_k in enumerate(spec.nvec):
        lo = g.const(f"slice{k}.start", np.array([start], np.int64))
        hi = g.const(f"slice{k}.end", np.array([start + n_k], np.int64))
        ax = g.const(f"slice{k}.axis", np.array([1], np.int64))
        part = g.op("Slice", [flat, lo, hi, ax], f"action{k}/Slice")
        parts.append(g.op("ArgMax", [part], f"action{k}/ArgMax", axis=1, keepdims=1))
        start += n_k
    g.nodes.append(helper.make_node("Concat", parts, ["actions"], name="actions", axis=1))
    rows = _rows(spec)
    outputs = [
        helper.make_tensor_value_info("logits", TensorProto.FLOAT, [rows, spec.num_logits]),
        helper.make_tensor_value_info("h_out", TensorProto.FLOAT, [rows, spec.state_size]),
        helper.make_tensor_value_info("actions", TensorProto.INT64, [rows, len(spec.nvec)]),
    ]
    meta = {
        "action_nvec": ",".join(str(n) for n in spec.nvec),
        "logits_split": "concatenated per sub-action in action_nvec order",
    }
    return outputs, meta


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
    model.ir_version = IR_VERSION
    helper.set_model_props(model, {**meta, **dict(metadata or {})})
    checker.check_model(model)
    return model
