"""``csp-server``: serve a policy bundle over gRPC, Zenoh, HTTP and the openpi WebSocket.

Long-running; SIGTERM or SIGINT stop it gracefully (in-flight requests finish). With
``--json`` one JSON line with the endpoints goes to stdout when it is ready, and a summary
JSON line when it stops (the last line). Errors follow the shared policy of
:mod:`csp_core.cli`: one ``error:`` line, exit 1 (2 for usage errors).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import sys
from collections.abc import Sequence

from csp_core.cli import add_common_flags, parser, run
from csp_server.config import ServerConfig, load_config

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    d = ServerConfig()
    p = parser(
        "csp-server",
        "Serve a CSP policy bundle. Every flag also reads CSP_SERVER_<FLAG> (e.g. CSP_SERVER_MAX_BATCH) "
        "and the --config file; flags win, then environment, then the file. "
        "Pass 'off' to disable a transport.",
    )
    add_common_flags(p)
    a = p.add_argument
    a("--bundle", metavar="DIR", help="bundle directory written by csp-export (required)")
    a("--config", metavar="FILE", help="settings file (JSON, or TOML), keys as the flag names")
    a("--grpc", metavar="HOST:PORT", help=f"gRPC address (default {d.grpc})")
    a("--http", metavar="HOST:PORT", help=f"HTTP health/metrics/spec address (default {d.http})")
    a("--openpi", metavar="HOST:PORT", help=f"openpi-compatible WebSocket address (default {d.openpi})")
    a(
        "--zenoh-listen",
        metavar="EP",
        action="append",
        help=f"Zenoh listen endpoint, repeatable (default {d.zenoh_listen[0]})",
    )
    a(
        "--zenoh-connect",
        metavar="EP",
        action="append",
        help="Zenoh endpoint to connect to (a router), repeatable",
    )
    a(
        "--zenoh-scout",
        action="store_true",
        default=None,
        help="enable Zenoh multicast scouting (off by default)",
    )
    a("--no-zenoh", action="store_true", default=None, help="do not start the Zenoh transport")
    a(
        "--zenoh-mode",
        choices=["peer", "client", "router"],
        help=f"Zenoh session mode (default {d.zenoh_mode})",
    )
    a("--zenoh-prefix", metavar="KEY", help=f"key expression prefix (default {d.zenoh_prefix})")
    a(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh's own JSON5 config, used as is instead of the --zenoh-listen/-connect/-scout/-mode"
        " flags: how to turn on Zenoh TLS, mutual TLS and access control (the token alone encrypts"
        " nothing)",
    )
    a(
        "--token-file",
        metavar="F",
        help="require this token on every transport (gRPC/HTTP Bearer, openpi Api-Key)",
    )
    a("--tls-cert", metavar="PEM", help="gRPC server certificate (enables TLS)")
    a("--tls-key", metavar="PEM", help="gRPC server private key")
    a("--tls-client-ca", metavar="PEM", help="require client certificates signed by this CA (mutual TLS)")
    a(
        "--providers",
        metavar="LIST",
        help="onnxruntime providers: auto or a comma list of cpu,cuda,tensorrt (default auto)",
    )
    a(
        "--engine",
        metavar="URL",
        help="where the graphs run: local (onnxruntime here, the default) or "
        "triton://HOST:PORT[,triton://HOST:PORT...] (Triton's gRPC ports; the server is then a gateway "
        "with failover across them; models written by csp-triton repo; triton://HOST:PORT/NAME for "
        "csp-triton repo --name NAME)",
    )
    a(
        "--require-gpu",
        action="store_true",
        default=None,
        help="stay not ready (/readyz 503, requests UNAVAILABLE) unless the graphs actually run on a GPU"
        " provider (CUDA/TensorRT, or Triton GPU instances)",
    )
    a(
        "--intra-threads",
        type=int,
        metavar="N",
        help="onnxruntime intra-op threads, shared by all sessions (0: auto)",
    )
    a(
        "--inter-threads",
        type=int,
        metavar="N",
        help=f"onnxruntime inter-op threads (default {d.inter_threads})",
    )
    a(
        "--max-batch",
        type=int,
        metavar="N",
        help=f"largest micro-batch; 1 turns batching off (default {d.max_batch})",
    )
    a(
        "--max-wait-ms",
        type=float,
        metavar="MS",
        help=f"longest wait to fill a batch (default {d.max_wait_ms})",
    )
    a(
        "--warmup-iters",
        type=int,
        metavar="N",
        help=f"warm-up runs per graph and batch size (default {d.warmup_iters})",
    )
    a(
        "--max-message-mb",
        type=float,
        metavar="MB",
        help=f"largest request/tensor (default {d.max_message_mb})",
    )
    a("--max-image-mb", type=float, metavar="MB", help=f"largest encoded image (default {d.max_image_mb})")
    a(
        "--grace-s",
        type=float,
        metavar="S",
        help=f"how long in-flight requests get at shutdown (default {d.grace_s})",
    )
    a("--log-level", choices=["debug", "info", "warning", "error"], help="log level (default info)")
    a(
        "--record",
        metavar="DIR",
        help="record every observation and reply as MCAP (csp.v1 protobuf; Foxglove, Rerun and"
        " csp-data replay read it) into rotating files in DIR, off the request path",
    )
    a(
        "--record-max-file-mb",
        type=float,
        metavar="MB",
        help=f"size of one recording file (default {d.record_max_file_mb:g})",
    )
    a(
        "--record-max-total-mb",
        type=float,
        metavar="MB",
        help=f"disk budget of the recordings; the oldest files go (default {d.record_max_total_mb:g})",
    )
    return p


async def _serve(cfg: ServerConfig, as_json: bool) -> int:
    from csp_server.app import ServerApp

    # The batching thread needs the GIL right after each model call while the event loop
    # thread is busy with protocol work; Python's default 5 ms switch interval would add up to
    # that much to every batch under load. Process-wide, so only the server process sets it.
    if cfg.gil_switch_ms > 0:
        sys.setswitchinterval(cfg.gil_switch_ms / 1000.0)
    app = ServerApp(cfg)
    recorder = None
    if cfg.record:
        from csp_server.recorder import Recorder

        svc = app.service
        recorder = Recorder(
            cfg.record,
            spec=svc.spec,
            info={"bundle": str(cfg.bundle), "model_version": app.engine.manifest.model_version},
            image_keys={f.key for f in svc.policy.observation if f.is_image},
            max_file_mb=cfg.record_max_file_mb,
            max_total_mb=cfg.record_max_total_mb,
        )
        svc.recorder = recorder
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    try:
        await app.start()
    except BaseException:
        if recorder is not None:
            recorder.close()
        raise
    logging.getLogger("csp_server").info("%s", app.startup_line())
    if as_json:
        print(json.dumps({"event": "ready", **app.endpoints}), flush=True)
    await stop.wait()
    logging.getLogger("csp_server").info("csp-server: shutting down (in-flight requests finish first)")
    await app.stop()
    if recorder is not None:
        recorder.close()
    if as_json:
        extra = {"record": recorder.summary()} if recorder is not None else {}
        print(json.dumps({"event": "stopped", **app.summary(), **extra}), flush=True)
    return 0


def _handler(args: argparse.Namespace) -> int:
    flags = {k: v for k, v in vars(args).items() if k not in ("json", "debug", "config")}
    cfg = load_config(flags, os.environ, args.config)
    level = "debug" if args.debug else cfg.log_level
    logging.basicConfig(
        level=getattr(logging, level.upper()),
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(message)s",
    )
    return asyncio.run(_serve(cfg, args.json))


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run(_handler, args)


if __name__ == "__main__":
    raise SystemExit(main())
