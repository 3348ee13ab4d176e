"""Camera sources: UVC webcams (OpenCV/V4L2), video files, callables, and robots' own renderers.

Each is a :class:`~csp_client.cameras.base.CameraSource`: ``start()``, ``latest()``,
``is_stale()``, ``close()``. RealSense lives in :mod:`csp_client.cameras.realsense`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .base import CameraError, CameraSource, CameraState, Frame

__all__ = ["CallableSource", "FileSource", "RobotCameraSource", "SimCameraSource", "UvcSource"]


def _cv2() -> Any:
    import cv2

    return cv2


def _fourcc(code: str) -> int:
    if len(code) != 4:
        raise ValueError(f"fourcc must be 4 characters, got {code!r}")
    return _cv2().VideoWriter_fourcc(*code)


class UvcSource(CameraSource):
    """A USB (UVC) webcam through OpenCV's V4L2 backend.

    Asks for ``fourcc`` (MJPG: what lets a USB 2 webcam deliver 640x480 at 30 fps), the
    resolution and rate, and a driver buffer of 1 frame, so ``grab()`` returns a fresh frame
    rather than one queued a few periods ago. The capture timestamp is taken right after
    ``grab()``; a stalled device fails ``grab()`` after ``OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT``
    seconds (set to 1 here unless already set; an unplugged one fails at once). ``device``
    is an index (``0`` = ``/dev/video0``) or a path; prefer the stable ``/dev/v4l/by-id/...``
    or ``/dev/v4l/by-path/...`` names on a rig with several cameras.
    On reconnection the device must be the same camera as at the first connection (its
    V4L2 name and USB port, from sysfs): a renumbered ``/dev/videoN`` that now belongs to
    another camera is refused, so its frames never go out under this key.
    """

    kind = "uvc"

    def __init__(
        self,
        key: str,
        device: int | str,
        *,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        fourcc: str = "MJPG",
        **kwargs: Any,
    ) -> None:
        super().__init__(key, **kwargs)
        self.device = device
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.fourcc = fourcc
        _fourcc(fourcc)
        # OpenCV's V4L2 grab() waits up to this many seconds for a frame (its default is 10):
        # a stalled camera becomes an error in 1 s. Read when the device is opened.
        os.environ.setdefault("OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT", "1")
        self._cap: Any = None
        self._identity: tuple[str, str] | None = None
        #: What the driver granted: (width, height, fps), after the first open.
        self.granted: tuple[int, int, float] | None = None

    @property
    def describe(self) -> str:
        return f"uvc:{self.device}"

    def _path(self) -> str:
        return f"/dev/video{self.device}" if isinstance(self.device, int) else str(self.device)

    def identity(self) -> tuple[str, str] | None:
        """(V4L2 card name, USB device path) from sysfs, or None where sysfs does not say."""
        node = os.path.basename(os.path.realpath(self._path()))
        sys_dir = Path("/sys/class/video4linux") / node
        try:
            name = (sys_dir / "name").read_text().strip()
        except OSError:
            return None
        return name, os.path.realpath(sys_dir / "device")

    def _open(self) -> None:
        cv2 = _cv2()
        path = self._path()
        if not os.path.exists(path):
            raise CameraError(f"{path} does not exist (unplugged?)")
        ident = self.identity()
        if self._identity is not None and ident is not None and ident != self._identity:
            raise CameraError(
                f"{path} is now {ident[0]!r} at {ident[1]}, was {self._identity[0]!r} at "
                f"{self._identity[1]}: not the same camera (use a /dev/v4l/by-id path)"
            )
        target: int | str = self.device if isinstance(self.device, int) else path
        cap = cv2.VideoCapture(target, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"{path} cannot be opened (busy, or not a capture device)")
        cap.set(cv2.CAP_PROP_FOURCC, _fourcc(self.fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self.granted = (
            int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            float(cap.get(cv2.CAP_PROP_FPS)),
        )
        self._cap = cap
        if self._identity is None:
            self._identity = ident

    def _read(self) -> tuple[np.ndarray, float, bool]:
        cap = self._cap
        if not cap.grab():
            raise CameraError("no frame from the device (unplugged or stalled)")
        t = self.clock()
        ok, img = cap.retrieve()
        if not ok or img is None:
            raise CameraError("the frame could not be decoded")
        if img.ndim != 3 or img.shape[2] != 3:
            raise CameraError(f"the device gives {img.shape} frames, not colour (H, W, 3)")
        return img, t, True

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class FileSource(CameraSource):
    """A video file played in a loop at its frame rate (tests, dry runs, replays).

    Each frame is released at its time on a fixed schedule (``fps``: the file's own rate
    unless given), timestamped then like a live camera's. At the end of the clip the file
    is opened again by its path, so a file that disappears turns into an error state and
    comes back when the file does (``stats.loops`` counts restarts).
    """

    kind = "file"

    def __init__(self, key: str, path: str | os.PathLike[str], *, fps: float | None = None, **kwargs: Any):
        super().__init__(key, **kwargs)
        self.path = Path(path)
        if fps is not None and not 0 < fps <= 1000:
            raise ValueError(f"fps must be in (0, 1000], got {fps}")
        self.fps_override = fps
        self.fps = fps or 30.0
        self._cap: Any = None
        self._next: float | None = None
        self._read_in_open = 0

    @property
    def describe(self) -> str:
        return f"file:{self.path}"

    def _open(self) -> None:
        cv2 = _cv2()
        if not self.path.is_file():
            raise CameraError(f"{self.path} does not exist")
        cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
        if not cap.isOpened():
            cap.release()
            cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"{self.path} is not a readable video file")
        if self.fps_override is None:
            file_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            self.fps = file_fps if 0 < file_fps <= 1000 else 30.0
        self._cap = cap
        self._read_in_open = 0

    def _read(self) -> tuple[np.ndarray, float, bool]:
        period = 1.0 / self.fps
        now = self.clock()
        if self._next is None or now - self._next > period:  # first frame, or fell behind: resync
            self._next = now
        else:
            self._stop.wait(max(0.0, self._next - now))
        self._next += period
        ok, img = self._cap.read()
        if not ok:
            if self._read_in_open == 0:
                raise CameraError(f"{self.path} has no frames")
            self._release()
            self._open()  # from the start, by path: a vanished file is an error here
            with self._lock:
                self.stats.loops += 1
            ok, img = self._cap.read()
            if not ok:
                raise CameraError(f"{self.path} has no frames")
        self._read_in_open += 1
        if img.ndim != 3 or img.shape[2] != 3:
            raise CameraError(f"{self.path} gives {img.shape} frames, not colour (H, W, 3)")
        return img, self.clock(), True

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class CallableSource(CameraSource):
    """Frames from ``fn() -> (H, W, 3) uint8 RGB array | None`` behind the same interface.

    ``threaded=True``: ``fn`` is called at ``fps`` on the source's own capture thread (it
    must be safe to call from there). ``threaded=False``: nothing runs in the background;
    :meth:`latest` calls ``fn`` on the caller's thread, which is what a renderer bound to
    the control thread needs (MuJoCo's GL context, data that must not be read while it is
    stepped). Either way a frame counts as new only when ``fn`` returns a different array
    object than last time (so polling a cached observation does not invent frames), and
    ``fn`` must not write into an array it has returned. An exception from ``fn`` is an
    error state; the next call (or the capture thread, with backoff) tries again.
    """

    kind = "callable"

    def __init__(
        self,
        key: str,
        fn: Callable[[], np.ndarray | None],
        *,
        threaded: bool = False,
        fps: float = 30.0,
        name: str = "callable",
        **kwargs: Any,
    ) -> None:
        super().__init__(key, **kwargs)
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.fn = fn
        self.threaded = bool(threaded)
        self.fps = float(fps)
        self.name = name
        self._last_raw: Any = None
        self._next: float | None = None

    @property
    def describe(self) -> str:
        return self.name

    def _grab(self) -> np.ndarray | None:
        img = self.fn()
        if img is None or img is self._last_raw:
            return None
        a = np.asarray(img)
        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
            raise CameraError(f"gave a {a.shape} {a.dtype} frame, expected (H, W, 3) uint8")
        self._last_raw = img
        return a

    # threaded mode
    def _open(self) -> None:
        self._next = None

    def _read(self) -> tuple[np.ndarray, float, bool]:
        period = 1.0 / self.fps
        while True:
            now = self.clock()
            if self._next is None or now - self._next > period:
                self._next = now
            else:
                self._stop.wait(max(0.0, self._next - now))
            self._next += period
            if self._stop.is_set():
                raise CameraError("closed")
            img = self._grab()
            if img is not None:
                # The base class may convert in place and marks frames read-only: hand it a
                # view so the caller's own array keeps its flags.
                return img.view(), self.clock(), False

    # inline mode
    def wait_first(self, timeout: float) -> Frame:
        if self.threaded:
            return super().wait_first(timeout)
        f = self.latest()
        if f is None:
            raise CameraError(f"{self.describe} ({self.key}): {self._error or 'no frame'}")
        return f

    def latest(self) -> Frame | None:
        if self.threaded:
            return super().latest()
        if self._state is CameraState.CLOSED:
            return None
        if self._state is CameraState.IDLE:
            self.start()
        try:
            img = self._grab()
        except Exception as exc:
            self._last_raw = None
            self._fail(f"{self.describe} failed: {exc}")
            return None
        if img is not None:
            self._publish(img.view(), self.clock(), False)
        return super().latest()


class RobotCameraSource(CallableSource):
    """A camera the robot renders itself, read from its observation (inline, on the control thread).

    The robot puts the image into each observation (``robot.observe()[obs_key]``) when it
    steps; this source hands that image out from the thread that calls :meth:`latest` (the
    control loop's), so a renderer bound to that thread (MuJoCo) is never touched from
    another one. A new observation array is a new frame; the same one is a repeat. Such a
    frame is exactly as old as the robot state it was rendered from, so it is never stale
    by the wall clock (``max_frame_age_ms`` is ignored): a robot that stops stepping stops
    the loop itself.
    """

    kind = "robot"
    #: What to tell the user when the observation has no such image.
    hint = "the robot does not render it"

    def __init__(self, key: str, robot: Any, *, obs_key: str | None = None, **kwargs: Any) -> None:
        self.robot = robot
        self.obs_key = obs_key or key

        def grab() -> np.ndarray:
            img = robot.observe().get(self.obs_key)
            if img is None:
                raise CameraError(f"the robot's observation has no {self.obs_key!r} ({self.hint})")
            return img

        kwargs.setdefault("name", f"{getattr(robot, 'name', 'robot')}:{self.obs_key}")
        kwargs["max_frame_age_ms"] = None
        super().__init__(key, grab, threaded=False, **kwargs)


class SimCameraSource(RobotCameraSource):
    """The sim robot's camera as a source (inline: frames from the control thread).

    ``SimRobot`` renders its cameras into each observation right after the physics step;
    this source hands out that image (see :class:`RobotCameraSource`). Build it with
    :meth:`for_camera` from a sim camera name.
    """

    kind = "sim"
    hint = "create SimRobot with cameras=... including this camera"

    def __init__(self, key: str, robot: Any, *, obs_key: str | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("name", f"sim:{obs_key or key}")
        super().__init__(key, robot, obs_key=obs_key, **kwargs)

    @classmethod
    def for_camera(cls, robot: Any, camera: str, *, key: str | None = None, **kwargs: Any) -> SimCameraSource:
        """``camera`` is a sim camera (``agentview``, ``eye_in_hand``); ``key`` defaults to
        its observation key (``agentview_image``, ``robot0_eye_in_hand_image``)."""
        from csp_sim.cameras import OBS_KEYS

        if camera not in OBS_KEYS:
            raise ValueError(f"unknown sim camera {camera!r}; valid: {sorted(OBS_KEYS)}")
        return cls(key or OBS_KEYS[camera], robot, obs_key=OBS_KEYS[camera], **kwargs)
