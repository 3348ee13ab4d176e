"""Optional offscreen RGB cameras.

Two cameras are always present in the model (cheap: they cost nothing until rendered):

* ``agentview``: fixed, in front of the table, looking back at the workspace and the robot.
* ``eye_in_hand``: on the hand, looking down past the fingertips.

Rendering uses ``mujoco.Renderer`` created lazily on the first frame, so environments without
cameras never touch OpenGL.  Headless Linux needs ``MUJOCO_GL=egl``, which must be set before MuJoCo is first
imported; ``csp_sim.env``, ``csp_sim.robot`` and this module set it as a default when there is no
display.  With software GL every effect costs, so shadows, reflections and the skybox are off and
images are small (96x96 or 128x128).

Policy images (the env's cameras) are anti-aliased by supersampling: rendered at ``supersample``
times the side without multisampling, then area-averaged down (the same four samples per pixel as
the 4x MSAA used before). On Mesa's llvmpipe the MSAA resolve inside ``glReadPixels`` was most of a
small frame's cost, and llvmpipe's rasteriser threads cost more than they save on a 64 px frame, so
they are off for small frames (``LP_NUM_THREADS=0``, set as a default before the first small-frame
context when the user has not chosen). Both cameras at 64 px, per control step, on this 2-core
machine: 5.9 ms before and 2.5 ms now when it was otherwise idle, 4.5 and 3.5 ms under load from
other jobs; at 96 px the two are about equal (``bench/bench_vision_data.py render``).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # must precede the first ``import mujoco``

import mujoco
import numpy as np

from .robot import RobotNames

CAMERA_NAMES = ("agentview", "eye_in_hand")
OBS_KEYS = {"agentview": "agentview_image", "eye_in_hand": "robot0_eye_in_hand_image"}

AGENTVIEW_POS = np.array([1.05, 0.0, 0.62])
AGENTVIEW_LOOKAT = np.array([0.48, 0.0, 0.1])


def _look_at_xyaxes(pos: np.ndarray, target: np.ndarray, up: np.ndarray) -> list[float]:
    """MuJoCo ``xyaxes`` for a camera at ``pos`` looking at ``target`` (cameras look along -z)."""
    z = pos - target
    z = z / np.linalg.norm(z)
    x = np.cross(up, z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return [*x.tolist(), *y.tolist()]


def add_cameras(spec: mujoco.MjSpec, names: RobotNames) -> None:
    """Add both cameras to an uncompiled spec (works for either robot source)."""
    spec.worldbody.add_camera(
        name="agentview",
        pos=AGENTVIEW_POS.tolist(),
        xyaxes=_look_at_xyaxes(AGENTVIEW_POS, AGENTVIEW_LOOKAT, np.array([0.0, 0.0, 1.0])),
        fovy=45.0,
    )
    # In the hand frame +z points from the hand towards the fingertips; the camera sits on the hand's
    # +x side and looks along +z, tilted slightly back towards the fingers (image "up" = hand +x).
    spec.body(names.hand_body).add_camera(
        name="eye_in_hand",
        pos=[0.065, 0.0, 0.02],
        xyaxes=[0.0, 1.0, 0.0, 1.0, 0.0, 0.28],
        fovy=75.0,
    )


#: Frames up to this side (after supersampling) render faster without llvmpipe threads.
SMALL_FRAME = 256


class CameraRenderer:
    """Lazily created offscreen renderer for square images of side ``size``.

    ``supersample=1`` keeps MuJoCo's multisampled offscreen buffer (what video frames use);
    ``supersample=s > 1`` renders ``s*size`` pixels without multisampling and averages each
    ``s x s`` block (what the env's policy cameras use, see the module docstring).
    """

    def __init__(
        self, model: mujoco.MjModel, size: int, supersample: int = 1, names: Sequence[str] = CAMERA_NAMES
    ) -> None:
        if size <= 0:
            raise ValueError(f"image_size must be positive, got {size}")
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.model = model
        self.size = int(size)
        self.supersample = int(supersample)
        self.names = tuple(names)  # the model's cameras this renderer may draw (another suite's too)
        self._renderer: mujoco.Renderer | None = None

    def _get(self) -> mujoco.Renderer:
        if self._renderer is None:
            side = self.size * self.supersample
            if side <= SMALL_FRAME:
                os.environ.setdefault("LP_NUM_THREADS", "0")
            vis = self.model.vis.global_
            vis.offwidth = max(int(vis.offwidth), side)
            vis.offheight = max(int(vis.offheight), side)
            quality = self.model.vis.quality
            samples = int(quality.offsamples)
            if self.supersample > 1:
                quality.offsamples = 0  # read when the GL context is made; restored at once
            try:
                self._renderer = mujoco.Renderer(self.model, side, side)
            finally:
                quality.offsamples = samples
        return self._renderer

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """HxWx3 uint8 image from ``camera`` (one of ``names``)."""
        if camera not in self.names:
            raise ValueError(f"unknown camera {camera!r}; valid: {list(self.names)}")
        renderer = self._get()
        renderer.update_scene(data, camera=camera)
        flags = renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        frame = renderer.render()
        s = self.supersample
        if s == 1:
            return np.ascontiguousarray(frame, dtype=np.uint8)
        n = self.size
        blocks = frame.reshape(n, s, n, s, 3).sum(axis=(1, 3), dtype=np.uint32)
        return ((blocks + (s * s) // 2) // (s * s)).astype(np.uint8)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


#: What :class:`StateRenderer` is given: MuJoCo's integration state (``mj_getState``).
RENDER_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def render_state(model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray | None = None) -> np.ndarray:
    """The physics state a frame is drawn from (positions, velocities, mocap, time): a copy."""
    size = mujoco.mj_stateSize(model, RENDER_STATE)
    if out is None or out.shape != (size,):
        out = np.empty(size, np.float64)
    mujoco.mj_getState(model, data, out, RENDER_STATE)
    return out


class StateRenderer:
    """Frames of one camera drawn from copies of the physics state, on the thread that calls it.

    Why: a video frame rendered on the control thread costs the sim client ~17 ms per tick at
    256 px. This renderer owns its own ``MjData`` (the model is only read, by both threads; the
    sim never edits it after building) and its own GL context, both made on first use, so the
    control thread only copies :func:`render_state` and an encoder thread draws the frame.
    """

    def __init__(
        self, model: mujoco.MjModel, size: int, camera: str, names: Sequence[str] = CAMERA_NAMES
    ) -> None:
        if camera not in names:
            raise ValueError(f"unknown camera {camera!r}; valid: {list(names)}")
        self.model = model
        self.camera = camera
        self._data = mujoco.MjData(model)
        self._cam = CameraRenderer(model, size, names=names)
        self._size = mujoco.mj_stateSize(model, RENDER_STATE)

    def frame(self, state: np.ndarray) -> np.ndarray:
        if state.shape != (self._size,):
            raise ValueError(f"a render state has {self._size} values, got shape {state.shape}")
        mujoco.mj_setState(self.model, self._data, state, RENDER_STATE)
        mujoco.mj_forward(self.model, self._data)  # positions of bodies, cameras and lights
        return self._cam.render(self._data, self.camera)

    def close(self) -> None:
        self._cam.close()
