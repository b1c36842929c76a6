"""int8: onnxruntime's dynamic quantization of an exported float model, which layers stay float32,
and the CPU's int8 instruction set the acceptance check ran on (see ``docs/export.md``)."""

from __future__ import annotations

import dataclasses
import logging
import platform
from collections.abc import Sequence
from pathlib import Path

from stigmax.nets.description import ActorDescription

FLOAT_NODES = ("dense_0/MatMul", "head/MatMul")
"""MatMul nodes the int8 export keeps in float32: the first Dense, which reads the raw sensor
features, and the policy head (``docs/export.md`` has the measurements)."""
GCN_FLOAT_NODES = ("embed_local/MatMul", "embed_msg/MatMul", "gate_*/MatMul", "head/MatMul")
"""The same for a graph-encoder actor (``gate_*``: every round's edge gate)."""

__all__ = [
    "FLOAT_NODES",
    "GCN_FLOAT_NODES",
    "QUANT_OPTIONS",
    "QuantOptions",
    "cpu_instruction_set",
    "float_nodes",
    "quantize",
]


@dataclasses.dataclass(frozen=True)
class QuantOptions:
    """The options given to ``onnxruntime.quantization.quantize_dynamic``.

    int8 kernels differ by instruction set: onnxruntime's uint8 × int8 kernels on x86 CPUs without
    VNNI (AVX2, AVX-512 without VNNI) add pairs of products in 16 bits (``vpmaddubsw``), which
    saturates with full-range int8 weights, while VNNI and ARM accumulate in 32 bits. uint8
    weights run on uint8 × uint8 kernels that accumulate in 32 bits on every CPU, so the model
    checked on the export machine computes the same on a robot (``docs/export.md`` has the
    measurements).

    Attributes:
        weight_type: ``uint8`` (asymmetric, a zero point per scale: the weights' own range) or
            ``int8`` (symmetric).
        per_channel: one weight scale per output column instead of one per matrix.
        reduce_range: 7-bit weights, the other remedy for the saturation (one bit less
            resolution); not needed with ``uint8`` weights.
    """

    weight_type: str = "uint8"
    per_channel: bool = True
    reduce_range: bool = False

    def __post_init__(self) -> None:
        if self.weight_type not in ("uint8", "int8"):
            raise ValueError(f"weight_type must be 'uint8' or 'int8', got {self.weight_type!r}")

    def metadata(self) -> str:
        """``key=value`` pairs of the quantization, for the model's metadata and the report."""
        return (
            f"weights={self.weight_type},per_channel={str(self.per_channel).lower()},"
            f"reduce_range={str(self.reduce_range).lower()},"
            "activations=uint8 per-tensor dynamic"
        )


QUANT_OPTIONS = QuantOptions()
"""The options every int8 export uses."""


def float_nodes(spec: ActorDescription) -> tuple[str, ...]:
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


def quantize(
    src: str | Path,
    dst: str | Path,
    keep_float: Sequence[str] = FLOAT_NODES,
    options: QuantOptions = QUANT_OPTIONS,
) -> None:
    """Writes the dynamically quantized model of the float model ``src`` to ``dst``: an 8-bit
    ``MatMulInteger`` for every MatMul with constant weights except ``keep_float``."""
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
            weight_type=QuantType.QUInt8 if options.weight_type == "uint8" else QuantType.QInt8,
            op_types_to_quantize=["MatMul"],
            nodes_to_exclude=list(keep_float),
            per_channel=options.per_channel,
            reduce_range=options.reduce_range,
            extra_options={"MatMulConstBOnly": True},
        )
    finally:
        root.setLevel(level)


_X86_LEVELS = (
    ("amx_int8", "AMX-INT8"),
    ("avx512_vnni", "AVX-512 VNNI"),
    ("avx_vnni", "AVX-VNNI"),
    ("avx512bw", "AVX-512, no VNNI"),
    ("avx2", "AVX2, no VNNI"),
    ("sse4_1", "SSE4.1, no AVX2"),
)
_ARM_LEVELS = (
    ("i8mm", "ARM NEON i8mm"),
    ("asimddp", "ARM NEON dot product"),
    ("asimd", "ARM NEON, no dot product"),
)


def cpu_instruction_set(cpuinfo: str | None = None) -> str:
    """The int8 instruction set of this CPU (the best onnxruntime's kernels can use), e.g.
    ``"AVX2, no VNNI (AMD EPYC)"``: from the flags of ``/proc/cpuinfo`` (or the given text)
    where present, else the platform's machine and processor names."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:
            cpuinfo = ""
    flags: set[str] = set()
    model = ""
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("flags", "features") and not flags:
            flags = set(value.split())
        elif key in ("model name", "cpu model", "hardware") and not model:
            model = value.strip()
    machine = platform.machine() or "unknown machine"
    name = model or platform.processor() or machine
    for levels in (_X86_LEVELS, _ARM_LEVELS):
        for flag, level in levels:
            if flag in flags:
                return f"{level} ({name})"
    return f"{machine}, instruction set not read ({name})"
