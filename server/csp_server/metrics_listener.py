"""``csp-server --metrics HOST:PORT``: ``/metrics`` on its own address, without the token.

Prometheus scrapers send no token by convention, and ``/metrics`` on the main HTTP address
sits behind ``--token-file`` with everything else. This listener serves exactly one thing,
``GET`` (or ``HEAD``) ``/metrics``, and nothing a robot or an outsider could use: every other
path is ``404``, every other method ``405``, no request body is read, and each connection is
closed after its one answer. It is deliberately tiny (asyncio streams, no web framework) so
that what it exposes is all in this file. Bounded like the other listeners: a request head
over 8 KiB is ``431``, one that does not arrive within ``head_timeout_s`` is dropped, and at
most ``max_connections`` connections are open at once (further ones are closed at accept).
Metrics carry no secrets, but put the address where only the scraper reaches it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable

from prometheus_client import CONTENT_TYPE_LATEST

__all__ = ["MAX_HEAD_BYTES", "MetricsListener"]

log = logging.getLogger("csp_server.metrics")

MAX_HEAD_BYTES = 8192
_REASONS = {
    200: "OK",
    404: "Not Found",
    405: "Method Not Allowed",
    400: "Bad Request",
    431: "Request Header Fields Too Large",
}


class MetricsListener:
    """Serves ``render()`` at ``/metrics`` on ``host:port`` (port 0: any free port)."""

    def __init__(
        self,
        render: Callable[[], bytes],
        host: str,
        port: int,
        *,
        max_connections: int = 32,
        head_timeout_s: float = 5.0,
    ) -> None:
        self.render = render
        self.host = host
        self.port = port
        self.max_connections = max_connections
        self.head_timeout_s = head_timeout_s
        self._open = 0
        self._server: asyncio.Server | None = None

    async def start(self) -> int:
        self._server = await asyncio.start_server(self._serve, self.host, self.port, limit=MAX_HEAD_BYTES)
        self.port = self._server.sockets[0].getsockname()[1]
        return self.port

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            self._server = None

    def _answer(self, head: bytes) -> tuple[int, bytes, bytes]:
        """(status, content type, body) for a request head."""
        line = head.split(b"\r\n", 1)[0]
        parts = line.split(b" ")
        if len(parts) != 3 or not parts[2].startswith(b"HTTP/1."):
            return 400, b"text/plain", b"bad request\n"
        method, target = parts[0], parts[1]
        if target.split(b"?", 1)[0] != b"/metrics":
            return 404, b"text/plain", b"only /metrics is served here\n"
        if method not in (b"GET", b"HEAD"):
            return 405, b"text/plain", b"GET /metrics\n"
        return 200, CONTENT_TYPE_LATEST.encode(), self.render()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._open >= self.max_connections:
            writer.close()
            return
        self._open += 1
        try:
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), self.head_timeout_s)
            except asyncio.LimitOverrunError:
                status, ctype, body = 431, b"text/plain", b"request head too large\n"
                head = b""
            except (TimeoutError, asyncio.IncompleteReadError, ConnectionError):
                return
            else:
                status, ctype, body = self._answer(head)
            is_head = head.startswith(b"HEAD ")
            out = (
                f"HTTP/1.1 {status} {_REASONS[status]}\r\n".encode()
                + b"Content-Type: "
                + ctype
                + f"\r\nContent-Length: {len(body)}\r\nConnection: close\r\n\r\n".encode()
                + (b"" if is_head else body)
            )
            writer.write(out)
            with contextlib.suppress(ConnectionError, TimeoutError):
                await asyncio.wait_for(writer.drain(), self.head_timeout_s)
        finally:
            self._open -= 1
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)
