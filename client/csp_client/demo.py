"""The client's part of ``make demo``: the sim Panda driven from a policy server, with a summary.

    python -m csp_client.demo --bundle DIR [--task press_key] [--episodes 2] [--out demo_out]
    python -m csp_client.demo --server grpc://127.0.0.1:50051 --task press_key
    python -m csp_client.demo                      # no server: the in-process sim expert

With ``--bundle`` a ``csp-server`` process is started on free loopback ports (gRPC only),
waited for, used and stopped; with ``--server`` an already running one is used. Prints the
summary table (success, chunk latency p50/p99, loop jitter, starvation ticks) and writes a
short video of the first episode plus the rollouts (dataset layout) to ``--out``.
:func:`run_demo` is the same thing as a function for the lead's ``make demo`` script.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from csp_core.cli import CliError, add_common_flags, dispatch, emit, parser

from .cli import format_table
from .loop import LoopConfig
from .runner import ClientOptions, run_client

__all__ = ["main", "run_demo"]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start_server(bundle: str | os.PathLike[str], log: Path) -> tuple[subprocess.Popen, str]:
    exe = shutil.which("csp-server", path=os.path.dirname(sys.executable)) or shutil.which("csp-server")
    if exe is None:
        raise CliError("csp-server is not installed (pip install -e '.[server]')")
    port = _free_port()
    cmd = [exe, "--bundle", str(bundle), "--grpc", f"127.0.0.1:{port}", "--http", "off", "--openpi", "off"]
    cmd += ["--no-zenoh"]
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "wb") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
    return proc, f"grpc://127.0.0.1:{port}"


def run_demo(
    *,
    server: str | None = None,
    bundle: str | os.PathLike[str] | None = None,
    task: str = "press_key",
    episodes: int = 2,
    out_dir: str | os.PathLike[str] = "demo_out",
    video: bool = True,
    seed: int = 0,
    merge: str | None = None,
    instruction: str | None = None,
    quiet: bool = False,
) -> dict[str, Any]:
    """Run the sim client against a server (or the in-process expert); returns the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    proc = None
    if server is None and bundle is not None:
        proc, server = _start_server(bundle, out / "csp-server.log")
    url = server or "fake://"
    loop = LoopConfig() if merge is None else LoopConfig(merge=merge)
    opts = ClientOptions(
        robot="sim",
        server=url,
        task=task,
        instruction=instruction,
        episodes=episodes,
        seed=seed,
        loop=loop,
        session_id="demo",
        connect_timeout_s=120.0,
        record=str(out / f"client_{task}_rollouts.hdf5"),
        video=str(out / f"client_{task}_{{episode}}.mp4") if video else None,
    )
    try:
        outcome = run_client(opts)
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
    summary = outcome.summary.as_dict()
    if not quiet:
        where = url if url != "fake://" else "the in-process sim expert (no server)"
        print(format_table(summary, f"csp-client on sim/{task} via {where}"), flush=True)
    return summary


def _handle(args: argparse.Namespace) -> int:
    if args.server and args.bundle:
        raise CliError("give --server or --bundle, not both")
    summary = run_demo(
        server=args.server,
        bundle=args.bundle,
        task=args.task,
        episodes=args.episodes,
        out_dir=args.out,
        video=not args.no_video,
        seed=args.seed,
        instruction=args.instruction,
        quiet=args.json,
    )
    emit(summary, args.json)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = parser("python -m csp_client.demo", "Run the sim client against a policy server and summarise.")
    p.add_argument("--server", help="grpc://HOST:PORT or zenoh://tcp/HOST:PORT of a running server")
    p.add_argument("--bundle", help="start csp-server on this bundle for the demo")
    p.add_argument("--task", default="press_key", help="sim task (default press_key)")
    p.add_argument("--episodes", type=int, default=2, help="episodes (default 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--instruction", help="override the task's instruction (must be one the policy knows)")
    p.add_argument("--out", default="demo_out", help="output directory (default demo_out)")
    p.add_argument("--no-video", action="store_true", help="skip the video")
    add_common_flags(p)
    p.set_defaults(handler=_handle)
    return dispatch(p, argv)


if __name__ == "__main__":
    sys.exit(main())
