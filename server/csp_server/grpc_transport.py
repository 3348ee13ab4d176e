"""gRPC (grpc.aio): ``csp.v1.PolicyService`` plus the standard ``grpc.health.v1.Health``.

* deadlines: the call's remaining time becomes the request's deadline; the engine drops work
  whose deadline passed, and gRPC cancelling the handler cancels the queued request;
* auth: ``authorization: Bearer <token>`` metadata on every PolicyService call (Health is
  exempt, like ``/readyz``: it says SERVING/NOT_SERVING and nothing else);
* TLS and mutual TLS from PEM files; message size limits and keepalive as channel options;
* StreamInfer is pipelined: observations are read as they come, each answered when ready
  (COARSE then FINAL when asked), and a bad observation gets a ``StreamReply.error`` while
  the stream goes on. At most ``stream_window`` observations of one stream are in flight,
  counted until their last reply is handed to gRPC: past it the stream is not read, so gRPC's
  flow control holds the sender back. Without the window a client that sends and never reads
  made the server answer everything into memory (14800 unread replies after 20 s, still
  rising); with it the same client stalls once gRPC's own bounded buffers are full.
* one connection has at most ``max_streams_per_connection`` calls open (HTTP/2
  MAX_CONCURRENT_STREAMS): a gRPC client holds further calls back until one ends, or has them
  refused (``UNAVAILABLE``, safe to retry; both were seen), so a flood on one connection
  leaves the others answered.
* connections are bounded (gRPC core does it, before any of our code runs): at most
  ``max_connections`` at once (further ones are closed as they are accepted, so the process
  never runs out of file descriptors), a connection must finish its TLS/HTTP/2 handshake
  within ``handshake_timeout_ms``, and one with no call open for ``idle_timeout_ms`` gets a
  GOAWAY (a client reconnects on its next call). Without them idle token-less sockets were
  held for good: 500 of 500 after 45 s.
* server reflection (``grpc.reflection.v1alpha``), so ``grpcurl list`` / ``describe`` work
  without the ``.proto``; like Health it needs no token (it describes the public csp.v1
  schema, nothing of the bundle).
* errors echo at most 200 characters of what the client sent (a refused 1 MiB
  ``session_id`` is not sent back whole).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from csp_core.settings import option
from csp_protos.codec import pb
from csp_server.memory import MEMORY, MessageMemory
from csp_server.service import CSP_V1, Call, PolicyService

__all__ = ["GrpcOptions", "GrpcTransport"]

log = logging.getLogger("csp_server.grpc")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name  # "csp.v1.PolicyService"
_ANSWERED = object()  # a StreamInfer observation's replies are all queued


@dataclass
class GrpcOptions:
    """The listener's options; the TLS ones are ``csp-server`` flags (its ``tls`` section)."""

    max_message_bytes: int = 32 << 20  # csp-server: from --max-message-mb
    keepalive_time_ms: int = 20_000
    keepalive_timeout_ms: int = 10_000
    tls_cert: str | None = option(None, metavar="PEM", help="gRPC server certificate (enables TLS)")
    tls_key: str | None = option(None, metavar="PEM", help="gRPC server private key")
    # set: clients must present a certificate signed by it
    tls_client_ca: str | None = option(
        None, metavar="PEM", help="require client certificates signed by this CA (mutual TLS)"
    )
    grace_s: float = 10.0  # stop() without a grace period
    stream_window: int = 8  # csp-server: from --stream-window
    # HTTP/2 MAX_CONCURRENT_STREAMS; csp-server: from --grpc-max-streams. Why: without it one
    # connection could hold 1000 unary calls open at once and every other robot's call queued
    # behind them (bench/grpc_flood.py: a median 0.96 s for a call on its own connection,
    # 0.16 s with 100).
    max_streams_per_connection: int = 100
    # csp-server: from --max-connections (or the descriptor budget), --idle-timeout-s and
    # --grpc-handshake-timeout-s; 0 max_connections: no cap
    max_connections: int = 0
    idle_timeout_ms: int = 10_000
    handshake_timeout_ms: int = 3_000

    @property
    def security(self) -> str:
        """``insecure``, ``tls`` or ``mtls`` (the ready line's ``grpc_security``)."""
        return "mtls" if self.tls_client_ca else "tls" if self.tls_cert else "insecure"


