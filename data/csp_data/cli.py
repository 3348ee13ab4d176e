"""``csp-data``: convert datasets, look at them in Rerun, replay recorded server traffic.

Sub-commands (the shared conventions of :mod:`csp_core.cli`: ``--json``, ``--debug``,
exit 0 / 1 runtime / 2 usage)::

    csp-data convert IN [IN ...] OUT --format lerobot|hdf5   HDF5 -> LeRobot v3 directory, or back
    csp-data view DATASET [--rerun ADDR|FILE.rrd] [--episode-ids LIST]   a dataset or .mcap in Rerun
    csp-data replay FILE.mcap [...] --server URL             re-send recorded observations
    csp-data info DATASET                                    episodes, frames, features

``--to`` (convert) and ``--episodes`` (view) are the old spellings of ``--format`` and
``--episode-ids``: still accepted, with a warning (``--episodes`` is a count in every other
command; a list here was a trap).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from csp_core.cli import (
    CliError,
    UsageError,
    add_common_flags,
    deprecated_alias,
    dispatch,
    emit,
    parse_int_list,
    parser,
    positive_int,
    progress,
)

__all__ = ["build_parser", "main", "view_target"]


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
    if args.format == "lerobot":
        if Path(out).exists() and not args.overwrite:
            raise CliError(f"{out}: already exists (--overwrite to replace it)")
        summary = hdf5_to_lerobot(
            inputs, out, codec=args.codec, crf=args.crf, threads=args.threads, state=not args.no_state,
            overwrite=args.overwrite, progress=bar,
        )  # fmt: skip
    else:
        if len(inputs) != 1:
            raise UsageError("--format hdf5 takes one LeRobot directory")
        if Path(out).exists() and not args.overwrite:
            raise CliError(f"{out}: already exists (--overwrite to replace it)")
        summary = lerobot_to_hdf5(inputs[0], out, progress=bar)
    summary["format"] = summary["to"] = args.format  # "to": the old name, kept for readers of it
    emit(
        summary,
        args.json,
        f"{summary['out']}: {summary['episodes']} episodes, {summary['frames']} frames in"
        f" {summary['seconds']:.2f} s ({summary['frames_per_s']} frames/s);"
        f" {summary['bytes_in'] / 1e6:.2f} MB -> {summary['bytes_out'] / 1e6:.2f} MB",
    )
    return 0


def view_target(requested: str | None, dataset: str | os.PathLike[str]) -> str:
    """Where ``--rerun requested`` really goes for ``dataset`` (``csp-data view``, ``csp-sim
    record --rerun``): a viewer that does not accept a connection, or a spawn with no display
    to open it on, becomes ``<dataset name>.rrd`` in the working directory, with one warning
    (an optional sink never fails the run; csp_core.formats.rerun_log decides)."""
    from csp_core.formats.rerun_log import resolve_target
    from csp_data.view import default_target

    fallback = default_target(dataset) if requested is None else None
    if fallback is not None and fallback.endswith(".rrd"):
        return fallback  # no display: the file, as before
    name = Path(dataset).name.removesuffix(".hdf5").removesuffix(".mcap") or "csp-data"
    where = resolve_target(requested or "", fallback=f"{name}.rrd")
    if where.note is not None:
        print(
            f"warning: --rerun {where.requested or '(spawn)'}: {where.note}; writing {where.target} instead"
            f" (open it with: rerun {where.target})",
            file=sys.stderr,
            flush=True,
        )
    return where.target if where.kind != "spawn" else "spawn"


@_dataset_errors
def _view(args: argparse.Namespace) -> int:
    try:
        import rerun  # noqa: F401
    except ImportError:
        raise CliError("csp-data view needs rerun-sdk: pip install 'causal-spectral-policy[viz]'") from None
    from csp_data.view import view

    if not Path(args.dataset).exists():
        raise CliError(f"{args.dataset}: no such file or directory")
    episodes = parse_int_list(args.episode_ids, "--episode-ids") if args.episode_ids else None
    target = view_target(args.rerun, args.dataset)
    summary = view(args.dataset, target, episodes=episodes)
    emit(summary, args.json, f"{args.dataset} -> {target}")
    return 0


def _require_server(url: str) -> None:
    """Nothing listening at ``--server``: one error line naming it, at once (csp_core.reach)."""
    from csp_core.hostport import parse_hostport
    from csp_core.reach import Endpoint, unreachable, unreachable_message

    try:
        if not url.startswith("grpc://"):
            raise ValueError(url)
        host, port = parse_hostport(url.removeprefix("grpc://"), "--server")
    except ValueError:
        return  # replay() refuses the URL itself, naming the form it needs
    ends = [Endpoint(url, host, port)]
    why = unreachable(ends)
    if why:
        raise CliError(
            unreachable_message(
                why, ends, "start one with: csp-server --bundle DIR, or pass --server grpc://HOST:PORT"
            )
        )


#: The first bytes of every MCAP file (the MCAP specification's magic, version 0).
MCAP_MAGIC = b"\x89MCAP0\r\n"


def _replay(args: argparse.Namespace) -> int:
    from csp_data.replay import replay

    token = None
    if args.token_file:
        try:
            token = Path(args.token_file).read_text().strip() or None
        except OSError as exc:
            raise UsageError(f"--token-file {args.token_file}: {exc.strerror or exc}") from None
    # a wrong file is named before the server is looked for (a --server that is not
    # grpc://HOST:PORT is replay()'s usage error, exit 2, before either)
    for path in args.recordings if args.server.startswith("grpc://") else ():
        try:
            with open(path, "rb") as f:
                magic = f.read(len(MCAP_MAGIC))
        except OSError as exc:
            raise CliError(f"{path}: {exc.strerror or exc}") from None
        if magic != MCAP_MAGIC:
            raise CliError(f"{path}: not a readable MCAP recording (no MCAP magic)")
    _require_server(args.server)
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
    add_common_flags(p)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    c = sub.add_parser("convert", help="HDF5 <-> LeRobotDataset v3.0 directory")
    add_common_flags(c, inherited=True)
    c.add_argument(
        "paths", nargs="+", metavar="IN... OUT", help="input file(s) or directory, then the output"
    )
    fmt = c.add_mutually_exclusive_group(required=True)
    deprecated_alias(
        fmt,
        "--to",
        fmt.add_argument("--format", choices=["lerobot", "hdf5"], help="output format (required)"),
    )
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
    add_common_flags(v, inherited=True)
    v.add_argument("dataset", metavar="DATASET", help="LeRobot v3 directory, .hdf5 file or .mcap recording")
    v.add_argument(
        "--rerun",
        nargs="?",
        const="",
        metavar="ADDR|FILE.rrd",
        help="a viewer (no value: spawn one), its address, or an .rrd file to write (default: spawn a"
        " viewer; without a display, DATASET.rrd); a viewer that does not answer writes DATASET.rrd",
    )
    deprecated_alias(
        v,
        "--episodes",
        v.add_argument(
            "--episode-ids", metavar="LIST", help="episode indices, comma-separated, e.g. 0,2,5 (default all)"
        ),
    )
    v.set_defaults(handler=_view)

    r = sub.add_parser("replay", help="re-send recorded observations (csp-server --record) to a server")
    add_common_flags(r, inherited=True)
    r.add_argument("recordings", nargs="+", metavar="FILE.mcap")
    r.add_argument("--server", required=True, metavar="URL", help="grpc://HOST:PORT")
    r.add_argument(
        "--compare", action="store_true", help="report how far the new actions are from the recorded"
    )
    r.add_argument(
        "--tolerance", type=float, default=1e-4, help="max |difference| counted as the same (1e-4)"
    )
    r.add_argument("--token-file", metavar="F", help="the server's token")
    r.add_argument("--limit", type=positive_int, metavar="N", help="only the first N observations")
    r.add_argument("--timeout", type=float, default=10.0, metavar="S", help="per-request timeout (10 s)")
    r.set_defaults(handler=_replay)

    i = sub.add_parser("info", help="episodes, frames and features of a dataset")
    add_common_flags(i, inherited=True)
    i.add_argument("dataset", metavar="DATASET")
    i.set_defaults(handler=_info)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return dispatch(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
