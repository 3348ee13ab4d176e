"""The transport interface between the control loop and a policy server.

The control thread must never block on the network, so a transport offers exactly two
things to it, both O(1) and lock-light: :meth:`PolicyTransport.request` hands an
observation to a background sender and returns a request id at once, and
:meth:`PolicyTransport.poll` pops an already-received reply or returns ``None``.
Connecting, encoding (JPEG/PNG images), sending, receiving, decoding and reconnecting all
run on the transport's own threads.

:class:`BackgroundTransport` implements that contract once: a single-slot outbox (a newer
observation replaces an unsent older one, because a stale observation is worth nothing), a
reply inbox (``collections.deque``, whose append/popleft are atomic), request bookkeeping
for latency on the client's monotonic clock, and connection-state events. Concrete
transports (gRPC, Zenoh, in-process) only implement ``_open``, ``_send`` and ``_close``
and call :meth:`BackgroundTransport._deliver` from their receive path.
"""

from __future__ import annotations

import collections
import contextlib
import math
import random
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .messages import Chunk, PolicySpec, ReplyError

__all__ = [
    "BackgroundTransport",
    "Backoff",
    "PolicyTransport",
    "Reply",
    "Request",
    "TransportError",
    "TransportStats",
]

Reply = Chunk | ReplyError


class TransportError(RuntimeError):
    """The server cannot be reached or answered something unusable."""


@dataclass
class Request:
    """One observation on its way to the server."""

    request_id: int
    tick: int
    obs: Mapping[str, np.ndarray]
    instruction: str
    coarse_first: bool
    sent_at: float


@dataclass
class TransportStats:
    requests: int = 0
    sent: int = 0
    replaced_unsent: int = 0
    chunks: int = 0
    errors: int = 0
    disconnects: int = 0
    reconnects: int = 0


@runtime_checkable
class PolicyTransport(Protocol):
    """What the control loop needs from a link to a policy server."""

    def connect(self, timeout_s: float = 10.0) -> PolicySpec:
        """Open the link and return the policy spec (blocking; before the loop starts)."""
        ...

    def request(
        self, obs: Mapping[str, np.ndarray], tick: int, *, instruction: str = "", coarse_first: bool = False
    ) -> int:
        """Queue an observation taken at ``tick``; never blocks. Returns the request id."""
        ...

    def poll(self) -> Reply | None:
        """The next received reply, or None; never blocks."""
        ...

    @property
    def connected(self) -> bool: ...

    @property
    def stats(self) -> TransportStats: ...

    def close(self) -> None: ...


class Backoff:
    """Exponential backoff with full jitter (so many clients do not reconnect in step)."""

    def __init__(self, initial_s: float = 0.05, max_s: float = 2.0, seed: int | None = None) -> None:
        self.initial_s = initial_s
        self.max_s = max_s
        self._n = 0
        self._rng = random.Random(seed)

    def next(self) -> float:
        cap = min(self.max_s, self.initial_s * (2.0**self._n))
        self._n += 1
        return cap * (0.5 + 0.5 * self._rng.random())

    def reset(self) -> None:
        self._n = 0


