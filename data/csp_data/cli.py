"""``csp-data``: convert datasets, look at them in Rerun, replay recorded server traffic.

Sub-commands (the shared conventions of :mod:`csp_core.cli`: ``--json``, ``--debug``,
exit 0 / 1 runtime / 2 usage)::

    csp-data convert IN [IN ...] OUT --to lerobot|hdf5   HDF5 -> LeRobot v3 directory, or back
    csp-data view DATASET [--rerun ADDR|FILE.rrd]        a dataset or .mcap in Rerun
    csp-data replay FILE.mcap [...] --server URL         re-send recorded observations
    csp-data info DATASET                                episodes, frames, features
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path

from csp_core.cli import (
    CliError,
    UsageError,
    add_common_flags,
    dispatch,
    emit,
    parse_int_list,
    parser,
    progress,
)

__all__ = ["build_parser", "main"]


def _dataset_errors(fn):  # DatasetError (a ValueError) is a runtime error with one clear line
    def wrapped(args: argparse.Namespace) -> int | None:
        from csp_core.dataset import DatasetError

        try:
            return fn(args)
        except DatasetError as exc:
            raise CliError(str(exc)) from None

    return wrapped


@_dataset_errors
def _convert(args: argparse.Namespace) -> int:
    from csp_core.formats.convert import hdf5_to_lerobot, lerobot_to_hdf5

    *inputs, out = args.paths
    if not inputs:
        raise UsageError("convert needs IN and OUT")
    for p in inputs:
        if not Path(p).exists():
            raise CliError(f"{p}: no such file or directory")
    bar = (lambda it, desc: progress(it, desc=desc)) if not args.quiet else None
    if args.to == "lerobot":
        if Path(out).exists() and not args.overwrite:
            raise CliError(f"{out}: already exists (--overwrite to replace it)")
        summary = hdf5_to_lerobot(
            inputs, out, codec=args.codec, crf=args.crf, threads=args.threads, state=not args.no_state,
            overwrite=args.overwrite, progress=bar,
        )  # fmt: skip
    else:
        if len(inputs) != 1:
            raise UsageError("--to hdf5 takes one LeRobot directory")
        if Path(out).exists() and not args.overwrite:
            raise CliError(f"{out}: already exists (--overwrite to replace it)")
        summary = lerobot_to_hdf5(inputs[0], out, progress=bar)
    summary["to"] = args.to
    emit(
        summary,
        args.json,
        f"{summary['out']}: {summary['episodes']} episodes, {summary['frames']} frames in"
        f" {summary['seconds']:.2f} s ({summary['frames_per_s']} frames/s);"
        f" {summary['bytes_in'] / 1e6:.2f} MB -> {summary['bytes_out'] / 1e6:.2f} MB",
    )
    return 0


@_dataset_errors
def _view(args: argparse.Namespace) -> int:
    try:
        import rerun  # noqa: F401
    except ImportError:
        raise CliError("csp-data view needs rerun-sdk: pip install 'causal-spectral-policy[viz]'") from None
    from csp_data.view import default_target, view

    if not Path(args.dataset).exists():
        raise CliError(f"{args.dataset}: no such file or directory")
    target = args.rerun if args.rerun is not None else default_target(args.dataset)
    episodes = parse_int_list(args.episodes, "--episodes") if args.episodes else None
    summary = view(args.dataset, target, episodes=episodes)
    emit(summary, args.json, f"{args.dataset} -> {target}")
    return 0


def _replay(args: argparse.Namespace) -> int:
    from csp_data.replay import replay

    token = None
    if args.token_file:
        try:
            token = Path(args.token_file).read_text().strip() or None
        except OSError as exc:
            raise UsageError(f"--token-file {args.token_file}: {exc.strerror or exc}") from None
    if args.limit is not None and args.limit < 1:
        raise UsageError("--limit must be >= 1")
    s = replay(
        args.recordings, args.server, compare=args.compare, token=token, limit=args.limit,
        tolerance=args.tolerance, timeout_s=args.timeout,
    )  # fmt: skip
    human = (
        f"{s['sent']} observations re-sent to {s['server']} (model {s['model_version_now']}; recorded with"
        f" {', '.join(s['model_version_recorded']) or '?'}); latency p50 {s['latency_ms_p50']:.2f} ms,"
        f" p99 {s['latency_ms_p99']:.2f} ms; new errors {s['errors_new'] or 'none'}"
    )
    if args.compare:
        if s["compared"]:
            human += (
                f"\ncompared {s['compared']} chunks: max |new - recorded| {s['max_abs']:.3g}"
                f" (p50 {s['max_abs_p50']:.3g},"
                f" p99 {s['max_abs_p99']:.3g}); {s['within_tolerance']} within {s['tolerance']:g};"
                f" RMSE per dim {[round(x, 5) for x in s['rmse_per_dim']]}"
            )
        else:
            human += "\nno recorded FINAL chunks to compare with"
    emit(s, args.json, human)
    return 0


@_dataset_errors
def _info(args: argparse.Namespace) -> int:
    from csp_core.formats.convert import LeRobotDemoFile, open_dataset

    if not Path(args.dataset).exists():
        raise CliError(f"{args.dataset}: no such file or directory")
    with open_dataset(args.dataset) as f:
        lengths = [len(f.load(n, [])) for n in f.demo_names]
        out = {
            "dataset": str(args.dataset),
            "format": "lerobot" if isinstance(f, LeRobotDemoFile) else "hdf5",
            "episodes": len(f.demo_names),
            "frames": sum(lengths),
            "control_hz": f.env_args.get("control_hz"),
            "action_dim": f.action_dim(),
            "obs_keys": f.obs_keys(),
            "instruction": f.instruction,
        }
        if isinstance(f, LeRobotDemoFile):
            out["tasks"] = f.ds.tasks
            out["features"] = {
                k: {"dtype": v["dtype"], "shape": v["shape"]} for k, v in f.ds.features.items()
            }
    emit(out, args.json, "\n".join(f"{k}: {v}" for k, v in out.items()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = parser(
        "csp-data", "Datasets in and out (LeRobot v3, HDF5), Rerun views, replay of server recordings."
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    c = sub.add_parser("convert", help="HDF5 <-> LeRobotDataset v3.0 directory")
    add_common_flags(c)
    c.add_argument(
        "paths", nargs="+", metavar="IN... OUT", help="input file(s) or directory, then the output"
    )
    c.add_argument("--to", required=True, choices=["lerobot", "hdf5"], help="output format")
    c.add_argument(
        "--codec", choices=["h264", "av1"], default="h264", help="camera video codec (default h264)"
    )
    c.add_argument(
        "--crf", type=int, metavar="N", help="video quality, lower is better (default: the codec's)"
    )
    c.add_argument("--threads", type=int, default=1, metavar="N", help="encoder threads (default 1)")
    c.add_argument("--no-state", action="store_true", help="do not add the derived observation.state vector")
    c.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(handler=_convert)

    v = sub.add_parser("view", help="a dataset (either format) or a .mcap recording in Rerun")
    add_common_flags(v)
    v.add_argument("dataset", metavar="DATASET", help="LeRobot v3 directory, .hdf5 file or .mcap recording")
    v.add_argument(
        "--rerun",
        metavar="ADDR|FILE.rrd",
        help="a viewer's address, or an .rrd file to write (default: spawn a viewer; without a display,"
        " DATASET.rrd)",
    )
    v.add_argument("--episodes", metavar="LIST", help="episode indices, comma-separated (default all)")
    v.set_defaults(handler=_view)

    r = sub.add_parser("replay", help="re-send recorded observations (csp-server --record) to a server")
    add_common_flags(r)
    r.add_argument("recordings", nargs="+", metavar="FILE.mcap")
    r.add_argument("--server", required=True, metavar="URL", help="grpc://HOST:PORT")
    r.add_argument(
        "--compare", action="store_true", help="report how far the new actions are from the recorded"
    )
    r.add_argument(
        "--tolerance", type=float, default=1e-4, help="max |difference| counted as the same (1e-4)"
    )
    r.add_argument("--token-file", metavar="F", help="the server's token")
    r.add_argument("--limit", type=int, metavar="N", help="only the first N observations")
    r.add_argument("--timeout", type=float, default=10.0, metavar="S", help="per-request timeout (10 s)")
    r.set_defaults(handler=_replay)

    i = sub.add_parser("info", help="episodes, frames and features of a dataset")
    add_common_flags(i)
    i.add_argument("dataset", metavar="DATASET")
    i.set_defaults(handler=_info)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return dispatch(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
