"""``csp-sim``: list tasks, record demonstrations, analyse their spectrum, truncate and replay."""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from csp_core import cli
from csp_core.camera_names import CAMERA_NAMES, parse_camera_names
from csp_core.dataset import DatasetError, DatasetFile
from csp_core.noise import NOISE_CHOICES
from csp_core.split_selection import (
    DEFAULT_SNAP_VALUES,
    episode_chunks,
    mean_power_spectrum,
    parse_rule,
    select_split,
)

_positive = cli.positive_int


def _cameras(text: str) -> tuple[str, ...]:
    """``--cameras``: camera names of any suite (a policy key is refused naming the camera to
    write); :func:`cmd_record` checks them against the chosen ``--suite``."""
    from csp_sim.suites import SUITES

    every = tuple(dict.fromkeys(c for s in SUITES.values() for c in s.cameras))
    try:
        return parse_camera_names(text, cameras=every)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _writable_out(path: str, flag: str) -> Path:
    out = Path(path)
    if not out.parent.exists():
        raise cli.UsageError(f"{flag} {out}: directory {out.parent} does not exist")
    return out


# -- tasks ------------------------------------------------------------------------------
def cmd_tasks(args: argparse.Namespace) -> int:
    from csp_sim.env import list_tasks

    tasks = list_tasks()
    rows = [
        {"name": t.name, "instruction": t.instruction, "variants": list(t.variants), "max_steps": t.max_steps}
        for t in tasks
    ]
    human = "\n".join(
        f"{r['name']:<12} {r['instruction']!r}"
        + (f"  variants: {','.join(r['variants'])}" if r["variants"] else "")
        for r in rows
    )
    cli.emit({"tasks": rows}, args.json, human)
    return 0


# -- record -----------------------------------------------------------------------------
def _check_task(task: str, variant: str | None) -> None:
    """Unknown task or variant is a usage error (exit 2), named with the valid choices."""
    from csp_sim.env import list_tasks

    tasks = {t.name: t for t in list_tasks()}
    if task not in tasks:
        raise cli.UsageError(f"unknown task {task!r}; choose from {', '.join(tasks)}")
    variants = list(tasks[task].variants)
    if variant is not None and variant not in variants:
        choices = ", ".join(variants) if variants else "none (this task has no variants)"
        raise cli.UsageError(f"unknown variant {variant!r} for task {task}; choose from {choices}")


def _resume_command(args: argparse.Namespace, out: Path) -> str:
    """The command that continues this recording (the settings a resume must repeat)."""
    words = ["csp-sim", "record", "--task", args.task]
    if args.suite != "csp":
        words += ["--suite", args.suite]
    if args.variant is not None:
        words += ["--variant", args.variant]
    words += ["--episodes", str(args.episodes), "--seed", str(args.seed), "--noise", args.noise]
    words += ["--out", str(out), "--format", args.format]
    if args.cameras:
        words += ["--cameras", ",".join(args.cameras), "--image-size", str(args.image_size)]
    if args.workers > 1:
        words += ["--workers", str(args.workers)]
    return shlex.join([*words, "--resume"])


def cmd_record(args: argparse.Namespace) -> int:
    from csp_sim.record import RecordError, RecordUsageError, record_dataset
    from csp_sim.suites import get_suite

    suite = get_suite(args.suite)
    if args.suite == "csp":
        _check_task(args.task, args.variant)  # another suite's env names its own tasks
    try:
        cameras = list(parse_camera_names(",".join(args.cameras), cameras=suite.cameras))
    except ValueError as exc:
        raise cli.UsageError(f"{exc} (suite {args.suite})") from None
    out = _writable_out(args.out, "--out")
    bar = cli.progress(total=args.episodes, desc=f"record {args.task} ({args.noise})", enable=not args.quiet)
    kept = [0]

    def tick(rec: Any) -> None:
        kept[0] += int(rec.success)
        bar.update(1)
        bar.set_postfix(kept=kept[0])

    try:
        summary = record_dataset(
            task=args.task,
            variant=args.variant,
            episodes=args.episodes,
            seed=args.seed,
            noise=args.noise,
            out=out,
            cameras=cameras,
            image_size=args.image_size,
            workers=args.workers,
            on_episode=tick,
            format=args.format,
            resume=args.resume,
            suite=args.suite,
        )
    except RecordUsageError as exc:
        raise cli.UsageError(str(exc)) from None
    except RecordError as exc:
        raise cli.CliError(str(exc)) from None
    finally:
        bar.close()
    s = summary.to_json()
    if summary.interrupted:
        kept = f"{summary.episodes_kept} demo(s) written to {out}" if summary.episodes_kept else "no demo yet"
        print(
            f"interrupted after {summary.episodes_attempted}/{summary.episodes_requested} episodes: {kept};"
            f" continue with: {_resume_command(args, out)}",
            file=sys.stderr,
        )
        cli.emit(s, args.json)
        return 130
    if args.rerun is not None:  # the demos as recorded: actions, observations, camera frames
        try:
            from csp_data.cli import view_target
            from csp_data.view import view
        except ImportError as exc:
            raise cli.UsageError(f"--rerun needs the data and viz extras: {exc}") from None
        s["rerun"] = view(out, view_target(args.rerun, out))["target"]
    human = (
        f"recorded {s['episodes_kept']}/{s['episodes_attempted']} successful episodes of {s['task']} "
        f"({s['instruction']!r}, noise {s['noise']}) -> {s['out']} "
        f"[{s['seconds']:.1f}s, kept fraction {s['expert_success_rate']:.2f}]"
    )
    cli.emit(s, args.json, human)
    return 0


