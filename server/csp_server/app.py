"""One server process: every transport on one event loop over one inference core.

Start order is chosen for probes: the manifest is read first (a bad bundle fails before any
port is bound), then HTTP and gRPC come up so ``/livez`` answers and health says NOT_SERVING
while the model loads and warms up, then openpi and Zenoh, then everything reports ready.
Stop order is the reverse, and graceful: readiness goes false, listeners stop accepting,
in-flight requests finish (up to ``grace_s``), then the engine drains and the process exits.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import hashlib
import importlib.metadata
import logging
import time
from collections.abc import Awaitable
from pathlib import Path
from typing import Any

from csp_core.bundle import BundleError
from csp_core.cli import CliError, UsageError
from csp_server.config import ServerConfig, is_loopback
from csp_server.engine import PolicyEngine
from csp_server.errors import ServeError
from csp_server.fdlimit import connection_cap, install_log_limits, raise_nofile
from csp_server.grpc_transport import GrpcTransport
from csp_server.http_transport import HttpLimits, HttpTransport, create_app
from csp_server.metrics import Metrics
from csp_server.metrics_listener import MetricsListener
from csp_server.openpi_aliases import load_aliases
from csp_server.openpi_transport import OpenpiTransport
from csp_server.service import PolicyService
from csp_server.zenoh_transport import ZenohTransport

__all__ = ["ServerApp", "read_token"]

log = logging.getLogger("csp_server")


def read_token(path: str | None) -> str | None:
    if not path:
        return None
    p = Path(path)
    try:
        token = p.read_text().strip()
    except OSError as exc:
        raise CliError(f"--token-file {path}: {exc.strerror or exc}") from None
    if not token:
        raise CliError(f"--token-file {path} is empty")
    return token


class ServerApp:
    """Owns the engine and the transports of one ``csp-server``."""

    def __init__(self, cfg: ServerConfig) -> None:
        self.cfg = cfg
        self.metrics = Metrics()
        self.token = read_token(cfg.token_file)
        backend = None
        if cfg.gateway:
            # a gateway: the bundle's graphs run on Triton (its per-host metrics on our /metrics)
            from csp_server.triton.backend import triton_backend_factory

            backend = triton_backend_factory(cfg.engine_url, registry=self.metrics.registry)
        # a copy: the engine may lower max_batch to what the backend takes; cfg stays as given
        engine_cfg = dataclasses.replace(cfg.engine)
        try:
            self.engine = PolicyEngine(cfg.bundle, engine_cfg, self.metrics, backend=backend)
        except (BundleError, ServeError, OSError) as exc:
            raise CliError(str(exc)) from None
        self.engine.sessions.on_evict = self.metrics.sessions_evicted.inc
        self.service = PolicyService(self.engine, self.token, cfg.limits.codec())
        self.grpc: GrpcTransport | None = None
        self.http: HttpTransport | None = None
        self.openpi: OpenpiTransport | None = None
        self.zenoh: ZenohTransport | None = None
        self.metrics_listener: MetricsListener | None = None
        self.endpoints: dict[str, Any] = {}
        self.started_at = 0.0
        self._stopping = False
        self._health_task: asyncio.Task[None] | None = None

    def is_ready(self) -> bool:
        """Loaded and warmed up, the backend able to compute (a gateway: one Triton host up), not stopping."""
        return self.engine.healthy() and not self._stopping

    async def _mirror_health(self, serving: bool) -> None:
        """gRPC health follows readiness as it changes (all Triton hosts down: NOT_SERVING)."""
        while not self._stopping:
            await asyncio.sleep(0.5)
            now = self.is_ready()
            if now != serving and self.grpc is not None and not self._stopping:
                await self.grpc.set_serving(now)
                serving = now

    def _info(self) -> dict[str, Any]:
        info = {
            "model_version": self.engine.manifest.model_version,
            "bundle": str(self.cfg.bundle),
            "providers": self.engine.providers,
        }
        if not self.engine.ready:
            info["reason"] = self.engine.not_ready_reason
        if self.engine.runtime.backend is not None:
            hosts = self.engine.backend.health().hosts
            if hosts:  # a gateway: each Triton host, up or not and why
                info["triton"] = list(hosts)
        return info

    def _warn_exposed(self, name: str, host: str) -> None:
        if not is_loopback(host) and self.token is None:
            log.warning(
                "%s listens on %s without --token-file: anyone who can reach it can drive the robot",
                name,
                host,
            )

    def connection_cap(self) -> int:
        """Connections each TCP transport may hold: ``--max-connections``, or a share of the
        descriptor limit (raised to the hard limit first) so that idle sockets cannot take
        the last descriptor from every transport (:mod:`csp_server.fdlimit`)."""
        lim = self.cfg.limits
        if lim.max_connections:
            return lim.max_connections
        tcp = sum(self.cfg.transports.enabled(n) for n in ("grpc", "http", "openpi"))
        return connection_cap(raise_nofile(), max(1, tcp))

    def set_build_info(self) -> None:
        """``csp_build_info``: the bundle (directory name and a hash of its manifest), the model
        and package versions and the providers that loaded (known once the model is loaded)."""
        bundle = Path(self.cfg.bundle)
        try:
            digest = hashlib.sha256((bundle / "manifest.json").read_bytes()).hexdigest()[:16]
        except OSError:
            digest = "unknown"
        try:
            version = importlib.metadata.version("causal-spectral-policy")
        except importlib.metadata.PackageNotFoundError:
            version = "unknown"
        self.metrics.set_build(
            bundle=bundle.name,
            bundle_hash=digest,
            model_version=self.engine.manifest.model_version,
            version=version,
            providers=",".join(self.engine.providers),
            engine="local" if not self.cfg.gateway else "triton",
        )

    async def _listen(self, flag: str, address: str, start: Awaitable[int]) -> int:
        """``start()`` (a transport binding its address); a busy or unusable address is an
        error naming the flag and the address, not a bare ``address already in use``."""
        try:
            return await start
        except OSError as exc:
            why = exc.strerror or str(exc)
        except RuntimeError as exc:  # grpc: "Failed to bind to address ..."
            if "bind" not in str(exc).lower():
                raise
            why = "address already in use or not available"
        raise CliError(
            f"{flag} {address}: cannot listen ({why}); another server may be using it:"
            f" pass another {flag} HOST:PORT, or {flag} off"
        )

    async def start(self) -> dict[str, Any]:
        cfg, t = self.cfg, self.cfg.transports
        self.started_at = time.monotonic()
        install_log_limits()
        cap = self.connection_cap()
        lim = cfg.limits
        aliases = self._openpi_aliases()
        await self.engine.start()
        try:
            if t.enabled("http"):
                host, port = t.address("http")
                self._warn_exposed("HTTP", host)
                app = create_app(self.service, self.is_ready, self._info)
                http_limits = HttpLimits(cap, lim.idle_timeout_s, lim.header_timeout_s)
                self.http = HttpTransport(app, host, port, http_limits)
                self.endpoints["http"] = (
                    f"http://{host}:{await self._listen('--http', t.http, self.http.start())}"
                )
            if t.enabled("metrics"):
                host, port = t.address("metrics")
                self.metrics_listener = MetricsListener(self.metrics.render, host, port)
                bound = await self._listen("--metrics", t.metrics, self.metrics_listener.start())
                self.endpoints["metrics"] = f"http://{host}:{bound}/metrics"
            if t.enabled("grpc"):
                host, _ = t.address("grpc")
                self._warn_exposed("gRPC", host)
                opts = dataclasses.replace(
                    cfg.tls,
                    max_message_bytes=cfg.limits.max_message_bytes,
                    stream_window=cfg.limits.stream_window,
                    max_streams_per_connection=cfg.limits.grpc_max_streams,
                    max_connections=cap,
                    idle_timeout_ms=int(lim.idle_timeout_s * 1000),
                    handshake_timeout_ms=int(lim.grpc_handshake_timeout_s * 1000),
                )
                self.grpc = GrpcTransport(self.service, t.grpc, opts)
                port = await self._listen("--grpc", t.grpc, self.grpc.start())
                self.endpoints["grpc"] = f"grpc://{host}:{port}"
                self.endpoints["grpc_security"] = opts.security
            await self.engine.load_async()
            self.set_build_info()
            if t.enabled("openpi"):
                host, port = t.address("openpi")
                self._warn_exposed("openpi WebSocket", host)
                self.openpi = OpenpiTransport(self.service, host, port, cfg.limits.max_message_bytes, aliases)
                self.endpoints["openpi"] = (
                    f"ws://{host}:{await self._listen('--openpi', t.openpi, self.openpi.start())}"
                )
            if t.enabled("zenoh"):
                z = dataclasses.replace(cfg.zenoh, window=cfg.limits.stream_window)
                self.zenoh = ZenohTransport(self.service, z)
                try:
                    await self.zenoh.start()
                except Exception as exc:  # zenoh.ZError: a busy listen endpoint, a bad config
                    where = " ".join(f"--zenoh-listen {e}" for e in z.listen) or "(Zenoh)"
                    if z.config_file:
                        where = f"--zenoh-config {z.config_file}"
                    raise CliError(f"{where}: cannot start Zenoh ({exc})") from None
                self.endpoints["zenoh"] = {
                    "listen": z.listen,
                    "connect": z.connect,
                    "scouting": z.scout,
                    "keys": [self.zenoh.key_infer, self.zenoh.key_spec, self.zenoh.key_obs],
                }
            if self.grpc is not None:
                serving = self.is_ready()  # False with --require-gpu and no GPU provider
                await self.grpc.set_serving(serving)
                self._health_task = asyncio.create_task(self._mirror_health(serving), name="csp-health")
        except OSError as exc:
            await self.stop()
            raise CliError(f"cannot start: {exc.strerror or exc}") from None
        except Exception as exc:
            await self.stop()
            if isinstance(exc, CliError):
                raise
            raise CliError(f"cannot start: {exc}") from None
        return self.endpoints

    def _openpi_aliases(self) -> dict[str, str]:
        path = self.cfg.transports.openpi_aliases
        if not path or not self.cfg.transports.enabled("openpi"):
            return {}
        keys = [f.key for f in self.engine.runtime.fields]
        try:
            return load_aliases(path, keys)
        except UsageError as exc:
            raise CliError(str(exc)) from None

    def startup_line(self) -> str:
        m, e = self.engine.manifest, self.engine.config
        parts = []
        for name in ("grpc", "http", "openpi", "metrics"):
            if name in self.endpoints:
                extra = f" ({self.endpoints['grpc_security']})" if name == "grpc" else ""
                parts.append(f"{name} {self.endpoints[name]}{extra}")
        if "zenoh" in self.endpoints:
            z = self.endpoints["zenoh"]
            where = ",".join(z["listen"] + [f"->{c}" for c in z["connect"]]) or "no endpoints"
            parts.append(
                f"zenoh {where} (scouting {'on' if z['scouting'] else 'off'}; keys {' '.join(z['keys'])})"
            )
        return (
            f"csp-server ready: bundle {self.cfg.bundle} ({m.method}, K={m.chunk}, split={m.split}, "
            f"model {m.model_version}, graphs {sorted(m.graphs)}, providers {self.engine.providers}"
            f"{f', engine {self.cfg.engine_url}' if self.cfg.gateway else ''}"
            f"{'' if self.engine.ready else f', NOT READY: {self.engine.not_ready_reason}'}); "
            f"{'; '.join(parts)}; batching max {e.max_batch} / {e.max_wait_ms:g} ms; "
            f"auth {'token' if self.token else 'none'}"
        )

    async def stop(self) -> None:
        """Graceful: not ready, stop accepting, finish in-flight work, then close everything."""
        if self._stopping:
            return
        self._stopping = True
        grace = self.cfg.grace_s
        if self._health_task is not None:
            self._health_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._health_task
        if self.grpc is not None:
            with contextlib.suppress(Exception):
                await self.grpc.set_serving(False)
        stops = []
        if self.zenoh is not None:
            stops.append(self.zenoh.stop(grace))
        if self.openpi is not None:
            stops.append(self.openpi.stop(grace))
        if self.grpc is not None:
            stops.append(self.grpc.stop(grace))
        results = await asyncio.gather(*stops, return_exceptions=True)
        for r in results:
            if isinstance(r, Exception):
                log.warning("transport stop failed: %s", r)
        await self.engine.close(grace)
        self.service.close()
        if self.http is not None:
            with contextlib.suppress(Exception):
                await self.http.stop()
        if self.metrics_listener is not None:
            await self.metrics_listener.stop()

    def summary(self) -> dict[str, Any]:
        served: dict[str, float] = {}
        for metric in self.metrics.requests.collect():
            for s in metric.samples:
                if s.name.endswith("_total"):
                    served[s.labels["transport"]] = s.value
        return {
            "bundle": str(self.cfg.bundle),
            "model_version": self.engine.manifest.model_version,
            "endpoints": self.endpoints,
            "requests": served,
            "uptime_s": round(time.monotonic() - self.started_at, 3),
        }
