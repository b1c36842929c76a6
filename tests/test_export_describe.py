"""Actors describe themselves for export (``describe`` -> ``ActorDescription``), export imports no
actor class, and the int8 instruction set is read from ``/proc/cpuinfo``-style text."""

from __future__ import annotations

import ast
from pathlib import Path

import flax.linen as nn
import pytest

from stigmax import export as X
from stigmax.algos.ddpg import DeterministicActor
from stigmax.algos.sac import SquashedGaussianActor
from stigmax.core.spaces import Box
from stigmax.export.quantization import QuantOptions, cpu_instruction_set
from stigmax.nets import Actor
from stigmax.nets.description import ActorDescription, NotExportable

EXPORT_DIR = Path(X.__file__).resolve().parent


def test_each_actor_class_describes_itself() -> None:
    categorical = Actor(num_actions=(5, 2), hidden=8, mlp_layers=1).describe(23)
    assert isinstance(categorical, ActorDescription)
    assert (categorical.nvec, categorical.head, categorical.state_size) == (
        (5, 2),
        "categorical",
        8,
    )
    gaussian = Actor(continuous_dim=2, hidden=8, recurrent=False).describe(3, Box(-1.0, 2.0, (2,)))
    assert (gaussian.head, gaussian.low, gaussian.high) == ("gaussian", (-1.0, -1.0), (2.0, 2.0))
    gcn = Actor(num_actions=(2,), hidden=8, encoder="gcn", graph_layout=(2, 1, 4)).describe(18)
    assert gcn.graph_layout == (2, 1, 5) and gcn.num_agents == 5  # the width fixes N
    for cls in (DeterministicActor, SquashedGaussianActor):
        d = cls(action_dim=2, low=(-1.0, 0.0), high=(1.0, 3.0), hidden=(16, 8)).describe(3)
        assert (d.head, d.widths, d.hidden, d.recurrent) == ("tanh", (16, 8), 8, False)
        assert (d.low, d.high, d.action_shape) == ((-1.0, 0.0), (1.0, 3.0), (2,))
    assert X.ActorSpec is ActorDescription and X.actor_spec(Actor((3,), hidden=4), 7).obs_dim == 7


def test_describe_raises_not_exportable_and_actor_spec_an_export_error() -> None:
    cnn = Actor(num_actions=(5,), encoder="cnn", obs_shape=(2, 4, 4), hidden=8)
    with pytest.raises(NotExportable, match="convolutional policies are not exportable yet"):
        cnn.describe(32)
    assert issubclass(NotExportable, ValueError)
    with pytest.raises(X.ExportError, match="convolutional policies") as caught:
        X.actor_spec(cnn, 32)
    assert isinstance(caught.value.__cause__, NotExportable)
    with pytest.raises(NotExportable, match="without hidden layers is not exportable"):
        DeterministicActor(action_dim=1, low=(0.0,), high=(1.0,), hidden=()).describe(3)
    with pytest.raises(NotExportable, match="needs the env's Box action space"):
        Actor(continuous_dim=2, hidden=8).describe(3)
    with pytest.raises(X.ExportError, match=r"actors of class Dense are not exportable.*describe"):
        X.actor_spec(nn.Dense(3), 3)


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_export_imports_no_actor_class() -> None:
    files = sorted(EXPORT_DIR.glob("*.py"))
    assert {p.name for p in files} >= {"describe.py", "graph.py", "verify.py", "pipeline.py"}
    for path in files:
        for name in _imports(path):
            assert not name.startswith(("stigmax.algos", "stigmax.nets.core")), (path.name, name)
            assert name not in ("stigmax.nets.Actor", "stigmax.nets.FeedForwardActor"), path.name


def test_export_modules_stay_small() -> None:
    for path in EXPORT_DIR.glob("*.py"):
        assert len(path.read_text().splitlines()) <= 700, path.name


VNNI = (
    "processor\t: 0\nmodel name\t: Intel Xeon\n"
    "flags\t\t: fpu sse4_1 avx2 avx512f avx512bw avx512_vnni\n"
)
AVX2 = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse4_1 avx avx2 fma\n"
ARM = "processor\t: 0\nFeatures\t: fp asimd evtstrm crc32 asimddp\nCPU part\t: 0xd0b\n"


@pytest.mark.parametrize(
    ("text", "want"),
    [
        (VNNI, "AVX-512 VNNI (Intel Xeon)"),
        (AVX2, "AVX2, no VNNI (AMD EPYC)"),
        (AVX2.replace("avx2", "avx2 avx512bw"), "AVX-512, no VNNI (AMD EPYC)"),
        (ARM, "ARM NEON dot product"),
    ],
    ids=["avx512-vnni", "avx2", "avx512-no-vnni", "arm-dotprod"],
)
def test_cpu_instruction_set_reads_the_flags(text: str, want: str) -> None:
    assert cpu_instruction_set(text).startswith(want)


def test_cpu_instruction_set_falls_back_to_the_platform() -> None:
    assert "instruction set not read" in cpu_instruction_set("")
    assert cpu_instruction_set()  # this machine: whatever it is, a non-empty name


def test_quant_options_metadata_names_every_option() -> None:
    assert X.QUANT_OPTIONS.weight_type == "uint8" and X.QUANT_OPTIONS.per_channel
    meta = QuantOptions("int8", per_channel=False, reduce_range=True).metadata()
    assert meta.startswith("weights=int8,per_channel=false,reduce_range=true,")
    with pytest.raises(ValueError, match="weight_type must be"):
        QuantOptions("int4")
