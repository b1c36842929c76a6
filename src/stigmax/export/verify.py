"""The checks an export must pass and what they measured: the float model against the flax actor,
the int8 model against the float one over a rollout, the time per robot, :class:`ExportReport`."""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stigmax.export.reference import greedy_actions
from stigmax.nets.description import ActorDescription

MAX_ACTION_DISAGREEMENT = 0.02
"""Default bound on the share of alive agent-steps whose int8 greedy joint action differs from the
float model's over the check rollout: 2%, one agent-step in fifty."""
MAX_LOGIT_ERROR = 0.05
"""Default bound on the largest absolute int8 − float logit difference over the check rollout,
relative to the range (max − min) of the float logits there: 5%. Relative because logit scales
differ by orders of magnitude between runs (an untrained head spans ~0.01, a trained one ~20)."""
MAX_ACTION_ERROR = 0.02
"""Default bound on the largest absolute int8 − float action entry of a continuous actor over the
check rollout, relative to the Box's width in that dimension: 2%."""
FLOAT_TOLERANCE = 1e-4
"""Largest logit or state difference between the float ONNX model and the flax actor that export
accepts (float32 rounding is ~1e-6; anything near this bound is a bug, not rounding)."""

__all__ = [
    "FLOAT_TOLERANCE",
    "MAX_ACTION_DISAGREEMENT",
    "MAX_ACTION_ERROR",
    "MAX_LOGIT_ERROR",
    "ExportReport",
    "check_float",
    "compare_rollout",
    "compare_rollout_box",
    "flax_step",
    "session",
    "time_per_robot",
]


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


def run_step(
    sess: Any, obs: np.ndarray, h: np.ndarray, out: str = "logits"
) -> tuple[np.ndarray, np.ndarray]:
    """``(out, h_out)`` of one call: ``out`` is ``logits`` (categorical) or ``actions`` (Box)."""
    y, h_out = sess.run([out, "h_out"], {"obs": obs, "h_in": h})
    return y, h_out


def _main_output(sess: Any) -> str:
    """``logits`` for a categorical model, ``actions`` for a continuous one (no logits)."""
    names = {o.name for o in sess.get_outputs()}
    return "logits" if "logits" in names else "actions"


def random_obs(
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
    obs = random_obs(rng, rows, obs_dim, layout)
    h = np.zeros((rows, hidden), np.float32)
    for _ in range(20):
        run_step(sess, obs, h, out)
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        run_step(sess, obs, h, out)
        times[i] = time.perf_counter() - t0
    return float(np.median(times)) / rows


# ------------------------------------------------------------------------------------------ checks
def flax_step(actor: Any, params: Any, spec: ActorDescription | None = None) -> Any:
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


def check_float(sess: Any, spec: ActorDescription, actor: Any, params: Any, seed: int) -> float:
    """Largest |ONNX − flax| over logits (a continuous actor's actions) and states: random batch,
    then a 20-step recurrence (one swarm of random graphs for a gcn actor)."""
    step = flax_step(actor, params, spec)
    out = "actions" if spec.continuous else "logits"
    rng = np.random.default_rng(seed)
    n = spec.num_agents or 16  # a gcn model takes exactly one swarm
    err = 0.0
    h_o = np.zeros((n, spec.state_size), np.float32)
    h_f = h_o.copy()
    for _ in range(20):
        obs = random_obs(rng, n, spec.obs_dim, spec.graph_layout)
        lo, h_o = run_step(sess, obs, h_o, out)
        lf, h_f = (np.asarray(a) for a in step(obs, h_f))
        err = max(err, float(np.abs(lo - lf).max()), float(np.abs(h_o - h_f).max(initial=0.0)))
    return err


def _rows_q(
    sess: Any, spec: ActorDescription, obs: np.ndarray, h: np.ndarray, out: str
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The int8 model's outputs for a swarm's rows: one robot per call (an MLP model, as on a
    robot), or the whole swarm in one call (a gcn model, which takes only that)."""
    if spec.num_agents is not None:
        return [run_step(sess, obs, h, out)]
    return [run_step(sess, obs[i : i + 1], h[i : i + 1], out) for i in range(obs.shape[0])]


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


def compare_rollout(
    setup: Any, sess_f: Any, sess_q: Any, spec: ActorDescription, steps: int, seed: int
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
        lf, h_f = run_step(sess_f, obs_np, h_f)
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


def compare_rollout_box(
    setup: Any, sess_f: Any, sess_q: Any, spec: ActorDescription, steps: int, seed: int
) -> dict[str, float]:
    """:func:`compare_rollout` for a continuous actor: the env is driven by the float model's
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
        af, h_f = run_step(sess_f, obs_np, h_f, "actions")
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
        int8_cpu: the int8 instruction set of the CPU the check ran on (int8 kernels differ by
            instruction set; :func:`stigmax.export.quantization.cpu_instruction_set`).
        quantization: the quantization options (:meth:`QuantOptions.metadata
            <stigmax.export.quantization.QuantOptions.metadata>`).
    """

    path: Path
    int8: bool
    spec: ActorDescription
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
    int8_cpu: str | None = None
    quantization: str | None = None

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
        if self.int8:
            lines.append(f"quantized: {self.quantization}; checked on {self.int8_cpu}")
        return "\n".join(lines)
