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

from csp_core import settings
from csp_core.cli import CliError, add_common_flags, parser, run
from csp_server.config import GROUPS, ServerConfig, load_config

__all__ = ["build_parser", "main", "tune_memory"]


def build_parser() -> argparse.ArgumentParser:
    """The flags, built from :class:`~csp_server.config.ServerConfig` (the one source of defaults)."""
    p = parser(
        "csp-server",
        "Serve a CSP policy bundle. Every flag also reads CSP_SERVER_<FLAG> (e.g. CSP_SERVER_MAX_BATCH) "
        "and the --config file; flags win, then environment, then the file. "
        "Pass 'off' to disable a transport.",
    )
    add_common_flags(p)
    p.add_argument("--config", metavar="FILE", help="settings file (JSON, or TOML), keys as the flag names")
    settings.add_arguments(p, ServerConfig, group_order=GROUPS)
    return p


def tune_memory(cfg: ServerConfig) -> None:
    """Process-wide memory settings of the server process (csp_server.memory): freed message
    buffers go back to the system, not to glibc's heap; large messages in flight are bounded
    by ``--max-inflight-mb``; the trimmer thread runs."""
    from csp_server.memory import MEMORY, tune_allocator

    tune_allocator()
    MEMORY.configure(int(cfg.limits.max_inflight_mb * (1 << 20)))
    MEMORY.trimmer.start()


async def _serve(cfg: ServerConfig, as_json: bool) -> int:
    from csp_server.app import ServerApp

    # The batching thread needs the GIL right after each model call while the event loop
    # thread is busy with protocol work; Python's default 5 ms switch interval would add up to
    # that much to every batch under load. Process-wide, so only the server process sets it.
    if cfg.gil_switch_ms > 0:
        sys.setswitchinterval(cfg.gil_switch_ms / 1000.0)
    tune_memory(cfg)
    app = ServerApp(cfg)
    recorder = None
    if cfg.record.directory:
        from csp_server.recorder import Recorder, RecorderError

        svc = app.service
        try:
            recorder = Recorder(
                cfg.record.directory,
                spec=svc.spec,
                info={"bundle": str(cfg.bundle), "model_version": app.engine.manifest.model_version},
                image_keys={f.key for f in svc.policy.observation if f.is_image},
                max_file_mb=cfg.record.max_file_mb,
                max_total_mb=cfg.record.max_total_mb,
                max_file_s=cfg.record.max_file_s,
                min_free_mb=cfg.record.min_free_mb,
            )
        except RecorderError as exc:  # not writable, too little free space: before any port is bound
            raise CliError(str(exc)) from None
        svc.recorder = recorder
        app.metrics.track_recorder(recorder.stats)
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
    cfg = load_config(vars(args), os.environ, args.config)  # --json, --debug, --config: not settings
    from csp_core.bundle import read_manifest

    read_manifest(cfg.bundle)  # a wrong --bundle is refused before onnxruntime, grpc's server, uvicorn load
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
