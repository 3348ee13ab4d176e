"""The queue between the event loop and the batching thread, and how a batch is gathered.

A batch is the first request plus whatever is queued; then, only while more sessions are
active than requests queued, the thread waits up to ``max_wait_ms`` (counted from the first
request's arrival) for company. A thread does this, not the event loop: its timed waits have
microsecond resolution, where the loop's timers round up to whole milliseconds. It sleeps on
one event that :meth:`BatchQueue.put` sets when enough requests are queued, so it wakes once
per batch instead of once per request (each wake costs a GIL hand-over from a busy loop).
``None`` in the queue is the stop mark.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time

from csp_server.requests import InferRequest

__all__ = ["BatchQueue"]


class BatchQueue:
    """Requests from the loop thread to the batching thread; see the module doc."""

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[InferRequest | None] = queue.SimpleQueue()
        self._want = 0  # requests the batching thread is waiting for (0: not waiting)
        self._enough = threading.Event()

    def put(self, req: InferRequest | None) -> None:
        """Queue a request (or the stop mark); wakes a waiting gatherer once it has enough."""
        self._q.put(req)
        want = self._want
        if want and self._q.qsize() >= want:
            self._enough.set()

    def get(self) -> InferRequest | None:
        """Block until a request (or the stop mark) arrives."""
        return self._q.get()

    def qsize(self) -> int:
        return self._q.qsize()

    def _drain(self, batch: list[InferRequest], cap: int) -> bool:
        """Move queued requests into ``batch`` (up to ``cap``); False once the stop mark is seen."""
        with contextlib.suppress(queue.Empty):
            while len(batch) < cap:
                item = self._q.get_nowait()
                if item is None:
                    self._q.put(None)  # leave the stop mark for the worker loop
                    return False
                batch.append(item)
        return True

    def gather(self, first: InferRequest, cap: int, max_wait_ms: float) -> list[InferRequest]:
        """``first`` + whatever is queued, waiting briefly while more sessions are active."""
        batch = [first]
        if not self._drain(batch, cap):
            return batch
        if len(batch) < cap and max_wait_ms > 0:
            target = min(cap, max(r.expect for r in batch))
            remaining = first.arrival + max_wait_ms / 1000.0 - time.perf_counter()
            if len(batch) < target and remaining > 0:
                self._enough.clear()
                self._want = target - len(batch)
                if self._q.qsize() < self._want:
                    self._enough.wait(remaining)
                self._want = 0
                self._drain(batch, cap)
        return batch
