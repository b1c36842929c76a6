"""``export_onnx``: a run's actor to a checked float32 or int8 ONNX file, written atomically."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

from stigmax.export.describe import ExportError, actor_spec, to_numpy
from stigmax.export.graph import build_onnx_model
from stigmax.export.quantization import QUANT_OPTIONS, cpu_instruction_set, float_nodes, quantize
from stigmax.export.verify import (
    FLOAT_TOLERANCE,
    MAX_ACTION_DISAGREEMENT,
    MAX_ACTION_ERROR,
    MAX_LOGIT_ERROR,
    ExportReport,
    check_float,
    compare_rollout,
    compare_rollout_box,
    session,
    time_per_robot,
)
from stigmax.fileio import atomic_write_bytes

__all__ = ["export_onnx"]

_REFUSED = "int8 model refused, nothing written: "
_FLOAT_INSTEAD = ". Export the float32 model instead (drop --int8)."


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
    Gaussian head, DDPG, SAC) their deterministic evaluation action (``docs/export.md``).

    The float model is always built and checked against the flax actor (random inputs and a
    20-step recurrence, within :data:`~stigmax.export.verify.FLOAT_TOLERANCE`). With ``int8`` the
    dynamically quantized model is checked over a ``check_steps``-step rollout of the run's env and
    written to ``path`` instead of the float one if it passes. The write is atomic (a temporary
    file in the same directory, then ``os.replace``): ``path`` holds the old file or the complete
    new one.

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
        An :class:`~stigmax.export.verify.ExportReport`.

    Raises:
        ExportError: the actor is not exportable (see :func:`~stigmax.export.actor_spec`), the
            float model does not match flax, or the int8 model exceeds a bound; nothing is
            written then.
        ValueError: not a run directory, or ``check_steps < 1`` with ``int8``.
    """
    from stigmax.training import load_run

    if int8 and check_steps < 1:
        raise ValueError(f"check_steps must be >= 1 to check an int8 export, got {check_steps}")
    run_dir, path = Path(run_dir), Path(path)
    setup, ts = load_run(run_dir)
    actor, params = setup.trainer.actor, ts.actor_params
    obs_dim = int(setup.env.observation_space().shape[-1])
    spec = actor_spec(actor, obs_dim, setup.env.action_space())
    meta = {"env": str(setup.config["env"]), "source_run": str(run_dir.resolve())}
    meta.update(_sim_params_meta(setup.env))
    float_bytes = build_onnx_model(spec, to_numpy(params), meta).SerializeToString()
    sess_f = session(float_bytes)
    float_err = check_float(sess_f, spec, actor, params, seed)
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
    q_model = _quantized(float_bytes, float_nodes(spec))
    sess_q = session(q_model)
    report.int8_us = 1e6 * time_per_robot(sess_q, spec.obs_dim, spec.state_size)
    report.check_steps = check_steps
    report.int8_cpu = cpu_instruction_set()
    report.quantization = QUANT_OPTIONS.metadata()
    if spec.continuous:
        stats = compare_rollout_box(setup, sess_f, sess_q, spec, check_steps, seed)
        checked = _accept_box(report, stats, max_action_error)
    else:
        stats = compare_rollout(setup, sess_f, sess_q, spec, check_steps, seed)
        checked = _accept_categorical(report, stats, max_disagreement, max_logit_error)
    return _write_int8(report, q_model, checked)


def _quantized(float_bytes: bytes, keep_float: tuple[str, ...]) -> Any:
    """The int8 ``ModelProto`` of a serialized float model (quantized in a temporary directory)."""
    import onnx

    with tempfile.TemporaryDirectory(prefix="stigmax-export-") as tmp:
        src, dst = Path(tmp) / "float.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(float_bytes)
        quantize(src, dst, keep_float, QUANT_OPTIONS)
        return onnx.load(str(dst))


def _accept_categorical(
    report: ExportReport, stats: dict[str, float], max_disagreement: float, max_logit_error: float
) -> dict[str, str]:
    """Records a categorical actor's int8 check (:func:`~stigmax.export.verify.compare_rollout`)
    in ``report``; the metadata to write with the model, or :class:`ExportError` if it fails."""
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
        raise ExportError(_REFUSED + "; ".join(problems) + _on_cpu(report) + _FLOAT_INSTEAD)
    return {
        "int8_action_disagreement": f"{stats['disagreement']:.6f}",
        "int8_max_logit_error": f"{stats['logit_error']:.6f}",
    }


def _accept_box(
    report: ExportReport, stats: dict[str, float], max_action_error: float
) -> dict[str, str]:
    """Records a continuous actor's int8 check
    (:func:`~stigmax.export.verify.compare_rollout_box`) in ``report``; the metadata to write
    with the model, or :class:`ExportError` if it fails."""
    report.agent_steps = int(stats["agent_steps"])
    report.max_action_error = stats["action_error"]
    report.relative_action_error = stats["relative_action_error"]
    report.max_state_error = stats["state_error"]
    report.action_error_bound = max_action_error
    if not stats["relative_action_error"] <= max_action_error:
        raise ExportError(
            _REFUSED + f"max action error {stats['action_error']:.4g} is "
            f"{100 * stats['relative_action_error']:.2f}% of the Box width over "
            f"{report.agent_steps} agent-steps (allowed {100 * max_action_error:.2f}%)"
            + _on_cpu(report)
            + _FLOAT_INSTEAD
        )
    return {
        "int8_max_action_error": f"{stats['action_error']:.6f}",
        "int8_relative_action_error": f"{stats['relative_action_error']:.6f}",
    }


def _on_cpu(report: ExportReport) -> str:
    return f" (checked on {report.int8_cpu}; int8 kernels differ by instruction set)"


def _write_int8(report: ExportReport, q_model: Any, checked: dict[str, str]) -> ExportReport:
    """Writes an accepted int8 model atomically to ``report.path``, with the quantization, the CPU
    it was checked on and the check's measured errors (``checked``) in its metadata."""
    import onnx

    q_meta = {p.key: p.value for p in q_model.metadata_props}
    q_meta.update(
        quantization="dynamic int8 (onnxruntime: 8-bit weights and activations), float32: "
        + ", ".join(float_nodes(report.spec)),
        quantization_options=str(report.quantization),
        **checked,
        int8_check_steps=str(report.check_steps),
        int8_check_cpu=str(report.int8_cpu),
    )
    onnx.helper.set_model_props(q_model, q_meta)
    q_bytes = q_model.SerializeToString()
    report.int8_bytes = len(q_bytes)
    atomic_write_bytes(report.path, q_bytes)
    return report


def _sim_params_meta(env: Any) -> dict[str, str]:
    """``{"sim_params": JSON}`` of a foraging env, so the robot runtime builds the observation
    with the constants the policy was trained with; empty for other envs."""
    from stigmax.robot.runtime import SimParams

    unwrapped = getattr(env, "unwrapped", env)
    if getattr(unwrapped, "env_id", None) != "foraging-v0":
        return {}
    return {"sim_params": json.dumps(SimParams.from_env(unwrapped).to_dict())}
