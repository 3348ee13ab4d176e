"""``csp-export``: checkpoint -> ONNX policy bundle, with a parity check (docs/interfaces.md §2, §4)."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from csp_core.cli import CliError, UsageError, add_common_flags, emit, parser, run

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = parser("csp-export", "Export a csp-train checkpoint to an ONNX bundle the server can load.")
    p.add_argument(
        "--checkpoint", required=True, metavar="CKPT", help="checkpoint directory (or its checkpoint.json)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="bundle directory")
    p.add_argument("--opset", type=int, default=20, help="ONNX opset (default 20)")
    p.add_argument("--int8", action="store_true", help="also write a dynamically int8-quantised fused graph")
    p.add_argument(
        "--free-text",
        choices=("auto", "on", "off"),
        default="auto",
        help="ship the sentence encoder so the bundle embeds unseen instructions (auto: when the"
        " checkpoint used MiniLM and the 'lang' extra is installed; on: require it; off: never)",
    )
    shown = p.add_mutually_exclusive_group()
    shown.add_argument(
        "--progress",
        action="store_true",
        help="one stderr line per stage even when stderr is not a terminal (default: on a terminal)",
    )
    shown.add_argument("--quiet", action="store_true", help="no stage lines")
    add_common_flags(p)
    return p


def _check_paths(args: argparse.Namespace) -> None:
    """The checkpoint and the bundle folder, checked before torch loads (seconds of imports)."""
    ck = Path(args.checkpoint)
    if not ck.exists():
        raise CliError(f"--checkpoint {ck}: no such file or directory (not a csp-train checkpoint)")
    if ck.is_dir() and not (ck / "checkpoint.json").is_file():
        raise CliError(f"--checkpoint {ck}: no checkpoint.json (not a csp-train checkpoint)")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out}: exists and is not a directory")


class _Stages:
    """One stderr line per export stage, with the seconds since the start."""

    def __init__(self, enable: bool) -> None:
        self.enable = enable
        self.t0 = time.perf_counter()

    def __call__(self, text: str) -> None:
        if self.enable:
            print(f"csp-export [{time.perf_counter() - self.t0:6.1f} s] {text}", file=sys.stderr, flush=True)


def _handler(args: argparse.Namespace) -> int:
    if not 17 <= args.opset <= 23:
        raise UsageError(f"--opset must be between 17 and 23, got {args.opset}")
    _check_paths(args)
    # on a terminal by default; a log or a pipe keeps the one-line error contract unless asked
    stages = _Stages(args.progress or (not args.quiet and sys.stderr.isatty()))
    stages("import torch and onnx")
    from csp_core.bundle import BundleError
    from csp_training.checkpoint import CheckpointError
    from csp_training.export import ExportError, export_bundle

    try:
        res = export_bundle(
            args.checkpoint,
            args.out,
            opset=args.opset,
            int8=args.int8,
            free_text=args.free_text,
            stage=stages,
        )
    except (CheckpointError, ExportError, BundleError) as exc:
        raise CliError(str(exc)) from None
    stages("done")
    human = f"bundle {res.bundle}: {', '.join(res.files)} (parity max abs err {res.parity_max_abs_err:.2e})"
    emit(res.to_json(), args.json, human)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run(_handler, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
