"""``csp-triton``: a Triton model repository from a bundle, and a local Triton to serve it.

Sub-commands:

* ``repo``: write (or add a version to) a model repository from a bundle
  (:mod:`csp_server.triton.repository`);
* ``stub-env``: the virtualenv a ``python``-kind model's ``EXECUTION_ENV_PATH`` points at
  (onnxruntime, ``numpy<2``), made with the system Python the backend stub embeds;
* ``serve``: run the ``nvidia-pytriton`` wheel's ``tritonserver`` on a repository (loopback by
  default; development and CI; GPU hosts run NVIDIA's Triton container instead);
* ``check``: probe Triton hosts as the gateway does (server and models ready, versions,
  fingerprint against a bundle), one line per host.

Errors follow :mod:`csp_core.cli`: one ``error:`` line, exit 1 (2 for usage errors).
``--json`` and ``--debug`` go before or after the sub-command (``csp-triton --json repo ...``).
``repo --model-version V`` was ``repo --version V``: that spelling still works, with a warning
(``--version`` is the package's version on every command).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from csp_core import cli
from csp_core.cli import CliError, UsageError

__all__ = ["build_parser", "main"]


#: ``csp-triton serve``'s gRPC default: 8001 (Triton's own) is csp-server's default --openpi,
#: so a gateway and its Triton on one host collided with both left at their defaults.
SERVE_GRPC_DEFAULT = "127.0.0.1:8101"


def _gpus(text: str | None) -> list[int] | None:
    if text is None or text.strip().lower() == "auto":
        return None
    if text.strip().lower() in ("none", "cpu", ""):
        return []
    return cli.parse_int_list(text, "--gpus")


def _repo(args: argparse.Namespace) -> int:
    from csp_server.triton.repository import RepoOptions, write_repository

    opts = RepoOptions(
        kind=args.kind,
        name=args.name,
        instances=args.instances,
        gpus=_gpus(args.gpus),
        max_batch=args.max_batch,
        max_queue_delay_us=args.max_queue_delay_us,
        tensorrt=args.tensorrt,
        tensorrt_precision=args.tensorrt_precision,
        version=args.model_version,
        threads=args.threads,
        execution_env=args.execution_env,
        providers=args.providers,
        queue_timeouts=args.queue_timeouts,
    )
    summary = write_repository(args.bundle, args.out, opts)
    models = ", ".join(f"{r}={n}" for r, n in summary["models"].items())
    human = (
        f"csp-triton repo: {summary['repository']} ({summary['kind']}), version {summary['version']}: "
        f"{models}; fingerprint {summary['fingerprint']}"
    )
    cli.emit(summary, args.json, human)
    return 0


def _stub_env(args: argparse.Namespace) -> int:
    from csp_server.triton.launcher import make_stub_env

    try:
        path = make_stub_env(args.out, args.python)
    except Exception as exc:
        raise CliError(f"stub-env: {exc}") from None
    cli.emit({"path": str(path)}, args.json, f"csp-triton stub-env: {path} (numpy<2, onnxruntime)")
    return 0


def _serve(args: argparse.Namespace) -> int:
    from csp_server.config import parse_hostport
    from csp_server.triton.launcher import TritonProcess, find_install

    install, why = find_install(args.python)
    if install is None:
        raise CliError(why)
    if not Path(args.repo).is_dir():
        raise UsageError(f"--repo {args.repo}: no such directory")
    host, grpc_port = parse_hostport(args.grpc, "--grpc")
    http_port = parse_hostport(args.http, "--http")[1] if args.http else None
    metrics_port = parse_hostport(args.metrics, "--metrics")[1] if args.metrics else None
    proc = TritonProcess(
        args.repo,
        grpc_port=grpc_port,
        http_port=http_port,
        metrics_port=metrics_port,
        install=install,
        address=host,
        log_path=args.log,
        poll_secs=args.poll_secs,
    )
    stop = {"sig": 0}

    def on_signal(sig: int, _frame: object) -> None:
        stop["sig"] = sig

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    proc.start()
    try:
        proc.wait_ready(timeout=args.ready_timeout)
        print(
            f"csp-triton serve: tritonserver ready on grpc {proc.url} (log {proc.log_path})", file=sys.stderr
        )
        where = {"grpc": proc.url, "log": str(proc.log_path), "repository": str(args.repo)}
        if args.json:  # as csp-server: a ready line, then the stop summary as the last line
            print(json.dumps({"event": "ready", **where}), flush=True)
        while not stop["sig"] and proc.alive:
            time.sleep(0.2)
        if not proc.alive and not stop["sig"]:
            raise CliError(f"tritonserver exited:\n{proc.log_tail()}")
    finally:
        proc.stop()
    cli.emit({"event": "stopped", "signal": signal.Signals(stop["sig"]).name, **where}, args.json)
    return 0


def _check(args: argparse.Namespace) -> int:
    from csp_core.bundle import BundleError, read_manifest
    from csp_server.triton.backend import TritonBackend, parse_engine_url

    opts = parse_engine_url(args.engine)
    opts.connect_timeout_s = args.timeout
    try:
        manifest = read_manifest(args.bundle)
    except BundleError as exc:
        raise CliError(str(exc)) from None
    roles = [r for r in ("fused", "low", "high") if r in manifest.graphs]
    try:
        backend = TritonBackend(Path(args.bundle), manifest, roles, opts)
    except RuntimeError as exc:
        raise CliError(str(exc)) from None
    try:
        status = backend.status()
    finally:
        backend.close()
    lines = [
        f"{s['host']}: {'up' if s['up'] else 'down'}, breaker {s['breaker']}, versions {s['versions']}"
        + (f" ({s['reason']})" if s["reason"] else "")
        for s in status
    ]
    cli.emit({"hosts": status, "fingerprint": backend.fingerprint}, args.json, "\n".join(lines))
    return 0 if any(s["up"] for s in status) else 1


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("csp-triton", "NVIDIA Triton for CSP bundles: model repositories and a local server.")
    cli.add_common_flags(p)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser("repo", help="write a Triton model repository from a bundle")
    cli.add_common_flags(r, inherited=True)
    r.add_argument("--bundle", required=True, metavar="DIR", help="bundle directory (csp-export)")
    r.add_argument("--out", required=True, metavar="REPO", help="model repository (created or extended)")
    r.add_argument(
        "--kind",
        choices=["onnxruntime", "python"],
        default="onnxruntime",
        help="onnxruntime: the graphs on Triton's ONNX Runtime backend (NVIDIA's container); python: a"
        " Python-backend model running onnxruntime (Triton builds without that backend). Default onnxruntime",
    )
    r.add_argument("--name", default="csp", help="model name prefix: NAME_low, NAME_high, ... (default csp)")
    r.add_argument(
        "--instances",
        type=cli.positive_int,
        default=1,
        metavar="N",
        help="instances per GPU / on the CPU (default 1)",
    )
    r.add_argument(
        "--gpus",
        metavar="LIST",
        help="GPU ids for the instances (0,1), 'none' for CPU instances; default: GPU when the host has one",
    )
    r.add_argument(
        "--max-batch", type=int, default=16, metavar="N", help="Triton max_batch_size (default 16)"
    )
    r.add_argument(
        "--max-queue-delay-us",
        type=int,
        default=100,
        metavar="N",
        help="dynamic batching: longest wait to fill a batch, microseconds (default 100)",
    )
    r.add_argument("--tensorrt", action="store_true", help="TensorRT as the GPU execution accelerator")
    r.add_argument(
        "--queue-timeouts",
        action="store_true",
        help="a dynamic-batching queue policy that drops requests past their timeout (off: it made"
        " Triton 2.51 stall requests for 500 ms here; measure first)",
    )
    r.add_argument(
        "--tensorrt-precision",
        choices=["fp16", "fp32"],
        default="fp16",
        help="TensorRT precision (default fp16)",
    )
    cli.deprecated_alias(
        r,
        "--version",
        r.add_argument(
            "--model-version", type=int, metavar="V", help="model version (default: 1, or the next free one)"
        ),
    )
    r.add_argument(
        "--threads", type=int, default=0, metavar="N", help="intra-op threads per instance (0: default)"
    )
    r.add_argument(
        "--execution-env",
        metavar="PATH",
        help="python kind: EXECUTION_ENV_PATH, a virtualenv with onnxruntime, numpy<2 (csp-triton stub-env)",
    )
    r.add_argument(
        "--providers",
        choices=["auto", "cpu", "cuda", "tensorrt"],
        default="auto",
        help="python kind: onnxruntime providers inside the model (auto: CUDA on GPU instances)",
    )
    r.set_defaults(handler=_repo)

    s = sub.add_parser("stub-env", help="make the python kind's EXECUTION_ENV_PATH virtualenv")
    cli.add_common_flags(s, inherited=True)
    s.add_argument("--out", required=True, metavar="DIR")
    s.add_argument("--python", metavar="X.Y", help="the stub's Python version (default this interpreter's)")
    s.set_defaults(handler=_stub_env)

    v = sub.add_parser("serve", help="run the nvidia-pytriton wheel's tritonserver on a repository")
    cli.add_common_flags(v, inherited=True)
    v.add_argument("--repo", required=True, metavar="REPO")
    v.add_argument(
        "--grpc",
        default=SERVE_GRPC_DEFAULT,
        metavar="HOST:PORT",
        help=f"gRPC address (default {SERVE_GRPC_DEFAULT}: not Triton's usual 8001, which is"
        " csp-server's default --openpi; a gateway on the same host then reaches it as"
        f" --engine triton://{SERVE_GRPC_DEFAULT})",
    )
    v.add_argument("--http", metavar="HOST:PORT", help="HTTP address (default off)")
    v.add_argument("--metrics", metavar="HOST:PORT", help="Prometheus metrics address (default off)")
    v.add_argument(
        "--poll-secs", type=int, metavar="S", help="poll the repository for new versions every S s"
    )
    v.add_argument("--log", metavar="FILE", help="tritonserver's log (default a temporary file)")
    v.add_argument(
        "--python", metavar="X.Y", help="the Python backend stub's Python (default this interpreter's)"
    )
    v.add_argument("--ready-timeout", type=float, default=120.0, metavar="S")
    v.set_defaults(handler=_serve)

    c = sub.add_parser("check", help="probe Triton hosts the way the gateway does")
    cli.add_common_flags(c, inherited=True)
    c.add_argument(
        "--engine", required=True, metavar="URL", help="triton://HOST:PORT[,triton://HOST:PORT...]"
    )
    c.add_argument("--bundle", required=True, metavar="DIR", help="the bundle the gateway serves")
    c.add_argument("--timeout", type=float, default=10.0, metavar="S", help="wait this long for a ready host")
    c.set_defaults(handler=_check)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return cli.dispatch(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
