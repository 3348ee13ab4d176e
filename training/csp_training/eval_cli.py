"""``csp-eval``: closed-loop success rate of a bundle in the sim, via onnxruntime (docs/interfaces.md §2)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from csp_core.cli import CliError, add_common_flags, emit, parser, positive_int, progress, run

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = parser("csp-eval", "Closed-loop rollouts of a policy bundle in the sim (onnxruntime only).")
    p.add_argument("--bundle", required=True, metavar="DIR")
    p.add_argument(
        "--task", required=True, help="sim task (csp-sim tasks), or point_reach (built-in stand-in)"
    )
    p.add_argument("--variant", default=None)
    p.add_argument(
        "--suite",
        choices=("csp", "metaworld"),
        default="csp",
        help="the simulation: csp (our own sim, default) or metaworld (the metaworld extra)",
    )
    p.add_argument("--episodes", type=positive_int, default=50, help="episodes to run (default 50)")
    p.add_argument(
        "--seed",
        type=int,
        default=100_000,
        help="episode i is reset with seed + i (default 100000: far from csp-sim record's 0, 1, ...,"
        " so the evaluation does not replay the training demos' scenes)",
    )
    p.add_argument("--horizon", type=int, default=None, help="actions executed per chunk (default min(K, 8))")
    p.add_argument("--graph", choices=("fused", "stages", "fused_int8"), default="fused")
    p.add_argument(
        "--instruction",
        default=None,
        metavar="TEXT",
        help="evaluate with this spelling of the instruction, accepted or refused exactly as"
        " csp-server would (default: the task's own instruction)",
    )
    p.add_argument("--video", default=None, metavar="PATH", help="MP4 (or .png strip) of the first episode")
    p.add_argument(
        "--rerun",
        nargs="?",
        const="",
        default=None,
        metavar="ADDR|FILE.rrd",
        help="log chunks, actions and camera frames to Rerun: a viewer (no value), an address or a .rrd",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_common_flags(p)
    return p


def _handler(args: argparse.Namespace) -> int:
    from csp_core.bundle import BundleError
    from csp_training.eval import evaluate

    bar: Any = None  # created at the first finished episode, so load errors print alone

    def tick(done: int, total: int, ok: int) -> None:
        nonlocal bar
        if bar is None:
            bar = progress(total=total, desc=f"eval {args.task}", enable=not args.quiet)
        if hasattr(bar, "update"):
            bar.update(1)
            bar.set_postfix(success=f"{ok}/{done}")

    try:
        res = evaluate(
            args.bundle,
            args.task,
            variant=args.variant,
            suite=args.suite,
            episodes=args.episodes,
            seed=args.seed,
            horizon=args.horizon,
            graph=args.graph,
            instruction=args.instruction,
            video=args.video,
            rerun=args.rerun,
            progress=tick,
        )
    except (BundleError, ValueError) as exc:
        raise CliError(str(exc)) from None
    finally:
        if hasattr(bar, "close"):
            bar.close()
    lo, hi = res.ci95
    human = (
        f"{res.task}: success {res.successes}/{res.episodes} = {res.success_rate:.1%}"
        f" (95% CI {lo:.1%}-{hi:.1%})"
    )
    emit(res.to_json(), args.json, human)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run(_handler, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
