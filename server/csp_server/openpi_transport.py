"""openpi-compatible WebSocket server, so ``openpi_client.WebsocketClientPolicy`` drives a CSP policy.

openpi's protocol: on connect the server sends one msgpack frame with its metadata; then each
binary frame from the client is a msgpack dict (numpy arrays as ``{b"__ndarray__": True,
b"data", b"dtype", b"shape"}``) and the reply is one such dict with ``actions``. A text frame
from the server is an error; openpi's own server then closes the connection, we keep it open
(docs/interfaces.md §5: errors never kill the connection's server). The API key arrives at connect in
``Authorization: Api-Key <token>``.

Clients that name observations their own way (openpi's LIBERO and DROID examples:
``observation/image``, ``observation/state``, ...) are served through the declared table of
``--openpi-aliases`` (:mod:`csp_server.openpi_aliases`); the first frame lists it.

The msgpack-numpy decoding here is strict: only bool/int/uint/float dtypes, shape and byte
count checked before any array is built. Object and void dtypes would let a peer make numpy
interpret raw bytes as pointers, so they are refused; nothing is ever unpickled.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import time
from collections.abc import Mapping
from http import HTTPStatus
from typing import Any

import msgpack
import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from csp_server.errors import ServeError
from csp_server.memory import MEMORY, MessageMemory
from csp_server.openpi_aliases import apply_aliases
from csp_server.requests import ChunkResult
from csp_server.service import Call, Mapped, PolicyService

__all__ = ["OpenpiTransport", "pack", "unpack"]

log = logging.getLogger("csp_server.openpi")


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"cannot send dtype {obj.dtype}")
        a = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack {type(obj).__name__}")


def pack(obj: Any) -> bytes:
    """Python/numpy -> openpi's msgpack-numpy bytes."""
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def _safe_dtype(raw: Any) -> np.dtype:
    text = raw.decode() if isinstance(raw, bytes) else raw
    if not isinstance(text, str):
        raise ServeError("INVALID_ARGUMENT", "array dtype must be a string", "frame")
    try:
        dt = np.dtype(text)
    except TypeError:
        raise ServeError("INVALID_ARGUMENT", f"unknown array dtype {text!r}", "frame") from None
    if dt.kind not in "biuf" or dt.fields is not None or dt.subdtype is not None:
        raise ServeError(
            "INVALID_ARGUMENT", f"array dtype {text!r} is not allowed (bool/int/uint/float only)", "frame"
        )
    return dt


def _unpack_hook(obj: dict[Any, Any]) -> Any:
    if b"__ndarray__" in obj:
        dt = _safe_dtype(obj.get(b"dtype"))
        shape = obj.get(b"shape")
        data = obj.get(b"data")
        if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise ServeError("INVALID_ARGUMENT", "array shape must be a list of non-negative ints", "frame")
        if not isinstance(data, bytes) or len(data) != math.prod(shape) * dt.itemsize:
            raise ServeError(
                "INVALID_ARGUMENT", f"array bytes do not match shape {list(shape)} of {dt.name}", "frame"
            )
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if b"__npgeneric__" in obj:
        dt = _safe_dtype(obj.get(b"dtype"))
        return dt.type(obj.get(b"data"))
    return obj


def unpack(data: bytes) -> Any:
    """openpi's msgpack-numpy bytes -> Python/numpy, refusing anything but plain numeric arrays.

    Frame size is bounded by the WebSocket's ``max_size`` before this runs.
    """
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False)
    except ServeError:
        raise
    except Exception as exc:
        raise ServeError(
            "INVALID_ARGUMENT", f"not an openpi msgpack frame ({type(exc).__name__})", "frame"
        ) from None


class _OpenpiWire:
    """openpi's msgpack frames: a dict of observations (and ``prompt``) in, a dict with
    ``actions`` out, an error as a text frame (:class:`csp_server.service.Wire`)."""

    def __init__(self, aliases: Mapping[str, str]) -> None:
        self.aliases = aliases

    def parse(self, data: bytes | str) -> Mapped:
        if isinstance(data, str):
            raise ServeError("INVALID_ARGUMENT", "expected a binary msgpack frame, got text", "frame")
        obs = unpack(data)
        if not isinstance(obs, dict):
            raise ServeError("INVALID_ARGUMENT", "the request must be a dict of observations", "frame")
        obs = apply_aliases(obs, self.aliases)
        prompt = obs.pop("prompt", "")
        if isinstance(prompt, np.ndarray) and prompt.dtype.kind in "SU":
            prompt = str(prompt.item())
        if isinstance(prompt, bytes):
            prompt = prompt.decode("utf-8", "replace")
        if not isinstance(prompt, str):
            raise ServeError("INVALID_ARGUMENT", "must be a string", "prompt")
        return Mapped(obs, prompt)

    def chunk(self, service: PolicyService, res: ChunkResult, parsed: Any, call: Call) -> bytes:
        return pack(service.openpi_reply(res))

    def error(self, service: PolicyService, err: ServeError, parsed: Any, call: Call) -> str:
        return f"error: {err.code}: {err}"


