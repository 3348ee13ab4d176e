"""Intel RealSense colour stream as a camera source (``realsense:SERIAL``).

pyrealsense2 is optional (``pip install 'causal-spectral-policy[realsense]'``) and imported
only when a RealSense source is created; without it the source cannot be built and says so.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import CameraError, CameraSource

__all__ = ["RealSenseSource", "import_pyrealsense2"]

INSTALL_HINT = "pip install 'causal-spectral-policy[realsense]' (brings pyrealsense2)"


def import_pyrealsense2() -> Any:
    """The pyrealsense2 module, or CameraError with the install hint."""
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise CameraError(
            f"realsense cameras need pyrealsense2, which is not installed ({exc}): {INSTALL_HINT}"
        ) from None
    return rs


class RealSenseSource(CameraSource):
    """The colour stream (``rgb8``) of the RealSense with serial number ``serial``.

    Opens only that device (``config.enable_device``), so frames can never come from another
    RealSense; a device that is unplugged makes ``wait_for_frames`` fail (error state) and is
    looked for again by serial with backoff. Frames are copied out of librealsense's buffer
    pool (it recycles them) and timestamped on arrival with the monotonic clock.
    """

    kind = "realsense"

    def __init__(
        self,
        key: str,
        serial: str,
        *,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        timeout_ms: int = 1000,
        **kwargs: Any,
    ) -> None:
        super().__init__(key, **kwargs)
        self.serial = str(serial)
        self.width, self.height, self.fps = int(width), int(height), round(fps)
        self.timeout_ms = int(timeout_ms)
        self._rs = import_pyrealsense2()  # here, not on the capture thread: a clear error at once
        self._pipe: Any = None

    @property
    def describe(self) -> str:
        return f"realsense:{self.serial}"

    def _open(self) -> None:
        rs = self._rs
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        if self.serial not in serials:
            raise CameraError(
                f"no RealSense with serial {self.serial} (connected: {', '.join(serials) or 'none'})"
            )
        cfg = rs.config()
        cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        pipe = rs.pipeline()
        pipe.start(cfg)
        self._pipe = pipe

    def _read(self) -> tuple[np.ndarray, float, bool]:
        frames = self._pipe.wait_for_frames(self.timeout_ms)
        t = self.clock()
        color = frames.get_color_frame()
        if not color:
            raise CameraError("a frame set without a colour frame")
        img = np.array(color.get_data(), dtype=np.uint8, copy=True)
        if img.ndim != 3 or img.shape[2] != 3:
            raise CameraError(f"colour frame of shape {img.shape}, expected (H, W, 3)")
        return img, t, False

    def _release(self) -> None:
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            pipe.stop()