class BackgroundTransport:
    """Outbox/inbox plumbing shared by every concrete transport (see module doc).

    Subclasses implement:

    * ``_open(timeout_s) -> PolicySpec``: connect and fetch the spec (may raise).
    * ``_send(req)``: put one request on the wire; runs on the sender thread. Raise
      :class:`TransportError` (or anything) when the link is down; the request is lost and
      the sender calls ``_on_link_down`` then keeps going.
    * ``_close()``: release sockets and threads.

    and call ``_deliver(reply)`` from whatever thread receives replies.
    """

    #: Requests remembered for latency matching; older ones are forgotten (lost replies).
    MAX_PENDING = 256
    #: Whether :meth:`connect` starts the generic sender thread that calls ``_send``; a
    #: streaming transport whose library pulls requests itself (gRPC) turns it off.
    USES_SEND_LOOP = True

    def __init__(self, session_id: str = "csp-client") -> None:
        self.session_id = session_id
        self._cv = threading.Condition()
        self._slot: Request | None = None
        self._inbox: collections.deque[Reply] = collections.deque()
        self._pending: collections.OrderedDict[int, float] = collections.OrderedDict()
        self._pending_lock = threading.Lock()
        self._next_id = 1
        self._closed = threading.Event()
        self._connected = threading.Event()
        self._sender: threading.Thread | None = None
        self._stats = TransportStats()
        self._listener: Callable[[Reply], None] | None = None
        self.spec: PolicySpec | None = None

    def set_listener(self, fn: Callable[[Reply], None] | None) -> None:
        """Hand replies to ``fn`` (on the receiving thread) instead of the inbox.

        For wrappers such as the fault injector, which would otherwise have to poll.
        """
        self._listener = fn

    # ------------------------------------------------------------------ interface
    def connect(self, timeout_s: float = 10.0) -> PolicySpec:
        spec = self._open(timeout_s)
        self.spec = spec
        self._connected.set()
        if self._sender is None and self.USES_SEND_LOOP:
            self._sender = threading.Thread(
                target=self._send_loop, name=f"{type(self).__name__}-send", daemon=True
            )
            self._sender.start()
        return spec

    def request(
        self, obs: Mapping[str, np.ndarray], tick: int, *, instruction: str = "", coarse_first: bool = False
    ) -> int:
        now = time.monotonic()
        with self._cv:
            rid = self._next_id
            self._next_id += 1
            if self._slot is not None:
                self._stats.replaced_unsent += 1
            self._slot = Request(rid, int(tick), obs, instruction, coarse_first, now)
            self._stats.requests += 1
            self._cv.notify()
        with self._pending_lock:
            self._pending[rid] = now
            while len(self._pending) > self.MAX_PENDING:
                self._pending.popitem(last=False)
        return rid

    def poll(self) -> Reply | None:
        try:
            return self._inbox.popleft()
        except IndexError:
            return None

    @property
    def connected(self) -> bool:
        return self._connected.is_set() and not self._closed.is_set()

    @property
    def stats(self) -> TransportStats:
        return self._stats

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        with self._cv:
            self._cv.notify_all()
        with contextlib.suppress(Exception):
            self._close()
        if self._sender is not None and self._sender is not threading.current_thread():
            self._sender.join(timeout=2.0)

    def __enter__(self) -> BackgroundTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------- for subclasses
    def _open(self, timeout_s: float) -> PolicySpec:  # pragma: no cover - abstract
        raise NotImplementedError

    def _send(self, req: Request) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _close(self) -> None:
        pass

    def _deliver(self, reply: Reply) -> None:
        """Stamp a reply with its arrival time and request's send time, then queue it."""
        now = time.monotonic()
        reply.received_at = now
        with self._pending_lock:
            sent = self._pending.get(reply.request_id, math.nan)
        if isinstance(reply, Chunk):
            reply.sent_at = sent
            self._stats.chunks += 1
        else:
            self._stats.errors += 1
        listener = self._listener
        if listener is not None:
            listener(reply)
        else:
            self._inbox.append(reply)

    def _on_link_down(self) -> None:
        if self._connected.is_set():
            self._connected.clear()
            self._stats.disconnects += 1

    def _on_link_up(self) -> None:
        if not self._connected.is_set():
            self._connected.set()
            self._stats.reconnects += 1

    def _take(self, timeout_s: float | None = None) -> Request | None:
        """Block (on a transport thread) until a request is queued or the transport closes."""
        with self._cv:
            if self._slot is None and not self._closed.is_set():
                self._cv.wait(timeout_s)
            req, self._slot = self._slot, None
            return req

    def _send_loop(self) -> None:
        while not self._closed.is_set():
            req = self._take(0.5)
            if req is None:
                continue
            try:
                self._send(req)
                self._stats.sent += 1
            except Exception:
                self._on_link_down()