class OpenpiTransport:
    def __init__(
        self,
        service: PolicyService,
        host: str,
        port: int,
        max_frame_bytes: int = 32 << 20,
        aliases: Mapping[str, str] | None = None,
        memory: MessageMemory = MEMORY,
    ) -> None:
        self.service = service
        self.memory = memory
        self.host = host
        self.port = port
        self.max_frame_bytes = max_frame_bytes
        # client key -> bundle key (--openpi-aliases; checked by csp_server.openpi_aliases)
        self.aliases = dict(aliases or {})
        self._wire = _OpenpiWire(self.aliases)
        self._server: Server | None = None
        self._ids = itertools.count(1)
        self._inflight = 0
        self._idle = asyncio.Event()
        self._idle.set()

    def metadata(self) -> dict[str, Any]:
        """The first frame: what openpi servers send as ``policy.metadata``, plus the CSP spec."""
        s = self.service.spec_dict
        return {
            "server": "csp-server",
            "protocol": "openpi-websocket",
            "action_horizon": s["chunk"],
            "action_dim": s["action_dim"],
            "control_hz": s["control_hz"],
            "observation_keys": [f["key"] for f in s["observation"]],
            "prompt_required": len(s["instructions"]) != 1,
            "observation_aliases": dict(self.aliases),
            "spec": s,
        }

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if not self.service.authorized(request.headers.get("Authorization"), scheme="Api-Key"):
            self.service.metrics.errors.labels("openpi", "UNAUTHENTICATED").inc()
            return connection.respond(
                HTTPStatus.UNAUTHORIZED, "missing or wrong api key (Authorization: Api-Key ...)\n"
            )
        if (err := self.service.unavailable()) is not None:
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, f"{err}\n")
        return None

    async def _handle(self, ws: ServerConnection) -> None:
        session = f"openpi-{next(self._ids)}"
        try:
            await ws.send(pack(self.metadata()))
            while True:
                try:
                    frame = await ws.recv()
                except ConnectionClosed:
                    return
                arrival = time.perf_counter()
                self._inflight += 1
                self._idle.clear()
                try:
                    await ws.send(await self._answer(frame, session, arrival))
                except ConnectionClosed:
                    return
                finally:
                    self._inflight -= 1
                    self.memory.freed(len(frame), "openpi")  # a large frame's memory goes back
                    frame = b""  # not held while the connection waits for its next frame
                    if self._inflight == 0:
                        self._idle.set()
        finally:
            self.service.forget(session)

    async def _answer(self, frame: str | bytes, session: str, arrival: float) -> bytes | str:
        """One frame's reply: the openpi wire around :meth:`PolicyService.handle` (final only)."""
        size = len(frame) if isinstance(frame, bytes) else 0
        call = Call("openpi", session, arrival, unary=True, memory=self.memory, size=size)
        reply: bytes | str = ""
        async for item in self.service.handle(call, frame, self._wire):
            reply = item  # unary: one reply, the final chunk or the error
        return reply

    async def start(self) -> int:
        self._server = await serve(
            self._handle,
            self.host,
            self.port,
            process_request=self._process_request,
            compression=None,
            max_size=self.max_frame_bytes,
            ping_interval=20,
            ping_timeout=20,
        )
        sock = next(iter(self._server.sockets))
        self.port = sock.getsockname()[1]
        return self.port

    async def stop(self, grace_s: float = 10.0) -> None:
        """Stop accepting, let in-flight requests be answered, then close the connections."""
        if self._server is None:
            return
        self._server.server.close()  # the listening socket only: open connections stay
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._idle.wait(), grace_s)
        self._server.close(close_connections=True)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._server.wait_closed(), 5.0)
        self._server = None
