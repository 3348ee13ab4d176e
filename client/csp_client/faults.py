"""Fault injection between client and server: latency, jitter and loss as a transport wrapper.

:class:`FaultInjector` wraps any :class:`~csp_client.transport.PolicyTransport` and delays
each request (uplink) and each reply (downlink) by half the configured latency plus a
uniform jitter, and drops a fraction ``loss`` of round trips (the request never reaches
the server). A single timer thread with a heap delivers delayed messages, so the wrapped
transport's threads never sleep on our behalf and the control loop's ``request``/``poll``
stay non-blocking. Jitter may reorder replies, as a real network can; the scheduler has to
cope with that anyway.

Latency seen by the client is measured on the client's clock from the moment
:meth:`FaultInjector.request` is called, so injected delay shows up in its statistics.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import random
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from .messages import Chunk, PolicySpec
from .transport import PolicyTransport, Reply, TransportStats

__all__ = ["FaultInjector", "FaultStats"]


class FaultStats:
    def __init__(self) -> None:
        self.dropped_requests = 0
        self.dropped_replies = 0
        self.delayed = 0


class FaultInjector:
    """Wrap ``inner`` with latency / jitter / loss (see module doc).

    Args:
        inner: the transport to wrap (already constructed, not necessarily connected).
        latency_s: mean extra round-trip time, split evenly between the two directions.
        jitter_s: each direction gets an extra uniform delay in ``[-jitter/2, +jitter/2]``
            (clipped so no delay is negative).
        loss: probability that a round trip is lost (the request is dropped).
        reply_loss: probability that an individual reply is dropped (e.g. a COARSE one).
        seed: RNG seed, for reproducible benchmarks.
    """

    def __init__(
        self,
        inner: PolicyTransport,
        *,
        latency_s: float = 0.0,
        jitter_s: float = 0.0,
        loss: float = 0.0,
        reply_loss: float = 0.0,
        seed: int | None = 0,
    ) -> None:
        if latency_s < 0 or jitter_s < 0:
            raise ValueError("latency and jitter must be >= 0")
        if not (0.0 <= loss <= 1.0 and 0.0 <= reply_loss <= 1.0):
            raise ValueError("loss must be within [0, 1]")
        self.inner = inner
        self.latency_s = float(latency_s)
        self.jitter_s = float(jitter_s)
        self.loss = float(loss)
        self.reply_loss = float(reply_loss)
        self._rng = random.Random(seed)
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._closed = False
        self._inbox: collections.deque[Reply] = collections.deque()
        self._partitioned = False
        self.fault_stats = FaultStats()
        self._timer = threading.Thread(target=self._run_timer, name="FaultInjector-timer", daemon=True)
        self._pump = threading.Thread(target=self._run_pump, name="FaultInjector-pump", daemon=True)
        self._ids = itertools.count(1)
        self._sent_at: dict[int, float] = {}
        self._inner_to_outer: dict[int, int] = {}
        self._map_lock = threading.Lock()
        self._push = False

    # --------------------------------------------------------------------- control
    def partition(self, on: bool = True) -> None:
        """Drop everything in both directions while on (a cable pulled, a router down)."""
        self._partitioned = on

    # ------------------------------------------------------------------- interface
    def connect(self, timeout_s: float = 10.0) -> PolicySpec:
        set_listener = getattr(self.inner, "set_listener", None)
        self._push = callable(set_listener)
        if self._push:
            set_listener(self._on_inner_reply)
        spec = self.inner.connect(timeout_s)
        if not self._timer.is_alive():
            self._timer.start()
            if not self._push:
                self._pump.start()
        return spec

    def request(
        self, obs: Mapping[str, np.ndarray], tick: int, *, instruction: str = "", coarse_first: bool = False
    ) -> int:
        outer_id = next(self._ids)
        now = time.monotonic()
        with self._map_lock:
            self._sent_at[outer_id] = now
            if len(self._sent_at) > 512:
                for k in sorted(self._sent_at)[:256]:
                    self._sent_at.pop(k, None)
        if self._partitioned or (self.loss > 0 and self._rng.random() < self.loss):
            self.fault_stats.dropped_requests += 1
            return outer_id

        def forward() -> None:
            # The lock is held across inner.request so a reply that comes back before the
            # mapping is stored (a fast in-process policy) waits for it in _on_inner_reply.
            with self._map_lock:
                inner_id = self.inner.request(obs, tick, instruction=instruction, coarse_first=coarse_first)
                self._inner_to_outer[inner_id] = outer_id
                if len(self._inner_to_outer) > 512:
                    for k in sorted(self._inner_to_outer)[:256]:
                        self._inner_to_outer.pop(k, None)

        self._schedule(self._delay(), forward)
        return outer_id

    def poll(self) -> Reply | None:
        try:
            return self._inbox.popleft()
        except IndexError:
            return None

    @property
    def connected(self) -> bool:
        return self.inner.connected and not self._partitioned

    @property
    def stats(self) -> TransportStats:
        return self.inner.stats

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self.inner.close()
        for t in (self._timer, self._pump):
            if t.is_alive():
                t.join(timeout=2.0)

    def __enter__(self) -> FaultInjector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __getattr__(self, name: str) -> Any:
        # kill()/revive() and friends of the wrapped transport stay reachable.
        return getattr(self.inner, name)

    # --------------------------------------------------------------------- helpers
    def _delay(self) -> float:
        d = self.latency_s / 2.0
        if self.jitter_s > 0:
            d += self._rng.uniform(-self.jitter_s / 2.0, self.jitter_s / 2.0)
        return max(0.0, d)

    def _schedule(self, delay_s: float, fn: Callable[[], None]) -> None:
        if delay_s <= 0:
            fn()
            return
        self.fault_stats.delayed += 1
        with self._cv:
            heapq.heappush(self._heap, (time.monotonic() + delay_s, next(self._seq), fn))
            self._cv.notify()

    def _run_timer(self) -> None:
        while True:
            with self._cv:
                while not self._closed and (not self._heap or self._heap[0][0] > time.monotonic()):
                    timeout = None if not self._heap else max(0.0, self._heap[0][0] - time.monotonic())
                    self._cv.wait(timeout)
                if self._closed:
                    return
                _, _, fn = heapq.heappop(self._heap)
            fn()

    def _run_pump(self) -> None:
        """For inner transports without a listener hook: poll them (rarely needed)."""
        while True:
            with self._cv:
                if self._closed:
                    return
            reply = self.inner.poll()
            if reply is None:
                time.sleep(0.0005)
                continue
            self._on_inner_reply(reply)

    def _on_inner_reply(self, reply: Reply) -> None:
        """Route one reply from the inner transport through the downlink delay line."""
        if self._partitioned or (self.reply_loss > 0 and self._rng.random() < self.reply_loss):
            self.fault_stats.dropped_replies += 1
            return
        with self._map_lock:
            outer = self._inner_to_outer.get(reply.request_id)
            sent = self._sent_at.get(outer, float("nan")) if outer is not None else float("nan")
        if outer is not None:
            reply.request_id = outer
        if isinstance(reply, Chunk):
            reply.sent_at = sent
        self._schedule(self._delay(), lambda r=reply: self._arrive(r))

    def _arrive(self, reply: Reply) -> None:
        reply.received_at = time.monotonic()
        self._inbox.append(reply)
