"""``csp-train``: dataset files -> checkpoint directory (docs/interfaces.md §2).

Data-parallel: ``torchrun --nproc_per_node N -m csp_training.train_cli ...`` (rank 0 writes
the checkpoint, the log and the ``--json`` line).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from csp_core.cli import CliError, UsageError, add_common_flags, emit, parse_int_list, parser, run
from csp_core.dataset import DatasetError
from csp_core.split_selection import parse_rule
from csp_training.config import PRESETS, ConfigError
from csp_training.data import OBS_PRESETS, obs_preset
from csp_training.language import CHOICES
from csp_training.methods import METHODS

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = parser("csp-train", "Train a CSP policy (or a baseline/ablation) from demonstration files.")
    p.add_argument(
        "--dataset",
        nargs="+",
        required=True,
        metavar="PATH",
        help="datasets, one per task: HDF5 files (csp-sim record) or LeRobot v3 directories",
    )
    p.add_argument("--method", choices=list(METHODS), default="csp")
    p.add_argument("--chunk", type=int, required=True, metavar="K", help="action chunk length")
    p.add_argument(
        "--split",
        default="auto",
        help="low/high split: N, or a rule: 'auto' (the default rule), 'paper', 'energy', 'elbow', "
        "'energy_denoised', 'frac:F' (csp_core.split_selection)",
    )
    p.add_argument("--config", default="small", help=f"{'|'.join(PRESETS)} or a JSON file")
    p.add_argument("--steps", type=int, default=None, help="total optimisation steps (default: the config's)")
    p.add_argument("--out", required=True, metavar="DIR", help="checkpoint directory")
    p.add_argument("--seed", type=int, default=0, help="weights, batches and augmentation (default 0)")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    obs = p.add_mutually_exclusive_group()
    obs.add_argument(
        "--obs-keys",
        default=None,
        help="comma-separated observation keys (default: eef pos/quat, gripper, object)",
    )
    obs.add_argument(
        "--obs",
        choices=list(OBS_PRESETS),
        default=None,
        help="a named observation set: state (privileged object pose), vision (both cameras +"
        " proprioception, no object), agentview, wrist (one camera + proprioception), proprio",
    )
    p.add_argument(
        "--spectral-dims", default=None, help="action dims through the DCT (default: all but the last)"
    )
    p.add_argument(
        "--language", choices=CHOICES, default="auto", help="sentence encoder (auto: MiniLM if installed)"
    )
    p.add_argument(
        "--high-lang",
        dest="high_lang",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="language in the second trunk (default: the method's)",
    )
    p.add_argument("--batch-size", type=int, default=None, help="global batch size (default: the config's)")
    p.add_argument(
        "--loader-workers",
        type=int,
        default=None,
        metavar="N",
        help="processes that gather and augment image batches (default: the config's; 0 = in-process)",
    )
    p.add_argument(
        "--aug-shift",
        type=int,
        default=None,
        metavar="PX",
        help="random-shift augmentation of images by up to PX pixels (default: the config's; 0 = off)",
    )
    p.add_argument(
        "--stop-after",
        type=int,
        default=None,
        metavar="N",
        help="run at most N steps now and checkpoint (continue later with --resume)",
    )
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, ...")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_common_flags(p)
    return p


def _check_paths(args: argparse.Namespace) -> None:
    """Every path the run needs, checked before torch loads (seconds of imports): a typo is
    an answer in well under a second. Each dataset is a file or a LeRobot directory."""
    for d in args.dataset:
        p = Path(d)
        if not p.exists():
            raise CliError(f"--dataset {p}: no such file or directory")
        if p.is_dir() and not (p / "meta" / "info.json").is_file():
            raise CliError(f"--dataset {p}: a directory without meta/info.json (not a LeRobot dataset)")
    if args.config not in PRESETS and not Path(args.config).is_file():
        raise CliError(f"--config {args.config}: no such config file (presets: {', '.join(PRESETS)})")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out}: exists and is not a directory")
    if args.resume and not (out / "checkpoint.json").is_file():
        raise CliError(f"--resume: {out} holds no checkpoint (checkpoint.json) to continue")


def _resume_command(argv: Sequence[str]) -> str:
    words = list(argv)
    return shlex.join(["csp-train", *words, *([] if "--resume" in words else ["--resume"])])


def _handler(args: argparse.Namespace, argv: Sequence[str] = ()) -> int:
    _check_paths(args)
    from csp_training.checkpoint import CheckpointError
    from csp_training.trainer import TrainError, TrainInterrupted, TrainRequest, train

    try:
        split: str | int = int(args.split)
    except ValueError:
        try:
            split = args.split if args.split == "auto" else parse_rule(args.split)
        except ValueError as exc:
            raise UsageError(f"--split must be 'auto' or an integer or a split rule: {exc}") from None
    if args.steps is not None and args.steps < 1:
        raise UsageError("--steps must be >= 1")
    if args.stop_after is not None and args.stop_after < 1:
        raise UsageError("--stop-after must be >= 1")
    if args.chunk < 2:
        raise UsageError(f"--chunk must be >= 2, got {args.chunk}")
    if args.threads is not None:
        import torch

        torch.set_num_threads(max(1, args.threads))
    for flag, value in (("--loader-workers", args.loader_workers), ("--aug-shift", args.aug_shift)):
        if value is not None and value < 0:
            raise UsageError(f"{flag} must be >= 0")
    overrides = {
        "second_stage_lang": args.high_lang,
        "batch_size": args.batch_size,
        "loader_workers": args.loader_workers,
        "aug_shift": args.aug_shift,
    }
    if args.obs:
        obs_keys: list[str] | None = obs_preset(args.obs)
    elif args.obs_keys:
        obs_keys = [k.strip() for k in args.obs_keys.split(",") if k.strip()]
    else:
        obs_keys = None
    req = TrainRequest(
        datasets=list(args.dataset),
        method=args.method,
        chunk=args.chunk,
        out=args.out,
        split=split,
        config=args.config,
        steps=args.steps,
        seed=args.seed,
        resume=args.resume,
        obs_keys=obs_keys,
        spectral_dims=parse_int_list(args.spectral_dims, "--spectral-dims") if args.spectral_dims else None,
        language=args.language,
        device=args.device,
        overrides={k: v for k, v in overrides.items() if v is not None},
        show_progress=not args.quiet,
        stop_after=args.stop_after,
    )
    try:
        res = train(req)
    except (TrainError, DatasetError, CheckpointError, ConfigError) as exc:
        raise CliError(str(exc)) from None
    except TrainInterrupted as stop:
        if int(os.environ.get("RANK", "0")) != 0:
            return 130
        if stop.step is None:
            print(f"interrupted ({stop.signal_name}) before the first step: nothing saved", file=sys.stderr)
        else:
            print(
                f"interrupted ({stop.signal_name}): checkpoint at step {stop.step} saved in {stop.out};"
                f" resume with: {_resume_command(argv)}",
                file=sys.stderr,
            )
        summary = {"interrupted": True, "signal": stop.signal_name, "step": stop.step}
        emit({**summary, "checkpoint": str(stop.out)}, args.json)
        return 130
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    summary = res.to_json()
    human = (
        f"{res.method}: K={res.chunk} split={res.split} steps={res.steps} final_loss={res.final_loss:.4f}"
        f" val_loss={res.val_loss if res.val_loss is None else round(res.val_loss, 4)} -> {res.checkpoint}"
    )
    emit(summary, args.json, human)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    return run(lambda args: _handler(args, words), build_parser().parse_args(words))


if __name__ == "__main__":
    sys.exit(main())
