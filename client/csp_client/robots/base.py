"""The one small interface every robot implements (sim, mock, real Panda).

The control loop calls, once per control tick: :meth:`Robot.observe` (the observation the
policy gets), then :meth:`Robot.apply` with the safety-filtered 7-D command (end-effector
twist in the world/base frame + gripper in [-1, 1], +1 = close). ``apply`` must not block
longer than a small fraction of the control period: a simulator steps its physics, a real
arm sends a short asynchronous motion that it stops by itself if no renewal follows.
:meth:`Robot.stop` commands zero twist at once (exit paths, signals).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Robot", "RobotError", "RobotFault", "RobotVideos", "StepResult"]


class RobotError(RuntimeError):
    """The robot refused a command or lost its connection."""


class RobotFault(RobotError):
    """The arm stopped by itself (a reflex, a user stop) and stays stopped until an explicit reset.

    The control loop ends the episode with it (``EpisodeResult.fault``) and the run stops;
    the robot sends no motion until :meth:`Robot.clear_fault`. ``kind`` is ``contact``,
    ``user_stop``, ``unknown`` or ``recoveries`` (too many automatic recoveries in a window).
    """

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass
class StepResult:
    done: bool = False
    success: bool = False
    failure: bool = False
    reward: float = 0.0
    info: dict = field(default_factory=dict)
    #: The robot recovered from an error this tick (the arm restarted from rest): the loop
    #: drops its plan and waits for a chunk asked for after this tick.
    recovered: bool = False


@dataclass(frozen=True)
class RobotVideos:
    """The episode videos a robot was asked to film: files named and what the encoder did.

    ``stats`` is :meth:`csp_client.video_sink.VideoStats.as_dict` (frames encoded and dropped,
    files, failures, the first error), None when the robot films nothing.
    """

    paths: tuple[Path, ...] = ()
    stats: dict[str, object] | None = None


class Robot(abc.ABC):
    """Base class; see the module doc."""

    name: str = "robot"
    action_dim: int = 7
    #: Task instruction the robot knows (the sim's task), or None.
    instruction: str | None = None
    #: Episode step limit the robot imposes (the sim's task), or None for unlimited.
    max_steps: int | None = None
    #: Default workspace box (low, high) in metres for the safety filter, or None.
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    #: A real arm: the loop refuses to start an episode whose start pose is outside the
    #: safety filter's workspace box (a simulator's start is its task's business).
    checks_start_pose: bool = False

    @abc.abstractmethod
    def reset(self, seed: int) -> dict[str, np.ndarray]:
        """Start an episode; returns the first observation."""

    @abc.abstractmethod
    def observe(self) -> dict[str, np.ndarray]:
        """The current observation (robomimic key names)."""

    @abc.abstractmethod
    def apply(self, action: np.ndarray) -> StepResult:
        """Execute one control tick's command."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Command zero twist now."""

    def eef_pos(self, obs: dict[str, np.ndarray]) -> np.ndarray | None:
        """End-effector position for the workspace check (from the observation)."""
        return obs.get("robot0_eef_pos")

    def state(self) -> np.ndarray | None:
        """Full simulator state for exact replay, when the robot has one."""
        return None

    @property
    def fault(self) -> RobotFault | None:
        """The sticky fault the robot is in (None: none), which only :meth:`clear_fault` clears."""
        return None

    def clear_fault(self) -> None:  # noqa: B027 - optional hook
        """The explicit reset of a sticky fault (an operator's decision, never automatic)."""

    def videos(self) -> RobotVideos:
        """The episode videos of this run (read after :meth:`close`, when they are finished)."""
        return RobotVideos()

    def end_episode(self, result: StepResult | None) -> None:  # noqa: B027 - optional hook
        """Called once after an episode (videos are finished here)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the robot (called once)."""

    def __enter__(self) -> Robot:
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.stop()
        finally:
            self.close()