class _Servicer:
    """The PolicyService methods, registered on raw bytes (see :meth:`handler`).

    Why raw bytes: with the generated deserializers, grpc parses a request before any of our
    code runs, so an undecodable message ended a StreamInfer with status OK and made a unary
    call fail with UNKNOWN and a traceback, before the token was checked. Parsing here lets
    the token be checked first and every bad message be answered as INVALID_ARGUMENT.
    """

    def __init__(
        self, service: PolicyService, stream_window: int = 8, memory: MessageMemory = MEMORY
    ) -> None:
        if stream_window < 1:
            raise ValueError("stream_window must be >= 1")
        self.service = service
        self.memory = memory
        self.stream_window = stream_window
        self._streams = itertools.count(1)

    def handler(self) -> grpc.GenericRpcHandler:
        return grpc.method_handlers_generic_handler(
            SERVICE_NAME,
            {
                "GetSpec": grpc.unary_unary_rpc_method_handler(
                    self.GetSpec, response_serializer=pb.PolicySpec.SerializeToString
                ),
                "Infer": grpc.unary_unary_rpc_method_handler(
                    self.Infer, response_serializer=pb.ActionChunk.SerializeToString
                ),
                "StreamInfer": grpc.stream_stream_rpc_method_handler(
                    self.StreamInfer, response_serializer=pb.StreamReply.SerializeToString
                ),
            },
        )

    def _refusal(self, context: grpc.aio.ServicerContext) -> tuple[grpc.StatusCode, str] | None:
        """The token first (an outsider learns nothing, not even whether the model is loaded),
        then readiness: the status to abort with, counted, or None."""
        if self.service.auth_required:
            header = None
            for key, value in context.invocation_metadata() or ():
                if key == "authorization":
                    header = value
                    break
            if not self.service.authorized(header):
                self.service.metrics.errors.labels("grpc", "UNAUTHENTICATED").inc()
                return grpc.StatusCode.UNAUTHENTICATED, "missing or wrong token (authorization: Bearer ...)"
        if (err := self.service.unavailable()) is not None:
            self.service.metrics.errors.labels("grpc", err.code).inc()
            return grpc.StatusCode[err.code], str(err)
        return None

    async def _check(self, context: grpc.aio.ServicerContext) -> None:
        if (refusal := self._refusal(context)) is not None:
            await context.abort(*refusal)

    # Why the unary methods abort only with nothing of the request alive in their frame:
    # ``context.abort`` keeps its exception on the call's state, and the exception's traceback
    # holds the handler's frame, which holds ``context``: a reference cycle that only the
    # garbage collector frees. Whatever the frame (or a ServeError's traceback) still held
    # then stayed: 37 refused 24 MiB requests (888 MB) alive after the attack had stopped.
    async def GetSpec(self, request: bytes, context: grpc.aio.ServicerContext) -> pb.PolicySpec:
        size = len(request)
        del request  # never read; see above
        try:
            await self._check(context)
            return self.service.spec
        finally:  # a large request's memory goes back, even an unauthenticated one's
            self.memory.freed(size, "grpc")

    async def Infer(self, request: bytes, context: grpc.aio.ServicerContext) -> pb.ActionChunk:
        arrival = time.perf_counter()
        size = len(request)
        try:
            refusal = self._refusal(context)
            if refusal is None:
                call = Call(
                    "grpc",
                    context.peer(),
                    arrival,
                    self.service.deadline(context.time_remaining()),
                    unary=True,
                    memory=self.memory,
                    size=size,
                )
                async with contextlib.aclosing(self.service.handle(call, request, CSP_V1)) as replies:
                    async for reply in replies:
                        if isinstance(reply, pb.ActionChunk):
                            return reply
                        refusal = grpc.StatusCode[reply.code], reply.message
            request = replies = None  # type: ignore[assignment]  # see above
            assert refusal is not None
            await context.abort(*refusal)
            raise AssertionError("unreachable: abort raises")
        finally:  # answered, refused or unauthenticated: a large request's memory goes back
            self.memory.freed(size, "grpc")

    async def StreamInfer(
        self, request_iterator: AsyncIterator[bytes], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamReply]:
        await self._check(context)
        default_session = f"{context.peer()}#{next(self._streams)}"
        # replies in order of readiness; _ANSWERED after an observation's last reply frees its
        # slot of the window once everything before it has been handed to gRPC
        out: asyncio.Queue[pb.StreamReply | object | None] = asyncio.Queue()
        window = asyncio.Semaphore(self.stream_window)
        pending: set[asyncio.Task[None]] = set()

        async def answer(data: bytes, arrival: float) -> None:
            call = Call(
                "grpc_stream",
                default_session,
                arrival,
                self.service.deadline(context.time_remaining()),
                error_echo=default_session,
                memory=self.memory,
                size=len(data),
            )
            try:
                async for reply in self.service.handle(call, data, CSP_V1):
                    if isinstance(reply, pb.ActionChunk):
                        out.put_nowait(pb.StreamReply(chunk=reply))
                    else:
                        out.put_nowait(pb.StreamReply(error=reply))
            finally:
                out.put_nowait(_ANSWERED)
                self.memory.freed(len(data), "grpc_stream")

        async def reader() -> None:
            try:
                async for data in request_iterator:
                    await window.acquire()  # full: stop reading, and gRPC stops the sender
                    t = asyncio.create_task(answer(data, time.perf_counter()))
                    pending.add(t)
                    t.add_done_callback(pending.discard)
                    del data  # not held while the next one is awaited
                if pending:
                    await asyncio.gather(*list(pending), return_exceptions=True)
            finally:
                out.put_nowait(None)

        read_task = asyncio.create_task(reader())
        try:
            while (item := await out.get()) is not None:
                if item is _ANSWERED:
                    window.release()
                else:
                    yield item  # type: ignore[misc]
        finally:
            read_task.cancel()
            for t in list(pending):
                t.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await read_task
            self.service.forget(default_session)


