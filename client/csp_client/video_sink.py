"""Episode videos encoded on their own thread, so that filming never costs the control loop a tick.

H.264 encoding of one 256 px frame takes tens of milliseconds on a shared core; done on the
control thread it pushed loop work p99 from 12–18 ms to ~103 ms, past the 50 ms tick; and
rendering the 256 px frame itself costs the sim ~17 ms. So the control thread hands
:meth:`VideoSink.put` either a finished frame or, with a ``source_factory``, only what the
frame is made from (the sim's physics state, a few hundred floats: MuJoCo's data must not be
read while it is being stepped, so the state is copied, never the data shared); the encoder
thread turns it into a frame with its own :class:`FrameSource` (its own MjData and GL
context, made and used on that thread) and encodes it. ``put`` never blocks: when the encoder
is behind by ``max_frames`` items the new one is dropped and counted. The encoder thread is
started with :func:`csp_client.threads.start_thread` (off real-time priority, like every
client thread).

An optional sink never fails a run: an encoder error aborts that episode's file (no
half-written video appears: :class:`csp_core.formats.video.VideoWriter` writes under a
temporary name), is logged once as a warning, and the run goes on. :meth:`VideoSink.close`
finishes the last file; drops and failures are logged once there and kept in
:attr:`VideoSink.stats`.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from .threads import start_thread

__all__ = ["DEFAULT_MAX_FRAMES", "FrameSource", "FrameWriter", "VideoSink", "VideoStats"]

log = logging.getLogger(__name__)

#: Frames the encoder may be behind before new ones are dropped (2.5 s at 20 Hz, ~5 MB at 256 px).
DEFAULT_MAX_FRAMES = 50


class FrameWriter(Protocol):
    """What the sink drives: :class:`csp_core.formats.video.VideoWriter`'s writing methods."""

    def add(self, rgb: np.ndarray) -> None: ...

    def close(self) -> Path: ...

    def abort(self) -> None: ...


class FrameSource(Protocol):
    """Turns what :meth:`VideoSink.put` was given into an RGB frame, on the encoder thread."""

    def frame(self, item: np.ndarray) -> np.ndarray: ...

    def close(self) -> None: ...


def _video_writer(path: Path, fps: float) -> FrameWriter:
    from csp_core.formats.video import VideoWriter

    return VideoWriter(path, fps)


@dataclass
class VideoStats:
    """What the sink did: frames encoded, dropped (encoder behind), files finished, failures."""

    encoded: int = 0
    dropped: int = 0
    files: int = 0
    failures: int = 0
    error: str | None = None  # the first failure's message

    def as_dict(self) -> dict[str, object]:
        return {
            "encoded": self.encoded,
            "dropped": self.dropped,
            "files": self.files,
            "failures": self.failures,
            "error": self.error,
        }


# items of the encoder's queue: a frame, or the start/end of an episode's file
_Open = tuple[str, Path]


