"""One video writer and reader on PyAV: browser-playable H.264 MP4 by default, AV1 as an option.

Every MP4 this project writes goes through :class:`VideoWriter` (or :func:`write_video`):
episode videos of ``csp-sim``, ``csp-eval`` and ``csp-client``, and the camera streams of
LeRobot v3 datasets (:mod:`csp_core.formats.lerobot`). The defaults are what a browser plays
without a plug-in: H.264 (libx264), ``yuv420p``, even frame sizes, and ``+faststart`` (the
index at the front, so playback starts before the download ends). OpenCV's ``mp4v`` (MPEG-4
part 2) does not play in Chrome, Firefox or Safari, which is why it is gone.

Frames are RGB ``(H, W, 3)`` uint8. Frame *i* gets the presentation time ``i / fps``
exactly (the stream's time base is a divisor of ``1 / fps``), which is what frame-accurate
seeking (:meth:`VideoReader.frames_at`) and LeRobot's timestamp tolerance rely on.

The file is written under a temporary name beside the target and renamed when
:meth:`VideoWriter.close` runs, so an interrupted run leaves no half-written video.

Reading opens every file as MP4 (:data:`READ_FORMAT`), never by sniffing its content: a
dataset's "video" that is really an ``ffconcat`` list or a playlist would otherwise make
FFmpeg open the files it names, from anywhere (a dataset's files stay in their folder,
:mod:`csp_core.safe_paths`). The MP4 demuxer's external data references stay off
(FFmpeg's ``enable_drefs`` default).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np

from csp_core.dataset import DatasetError

__all__ = [
    "CODECS",
    "VideoError",
    "VideoReader",
    "VideoWriter",
    "probe_video",
    "read_video",
    "write_video",
]

#: codec name -> (PyAV encoder, default CRF). ``h264`` plays in every browser; ``av1``
#: (SVT-AV1) is smaller for the same quality and plays in current browsers, and is what
#: LeRobot's own recorder writes by default.
CODECS: dict[str, tuple[str, int]] = {"h264": ("libx264", 23), "av1": ("libsvtav1", 30)}
#: The only demuxer a read uses (FFmpeg's ``mov,mp4,...``): what the writer writes and what
#: LeRobot v3 stores.
READ_FORMAT = "mp4"


class VideoError(DatasetError):
    """A video cannot be written, opened or decoded; the message names the file."""


def _rate(fps: float) -> Fraction:
    if not (fps > 0 and np.isfinite(fps)):
        raise VideoError(f"fps must be a positive number, got {fps!r}")
    return Fraction(fps).limit_denominator(1001)


class VideoWriter:
    """Stream RGB frames into an MP4; opened on the first frame (its size fixes the video's).

    Args:
        path: the ``.mp4`` to write (its directory is created).
        fps: frames per second.
        codec: ``h264`` (default) or ``av1``.
        crf: quality (lower is better, bigger); the codec's default when None.
        gop: keyframe interval in frames (None: the encoder's default). Small values make
            random access cheap (LeRobot datasets use 2); playback files keep the default.
        pix_fmt: ``yuv420p`` (default; browsers need it) or e.g. ``yuv444p``.
        preset: encoder speed preset (``veryfast`` for libx264 by default).
        threads: encoder threads (1 by default: the control loop and the loaders share cores).
        pad_even: ``yuv420p`` needs even sizes; pad the last row/column by repeating it
            (True) or refuse odd sizes (False).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        fps: float,
        *,
        codec: str = "h264",
        crf: int | None = None,
        gop: int | None = None,
        pix_fmt: str = "yuv420p",
        preset: str | None = None,
        threads: int = 1,
        pad_even: bool = True,
    ) -> None:
        if codec not in CODECS:
            raise VideoError(f"{path}: unknown codec {codec!r} (choose from {', '.join(CODECS)})")
        self.path = Path(path)
        self.fps = float(fps)
        self.rate = _rate(fps)
        self.codec = codec
        encoder, default_crf = CODECS[codec]
        self._encoder = encoder
        self._options: dict[str, str] = {"crf": str(default_crf if crf is None else crf)}
        if gop is not None:
            self._options["g"] = str(int(gop))
        if encoder == "libx264":
            self._options["preset"] = preset or "veryfast"
            self._options["threads"] = str(int(threads))
        else:
            os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner on stderr otherwise
            self._options["preset"] = preset or "10"
            # SVT-AV1 takes its thread count as a library parameter
            self._options["svtav1-params"] = f"lp={max(1, int(threads))}"
        self.pix_fmt = pix_fmt
        self.pad_even = pad_even
        self.frames = 0
        self.size: tuple[int, int] | None = None  # (height, width) of the input frames
        self._tmp = self.path.with_name(f".{self.path.stem}.{os.getpid()}.tmp{self.path.suffix or '.mp4'}")
        self._container: Any = None
        self._stream: Any = None
        self._closed = False

    def _open(self, h: int, w: int) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._container = av.open(str(self._tmp), "w", format="mp4", options={"movflags": "+faststart"})
            self._stream = self._container.add_stream(self._encoder, rate=self.rate, options=self._options)
        except (av.FFmpegError, ValueError) as exc:
            self._cleanup()
            raise VideoError(f"{self.path}: cannot open a {self.codec} encoder ({exc})") from None
        ph, pw = h, w
        if self.pix_fmt == "yuv420p" and (h % 2 or w % 2):
            if not self.pad_even:
                self._cleanup()
                raise VideoError(f"{self.path}: yuv420p needs an even frame size, got {w}x{h}")
            ph, pw = h + h % 2, w + w % 2
        self._stream.width = pw
        self._stream.height = ph
        self._stream.pix_fmt = self.pix_fmt
        self.size = (h, w)

    def add(self, rgb: np.ndarray) -> None:
        """Append one ``(H, W, 3)`` uint8 RGB frame (every frame the size of the first)."""
        if self._closed:
            raise VideoError(f"{self.path}: the writer is closed")
        img = np.asarray(rgb)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise VideoError(
                f"{self.path}: frames must be uint8 (H, W, 3) RGB, got {img.dtype} {tuple(img.shape)}"
            )
        if self._container is None:
            self._open(img.shape[0], img.shape[1])
        elif img.shape[:2] != self.size:
            raise VideoError(
                f"{self.path}: frame {self.frames} is {img.shape[1]}x{img.shape[0]}, the video is "
                f"{self.size[1]}x{self.size[0]}"  # type: ignore[index]
            )
        if self._stream.height != img.shape[0] or self._stream.width != img.shape[1]:
            img = np.pad(
                img,
                ((0, self._stream.height - img.shape[0]), (0, self._stream.width - img.shape[1]), (0, 0)),
                mode="edge",
            )
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        frame.pts = self.frames
        frame.time_base = 1 / self.rate
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    write = add

    def extend(self, frames: Iterable[np.ndarray]) -> None:
        for f in frames:
            self.add(f)

    def close(self) -> Path:
        """Flush the encoder and move the file into place; returns its path."""
        if self._closed:
            return self.path
        if self._container is None:
            self._closed = True
            raise VideoError(f"{self.path}: no frames were written")
        try:
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
        except av.FFmpegError as exc:
            self._cleanup()
            raise VideoError(f"{self.path}: encoding failed ({exc})") from None
        self._closed = True
        os.replace(self._tmp, self.path)
        return self.path

    def _cleanup(self) -> None:
        if self._container is not None:
            with contextlib.suppress(Exception):
                self._container.close()
        self._container = None
        self._closed = True
        self._tmp.unlink(missing_ok=True)

    def abort(self) -> None:
        """Drop what was written; no file appears."""
        self._cleanup()

    @property
    def nbytes(self) -> int:
        """Bytes written so far (an estimate while open: the encoder buffers a few frames)."""
        p = self.path if self._closed else self._tmp
        try:
            return p.stat().st_size
        except OSError:
            return 0

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._closed:
            self.close()


def write_video(
    path: str | os.PathLike[str],
    frames: Iterable[np.ndarray],
    fps: float,
    *,
    codec: str = "h264",
    crf: int | None = None,
    threads: int = 1,
) -> Path:
    """All ``frames`` (RGB uint8) into one browser-playable MP4; returns its path."""
    with VideoWriter(path, fps, codec=codec, crf=crf, threads=threads) as w:
        w.extend(frames)
        if w.frames == 0:
            w.abort()
            raise VideoError(f"{path}: no frames to write")
    return Path(path)


class VideoReader:
    """Frames of one video file, by presentation time, decoded with PyAV.

    Errors (a missing file, no video stream, a corrupt file, a timestamp with no frame
    within the tolerance) are :class:`VideoError` naming the file.
    """

    def __init__(self, path: str | os.PathLike[str], *, threads: int = 1) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise VideoError(f"{self.path}: no such video file")
        try:
            self._container = av.open(str(self.path), format=READ_FORMAT)
        except (av.FFmpegError, ValueError, OSError) as exc:
            raise VideoError(f"{self.path}: not a readable video ({exc})") from None
        if not self._container.streams.video:
            self._container.close()
            raise VideoError(f"{self.path}: has no video stream")
        self._stream = self._container.streams.video[0]
        self._stream.thread_count = max(1, int(threads))
        self.time_base = self._stream.time_base
        self.width = int(self._stream.width)
        self.height = int(self._stream.height)
        if self.width <= 0 or self.height <= 0:
            self._container.close()
            raise VideoError(f"{self.path}: the video stream has no frame size (corrupt header?)")

    @property
    def fps(self) -> float:
        rate = self._stream.average_rate or self._stream.base_rate
        return float(rate) if rate else float("nan")

    def _decode_from(self, start_s: float) -> Iterable[tuple[float, Any]]:
        try:
            # always seek: the reader may be reused after an earlier read left it mid-file
            self._container.seek(
                max(0, int(start_s / self.time_base) - 1), stream=self._stream, backward=True
            )
            for frame in self._container.decode(self._stream):
                if frame.pts is None:
                    continue
                yield float(frame.pts * self.time_base), frame
        except av.FFmpegError as exc:
            raise VideoError(f"{self.path}: cannot decode ({exc})") from None

    def _rgb(self, frame: Any) -> np.ndarray:
        return frame.to_ndarray(format="rgb24")

    def read_range(
        self, start_s: float = 0.0, end_s: float = float("inf"), tolerance_s: float = 1e-4
    ) -> np.ndarray:
        """Every frame with ``start_s - tol <= t < end_s - tol``, as ``(N, H, W, 3)`` uint8."""
        out: list[np.ndarray] = []
        for t, frame in self._decode_from(start_s):
            if t < start_s - tolerance_s:
                continue
            if t >= end_s - tolerance_s:
                break
            out.append(self._rgb(frame))
        if not out:
            return np.zeros((0, self.height, self.width, 3), np.uint8)
        return np.stack(out)

    def frames_at(self, timestamps: Sequence[float], tolerance_s: float = 1e-4) -> np.ndarray:
        """The frames shown at ``timestamps`` (seconds), frame-accurately: seek to the keyframe
        before the first, decode forward, keep each frame whose time is within ``tolerance_s``."""
        ts = np.asarray(timestamps, dtype=np.float64)
        if ts.size == 0:
            return np.zeros((0, self.height, self.width, 3), np.uint8)
        order = np.argsort(ts, kind="stable")
        out: list[np.ndarray | None] = [None] * ts.size
        k = 0
        last = float(ts[order[-1]])
        for t, frame in self._decode_from(float(ts[order[0]])):
            if k < ts.size and t > ts[order[k]] + tolerance_s:
                raise VideoError(
                    f"{self.path}: no frame at t={ts[order[k]]:.6f} s (nearest decoded {t:.6f} s,"
                    f" tolerance {tolerance_s} s)"
                )
            arr = None
            while k < ts.size and abs(t - ts[order[k]]) <= tolerance_s:
                arr = self._rgb(frame) if arr is None else arr
                out[order[k]] = arr
                k += 1
            if k >= ts.size or t > last + tolerance_s:
                break
        if k < ts.size:
            raise VideoError(f"{self.path}: no frame at t={ts[order[k]]:.6f} s (the video ends before it)")
        return np.stack(out)  # type: ignore[arg-type]

    def read_all(self) -> np.ndarray:
        return self.read_range()

    def close(self) -> None:
        self._container.close()

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_video(path: str | os.PathLike[str]) -> np.ndarray:
    """Every frame of a video as ``(T, H, W, 3)`` uint8 RGB."""
    with VideoReader(path) as r:
        return r.read_all()


def probe_video(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``video.*`` keys LeRobot keeps in ``meta/info.json`` for a video feature, plus the
    duration (``stream.duration * time_base``, as LeRobot's ``get_video_duration_in_s``)."""
    try:
        with av.open(str(path), format=READ_FORMAT) as c:
            if not c.streams.video:
                raise VideoError(f"{path}: has no video stream")
            s = c.streams.video[0]
            duration = (
                float(s.duration * s.time_base)
                if s.duration is not None
                else float(c.duration / av.time_base)
            )
            return {
                "video.height": int(s.height),
                "video.width": int(s.width),
                "video.codec": s.codec.canonical_name,
                "video.pix_fmt": s.pix_fmt,
                "video.fps": int(s.base_rate),
                "video.channels": len(av.VideoFormat(s.pix_fmt).components),
                "has_audio": bool(c.streams.audio),
                "duration_s": duration,
                "frames": int(s.frames),
            }
    except (av.FFmpegError, OSError) as exc:
        raise VideoError(f"{path}: not a readable video ({exc})") from None
