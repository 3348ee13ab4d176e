"""HTTP (FastAPI on uvicorn, in the server's event loop): health, metrics, spec.

``/livez`` says the process runs; ``/readyz`` (and ``/healthz``) say 200 only after the model
is loaded and warmed up and until shutdown starts, which is what a load balancer or the
compose healthcheck needs; a gateway (``--engine triton://...``) is ready only while at least
one Triton host is, and with ``--require-gpu`` only when the GPU provider loaded.
``/readyz`` reveals nothing else; ``/healthz`` adds the model version, bundle, providers and
(a gateway) each Triton host's state; ``/v1/spec`` the spec plus the providers. With a
token, everything except ``/livez`` and ``/readyz`` requires ``Authorization: Bearer <token>``
(docs/interfaces.md §5, §7). The probes answer ``HEAD`` as well as ``GET``.

Connections are bounded (:class:`_GuardedH11`): a request head must arrive within
``header_timeout_s`` of connecting (or of the previous response), a keep-alive connection
with nothing to do is closed after ``idle_timeout_s``, and at most ``max_connections`` are
held: at the cap a new connection evicts the longest-waiting one that has not sent a request,
so idle sockets cannot lock robots out. A head larger than ``MAX_HEAD_BYTES`` is answered
``431`` and the rest of what the client sends is read and discarded (bounded) before the
socket closes, so the client reads the status instead of a connection reset.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time
from collections.abc import AsyncIterator, Callable, Generator
from dataclasses import dataclass
from typing import Any

import h11
import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, RedirectResponse, Response
from fastapi.routing import APIRoute
from prometheus_client import CONTENT_TYPE_LATEST
from uvicorn.protocols.http.h11_impl import H11Protocol

from csp_server.service import PolicyService

__all__ = ["MAX_HEAD_BYTES", "HttpLimits", "HttpTransport", "create_app"]

log = logging.getLogger("csp_server.http")

#: Largest request head (request line and headers) read; past it the answer is 431.
MAX_HEAD_BYTES = 64 * 1024
#: After a 431, at most this much more of the request is read and discarded, for at most
#: ``_DRAIN_S``, so that the client gets to read the answer.
_DRAIN_BYTES = 4 << 20
_DRAIN_S = 2.0
_PROBES = ("GET", "HEAD")


def create_app(
    service: PolicyService, is_ready: Callable[[], bool], info: Callable[[], dict[str, Any]]
) -> FastAPI:
    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.service = service
        log.debug("http app started")
        yield
        log.debug("http app stopped")

    # redirect_slashes off: Starlette's redirect built Location from the Host header (an
    # attacker's host in a redirect from our server); _trailing_slash redirects relatively
    app = FastAPI(
        title="csp-server",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        redirect_slashes=False,
    )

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

    @app.api_route("/livez", methods=_PROBES)
    async def livez() -> dict[str, str]:
        return {"status": "alive"}

    @app.api_route("/readyz", methods=_PROBES)
    async def readyz() -> Response:
        # open to probes, so it says ready or not and nothing about the model or the host
        return readiness(details=False)

    @app.api_route("/healthz", methods=_PROBES)
    async def healthz(request: Request) -> Response:
        return denied(request) or readiness(details=True)

    @app.get("/metrics")
    async def metrics(request: Request) -> Response:
        return denied(request) or Response(service.metrics.render(), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/spec")
    async def spec(request: Request) -> Response:
        # plus the execution providers the sessions actually loaded (not the requested ones)
        return denied(request) or JSONResponse({**service.spec_dict, "providers": service.providers})

    known = {r.path for r in app.routes if isinstance(r, APIRoute)}

    @app.api_route("/{path:path}/", methods=_PROBES, include_in_schema=False)
    async def _trailing_slash(path: str) -> Response:
        """``/metrics/`` -> ``/metrics``, as a relative Location: only our own routes, so
        ``//evil.example/`` is a 404, not an open redirect."""
        target = "/" + path.strip("/")
        if target in known:
            return RedirectResponse(target, status_code=307)
        return JSONResponse({"detail": "Not Found"}, status_code=404)

    return app


class _Server(uvicorn.Server):
    """uvicorn inside our loop: signals belong to the whole server, not to uvicorn."""

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        yield


