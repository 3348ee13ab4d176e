"""The Franka arm behind the robot interface: ticks become short motions, the gripper a worker.

:class:`PandaRobot` is backend-neutral: every tick it sends one twist that ends by itself
(so if this process dies or stalls the arm stops on its own), posts a gripper command only
when the width changes, and reads the arm plus the gripper worker's cached width. Errors
(reflexes, ``communication_constraints_violation``) are recovered automatically up to
``max_recoveries`` times in a row, after which :class:`~csp_client.robots.base.RobotError`
ends the run.

Speed cap from the stopping distance. After the last renewal the arm runs on for the
motion's expiry and then brakes; at franky's default dynamics factor (0.1 of 9 m/s^2) and a
3-tick (0.15 s) expiry that is 7.2 cm from 0.25 m/s per axis and 0.9 cm from 0.05 m/s. The
robot therefore caps the linear speed so that the backend's worst-case stopping distance
stays within ``max_stop_distance`` (2 cm by default: about 0.10 m/s on franky at factor
0.1). The cap comes on top of the safety filter's ``--max-lin-speed``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np

from ..base import Robot, RobotError, StepResult
from .common import DEFAULT_WORKSPACE, PandaBackend, gripper_width, max_speed_within

__all__ = ["PandaRobot", "make_backend"]

log = logging.getLogger(__name__)


def make_backend(kind: str, host: str, *, dynamics_factor: float = 0.1) -> PandaBackend:
    """The backend ``--panda-backend`` names; the library is imported only here."""
    if kind == "franky":
        from .franky_backend import FrankyBackend

        return FrankyBackend(host, dynamics_factor=dynamics_factor)
    if kind in ("panda_py", "panda-python", "panda-py"):
        from .panda_py_backend import PandaPyBackend

        return PandaPyBackend(host, dynamics_factor=dynamics_factor)
    if kind == "fake":
        from .fake import FakePandaBackend

        return FakePandaBackend(dynamics_factor=dynamics_factor)
    raise ValueError(f"unknown panda backend {kind!r}; valid: franky, panda_py, fake")


class PandaRobot(Robot):
    """A Franka arm at ``control_hz`` through ``backend`` (see the module doc).

    Args:
        backend: a :class:`~.common.PandaBackend`.
        control_hz: the policy's control rate.
        motion_ticks: each motion expires after this many ticks unless renewed (>= 2, so one
            late tick does not stop the arm; small, so a dead client stops it quickly).
        max_steps: episode length (a real arm has no success signal of its own).
        home_q: joint configuration to move to at each reset (None: start where it is).
        max_recoveries: consecutive error recoveries before giving up.
        gripper_deadband: minimum width change (m) that sends a new gripper command.
        max_stop_distance: worst-case stopping distance (m) the linear speed is capped for;
            None for no cap.
        workspace: default box for the safety filter.
        instruction: the task instruction, when the caller knows it.
    """

    name = "panda"

    def __init__(
        self,
        backend: PandaBackend,
        control_hz: float = 20.0,
        *,
        motion_ticks: int = 3,
        max_steps: int = 600,
        home_q: Sequence[float] | None = None,
        max_recoveries: int = 3,
        gripper_deadband: float = 0.005,
        max_stop_distance: float | None = 0.02,
        workspace: tuple[tuple[float, float, float], tuple[float, float, float]] | None = DEFAULT_WORKSPACE,
        instruction: str | None = None,
    ) -> None:
        if motion_ticks < 2:
            raise ValueError("motion_ticks must be >= 2")
        self.backend = backend
        self.dt = 1.0 / float(control_hz)
        self.motion_s = motion_ticks * self.dt
        self.max_steps = max_steps
        self.home_q = None if home_q is None else tuple(float(v) for v in home_q)
        self.max_recoveries = max_recoveries
        self.gripper_deadband = gripper_deadband
        self.workspace = workspace
        self.instruction = instruction
        self.max_lin_speed = (
            math.inf
            if max_stop_distance is None
            else max_speed_within(
                lambda v: backend.stopping_distance(v, self.dt, self.motion_s), float(max_stop_distance)
            )
        )
        self._last_width: float | None = None
        self._failed_grasps_seen = 0
        self._failures = 0
        self.recoveries = 0
        self.speed_capped = 0
        self.t = 0

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        self.backend.recover()
        if self.home_q is not None:
            self.backend.move_home(self.home_q)
        self._failures = 0
        self.t = 0
        return self.observe()

    def observe(self) -> dict[str, np.ndarray]:
        s = self.backend.read()
        w = (
            s.gripper_width
            if math.isfinite(s.gripper_width)
            else (self._last_width if self._last_width is not None else self.backend.max_width)
        )
        return {
            "robot0_eef_pos": s.pos,
            "robot0_eef_quat": s.quat,
            "robot0_joint_pos": s.q,
            "robot0_gripper_qpos": np.array([w / 2.0, w / 2.0]),
        }

    def _twist(self, action: np.ndarray) -> np.ndarray:
        twist = np.asarray(action[:6], dtype=np.float64).copy()
        n = float(np.linalg.norm(twist[:3]))
        if n > self.max_lin_speed:
            twist[:3] *= self.max_lin_speed / n
            self.speed_capped += 1
        return twist

    def _gripper(self, command: float) -> bool:
        """Post a gripper command on a width change; True once per newly failed grasp."""
        width = gripper_width(command, self.backend.max_width)
        status = self.backend.gripper_status()
        if self._last_width is None or abs(width - self._last_width) > self.gripper_deadband:
            ref = self._last_width
            if ref is None:
                ref = status.width if math.isfinite(status.width) else self.backend.max_width
            self.backend.gripper(width, grasp=width < ref - 1e-9)  # closing grasps with force
            self._last_width = width
        failed = status.failed_grasps > self._failed_grasps_seen
        self._failed_grasps_seen = status.failed_grasps
        return failed

    def apply(self, action: np.ndarray) -> StepResult:
        try:
            self.backend.send_twist(self._twist(action), self.dt, self.motion_s)
            self._failures = 0
        except Exception as exc:
            self._failures += 1
            if self._failures > self.max_recoveries:
                raise RobotError(f"{self.backend.name}: {exc} ({self._failures} failures in a row)") from exc
            log.warning("%s: %s; recovering", self.backend.name, exc)
            self.backend.recover()  # the next tick's motion restarts from rest
            self.recoveries += 1
        info = {"grasp_failed": True} if self._gripper(float(action[6])) else {}
        self.t += 1
        return StepResult(done=self.t >= self.max_steps, info=info)

    def stop(self) -> None:
        try:
            self.backend.stop()
        except Exception as exc:
            log.warning("%s: stop failed (%s); recovering", self.backend.name, exc)
            self.backend.recover()

    def close(self) -> None:
        self.backend.close()
