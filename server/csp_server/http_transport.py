"""HTTP (FastAPI on uvicorn, in the server's event loop): health, metrics, spec.

``/livez`` says the process runs; ``/readyz`` (and ``/healthz``) say 200 only after the model
is loaded and warmed up and until shutdown starts, which is what a load balancer or the
compose healthcheck needs; a gateway (``--engine triton://...``) is ready only while at least
one Triton host is, and with ``--require-gpu`` only when the GPU provider loaded.
``/readyz`` reveals nothing else; ``/healthz`` adds the model version, bundle, providers and
(a gateway) each Triton host's state; ``/v1/spec`` the spec plus the providers. With a
token, everything except ``/livez`` and ``/readyz`` requires ``Authorization: Bearer <token>``
(docs/interfaces.md §5, §7).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
from collections.abc import AsyncIterator, Callable, Generator
from typing import Any

import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from csp_server.service import PolicyService

__all__ = ["HttpTransport", "create_app"]

log = logging.getLogger("csp_server.http")


def create_app(
    service: PolicyService, is_ready: Callable[[], bool], info: Callable[[], dict[str, Any]]
) -> FastAPI:
    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.service = service
        log.debug("http app started")
        yield
        log.debug("http app stopped")

    app = FastAPI(title="csp-server", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)

    def denied(request: Request) -> Response | None:
        if service.authorized(request.headers.get("authorization")):
            return None
        service.metrics.errors.labels("http", "UNAUTHENTICATED").inc()
        return JSONResponse(
            {"error": "UNAUTHENTICATED", "message": "missing or wrong token (Authorization: Bearer ...)"},
            status_code=401,
            headers={"WWW-Authenticate": "Bearer"},
        )

    def readiness(details: bool) -> Response:
        ok = is_ready()
        body: dict[str, Any] = {"status": "ready" if ok else "not ready"}
        if details:
            body.update(info())
        return JSONResponse(body, status_code=200 if ok else 503)

    @app.get("/livez")
    async def livez() -> dict[str, str]:
        return {"status": "alive"}

    @app.get("/readyz")
    async def readyz() -> Response:
        # open to probes, so it says ready or not and nothing about the model or the host
        return readiness(details=False)

    @app.get("/healthz")
    async def healthz(request: Request) -> Response:
        return denied(request) or readiness(details=True)

    @app.get("/metrics")
    async def metrics(request: Request) -> Response:
        return denied(request) or Response(service.metrics.render(), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/spec")
    async def spec(request: Request) -> Response:
        # plus the execution providers the sessions actually loaded (not the requested ones)
        return denied(request) or JSONResponse({**service.spec_dict, "providers": service.engine.providers})

    return app


class _Server(uvicorn.Server):
    """uvicorn inside our loop: signals belong to the whole server, not to uvicorn."""

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        yield


class HttpTransport:
    def __init__(self, app: FastAPI, host: str, port: int) -> None:
        self.config = uvicorn.Config(
            app, host=host, port=port, log_level="warning", access_log=False, lifespan="on", loop="none"
        )
        self.server = _Server(self.config)
        self.port: int | None = None
        self._task: Any = None

    async def start(self) -> int:
        """Bind (errors surface here as OSError, not as uvicorn's sys.exit) and serve."""
        family = socket.AF_INET6 if ":" in self.config.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        # Accepted connections inherit this on Linux. Without it a keep-alive response that
        # uvicorn writes in two parts waits for the client's delayed ACK: ~44 ms a request
        # instead of ~1 ms (measured). asyncio only sets it on sockets it creates itself.
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            sock.bind((self.config.host, self.config.port))
        except OSError:
            sock.close()
            raise
        sock.set_inheritable(True)
        self.port = sock.getsockname()[1]
        self._task = asyncio.create_task(self.server.serve(sockets=[sock]), name="csp-http")
        while not self.server.started:
            if self._task.done():
                self._task.result()
                raise OSError(f"HTTP server on {self.config.host}:{self.port} exited early")
            await asyncio.sleep(0.005)
        return self.port

    async def stop(self) -> None:
        if self._task is None:
            return
        self.server.should_exit = True
        await self._task
        self._task = None
