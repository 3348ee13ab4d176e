"""The camera-source interface: one capture thread per camera, only its newest frame kept.

A :class:`CameraSource` subclass implements three hooks, all called on the capture thread:
``_open()`` (connect; raise on failure), ``_read()`` (block until the next frame; raise
when the device is gone) and ``_release()``. The base class runs them in a loop, keeps
only the newest frame (as a read-only :class:`Frame` with its capture timestamp and
sequence number), reports failures as an error state with a message, and reconnects with
exponential backoff. Consumers only call :meth:`~CameraSource.start`,
:meth:`~CameraSource.latest`, :meth:`~CameraSource.is_stale` and
:meth:`~CameraSource.close`.
"""

from __future__ import annotations

import abc
import enum
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from ..threads import start_thread
from .image import fit_to

__all__ = ["CameraError", "CameraSource", "CameraState", "CameraStats", "Frame"]

log = logging.getLogger("csp_client.cameras")
_NEWEST = object()  # is_stale(): "the newest frame", distinct from an explicit None


class CameraError(RuntimeError):
    """A camera could not be opened or read (the message says which and why)."""


class CameraState(str, enum.Enum):
    IDLE = "idle"  # constructed, not started
    CONNECTING = "connecting"  # started, no frame yet
    OK = "ok"  # frames arriving
    ERROR = "error"  # open or read failed; reconnecting with backoff (``error`` says why)
    CLOSED = "closed"


@dataclass(frozen=True, slots=True)
class Frame:
    """One captured frame.

    Attributes:
        image: ``(H, W, 3)`` uint8 RGB, read-only (resized to the source's ``size`` if set).
        t_capture: ``time.monotonic()`` when the frame left the device (right after grab).
        seq: the source's frame counter, from 1, never reset (reconnects included).
        key: the observation key this source feeds (a frame never changes key).
        source: what produced it, e.g. ``"uvc:/dev/video0"``.
    """

    image: np.ndarray
    t_capture: float
    seq: int
    key: str
    source: str

    def age_ms(self, now: float | None = None) -> float:
        return ((time.monotonic() if now is None else now) - self.t_capture) * 1e3


