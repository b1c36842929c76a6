"""``stigmax export RUN --onnx FILE [--int8]``: the command line of :func:`export_onnx`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from stigmax.export.describe import ExportError
from stigmax.export.pipeline import export_onnx
from stigmax.export.verify import MAX_ACTION_DISAGREEMENT, MAX_ACTION_ERROR, MAX_LOGIT_ERROR

__all__ = ["main_export"]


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