@dataclass(frozen=True)
class HttpLimits:
    """Per-connection bounds of the HTTP listener (csp-server: from the ``limits`` section).

    ``max_descriptors`` is what the listener may hold in all: asyncio accepts up to
    ``backlog`` connections in one go before any of them is looked at, so the connection cap
    is what is left after that burst (idle sockets at a 256-descriptor limit otherwise took
    the last descriptor before the cap could act).
    """

    max_descriptors: int = 256
    idle_timeout_s: float = 10.0  # a keep-alive connection between requests
    header_timeout_s: float = 10.0  # from connecting (or the last response) to a full request head

    @property
    def backlog(self) -> int:
        return max(1, min(128, self.max_descriptors // 8))

    @property
    def max_connections(self) -> int:
        return max(1, self.max_descriptors - self.backlog)


class _GuardedH11(H11Protocol):
    """uvicorn's h11 protocol with a request-head deadline, a connection cap that evicts idle
    connections first, and a readable 431 (module doc). ``limits`` is set per server by
    :func:`_protocol`."""

    limits: HttpLimits = HttpLimits()

    def connection_made(self, transport: Any) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._draining = 0  # bytes discarded after a 431; 0: not draining
        self._waiting_since: float | None = None
        self._head_timer: asyncio.TimerHandle | None = None
        self._await_head()
        if len(self.connections) > self.limits.max_connections:
            self._evict()

    def _await_head(self) -> None:
        """From now the peer owes us a request head within ``header_timeout_s``."""
        self._waiting_since = time.monotonic()
        if self._head_timer is not None:
            self._head_timer.cancel()
        self._head_timer = self.loop.call_later(self.limits.header_timeout_s, self._head_timeout)

    def _head_timeout(self) -> None:
        self._head_timer = None
        if self._waiting_since is not None:
            self._close_quietly()

    def _close_quietly(self) -> None:
        self._waiting_since = None  # closing: not a candidate for eviction any more
        if not self.transport.is_closing():
            with contextlib.suppress(h11.LocalProtocolError):
                self.conn.send(h11.ConnectionClosed())
            self.transport.close()

    def _evict(self) -> None:
        """Over the cap: close the connection that has waited longest without a request
        (this new one if no other is waiting)."""
        waiting = [
            c
            for c in self.connections
            if isinstance(c, _GuardedH11)
            and c is not self
            and c._waiting_since is not None
            and not c.transport.is_closing()
        ]
        victim = min(waiting, key=lambda c: c._waiting_since or 0.0) if waiting else self
        victim._close_quietly()

    def data_received(self, data: bytes) -> None:
        if self._draining:
            self._draining += len(data)
            if self._draining > _DRAIN_BYTES:
                self.transport.close()
            return
        super().data_received(data)

    def handle_events(self) -> None:
        cycle = self.cycle
        super().handle_events()
        if self.cycle is not cycle and self._waiting_since is not None:  # a request head arrived
            self._waiting_since = None
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

    def on_response_complete(self) -> None:
        if not self.transport.is_closing():
            self._await_head()
        super().on_response_complete()

    def send_400_response(self, msg: str) -> None:
        if len(self.conn.trailing_data[0]) <= MAX_HEAD_BYTES:
            super().send_400_response(msg)
            return
        body = f"request head over {MAX_HEAD_BYTES} bytes".encode()
        headers = [(b"content-type", b"text/plain; charset=utf-8"), (b"connection", b"close")]
        self.transport.write(self.conn.send(h11.Response(status_code=431, headers=headers)))
        self.transport.write(self.conn.send(h11.Data(data=body)))
        self.transport.write(self.conn.send(h11.EndOfMessage()))
        # close only after reading (and dropping) what the client is still sending: closing
        # with unread data makes the kernel send a reset, and the client never sees the 431
        self._draining = 1
        if self._head_timer is not None:
            self._head_timer.cancel()
        self._head_timer = self.loop.call_later(_DRAIN_S, self.transport.close)
        if self.transport.can_write_eof():
            self.transport.write_eof()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None
        self._waiting_since = None
        super().connection_lost(exc)


def _protocol(limits: HttpLimits) -> type[_GuardedH11]:
    """A :class:`_GuardedH11` with this server's limits."""
    return type("GuardedH11", (_GuardedH11,), {"limits": limits})


class HttpTransport:
    def __init__(self, app: FastAPI, host: str, port: int, limits: HttpLimits | None = None) -> None:
        self.limits = limits or HttpLimits()
        self.config = uvicorn.Config(
            app,
            host=host,
            port=port,
            log_level="warning",
            access_log=False,
            lifespan="on",
            loop="none",
            http=_protocol(self.limits),
            timeout_keep_alive=self.limits.idle_timeout_s,  # type: ignore[arg-type]
            h11_max_incomplete_event_size=MAX_HEAD_BYTES,
            # uvicorn answers 503 once connections >= this; ours never pass max_connections
            limit_concurrency=self.limits.max_connections + 1,
            backlog=self.limits.backlog,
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
