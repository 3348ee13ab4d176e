"""``csp-client``: drive a robot from a policy server (docs/interfaces.md §2).

    csp-client --robot {sim,panda,mock} --server URL [--task T | --instruction TEXT]
               [--episodes N] [--json]

``URL`` is ``grpc://HOST:PORT`` or ``zenoh://tcp/HOST:PORT``; ``fake://`` runs an in-process
stand-in policy (the sim's scripted expert for ``--robot sim``, a reach controller for the
mock) for trying the client without a server. The policy's spec (chunk length, control
rate, observation keys) is read from the server; the loop runs at its control rate.

SIGINT/SIGTERM: the current tick finishes, the robot gets zero twist, the episodes so far
are summarised (and recorded with ``--record``) and the exit code is 130/143. With
``--json`` the last stdout line is the summary object; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from csp_core.cli import UsageError, add_common_flags, dispatch, emit, parser

from .loop import LoopConfig
from .merges import MERGES
from .runner import ClientOptions, default_session_id, run_client
from .safety import SafetyConfig, parse_workspace
from .transports.urls import parse_server_url

__all__ = ["build_parser", "format_table", "main"]

#: Chosen by bench/bench_client.py (see the report in the module doc there).
DEFAULT_MERGE = "spectral"


def build_parser() -> argparse.ArgumentParser:
    p = parser("csp-client", "Drive a robot from a CSP policy server with asynchronous chunk execution.")
    g = p.add_argument_group("run")
    g.add_argument("--robot", choices=("sim", "panda", "mock"), required=True, help="which robot to drive")
    g.add_argument("--server", required=True, help="grpc://HOST:PORT, zenoh://tcp/HOST:PORT (or fake://)")
    g.add_argument("--task", help="sim task (csp-sim tasks); names the recording for other robots")
    g.add_argument("--variant", help="sim task variant")
    g.add_argument(
        "--instruction", help="language instruction (default: the task's, or the policy's only one)"
    )
    g.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    g.add_argument("--seed", type=int, default=0, help="seed of the first episode (episode i uses seed+i)")
    g.add_argument("--max-steps", type=int, help="episode length limit in ticks (default: the task's)")
    g.add_argument("--record", metavar="FILE", help="write the rollouts to this HDF5 file (dataset layout)")
    g.add_argument("--video", metavar="MP4", help="sim: episode video; '{episode}' in the name is replaced")
    g.add_argument("--video-size", type=int, default=256, help="sim: video frame side in pixels")
    g.add_argument("--cameras", help="sim: comma-separated cameras (default: what the policy observes)")
    g.add_argument("--image-size", type=int, help="sim: camera image side (default: the policy's)")
    c = p.add_argument_group("chunks")
    c.add_argument(
        "--merge", choices=MERGES, default=DEFAULT_MERGE, help=f"overlap merge (default {DEFAULT_MERGE})"
    )
    c.add_argument(
        "--threshold", default="auto", help="ask for the next chunk when this many ticks are left (auto)"
    )
    c.add_argument("--margin-ticks", type=int, default=1, help="extra ticks in the automatic threshold")
    c.add_argument(
        "--coarse-first", action="store_true", help="start on the coarse chunk before the final one"
    )
    c.add_argument(
        "--crossfade-width", type=int, help="crossfade ramp length in ticks (default: the overlap)"
    )
    c.add_argument("--ensemble-m", type=float, default=0.01, help="ACT ensemble decay m (default 0.01)")
    c.add_argument(
        "--spectral-high-gain", type=float, default=0.0, help="spectral merge high-band weight of new"
    )
    s = p.add_argument_group("safety")
    s.add_argument("--max-lin-speed", type=float, default=0.25, help="m/s per axis (default 0.25)")
    s.add_argument("--max-ang-speed", type=float, default=1.0, help="rad/s per axis (default 1.0)")
    s.add_argument("--max-lin-accel", type=float, default=2.5, help="m/s^2 per axis (default 2.5)")
    s.add_argument("--max-ang-accel", type=float, default=10.0, help="rad/s^2 per axis (default 10)")
    s.add_argument("--workspace", help="x0,y0,z0,x1,y1,z1 in metres, or 'none' (default: the robot's)")
    s.add_argument(
        "--watchdog-ms", type=float, default=250.0, help="zero twist after this long without action"
    )
    s.add_argument("--link-timeout-ms", type=float, default=1000.0, help="unanswered requests -> link down")
    n = p.add_argument_group("network")
    n.add_argument("--session-id", help="robot/session id on the server (default: host-pid)")
    n.add_argument("--token-file", help="file holding the server's bearer token")
    n.add_argument(
        "--zenoh-mode", choices=("pubsub", "query"), default="pubsub", help="zenoh: pub/sub or queries"
    )
    n.add_argument("--image-encoding", choices=("jpeg", "png", "raw"), default="jpeg", help="camera frames")
    n.add_argument("--connect-timeout", type=float, default=15.0, help="seconds to reach the server")
    n.add_argument(
        "--first-chunk-timeout", type=float, default=15.0, help="seconds to wait for the first chunk"
    )
    f = p.add_argument_group("fault injection (tests, benchmarks)")
    f.add_argument("--inject-latency-ms", type=float, default=0.0, help="extra round-trip latency")
    f.add_argument("--inject-jitter-ms", type=float, default=0.0, help="uniform jitter per direction")
    f.add_argument("--inject-loss", type=float, default=0.0, help="fraction of round trips lost")
    r = p.add_argument_group("panda (real Franka)")
    r.add_argument("--panda-host", default="172.16.0.2", help="FCI address of the control box")
    r.add_argument("--panda-backend", choices=("franky", "panda_py", "fake"), default="franky")
    r.add_argument("--dynamics-factor", type=float, default=0.1, help="franky relative dynamics factor")
    r.add_argument("--home", help="comma-separated 7 joint angles to move to before each episode")
    add_common_flags(p)
    return p


def _options(args: argparse.Namespace) -> ClientOptions:
    try:
        parse_server_url(args.server)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.episodes < 1:
        raise UsageError("--episodes must be >= 1")
    if args.threshold == "auto":
        threshold = None
    else:
        try:
            threshold = int(args.threshold)
        except ValueError:
            raise UsageError(f"--threshold must be an integer or 'auto', got {args.threshold!r}") from None
        if threshold < 0:
            raise UsageError("--threshold must be >= 0")
    if args.robot == "sim" and not args.task:
        raise UsageError("--robot sim needs --task")
    for name in ("inject_latency_ms", "inject_jitter_ms", "watchdog_ms", "link_timeout_ms"):
        if getattr(args, name) < 0:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 0")
    if not 0 <= args.inject_loss <= 1:
        raise UsageError("--inject-loss must be within [0, 1]")
    ws_low = ws_high = None
    workspace_given = args.workspace is not None and args.workspace.lower() != "none"
    if workspace_given:
        try:
            ws_low, ws_high = parse_workspace(args.workspace)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    try:
        lin, ang = args.max_lin_speed, args.max_ang_speed
        la, aa = args.max_lin_accel, args.max_ang_accel
        safety = SafetyConfig(
            max_twist=(lin,) * 3 + (ang,) * 3,
            max_accel=(la,) * 3 + (aa,) * 3,
            starvation_decel=(la / 2,) * 3 + (aa / 2,) * 3,
            workspace_low=ws_low,
            workspace_high=ws_high,
            watchdog_s=args.watchdog_ms / 1000.0 if args.watchdog_ms > 0 else 1e-3,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    home = None
    if args.home:
        try:
            home = tuple(float(v) for v in args.home.split(","))
        except ValueError:
            raise UsageError("--home must be 7 comma-separated joint angles") from None
        if len(home) != 7:
            raise UsageError("--home must be 7 comma-separated joint angles")
    token = None
    if args.token_file:
        try:
            token = Path(args.token_file).read_text().strip()
        except OSError as exc:
            raise UsageError(f"--token-file: {exc}") from None
    if args.record and not Path(args.record).resolve().parent.exists():
        raise UsageError(f"--record: directory {Path(args.record).parent} does not exist")
    video = args.video
    if video and args.episodes > 1 and "{episode}" not in video:
        stem = Path(video)
        video = str(stem.with_name(f"{stem.stem}_{{episode}}{stem.suffix or '.mp4'}"))
    loop = LoopConfig(
        merge=args.merge,
        threshold=threshold,
        margin_ticks=args.margin_ticks,
        coarse_first=args.coarse_first,
        first_chunk_timeout_s=args.first_chunk_timeout,
        link_timeout_s=args.link_timeout_ms / 1000.0,
        max_steps=args.max_steps,
        instruction=args.instruction or "",
        crossfade_width=args.crossfade_width,
        ensemble_m=args.ensemble_m,
        spectral_high_gain=args.spectral_high_gain,
    )
    opts = ClientOptions(
        robot=args.robot,
        server=args.server,
        task=args.task,
        variant=args.variant,
        instruction=args.instruction,
        episodes=args.episodes,
        seed=args.seed,
        loop=loop,
        safety=safety,
        robot_workspace=args.workspace is None,
        session_id=args.session_id or default_session_id(),
        token=token,
        image_encoding=args.image_encoding,
        zenoh_mode=args.zenoh_mode,
        connect_timeout_s=args.connect_timeout,
        record=args.record,
        video=video,
        video_size=args.video_size,
        cameras=tuple(c for c in args.cameras.split(",") if c) if args.cameras else None,
        image_size=args.image_size,
        inject_latency_s=args.inject_latency_ms / 1000.0,
        inject_jitter_s=args.inject_jitter_ms / 1000.0,
        inject_loss=args.inject_loss,
        panda_host=args.panda_host,
        panda_backend=args.panda_backend,
        dynamics_factor=args.dynamics_factor,
        home_q=home,
    )
    return opts


def _fmt(v: Any, unit: str = "", digits: int = 1) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}{unit}"
    return f"{v}{unit}"


def format_table(summary: dict[str, Any], title: str = "") -> str:
    """The human summary: success, chunk latency, loop jitter, starvation (one run)."""
    per = summary.get("per_episode") or []
    ok = sum(1 for e in per if e.get("success"))
    rows = [
        ("episodes", f"{summary['episodes']}"),
        ("success", f"{ok}/{len(per)} ({summary['success_rate']:.2f})"),
        (
            "chunk latency",
            f"p50 {_fmt(summary['chunk_latency_ms_p50'], ' ms')}   "
            f"p99 {_fmt(summary['chunk_latency_ms_p99'], ' ms')}",
        ),
        (
            "loop jitter",
            f"p50 {_fmt(summary.get('loop_jitter_p50_ms'), ' ms', 2)}   "
            f"p99 {_fmt(summary['loop_jitter_p99_ms'], ' ms', 2)}",
        ),
        ("starvation ticks", f"{summary['starvation_ticks']}"),
        ("control rate", f"{summary['control_hz']:g} Hz"),
        ("merge", str(summary.get("merge", "-"))),
        ("chunks / requests", f"{summary.get('chunks', '-')} / {summary.get('requests', '-')}"),
        ("watchdog / link downs", f"{summary.get('watchdog_trips', 0)} / {summary.get('link_downs', 0)}"),
    ]
    if summary.get("record"):
        rows.append(("recording", str(summary["record"])))
    for v in summary.get("videos") or []:
        rows.append(("video", str(v)))
    width = max(len(k) for k, _ in rows)
    lines = [title] if title else []
    lines += [f"  {k:<{width}}  {v}" for k, v in rows]
    return "\n".join(lines)


class _Signals:
    """SIGINT/SIGTERM -> set ``stop`` (the loop zeroes the twist and ends cleanly)."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        if self.signum is not None:  # a second signal: stop waiting politely
            raise KeyboardInterrupt
        self.signum = signum
        self.stop.set()

    def __enter__(self) -> _Signals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _handle(args: argparse.Namespace) -> int:
    opts = _options(args)
    stop = threading.Event()
    total = opts.episodes

    def on_episode(i: int, res: Any) -> None:
        state = "success" if res.success else ("interrupted" if res.interrupted else "failure")
        print(
            f"episode {i + 1}/{total}: {state}, {res.steps} steps, {res.starvation_ticks} starved ticks",
            file=sys.stderr,
            flush=True,
        )

    with _Signals(stop) as sig:
        outcome = run_client(opts, stop=stop, on_episode=on_episode)
    summary = outcome.summary.as_dict()
    summary["interrupted"] = sig.signum is not None or summary.get("interrupted", False)
    title = f"csp-client: {opts.robot}{'/' + opts.task if opts.task else ''} via {opts.server}"
    emit(summary, args.json, format_table(summary, title))
    if sig.signum is not None:
        return 128 + int(sig.signum)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    p.set_defaults(handler=_handle)
    return dispatch(p, argv)


if __name__ == "__main__":
    sys.exit(main())
