"""The numpy reference of one actor step, written from the network's definition: the float ONNX
graph and the flax module are both tested against it."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from stigmax.export.describe import f32, layers
from stigmax.nets.description import ActorDescription

LAYER_NORM_EPS = 1e-6
"""flax ``nn.LayerNorm``'s default epsilon, which every LayerNorm in :mod:`stigmax.nets` uses."""

__all__ = ["LAYER_NORM_EPS", "greedy_actions", "numpy_action", "numpy_forward"]


def _layer_norm(x: np.ndarray, p: Mapping[str, Any] | None) -> np.ndarray:
    if p is None:
        return x
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + LAYER_NORM_EPS) * f32(p["scale"]) + f32(p["bias"])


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
    local_dim = f32(torso["embed_local"]["kernel"]).shape[0]
    msg_dim = f32(torso["embed_msg"]["kernel"]).shape[0]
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
        return v @ f32(torso[name]["kernel"]) + f32(torso[name]["bias"])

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
    torso, rnn, head = layers(params)
    x = np.asarray(obs, np.float64)
    if "embed_local" in torso:
        x = _numpy_gcn(torso, x, activation)
    else:
        x = _layer_norm(x, torso.get("input_norm"))
        i = 0
        while f"dense_{i}" in torso:
            d = torso[f"dense_{i}"]
            x = _activate(x @ f32(d["kernel"]) + f32(d["bias"]), activation)
            x = _layer_norm(x, torso.get(f"norm_{i}"))
            i += 1
    h = np.asarray(h, np.float64)
    h_next = h
    if rnn is not None:
        g = rnn["cell"]["gru"]
        r = _sigmoid(x @ f32(g["ir"]["kernel"]) + f32(g["ir"]["bias"]) + h @ f32(g["hr"]["kernel"]))
        z = _sigmoid(x @ f32(g["iz"]["kernel"]) + f32(g["iz"]["bias"]) + h @ f32(g["hz"]["kernel"]))
        n = np.tanh(
            x @ f32(g["in"]["kernel"])
            + f32(g["in"]["bias"])
            + r * (h @ f32(g["hn"]["kernel"]) + f32(g["hn"]["bias"]))
        )
        h_next = (1.0 - z) * n + z * h
        x = _layer_norm(h_next, rnn.get("norm"))
    logits = x @ f32(head["kernel"]) + f32(head["bias"])
    return logits.astype(np.float32), h_next.astype(np.float32)


def _box_action(spec: ActorDescription, out: np.ndarray) -> np.ndarray:
    """The env action ``[N, D]`` of a continuous head's linear output, clipped to the Box."""
    low = np.asarray(spec.low, np.float32)
    high = np.asarray(spec.high, np.float32)
    x = np.asarray(out, np.float64)
    if spec.head == "tanh":
        x = 0.5 * (high + low) + 0.5 * (high - low) * np.tanh(x)
    return np.clip(x, low, high).astype(np.float32)


def numpy_action(
    spec: ActorDescription, params: Mapping[str, Any], obs: np.ndarray, h: np.ndarray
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
