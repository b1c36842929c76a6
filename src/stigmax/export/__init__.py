"""Export a trained actor to ONNX (float32 or int8) for robots: ``stigmax export RUN --onnx FILE``.

One model step is ``(obs, h_in) -> (logits, h_out, actions)`` (``(actions, h_out)`` for a Box
actor), the GRU state an explicit input/output, so onnxruntime runs it statelessly on a robot.
Modules: :mod:`.describe` (the actor's shape), :mod:`.reference` (numpy forward pass),
:mod:`.graph` (ONNX graph), :mod:`.quantization` (int8), :mod:`.verify` (checks, timing, report),
:mod:`.pipeline` (:func:`export_onnx`), :mod:`.cli`. Interface, design and measurements:
``docs/export.md``.
"""

from stigmax.export.cli import main_export
from stigmax.export.describe import ENCODERS, HEADS, ActorSpec, ExportError, actor_spec, to_numpy
from stigmax.export.graph import OPSET, build_onnx_model
from stigmax.export.pipeline import export_onnx
from stigmax.export.quantization import (
    FLOAT_NODES,
    GCN_FLOAT_NODES,
    QUANT_OPTIONS,
    QuantOptions,
    cpu_instruction_set,
    float_nodes,
    quantize,
)
from stigmax.export.reference import (
    LAYER_NORM_EPS,
    greedy_actions,
    numpy_action,
    numpy_forward,
)
from stigmax.export.verify import (
    FLOAT_TOLERANCE,
    MAX_ACTION_DISAGREEMENT,
    MAX_ACTION_ERROR,
    MAX_LOGIT_ERROR,
    ExportReport,
    session,
    time_per_robot,
)
from stigmax.nets.description import ActorDescription

__all__ = [
    "ENCODERS",
    "FLOAT_NODES",
    "FLOAT_TOLERANCE",
    "GCN_FLOAT_NODES",
    "HEADS",
    "LAYER_NORM_EPS",
    "MAX_ACTION_DISAGREEMENT",
    "MAX_ACTION_ERROR",
    "MAX_LOGIT_ERROR",
    "OPSET",
    "QUANT_OPTIONS",
    "ActorDescription",
    "ActorSpec",
    "ExportError",
    "ExportReport",
    "QuantOptions",
    "actor_spec",
    "build_onnx_model",
    "cpu_instruction_set",
    "export_onnx",
    "float_nodes",
    "greedy_actions",
    "main_export",
    "numpy_action",
    "numpy_forward",
    "quantize",
    "session",
    "time_per_robot",
    "to_numpy",
]