# -- spectrum ---------------------------------------------------------------------------
def _load_actions(paths: Sequence[str]) -> tuple[list[np.ndarray], int]:
    episodes: list[np.ndarray] = []
    dim = None
    for p in paths:
        with DatasetFile(p) as f:
            a_dim = f.action_dim()
            if dim is not None and a_dim != dim:
                raise DatasetError(f"{p}: actions have {a_dim} dims, earlier files {dim}")
            dim = a_dim
            episodes.extend(f.load(n, obs_keys=[]).actions for n in f.demo_names)
    assert dim is not None
    return episodes, dim


def cmd_spectrum(args: argparse.Namespace) -> int:
    if args.smooth % 2 == 0:  # a usage error (exit 2) before any file is read
        raise cli.UsageError(f"--smooth: the moving-average window must be odd, got {args.smooth}")
    episodes, a_dim = _load_actions(args.dataset)
    dims = cli.parse_int_list(args.dims, "--dims") if args.dims else list(range(a_dim - 1))
    if any(not 0 <= d < a_dim for d in dims):
        raise cli.UsageError(f"--dims {dims} out of range for {a_dim}-D actions")
    try:
        rule = parse_rule(args.rule)
    except ValueError as exc:
        raise cli.UsageError(f"--rule: {exc}") from None
    chunks = episode_chunks(episodes, args.chunk, dims=dims, stride=args.stride)
    result = select_split(
        mean_power_spectrum(chunks),
        rule=rule,
        alpha=args.alpha,
        smooth=args.smooth,
        snap=DEFAULT_SNAP_VALUES if args.snap else None,
    )
    summary = {
        **result.to_json(),
        "chunks": int(chunks.shape[0]),
        "dims": dims,
        "datasets": list(args.dataset),
    }
    if args.plot:
        from csp_sim.plots import plot_spectrum

        summary["plot"] = str(plot_spectrum(result, _writable_out(args.plot, "--plot")))
    human = (
        f"K={result.chunk} over {chunks.shape[0]} chunks: energy cutoff {result.energy_cutoff} "
        f"(alpha {result.alpha}), elbow {result.elbow}, denoised energy cutoff {result.denoised_cutoff} "
        f"-> split {result.split} (rule {result.rule})" + (f"; plot {summary['plot']}" if args.plot else "")
    )
    cli.emit(summary, args.json, human)
    return 0