def _enable_reflection(server: grpc.aio.Server) -> bool:
    """gRPC server reflection (``grpcurl``, Postman, Evans list and call the services without
    the ``.proto``). It describes the csp.v1 schema, which is public, and nothing of the
    bundle (``GetSpec`` stays behind the token). grpcio-reflection is in the ``server``
    extra; an install without it serves everything else and says so once."""
    try:
        from grpc_reflection.v1alpha import reflection
    except ImportError:
        log.warning("gRPC reflection off: grpcio-reflection is not installed (pip install grpcio-reflection)")
        return False
    names = (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME)
    reflection.enable_server_reflection(names, server)
    return True


def _read(path: str | None) -> bytes | None:
    return Path(path).read_bytes() if path else None


class GrpcTransport:
    """Owns the grpc.aio server; ``start`` binds, ``set_serving`` flips health, ``stop`` drains."""

    def __init__(
        self,
        service: PolicyService,
        address: str,
        options: GrpcOptions | None = None,
        memory: MessageMemory = MEMORY,
    ) -> None:
        self.service = service
        self.memory = memory
        self.address = address
        self.options = options or GrpcOptions()
        self.port: int | None = None
        self.health = health.aio.HealthServicer()
        self.reflection = False  # True once the reflection service is registered (start)
        self._server: grpc.aio.Server | None = None

    def channel_options(self) -> list[tuple[str, Any]]:
        o = self.options
        return [
            ("grpc.max_receive_message_length", o.max_message_bytes),
            ("grpc.max_send_message_length", o.max_message_bytes),
            ("grpc.keepalive_time_ms", o.keepalive_time_ms),
            ("grpc.keepalive_timeout_ms", o.keepalive_timeout_ms),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_recv_ping_interval_without_data_ms", 5_000),
            ("grpc.http2.max_ping_strikes", 2),
            ("grpc.so_reuseport", 0),
            ("grpc.max_concurrent_streams", o.max_streams_per_connection),
            ("grpc.max_connection_idle_ms", o.idle_timeout_ms),
            ("grpc.server_handshake_timeout_ms", o.handshake_timeout_ms),
            *([("grpc.max_allowed_incoming_connections", o.max_connections)] if o.max_connections else []),
        ]

    @property
    def tls(self) -> bool:
        return bool(self.options.tls_cert)

    async def start(self) -> int:
        server = grpc.aio.server(options=self.channel_options())
        server.add_generic_rpc_handlers(
            (_Servicer(self.service, self.options.stream_window, self.memory).handler(),)
        )
        health_pb2_grpc.add_HealthServicer_to_server(self.health, server)
        self.reflection = _enable_reflection(server)
        o = self.options
        if o.tls_cert:
            if not o.tls_key:
                raise ValueError("--tls-cert needs --tls-key")
            creds = grpc.ssl_server_credentials(
                [(_read(o.tls_key), _read(o.tls_cert))],
                root_certificates=_read(o.tls_client_ca),
                require_client_auth=o.tls_client_ca is not None,
            )
            port = server.add_secure_port(self.address, creds)
        else:
            port = server.add_insecure_port(self.address)
        if port == 0:
            raise OSError(f"gRPC could not bind {self.address}")
        await self.set_serving(False)
        await server.start()
        self._server = server
        self.port = port
        return port

    async def set_serving(self, serving: bool) -> None:
        status = (
            health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        )
        for name in ("", SERVICE_NAME):
            await self.health.set(name, status)

    async def stop(self, grace_s: float | None = None) -> None:
        """Refuse new calls and give in-flight ones ``grace_s`` to finish."""
        if self._server is None:
            return
        await self.set_serving(False)
        await self._server.stop(self.options.grace_s if grace_s is None else grace_s)
        self._server = None
