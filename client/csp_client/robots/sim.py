"""The simulated Panda (``csp_sim.env.PandaEnv``) in-process, behind the robot interface.

One ``apply`` = one ``env.step`` (one control period of physics). Camera frames go into
the observation when the policy asks for them (the client reads them through
:class:`~csp_client.cameras.SimCameraSource`, the sim's renderer behind the camera
interface). An MP4 of each episode can be written from any camera with
:class:`csp_core.formats.video.VideoWriter` (H.264, ``yuv420p``: plays in browsers). Right
after the step the control thread copies only the physics state (MuJoCo's data must not be
read while it is being stepped); the frame is drawn from that copy (its own MjData and GL
context, :class:`csp_sim.cameras.StateRenderer`) and encoded on the encoder thread of a
:class:`~csp_client.video_sink.VideoSink` (a bounded queue that drops frames rather than
ever making a tick wait; an encoder failure warns once and the run goes on).
``expose_state=True`` adds the full sim state as ``_sim_state`` to observations, which only
the in-process oracle policy reads (it never goes on the wire).

Importing this module needs mujoco (the ``sim`` extra); nothing else in the client does.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..video_sink import DEFAULT_MAX_FRAMES, FrameSource, FrameWriter, VideoSink
from .base import Robot, RobotVideos, StepResult

__all__ = ["SimRobot"]

# Table top at z = 0, centred at x = 0.45 (csp_sim.tasks.base.add_workspace); the box lets the
# fingers touch the table (press/insert tasks) but not leave it.
SIM_WORKSPACE = ((-0.05, -0.6, -0.02), (1.0, 0.6, 0.8))


class SimRobot(Robot):
    """Simulated Panda on one task.

    Args:
        task, variant: the sim task (``csp_sim.env.list_tasks()``).
        control_hz: must equal the policy's control rate.
        cameras: cameras whose images go into observations (e.g. ``("agentview",)``).
        image_size: camera image side in pixels.
        video: MP4 path pattern for episode videos (``{episode}`` is replaced), or None.
        video_camera: camera to film.
        video_size: side of the video frames in pixels.
        video_queue: frames the video encoder may be behind before new frames are dropped.
        video_writer: ``(path, fps) -> FrameWriter`` for the episode files (None: H.264).
        expose_state: add ``_sim_state`` to observations (in-process oracle only).
        suite: the simulation (:mod:`csp_sim.suites`: ``csp``, our Panda; ``metaworld``).
    """

    name = "sim"

    def __init__(
        self,
        task: str,
        variant: str | None = None,
        *,
        control_hz: float = 20.0,
        cameras: Sequence[str] = (),
        image_size: int = 96,
        video: str | os.PathLike[str] | None = None,
        video_camera: str = "agentview",
        video_size: int = 256,
        video_queue: int = DEFAULT_MAX_FRAMES,
        video_writer: Callable[[Path, float], FrameWriter] | None = None,
        expose_state: bool = False,
        max_steps: int | None = None,
        suite: str = "csp",
    ) -> None:
        from csp_sim.suites import get_suite

        self._suite = get_suite(suite)
        self.env = self._suite.make(task, variant, control_hz, tuple(cameras), image_size)
        if suite != "csp":
            self.name = suite
        self.instruction = self.env.instruction
        self.max_steps = max_steps or self.env.max_steps
        self.workspace = SIM_WORKSPACE if self._suite.workspace is None else self._suite.workspace
        self.video_pattern = None if video is None else str(video)
        self.video_camera = video_camera
        self.video_size = int(video_size)
        self.video_queue = int(video_queue)
        self._video_writer = video_writer
        self.expose_state = expose_state
        self.control_hz = float(control_hz)
        self._obs: dict[str, np.ndarray] = {}
        self._video: VideoSink | None = None  # started on the first filmed episode
        self._filming = False  # an episode's file is open on the sink
        self._state_buf: np.ndarray | None = None
        self.episode = -1
        self.video_paths: list[Path] = []

    # ------------------------------------------------------------------ video
    def _frame_source(self) -> FrameSource:
        """Called on the encoder thread: the renderer (its MjData, its GL context) lives there."""
        from csp_sim.cameras import StateRenderer

        return StateRenderer(self.env.model, self.video_size, self.video_camera, names=self._suite.cameras)

    def _video_frame(self) -> None:
        if self._video is not None and self._filming:
            from csp_sim.cameras import render_state

            self._state_buf = render_state(self.env.model, self.env.data, self._state_buf)
            self._video.put(self._state_buf)  # copied by put; drawn and encoded off this thread

    def videos(self) -> RobotVideos:
        """The files asked for, and frames encoded and dropped, files and failures (None: no video)."""
        stats = None if self._video is None else self._video.stats.as_dict()
        return RobotVideos(tuple(self.video_paths), stats)

    # ------------------------------------------------------------- interface
    def reset(self, seed: int) -> dict[str, np.ndarray]:
        self.episode += 1
        self._obs = self.env.reset(seed)
        if self.video_pattern is not None:
            path = self.video_pattern.replace("{episode}", str(self.episode))
            if self._video is None:
                self._video = VideoSink(
                    self.control_hz,
                    max_frames=self.video_queue,
                    writer_factory=self._video_writer,
                    source_factory=self._frame_source,
                )
            self._video.open(path)
            self._filming = True
            self.video_paths.append(Path(path))
            self._video_frame()
        return self.observe()

    def observe(self) -> dict[str, np.ndarray]:
        if self.expose_state:
            obs = dict(self._obs)
            obs["_sim_state"] = self.env.get_state()
            return obs
        return self._obs

    def apply(self, action: np.ndarray) -> StepResult:
        obs, reward, done, info = self.env.step(action)
        self._obs = obs
        self._video_frame()
        return StepResult(
            done=bool(done),
            success=bool(info.get("success", False)),
            failure=bool(info.get("failure", False)),
            reward=float(reward),
            info=info,
        )

    def stop(self) -> None:
        """The sim does not move between steps: zero twist is simply the next command."""

    def state(self) -> np.ndarray | None:
        return self.env.get_state()

    def end_episode(self, result: StepResult | None) -> None:
        if self._video is not None and self._filming:
            self._video.end()
            self._filming = False

    def close(self) -> None:
        self.end_episode(None)
        if self._video is not None:
            self._video.close()  # finishes the last file; logs drops and failures once
        self.env.close()