# -- truncate ---------------------------------------------------------------------------
def cmd_truncate(args: argparse.Namespace) -> int:
    from csp_sim.replay import truncation_sweep

    cuts = cli.parse_int_list(args.cut, "--cut")
    for c in cuts:
        if not 0 <= c < args.chunk:
            raise cli.UsageError(f"--cut {c} is out of range for --chunk {args.chunk} (0 <= cut < K)")
    plot_out = _writable_out(args.plot, "--plot") if args.plot else None
    with DatasetFile(args.dataset) as f:
        n = min(len(f), args.max_episodes) if args.max_episodes else len(f)
        task = f.env_args.get("env_kwargs", {}).get("task", "?")
    bar = cli.progress(total=n * len(cuts), desc=f"truncate K={args.chunk}", enable=not args.quiet)
    try:
        rows, outcomes = truncation_sweep(
            args.dataset,
            k=args.chunk,
            cuts=cuts,
            max_episodes=args.max_episodes,
            pad_short=args.pad_short,
            workers=args.workers,
            on_result=lambda _: bar.update(1),
        )
    finally:
        bar.close()
    results = [{**r.to_json(), "chunk": args.chunk} for r in rows]
    exact = all(o.success for o in outcomes if o.cut == 0)
    summary: dict[str, Any] = {"chunk": args.chunk, "task": task, "dataset": args.dataset, "results": results}
    if 0 in cuts:
        summary["replay_exact"] = exact
        if not exact:
            bad = [o.demo for o in outcomes if o.cut == 0 and not o.success]
            print(
                f"warning: unmodified replay failed on {len(bad)} demo(s) ({', '.join(bad[:5])}): "
                "the sim is not deterministic; this is a bug",
                file=sys.stderr,
            )
    if plot_out is not None:
        from csp_sim.plots import plot_truncation

        summary["plot"] = str(plot_truncation({f"{task} K={args.chunk}": results}, plot_out))
    lines = [f"{'cut':>4} {'success':>8} {'episodes':>8} {'median err (mm)':>16}"]
    for r in results:
        e = r["precision_error_median"]
        err = "-" if e is None else f"{1000 * e:.1f}"
        lines.append(f"{r['cut']:>4} {r['success_rate']:>8.2f} {r['episodes']:>8} {err:>16}")
    cli.emit(summary, args.json, "\n".join(lines))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("csp-sim", "MuJoCo Franka Panda tasks: demonstrations and spectral analysis.")
    cli.add_common_flags(p)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    t = sub.add_parser("tasks", help="list tasks, instructions and variants")
    cli.add_common_flags(t, inherited=True)
    t.set_defaults(handler=cmd_tasks)

    r = sub.add_parser(
        "record", help="record scripted-expert demonstrations (HDF5, or LeRobot v3 with --format)"
    )
    r.add_argument("--task", required=True)
    r.add_argument(
        "--suite",
        choices=("csp", "metaworld"),
        default="csp",
        help="the simulation: csp (our own sim, default) or metaworld (the metaworld extra: its"
        " v3 task names, cameras corner, corner2, corner3, topview, behindGripper, gripperPOV)",
    )
    r.add_argument("--variant", default=None, help="task variant (e.g. the key for press_key)")
    r.add_argument(
        "--episodes", type=_positive, default=50, help="episodes to attempt (failures are dropped)"
    )
    r.add_argument(
        "--seed", type=int, default=0, help="seed of the first episode; episode i uses seed + i (default 0)"
    )
    r.add_argument("--noise", choices=NOISE_CHOICES, default="none")
    r.add_argument(
        "--out", required=True, help="output .hdf5 file, or the LeRobot directory with --format lerobot"
    )
    r.add_argument(
        "--format",
        choices=("hdf5", "lerobot"),
        default="hdf5",
        help="robomimic/LIBERO HDF5 (default) or a LeRobotDataset v3.0 directory",
    )
    cams = ", ".join(CAMERA_NAMES)
    r.add_argument(
        "--cameras",
        type=_cameras,
        default=(),
        metavar="NAME[,NAME]",
        help=f"comma-separated camera names to record: {cams} (stored as NAME_image keys; default none)",
    )
    r.add_argument(
        "--image-size", type=_positive, default=96, help="camera image side in pixels (default 96)"
    )
    r.add_argument("--workers", type=_positive, default=1, help="parallel processes")
    r.add_argument(
        "--rerun",
        nargs="?",
        const="",
        default=None,
        metavar="ADDR|FILE.rrd",
        help="show the recorded demos in Rerun: a viewer (no value), an address, or a .rrd file; a"
        " viewer that does not answer (or no display to spawn one on) writes NAME.rrd instead",
    )
    r.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted recording of --out (its OUT.journal) with the same settings",
    )
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    cli.add_common_flags(r, inherited=True)
    r.set_defaults(handler=cmd_record)

    s = sub.add_parser("spectrum", help="mean DCT power spectrum and the frequency split")
    s.add_argument("--dataset", nargs="+", required=True)
    s.add_argument("--chunk", type=_positive, required=True)
    s.add_argument("--alpha", type=float, default=0.9)
    s.add_argument(
        "--rule",
        default="auto",
        help="split rule: auto, paper, energy, elbow, energy_denoised or frac:F (csp_core.split_selection)",
    )
    s.add_argument("--smooth", type=_positive, default=1, help="moving-average window (odd)")
    s.add_argument("--snap", action="store_true", help=f"snap the split to {DEFAULT_SNAP_VALUES}")
    s.add_argument("--dims", default=None, help="action dims through the DCT (default: all but the last)")
    s.add_argument("--stride", type=_positive, default=None, help="chunk stride (default K)")
    s.add_argument("--plot", default=None, help="write a PNG of the spectrum")
    cli.add_common_flags(s, inherited=True)
    s.set_defaults(handler=cmd_spectrum)

    u = sub.add_parser("truncate", help="replay demos with the highest H coefficients zeroed")
    u.add_argument("--dataset", required=True)
    u.add_argument("--chunk", type=_positive, required=True)
    u.add_argument("--cut", required=True, help="comma-separated numbers of removed coefficients, e.g. 0,4,8")
    u.add_argument("--max-episodes", type=_positive, default=None)
    u.add_argument("--workers", type=_positive, default=1)
    u.add_argument("--pad-short", action="store_true", help="pad demos shorter than K with their last action")
    u.add_argument("--plot", default=None, help="write a PNG of success vs cut")
    u.add_argument("--quiet", action="store_true")
    cli.add_common_flags(u, inherited=True)
    u.set_defaults(handler=cmd_truncate)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return cli.dispatch(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
