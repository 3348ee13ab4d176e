"""Cameras for the robot client: sources, the per-tick snapshot, resize and encode.

Interface (all a control loop needs)::

    rig = CameraRig.from_args(args.camera,                      # ["agentview_image=uvc:0", ...]
                              sizes=image_shapes,               # {key: (H, W, 3)} from the spec
                              max_frame_age_ms=args.max_frame_age_ms)
    rig.check_keys(image_shapes)          # ValueError unless --camera gives exactly those keys
    rig.start(wait_s=5.0)                 # CameraError naming each camera without a first frame
    ...
    snap = rig.snapshot()                 # once per tick: never blocks, never queues
    if snap.errors:      -> safe stop (zero twist), log snap.describe_problems(); sources reconnect
    elif snap.all_stale: -> decelerate as on starvation (stale frames are counted per source)
    else:
        images = rig.encode(snap, image_shapes, jpeg_quality=args.jpeg_quality)  # {key: pb.Image}
        obs = make_observation(state, images, ...)
    ...
    rig.stats()          # {key: {frames, skipped, repeats, stale, errors, reconnects, ..., state}}
    rig.close()

Pieces:

* :class:`CameraSource` (``base``): ``start()``, ``latest() -> Frame | None``,
  ``is_stale(now, frame)``, ``wait_first(timeout)``, ``close()``, ``state`` / ``error`` /
  ``stats``. A :class:`Frame` is ``image`` (``(H, W, 3)`` uint8 RGB, read-only),
  ``t_capture`` (``time.monotonic()``), ``seq`` (per source, from 1), ``key``, ``source``.
  Each threaded source captures on its own thread and keeps only the newest frame; a read
  or open failure clears the frame, sets ``state = ERROR`` with a message in ``error``, and
  the thread reconnects with exponential backoff (``backoff=(0.1, 2.0)`` s).
* Sources: :class:`UvcSource` (``uvc:INDEX`` / ``uvc:/dev/videoN``: OpenCV V4L2, MJPG,
  640x480 @ 30 by default, buffer size 1), :class:`RealSenseSource` (``realsense:SERIAL``,
  pyrealsense2 from the ``[realsense]`` extra, imported lazily), :class:`FileSource`
  (``file:PATH``, looped at the file's fps), :class:`CallableSource` (any
  ``fn() -> RGB array``, on its own thread or inline), :class:`RobotCameraSource` (an image
  the robot puts in its own observation, inline on the control thread, never stale by the
  clock) and :class:`SimCameraSource` (the ``SimRobot``'s rendered camera:
  ``SimCameraSource.for_camera(robot, "agentview")``).
* :func:`parse_camera_arg` / :func:`parse_camera_args` (``spec``): ``KEY=SOURCE[,opt=v]``
  strings -> :class:`CameraSpec`; malformed values are ValueErrors naming the value.
* :func:`fit_to` / :func:`encode_frame` / :func:`encode_frames` (``image``): resize to the
  policy's ``(H, W)`` (centre crop to its aspect, ``INTER_AREA``) and encode at
  ``jpeg_quality``; sources given ``size=`` already resize on their capture thread.
* :class:`FrameEncoder` (``encoder``): what the control loop encodes each request's frames
  with, timed and counted (bytes per request); on the control thread while that costs under
  1 ms (measured in the loop: 0.24 ms p50 for two 96 px JPEGs), else on the sender thread.

The package imports numpy only; OpenCV when a UVC / file source opens or a frame is
resized; pyrealsense2 when a RealSense source is created; mujoco never (the sim source reads
the robot's observation).
"""

from __future__ import annotations

from .base import CameraError, CameraSource, CameraState, CameraStats, Frame
from .encoder import FrameEncoder
from .image import encode_frame, encode_frames, fit_to
from .realsense import RealSenseSource
from .rig import CameraRig, CameraSnapshot
from .sources import CallableSource, FileSource, RobotCameraSource, SimCameraSource, UvcSource
from .spec import SOURCE_KINDS, CameraSpec, parse_camera_arg, parse_camera_args

__all__ = [
    "SOURCE_KINDS",
    "CallableSource",
    "CameraError",
    "CameraRig",
    "CameraSnapshot",
    "CameraSource",
    "CameraSpec",
    "CameraState",
    "CameraStats",
    "FileSource",
    "Frame",
    "FrameEncoder",
    "RealSenseSource",
    "RobotCameraSource",
    "SimCameraSource",
    "UvcSource",
    "encode_frame",
    "encode_frames",
    "fit_to",
    "parse_camera_arg",
    "parse_camera_args",
]