class VideoSink:
    """One encoder thread for a run's episode videos, fed by a bounded, never-blocking queue.

    Args:
        fps: frames per second of every file.
        max_frames: frames waiting for the encoder before new frames are dropped.
        writer_factory: ``(path, fps) -> FrameWriter`` (None: the H.264 ``VideoWriter``).
        source_factory: ``() -> FrameSource``, called on the encoder thread before the first
            item is turned into a frame (None: :meth:`put` is given finished frames).
        close_timeout_s: how long :meth:`close` waits for the encoder to finish the last file.
    """

    def __init__(
        self,
        fps: float,
        *,
        max_frames: int = DEFAULT_MAX_FRAMES,
        writer_factory: Callable[[Path, float], FrameWriter] | None = None,
        source_factory: Callable[[], FrameSource] | None = None,
        close_timeout_s: float = 60.0,
    ) -> None:
        if max_frames < 1:
            raise ValueError(f"max_frames must be at least 1, got {max_frames}")
        self.fps = float(fps)
        self.max_frames = int(max_frames)
        self.close_timeout_s = float(close_timeout_s)
        self.stats = VideoStats()
        self._factory = writer_factory or _video_writer
        self._source_factory = source_factory
        self._source: FrameSource | None = None  # made on the encoder thread
        self._items: collections.deque[np.ndarray | _Open | None] = collections.deque()
        self._pending = 0  # frames in _items
        self._cond = threading.Condition()
        self._closed = False
        self._warned = False
        self._thread = start_thread(self._run, name="csp-video")

    # ------------------------------------------------------------ control thread
    def open(self, path: str | Path) -> None:
        """Start a new file (the previous one is finished first); never blocks."""
        self._push(("open", Path(path)))

    def put(self, frame: np.ndarray) -> bool:
        """Queue one RGB frame, or a frame source's input (copied); False when it was dropped
        because the encoder is behind."""
        with self._cond:
            if self._closed or self._pending >= self.max_frames:
                self.stats.dropped += 1
                return False
            self._items.append(np.array(frame, copy=True))
            self._pending += 1
            self._cond.notify()
        return True

    def end(self) -> None:
        """Finish the current file (on the encoder thread); never blocks."""
        self._push(("end", Path()))

    def close(self) -> VideoStats:
        """Finish the last file and stop the thread (waits up to ``close_timeout_s``)."""
        with self._cond:
            if not self._closed:
                self._closed = True
                self._items.append(None)
                self._cond.notify()
        self._thread.join(self.close_timeout_s)
        if self._thread.is_alive():
            log.warning(
                "video: the encoder did not finish within %.0f s; the last video may be missing",
                self.close_timeout_s,
            )
        s = self.stats
        if s.dropped or s.failures:
            log.warning(
                "video: %d frames encoded, %d dropped (encoder behind), %d failures",
                s.encoded,
                s.dropped,
                s.failures,
            )
        return s

    def _push(self, item: _Open) -> None:
        with self._cond:
            if self._closed:
                return
            self._items.append(item)
            self._cond.notify()

    # ------------------------------------------------------------ encoder thread
    def _next(self) -> np.ndarray | _Open | None:
        with self._cond:
            while not self._items:
                self._cond.wait()
            item = self._items.popleft()
            if isinstance(item, np.ndarray):
                self._pending -= 1
            return item

    def _fail(self, path: Path | None, exc: BaseException) -> None:
        self.stats.failures += 1
        if not self._warned:
            self._warned = True
            self.stats.error = f"{path}: {exc}"
            log.warning("video: writing %s failed (%s); the run goes on without it", path, exc)

    def _render(self, item: np.ndarray) -> np.ndarray:
        if self._source_factory is None:
            return item
        if self._source is None:
            self._source = self._source_factory()
        return self._source.frame(item)

    def _close_source(self) -> None:
        if self._source is not None:
            try:
                self._source.close()
            except Exception as exc:  # an optional sink never fails a run
                log.warning("video: closing the frame renderer failed (%s)", exc)
            self._source = None

    def _run(self) -> None:
        writer: FrameWriter | None = None
        path: Path | None = None
        while True:
            item = self._next()
            if isinstance(item, np.ndarray):
                if writer is None:
                    continue  # no file open, or this episode's file failed
                try:
                    writer.add(self._render(item))
                    self.stats.encoded += 1
                except Exception as exc:
                    self._fail(path, exc)
                    with contextlib.suppress(Exception):
                        writer.abort()
                    writer = None
                continue
            if writer is not None:  # open, end and stop all finish the current file
                try:
                    writer.close()
                    self.stats.files += 1
                except Exception as exc:
                    self._fail(path, exc)
                    with contextlib.suppress(Exception):
                        writer.abort()
                writer = None
            if item is None:
                self._close_source()
                return
            kind, path = item
            if kind == "open":
                try:
                    writer = self._factory(path, self.fps)
                except Exception as exc:
                    self._fail(path, exc)
