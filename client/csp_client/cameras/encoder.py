"""Camera frames -> the request's ``csp.v1.Image`` messages: resized, encoded, timed, counted.

The control loop hands :meth:`FrameEncoder.for_request` the frames of the observation it is
about to send. Where the encoding runs is decided by measurement:

* ``where="loop"``: encoded at once on the control thread (the request then carries the
  finished messages; the link sends them as they are, never re-encoding);
* ``where="sender"``: the request carries a function the mailbox's sender thread calls
  when it puts the request on the wire, so the control thread pays nothing;
* ``where="auto"`` (default): on the control thread while that is cheap. The first
  ``calibrate`` requests are encoded there and timed; if their median exceeds
  ``budget_ms`` (1 ms), every later request is encoded on the sender thread.

Measured (``bench/bench_client.py --parts images``, simplejpeg at quality 90, 2 shared
cores): 0.023 ms per 64 px and 0.035 ms per 96 px frame in a tight loop; inside the 20 Hz
control loop (cold caches after each tick's sleep) a request's two cameras cost 0.20 ms p50
/ 0.30 ms p99 at 64 px and 0.24 / 0.32 ms at 96 px, on request ticks only (about one in
twelve). That is well under the 1 ms budget, so encoding stays on the control thread and
the frame sent is exactly the one the tick saw; ``auto`` moves it off only for inputs much
larger than a policy's (a 224 px frame is 0.2 ms in a tight loop). Frames are immutable
(sources publish read-only arrays and never write into them), so handing them to the sender
thread needs no copy either.

An encoding failure on the control thread is not raised there: the request then carries a
function that raises it on the sender thread, which the mailbox answers like a server would
(an ``INVALID_ARGUMENT`` reply for that request), and the loop goes on.
"""

from __future__ import annotations

import collections
import functools
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from .image import encode_frames

__all__ = ["FrameEncoder"]

WHERE = ("auto", "loop", "sender")


class FrameEncoder:
    """Encode camera frames for requests (see the module doc).

    Args:
        sizes: ``{key: (H, W, ...)}``, the policy's image shapes (the spec's work as they are).
        encoding: ``jpeg``, ``png`` or ``raw``.
        jpeg_quality: 1..100.
        where: ``auto``, ``loop`` or ``sender``.
        budget_ms: ``auto`` moves encoding off the control thread above this median.
        calibrate: how many requests ``auto`` measures before it decides.
    """

    def __init__(
        self,
        sizes: Mapping[str, tuple[int, ...]],
        *,
        encoding: str = "jpeg",
        jpeg_quality: int = 90,
        where: str = "auto",
        budget_ms: float = 1.0,
        calibrate: int = 5,
        window: int = 4096,
    ) -> None:
        if where not in WHERE:
            raise ValueError(f"where must be one of {', '.join(WHERE)}, got {where!r}")
        if isinstance(jpeg_quality, bool) or not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality!r}")
        self.sizes = {k: tuple(int(v) for v in s) for k, s in sizes.items()}
        self.encoding = encoding
        self.jpeg_quality = int(jpeg_quality)
        self.requested_where = where
        self.where = "loop" if where == "auto" else where
        self.budget_ms = float(budget_ms)
        self.calibrate = max(1, int(calibrate))
        self._decided = where != "auto"
        self._lock = threading.Lock()
        self.requests = 0
        self.failures = 0
        self.bytes_total = 0
        self.bytes_by_key = dict.fromkeys(self.sizes, 0)
        self._ms: collections.deque[float] = collections.deque(maxlen=window)
        self._bytes: collections.deque[int] = collections.deque(maxlen=window)
        self._calib: list[float] = []

    def encode(self, images: Mapping[str, np.ndarray]) -> dict[str, Any]:
        """``{key: RGB frame}`` -> ``{key: csp.v1.Image}`` at the policy's sizes (any thread)."""
        t0 = time.perf_counter()
        try:
            out = encode_frames(images, self.sizes, encoding=self.encoding, jpeg_quality=self.jpeg_quality)
        except Exception:
            with self._lock:
                self.failures += 1
            raise
        ms = (time.perf_counter() - t0) * 1e3
        sizes = {k: len(m.data) for k, m in out.items()}
        n = sum(sizes.values())
        with self._lock:
            self.requests += 1
            self.bytes_total += n
            for k, b in sizes.items():
                self.bytes_by_key[k] = self.bytes_by_key.get(k, 0) + b
            self._ms.append(ms)
            self._bytes.append(n)
        return out

    def for_request(
        self, images: Mapping[str, np.ndarray]
    ) -> Mapping[str, Any] | Callable[[], Mapping[str, Any]]:
        """What the request carries: the encoded images (``loop``), or a function that encodes
        them when called (``sender``, and any encoding error on the control thread)."""
        if self.where == "sender":
            return functools.partial(self.encode, dict(images))
        t0 = time.perf_counter()
        try:
            out = self.encode(images)
        except Exception as exc:
            return functools.partial(_raise, exc)
        if not self._decided:
            self._calib.append((time.perf_counter() - t0) * 1e3)
            if len(self._calib) >= self.calibrate:
                self._decided = True
                if float(np.median(self._calib)) > self.budget_ms:
                    self.where = "sender"
        return out

    def summary(self) -> dict[str, Any]:
        """For the run's JSON summary: where, how long, how many bytes per request."""
        with self._lock:
            ms = np.asarray(self._ms, dtype=np.float64)
            by = np.asarray(self._bytes, dtype=np.float64)
            n = self.requests
            per_key = {k: (v / n if n else None) for k, v in self.bytes_by_key.items()}
        return {
            "encoding": self.encoding,
            "jpeg_quality": self.jpeg_quality if self.encoding == "jpeg" else None,
            "encoded_on": "control thread" if self.where == "loop" else "sender thread",
            "calibration_ms_median": float(np.median(self._calib)) if self._calib else None,
            "requests": n,
            "failures": self.failures,
            "bytes_per_request_mean": self.bytes_total / n if n else None,
            "bytes_per_request_p50": float(np.percentile(by, 50)) if by.size else None,
            "bytes_per_request_by_key": per_key,
            "encode_ms_p50": float(np.percentile(ms, 50)) if ms.size else None,
            "encode_ms_p99": float(np.percentile(ms, 99)) if ms.size else None,
        }


def _raise(exc: BaseException) -> Any:
    raise exc