@dataclass
class CameraStats:
    """Counters of one source (read them any time; ints only, updated under the lock)."""

    frames: int = 0  # frames captured and published
    skipped: int = 0  # published frames replaced before latest() ever returned them
    repeats: int = 0  # latest() calls that returned a frame already returned
    stale: int = 0  # is_stale() answers that were True
    errors: int = 0  # open / read failures
    reconnects: int = 0  # recoveries: first frame after an error
    loops: int = 0  # file sources: times the clip started again

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class CameraSource(abc.ABC):
    """Base class of every camera source; see the module doc.

    Args:
        key: the observation key this source feeds (``agentview_image``).
        size: ``(height, width)`` to resize every frame to on the capture thread
            (:func:`~csp_client.cameras.image.fit_to`), or None to keep the device's size.
        max_frame_age_ms: frames older than this are stale (:meth:`is_stale`); None = never.
        backoff: ``(first, max)`` seconds between reconnection attempts (doubling).
        clock: monotonic clock in seconds (tests may pass a fake one).
    """

    kind = "camera"
    #: Whether frames come from a capture thread (False: :meth:`latest` captures inline).
    threaded = True

    def __init__(
        self,
        key: str,
        *,
        size: tuple[int, int] | None = None,
        max_frame_age_ms: float | None = None,
        backoff: tuple[float, float] = (0.1, 2.0),
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not key:
            raise ValueError("a camera source needs a non-empty key")
        if size is not None and (len(size) != 2 or min(size) <= 0):
            raise ValueError(f"size must be (height, width) > 0, got {size}")
        if max_frame_age_ms is not None and max_frame_age_ms <= 0:
            raise ValueError(f"max_frame_age_ms must be > 0, got {max_frame_age_ms}")
        if not 0 < backoff[0] <= backoff[1]:
            raise ValueError(f"backoff must be 0 < first <= max, got {backoff}")
        self.key = key
        self.size = None if size is None else (int(size[0]), int(size[1]))
        self.max_frame_age_ms = max_frame_age_ms
        self.backoff = (float(backoff[0]), float(backoff[1]))
        self.clock = clock
        self.stats = CameraStats()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._first = threading.Event()
        self._thread: threading.Thread | None = None
        self._frame: Frame | None = None
        self._served = 0  # seq of the last frame latest() returned
        self._seq = 0
        self._state = CameraState.IDLE
        self._error: str | None = None
        self.last_error: str | None = None

    # ----------------------------------------------------------------- hooks
    @property
    @abc.abstractmethod
    def describe(self) -> str:
        """The source as the user wrote it, e.g. ``uvc:/dev/video0`` (for messages)."""

    @abc.abstractmethod
    def _open(self) -> None:
        """Connect to the device; raise (any exception) with a clear message on failure."""

    @abc.abstractmethod
    def _read(self) -> tuple[np.ndarray, float, bool]:
        """Block until the next frame: ``(image HxWx3 uint8, t_capture, is_bgr)``.

        The image must be a new array (the base class may convert it in place). Raise when
        the device is gone or the read fails."""

    def _release(self) -> None:  # noqa: B027 - optional hook
        """Disconnect (called after a failure and on close)."""

    # ------------------------------------------------------------- consumers
    @property
    def state(self) -> CameraState:
        return self._state

    @property
    def error(self) -> str | None:
        """The current error (None once frames flow again); ``last_error`` keeps the last."""
        return self._error

    def start(self) -> CameraSource:
        """Start capturing (idempotent); returns self. Failures show up as :attr:`error`."""
        if self._state is CameraState.CLOSED:
            raise CameraError(f"{self.describe} ({self.key}) is closed")
        if self._thread is None and self.threaded:
            self._state = CameraState.CONNECTING
            self._thread = start_thread(self._run, name=f"camera-{self.key}")
        elif not self.threaded and self._state is CameraState.IDLE:
            self._state = CameraState.CONNECTING
        return self

    def latest(self) -> Frame | None:
        """The newest frame, or None (none yet, or the camera is in error).

        Never blocks and never queues: two calls between frames return the same frame
        (counted in ``stats.repeats``); frames nobody asked for are dropped (``skipped``).
        """
        with self._lock:
            f = self._frame
            if f is not None:
                if f.seq == self._served:
                    self.stats.repeats += 1
                self._served = f.seq
            return f

    def wait_first(self, timeout: float) -> Frame:
        """Block until the first frame (at most ``timeout`` s); CameraError with the reason if none."""
        self.start()
        if not self._first.wait(timeout):
            why = self._error or "no frame yet"
            raise CameraError(f"{self.describe} ({self.key}): no frame within {timeout:g} s: {why}")
        f = self.latest()
        if f is None:
            raise CameraError(f"{self.describe} ({self.key}): {self._error or 'no frame'}")
        return f

    def is_stale(self, now: float | None = None, frame: Frame | object | None = _NEWEST) -> bool:
        """Whether ``frame`` (default: the newest) is missing or older than ``max_frame_age_ms``.

        Counts every True answer in ``stats.stale``: call it once per control tick. Pass the
        frame you got from :meth:`latest` (None included) so the answer is about the frame
        you will send, not one that arrived in between.
        """
        f = self._frame if frame is _NEWEST else frame
        assert f is None or isinstance(f, Frame)
        now = self.clock() if now is None else now
        stale = f is None or (
            self.max_frame_age_ms is not None and (now - f.t_capture) * 1e3 > self.max_frame_age_ms
        )
        if stale:
            with self._lock:
                self.stats.stale += 1
        return stale

    def close(self, timeout: float = 2.0) -> None:
        """Stop the capture thread and release the device (idempotent)."""
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)
            if t.is_alive():
                log.warning(
                    "camera %s (%s): capture thread did not stop in %.1f s", self.key, self.describe, timeout
                )
        if t is None:
            self._safe_release()
        with self._lock:
            self._frame = None
            self._state = CameraState.CLOSED

    def __enter__(self) -> CameraSource:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.key}={self.describe}, state={self._state.value})"

    # ---------------------------------------------------------- capture side
    def _publish(self, image: np.ndarray, t_capture: float, bgr: bool) -> Frame:
        img = image
        if self.size is not None:
            img = fit_to(img, self.size)
        if bgr:
            import cv2

            img = np.ascontiguousarray(img)
            if img.flags.writeable:  # _read hands over a new array: convert it in place
                cv2.cvtColor(img, cv2.COLOR_BGR2RGB, dst=img)
            else:
                img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        view = img.view()
        view.flags.writeable = False
        with self._lock:
            self._seq += 1
            frame = Frame(view, float(t_capture), self._seq, self.key, self.describe)
            if self._frame is not None and self._frame.seq != self._served:
                self.stats.skipped += 1
            self._frame = frame
            self.stats.frames += 1
            recovered = self._state is CameraState.ERROR
            if recovered:
                self.stats.reconnects += 1
            self._state = CameraState.OK
            self._error = None
        if recovered:
            log.warning("camera %s (%s): frames again", self.key, self.describe)
        self._first.set()
        return frame

    def _fail(self, message: str) -> None:
        with self._lock:
            first = self._error != message
            self._frame = None  # never serve a frame from before the failure
            self._state = CameraState.ERROR
            self._error = self.last_error = message
            self.stats.errors += 1
        if first:
            log.warning("camera %s: %s (reconnecting)", self.key, message)

    def _safe_release(self) -> None:
        try:
            self._release()
        except Exception as exc:  # a release must never take the capture thread down
            log.debug("camera %s: release failed: %s", self.key, exc)

    def _run(self) -> None:
        delay = self.backoff[0]
        while not self._stop.is_set():
            try:
                self._open()
            except Exception as exc:
                self._safe_release()
                self._fail(f"cannot open {self.describe}: {_reason(exc)}")
            else:
                try:
                    while not self._stop.is_set():
                        image, t, bgr = self._read()
                        if self._stop.is_set():
                            break
                        self._publish(image, t, bgr)
                        delay = self.backoff[0]
                except Exception as exc:
                    if not self._stop.is_set():
                        self._fail(f"{self.describe} failed: {_reason(exc)}")
                finally:
                    self._safe_release()
            if self._stop.wait(delay):
                break
            delay = min(delay * 2.0, self.backoff[1])


def _reason(exc: BaseException) -> str:
    text = str(exc).strip()
    return text if text else type(exc).__name__
