"""Fault injection as a link decorator: latency, jitter, loss and partitions between client and server.

:class:`FaultyLink` wraps any :class:`~csp_client.link.Link`. It is the inner link's
:class:`~csp_client.link.LinkEvents` (``open`` hands it itself), so every request on the way
down and every reply on the way up passes through it: each direction is delayed by half the
configured latency plus a uniform jitter, a fraction ``loss`` of requests never reaches the
inner link, a fraction ``reply_loss`` of replies never comes back, and :meth:`partition`
cuts both directions and reports the link down. One delay line per direction (a heap and a
thread) carries the delayed messages, so the inner link's threads never sleep on our behalf
and a slow inner ``send`` (model time) never holds replies back. Jitter may reorder
replies, as a real network can; the scheduler copes with that anyway.

Nothing here keeps request ids or send times: the mailbox above stamps each reply when it
finally arrives, so injected delay shows up in the measured latency.
"""

from __future__ import annotations

import heapq
import itertools
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

from .link import Link, LinkError, LinkEvents
from .messages import PolicySpec, Reply, ReplyError, Request
from .threads import make_thread

__all__ = ["DelayLine", "FaultStats", "FaultyLink"]

T = TypeVar("T")


@dataclass
class FaultStats:
    dropped_requests: int = 0
    dropped_replies: int = 0
    delayed: int = 0


class DelayLine(Generic[T]):
    """Hands each item to ``fn`` on one thread after its own delay (zero delay: at once)."""

    def __init__(
        self, fn: Callable[[T], None], name: str, on_error: Callable[[T, Exception], None] | None = None
    ) -> None:
        self._fn = fn
        self._on_error = on_error
        self._heap: list[tuple[float, int, T]] = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._closed = False
        self._thread = make_thread(self._run, name=name)

    def put(self, delay_s: float, item: T) -> bool:
        """Queue ``item``; True when it was delayed, False when it went through at once.

        At once means on the caller's thread, and ``fn``'s exceptions are the caller's; a
        delayed item's exception goes to ``on_error(item, exc)`` on the line's thread.
        """
        if delay_s <= 0:
            self._fn(item)
            return False
        with self._cv:
            if not self._thread.is_alive() and not self._closed:
                self._thread.start()
            heapq.heappush(self._heap, (time.monotonic() + delay_s, next(self._seq), item))
            self._cv.notify()
        return True

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    def _call(self, item: T) -> None:
        try:
            self._fn(item)
        except Exception as exc:
            if self._on_error is None:
                raise
            self._on_error(item, exc)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._closed and (not self._heap or self._heap[0][0] > time.monotonic()):
                    self._cv.wait(None if not self._heap else max(0.0, self._heap[0][0] - time.monotonic()))
                if self._closed:
                    return
                _, _, item = heapq.heappop(self._heap)
            self._call(item)


class FaultyLink:
    """Wrap ``inner`` with latency / jitter / loss / partitions (see module doc).

    Args:
        inner: the link to wrap (not yet opened).
        latency_s: mean extra round-trip time, split evenly between the two directions.
        jitter_s: each direction gets an extra uniform delay in ``[-jitter/2, +jitter/2]``
            (clipped so no delay is negative).
        loss: probability that a round trip is lost (the request is dropped).
        reply_loss: probability that an individual reply is dropped (e.g. a COARSE one).
        seed: RNG seed, for reproducible benchmarks.
    """

    def __init__(
        self,
        inner: Link,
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
        self.fault_stats = FaultStats()
        self._rng = random.Random(seed)
        self._events: LinkEvents | None = None
        self._inner_up = True
        self._partitioned = False
        self._uplink: DelayLine[Request] = DelayLine(inner.send, "FaultyLink-up", on_error=self._send_failed)
        self._downlink: DelayLine[Reply] = DelayLine(self._arrive, "FaultyLink-down")

    def partition(self, on: bool = True) -> None:
        """Cut both directions while on (a cable pulled, a router down): the link reports down."""
        self._partitioned = on
        events = self._events
        if events is None:
            return
        if on:
            events.link_down()
        elif self._inner_up:
            events.link_up()

    # -------------------------------------------------------------------- Link
    def open(self, events: LinkEvents, timeout_s: float) -> PolicySpec:
        self._events = events
        return self.inner.open(self, timeout_s)

    def send(self, request: Request) -> None:
        if self._partitioned:
            self.fault_stats.dropped_requests += 1
            raise LinkError("partitioned")
        if self.loss > 0 and self._rng.random() < self.loss:
            self.fault_stats.dropped_requests += 1
            return
        self._count(self._uplink.put(self._delay(), request))

    def close(self) -> None:
        self._uplink.close()
        self._downlink.close()
        self.inner.close()

    # ------------------------------------------------- LinkEvents (from inner)
    def deliver(self, reply: Reply) -> None:
        if self._partitioned or (self.reply_loss > 0 and self._rng.random() < self.reply_loss):
            self.fault_stats.dropped_replies += 1
            return
        self._count(self._downlink.put(self._delay(), reply))

    def link_up(self) -> None:
        self._inner_up = True
        if not self._partitioned and self._events is not None:
            self._events.link_up()

    def link_down(self) -> None:
        self._inner_up = False
        if self._events is not None:
            self._events.link_down()

    def unverified(self, what: str) -> None:
        if self._events is not None:
            self._events.unverified(what)

    # ---------------------------------------------------------------- helpers
    def _send_failed(self, request: Request, exc: Exception) -> None:
        """What the mailbox does when ``send`` raises, for a send we delayed."""
        if isinstance(exc, LinkError):
            self.link_down()
        else:
            self.deliver(ReplyError.not_sent(request, exc))

    def _arrive(self, reply: Reply) -> None:
        if self._partitioned:
            self.fault_stats.dropped_replies += 1
        elif self._events is not None:
            self._events.deliver(reply)

    def _count(self, delayed: bool) -> None:
        if delayed:
            self.fault_stats.delayed += 1

    def _delay(self) -> float:
        d = self.latency_s / 2.0
        if self.jitter_s > 0:
            d += self._rng.uniform(-self.jitter_s / 2.0, self.jitter_s / 2.0)
        return max(0.0, d)
