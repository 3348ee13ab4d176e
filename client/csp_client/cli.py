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

Settings come from the flags, ``CSP_CLIENT_<FLAG>`` variables and ``--config FILE``, in
that order of precedence (:mod:`csp_client.settings`, the server's scheme).

Nothing accepting connections at ``--server``'s address is exit 1 within ``--wait-for-server``
(1 s), one ``error:`` line naming the address, why, and what to do (:mod:`csp_core.reach`);
a server that accepts but does not answer in ``--connect-timeout`` is exit 1 too. A server
that stops answering during the run (longer than ``--first-chunk-timeout``) fails only the
episode it happens in (robot stopped, the reason in its ``error``); the run goes on and is
summarised, and then exits 1 with an ``error:`` line saying how many episodes failed so.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Mapping, Sequence
from typing import Any

from csp_core import settings
from csp_core.cli import CliError, add_common_flags, dispatch, emit, parser

from .options import GROUPS, ClientOptions
from .runner import run_client
from .settings import ENV_PREFIX, load_options

__all__ = ["build_parser", "format_table", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The flags, built from :class:`~csp_client.options.ClientOptions` (the one source of defaults)."""
    p = parser(
        "csp-client",
        "Drive a robot from a CSP policy server with asynchronous chunk execution. Every flag also reads"
        f" {ENV_PREFIX}<FLAG> (e.g. {ENV_PREFIX}MAX_LIN_SPEED) and the --config file; flags win, then"
        " environment, then the file.",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="settings file (JSON, or TOML), keys as the flag names (max_lin_speed)",
    )
    settings.add_arguments(p, ClientOptions, group_order=GROUPS)
    _value_optional(p, "--rerun", "")
    add_common_flags(p)
    return p


def _value_optional(p: argparse.ArgumentParser, flag: str, const: str) -> None:
    """Let ``flag`` be given without a value (``--rerun`` alone: ``const``), as ``csp-eval``'s.

    ``csp_core.settings`` builds every flag with one value; this changes only how many
    values the already declared flag takes (its default, help and checks stay the
    declaration's)."""
    for action in p._actions:
        if flag in action.option_strings:
            action.nargs = "?"
            action.const = const
            return
    raise KeyError(flag)


def _options(args: argparse.Namespace, env: Mapping[str, str] = os.environ) -> ClientOptions:
    """The parsed flags (over ``env`` and ``--config``) as nested options, checked across fields."""
    return load_options(args, env, getattr(args, "config", None))


#: What to do when nothing answers at --server (the error's hint).
_HINT = {
    "grpc": "start one with: csp-server --bundle DIR (gRPC on 127.0.0.1:50051; --grpc HOST:PORT), or"
    " pass --server grpc://HOST:PORT",
    "zenoh": "start one with: csp-server --bundle DIR (Zenoh on tcp/127.0.0.1:7447; --zenoh-listen EP) or a"
    " Zenoh router in front of it, or pass --server zenoh://tcp/HOST:PORT",
}


def _require_servers(opts: ClientOptions) -> None:
    """Fail at once, naming the address, when nothing accepts connections at any ``--server``
    (the transports would wait ``--connect-timeout`` in silence); with a failover list, warn
    about each one that is down and go on while one is up."""
    from csp_core.reach import Endpoint, unreachable, unreachable_message

    from .transports.urls import parse_server_url

    ends = []
    if opts.zenoh_config and any(parse_server_url(url).scheme == "zenoh" for url in opts.servers):
        from csp_protos.zenoh_config import build_config

        try:  # a broken file is the first thing to fix, whether or not a server answers
            build_config(config_file=opts.zenoh_config)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    for url in opts.servers:
        u = parse_server_url(url)
        if u.scheme == "grpc" or (u.scheme == "zenoh" and u.endpoint.split("/")[0] in ("tcp", "tls", "ws")):
            ends.append((u.scheme, Endpoint(url, u.host, u.port)))
    if not ends or opts.wait_for_server_s == 0:
        return  # fake://, Zenoh over UDP: nothing to probe; 0: the check is off
    why = unreachable([e for _, e in ends], within_s=opts.wait_for_server_s)
    if len(why) < len(opts.servers):
        for url, reason in why.items():
            print(f"warning: --server {url}: nothing answers ({reason}); trying the others", file=sys.stderr)
        return
    scheme = ends[0][0]
    raise CliError(unreachable_message(why, [e for _, e in ends], _HINT[scheme]))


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
    if summary.get("failovers"):
        rows.append(("failovers", str(summary["failovers"])))
    refused = (summary.get("unverified_replies") or 0, summary.get("unmatched_replies") or 0)
    if any(refused):
        rows.append(("refused replies", f"{refused[0]} unverified / {refused[1]} unmatched"))
    if summary.get("arm_faults"):
        rows.append(("ARM FAULT (reset needed)", str(summary.get("fault"))))
    if summary.get("arm_recoveries"):
        rows.append(("arm recoveries", str(summary["arm_recoveries"])))
    server_errors = (summary.get("episode_errors") or 0) - (summary.get("arm_faults") or 0)
    if server_errors > 0:
        rows.append(("episodes failed by the server", str(server_errors)))
    for key, cam in (summary.get("cameras") or {}).items():
        rows.append(
            (
                f"camera {key}",
                f"{cam['source']}: {cam['frames']} frames, {cam['stale']} stale, {cam['errors']} errors,"
                f" {cam['reconnects']} reconnects",
            )
        )
    img = summary.get("images")
    if img and img.get("requests"):
        rows.append(
            (
                "image bytes / request",
                f"{img['bytes_per_request_mean']:.0f} ({img['encoding']}"
                + (f" q{img['jpeg_quality']}" if img.get("jpeg_quality") else "")
                + f", encoded on the {img['encoded_on']} in {_fmt(img['encode_ms_p50'], ' ms', 3)} p50)",
            )
        )
    if summary.get("stale_ticks") or summary.get("camera_error_ticks"):
        rows.append(
            (
                "camera stale / error ticks",
                f"{summary.get('stale_ticks', 0)} / {summary.get('camera_error_ticks', 0)}"
                f" ({summary.get('requests_held', 0)} requests held)",
            )
        )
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
    _require_servers(opts)
    stop = threading.Event()
    total = opts.episodes

    def on_episode(i: int, res: Any) -> None:
        state = (
            "ARM FAULT"
            if res.fault
            else ("success" if res.success else ("interrupted" if res.interrupted else "failure"))
        )
        why = f" ({res.error})" if res.error else ""
        print(
            f"episode {i + 1}/{total}: {state}{why}, {res.steps} steps, {res.starvation_ticks} starved ticks",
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
    failed = [r for r in outcome.results if r.error]
    if failed:  # the run is summarised, but the server (or the arm) let it down: exit 1
        print(
            f"error: {len(failed)} of {len(outcome.results)} episodes failed: {failed[0].error}",
            file=sys.stderr,
        )
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    p.set_defaults(handler=_handle)
    return dispatch(p, argv)


if __name__ == "__main__":
    sys.exit(main())
