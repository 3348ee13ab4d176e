"""A whole server in a background thread, and free ports: for tests and benchmarks."""

from __future__ import annotations

import asyncio
import socket
import threading
from typing import Any

__all__ = ["ServerThread", "free_port", "loopback_config"]


class ServerThread:
    """A whole :class:`csp_server.app.ServerApp` on its own event loop in a background thread.

    Tests and benchmarks drive it with ordinary blocking clients (grpc, httpx, zenoh,
    openpi-client) from the main thread, the way a robot would, without an async test
    framework. Use as a context manager; ``endpoints`` holds the bound addresses (port 0 in
    the config means "pick a free one").
    """

    def __init__(self, cfg: Any) -> None:
        self.cfg = cfg
        self.app: Any = None
        self.endpoints: dict[str, Any] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None

    def _run(self) -> None:
        from csp_server.app import ServerApp

        loop = asyncio.new_event_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)
        try:
            self.app = ServerApp(self.cfg)
            self.endpoints = loop.run_until_complete(self.app.start())
        except BaseException as exc:
            self._error = exc
            self._started.set()
            loop.close()
            return
        self._started.set()
        loop.run_forever()
        loop.run_until_complete(loop.shutdown_asyncgens())
        loop.close()

    def __enter__(self) -> ServerThread:
        self._thread = threading.Thread(target=self._run, name="csp-server-test", daemon=True)
        self._thread.start()
        self._started.wait(120)
        if self._error is not None:
            raise self._error
        return self

    def call(self, coro: Any, timeout: float = 30.0) -> Any:
        """Run a coroutine on the server's loop and wait for its result."""
        assert self._loop is not None
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    def stop(self) -> None:
        if self._loop is None or self._thread is None:
            return
        try:
            self.call(self.app.stop(), timeout=60)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(30)
            self._thread = None

    def __exit__(self, *exc: object) -> None:
        self.stop()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for transports that cannot bind 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_config(bundle: Any, **overrides: Any) -> Any:
    """A server config for tests: gRPC and HTTP on free loopback ports, no Zenoh, no openpi,
    one warm-up pass, its own thread pool; ``overrides`` are further flat config keys."""
    from csp_server.config import ServerConfig

    base: dict[str, Any] = {
        "bundle": str(bundle),
        "grpc": "127.0.0.1:0",
        "http": "127.0.0.1:0",
        "openpi": "off",
        "no_zenoh": True,
        "warmup_iters": 1,
        "global_threadpool": False,
    }
    return ServerConfig.of(**{**base, **overrides})
