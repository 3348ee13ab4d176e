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

import numpy as np

__all__ = ["Robot", "RobotError", "StepResult"]


class RobotError(RuntimeError):
    """The robot refused a command or lost its connection."""


@dataclass
class StepResult:
    done: bool = False
    success: bool = False
    failure: bool = False
    reward: float = 0.0
    info: dict = field(default_factory=dict)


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
