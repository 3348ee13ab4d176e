"""franky-control (``import franky``, >= 1.1.4) behind :class:`~.common.PandaBackend`.

Every tick sends ``robot.move(CartesianVelocityMotion(Twist(v, w), Duration(hold)),
asynchronous=True)``. franky holds the target for at most ``hold`` (its first waypoint's
``max_total_duration``), then ramps to zero and holds that for 50 ms; a renewal preempts the
running motion and Ruckig replans from the current state. So the arm stops by itself when
renewals stop, after at most ``hold`` at speed plus the braking ramp.

What franky enforces and this backend therefore respects (franky 2.0 ``robot.hpp``):

* the control signal type cannot change while a motion runs: a ``JointMotion`` sent while a
  velocity motion (a stop ramp included) is still running raises
  ``InvalidMotionTypeException``. Any motion of another type is preceded by
  ``robot.join_motion()``, and so is :meth:`close`;
* an exception in an asynchronous motion (a reflex) is stored and rethrown by the next
  ``move`` or ``join_motion`` once the motion has ended;
* ``recover_from_errors`` is libfranka's automatic error recovery, which libfranka refuses
  while a control loop runs, so :meth:`recover` joins first; what ended the last motion is
  read by :meth:`settle` (rethrown for :class:`~.robot.PandaRobot` to judge), never
  swallowed on the way to a recovery.

Homing is an asynchronous ``JointMotion`` joined in 50 ms slices: between two slices
``should_stop()`` (the run's Ctrl-C) is polled, and a stop sends ``JointStopMotion`` (same
control signal type, so it preempts at once) and waits for the arm to stand. A synchronous
move would block the main thread in C++, where Python's signal handler cannot run.

Collision thresholds are set explicitly (:class:`~.common.CollisionThresholds`, franky's
own defaults: 20 Nm, 30 N) so both backends start from the same numbers.

``--dynamics-factor`` is ``robot.relative_dynamics_factor``. In velocity motions franky
applies it to the acceleration and jerk limits only (the commanded twist is the speed), so
it sets how hard the arm speeds up and brakes, and how fast ``JointMotion`` homing goes.
The panda_py backend gives it the same meaning.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..base import RobotError
from .common import (
    FRANKY_LIMITS,
    MAX_WIDTH,
    CartesianLimits,
    CollisionThresholds,
    GripperConfig,
    GripperStatus,
    PandaState,
    braking_distance,
)
from .gripper import ThreadGripperWorker, franky_width
from .joints import COMMON_LIMITS

__all__ = ["FrankyBackend", "import_franky"]

log = logging.getLogger(__name__)


def import_franky() -> Any:
    """The franky module, or a :class:`RobotError` that says what to install."""
    try:
        import franky  # type: ignore[import-not-found]
    except ImportError as exc:
        raise RobotError(
            "the franky backend needs franky-control >= 1.1.4 (pip install 'franky-control>=1.1.4' for an "
            "FR3; a Panda on libfranka 0.9 needs franky's libfranka 0.9.2 wheels or --panda-backend "
            "panda_py)"
        ) from exc
    return franky


def _limits(robot: Any) -> CartesianLimits:
    """The arm's Cartesian limits as franky has them (its defaults when a fake has none)."""
    try:
        return CartesianLimits(
            lin_accel=float(robot.translation_acceleration_limit.get()),
            lin_jerk=float(robot.translation_jerk_limit.get()),
            ang_accel=float(robot.rotation_acceleration_limit.get()),
            ang_jerk=float(robot.rotation_jerk_limit.get()),
        )
    except AttributeError:
        return FRANKY_LIMITS


class FrankyBackend:
    """A Franka arm through franky (see the module doc).

    Args:
        host: the FCI address of the control box.
        dynamics_factor: franky's relative dynamics factor in (0, 1].
        gripper: how gripper commands become calls.
        join_timeout_s: longest wait for a running motion to end before another type starts.
        collision: libfranka's collision thresholds (set at connection).
        poll_s: how often homing looks at ``should_stop``.
        robot_factory, gripper_factory: ``franky.Robot`` / ``franky.Gripper`` by default;
            tests pass fakes of these two (they need an arm) and nothing else, so every motion
            and twist is built with franky's own classes.
    """

    name = "franky"

    def __init__(
        self,
        host: str,
        *,
        dynamics_factor: float = 0.1,
        gripper: GripperConfig | None = None,
        join_timeout_s: float = 10.0,
        collision: CollisionThresholds | None = None,
        poll_s: float = 0.05,
        robot_factory: Callable[[str], Any] | None = None,
        gripper_factory: Callable[[str], Any] | None = None,
    ) -> None:
        if not 0.0 < dynamics_factor <= 1.0:
            raise ValueError("dynamics_factor must be in (0, 1]")
        self.fr = import_franky()
        self.dynamics_factor = float(dynamics_factor)
        self.join_timeout_s = float(join_timeout_s)
        self.max_width = MAX_WIDTH
        #: franky drives a Panda or an FR3: a home pose must suit both.
        self.joint_limits = COMMON_LIMITS
        self.poll_s = float(poll_s)
        self.collision = collision or CollisionThresholds()
        self.robot = (robot_factory or self.fr.Robot)(host)
        self.robot.relative_dynamics_factor = self.dynamics_factor
        self.robot.set_collision_behavior(self.collision.torques(), self.collision.forces())
        self.limits = _limits(self.robot)
        self.lin_accel = self.dynamics_factor * self.limits.lin_accel
        #: Control signal type of the last motion sent ("velocity", "joint"), for the join rule.
        self._motion_type: str | None = None
        self.recover()
        device = (gripper_factory or self.fr.Gripper)(host)
        self._grip = ThreadGripperWorker(device, franky_width, gripper or GripperConfig())

    # ------------------------------------------------------------------ motions
    def _join(self) -> None:
        """Wait for the running motion to end; rethrows what ended it (franky's rule)."""
        if not self.robot.join_motion(self.join_timeout_s):
            raise RobotError(f"franky: the running motion did not end within {self.join_timeout_s:.0f} s")

    def _prepare(self, motion_type: str) -> None:
        """Join the running motion before one of another control signal type starts."""
        if self._motion_type is not None and self._motion_type != motion_type:
            self._join()
        self._motion_type = motion_type

    def send_twist(self, twist: np.ndarray, period_s: float, hold_s: float) -> None:
        """One renewal: a velocity motion that franky holds for ``hold_s`` at most."""
        fr = self.fr
        self._prepare("velocity")
        motion = fr.CartesianVelocityMotion(
            fr.Twist(np.asarray(twist[:3], dtype=np.float64), np.asarray(twist[3:6], dtype=np.float64)),
            fr.Duration(max(1, round(1000.0 * hold_s))),
        )
        self.robot.move(motion, asynchronous=True)

    def stop(self) -> None:
        """Brake to rest (asynchronous; whatever follows joins it first)."""
        self._prepare("velocity")
        self.robot.move(self.fr.CartesianVelocityStopMotion(), asynchronous=True)

    def settle(self) -> None:
        """Let the running motion end; raises what ended it (franky's stored exception)."""
        self._join()
        self._motion_type = None

    def halt(self) -> None:
        """End a motion that still runs without a new one (``Robot.stop`` preempts it)."""
        self._motion_type = None
        if self.robot.is_in_control:
            self.robot.stop()

    def recover(self) -> None:
        """Let the running motion end, then run libfranka's automatic error recovery.

        The caller has read the error being recovered from (the tick that raised it, or
        :meth:`settle`); one that arrives in between is logged here.
        """
        try:
            self._join()
        except RobotError:
            raise
        except Exception as exc:
            log.warning("franky: the last motion ended with %s: %s", type(exc).__name__, exc)
        self._motion_type = None
        if self.robot.recover_from_errors() is False:
            raise RobotError("franky: automatic error recovery failed (check Desk)")

    def move_home(self, q: Sequence[float], should_stop: Callable[[], bool]) -> bool:
        """Joint motion to ``q`` at the robot's dynamics factor, stopped when ``should_stop()``."""
        self._prepare("joint")
        self.robot.move(self.fr.JointMotion(np.asarray(q, dtype=np.float64)), asynchronous=True)
        while not self.robot.join_motion(self.poll_s):  # a reflex is rethrown here
            if should_stop():
                self.robot.move(self.fr.JointStopMotion(), asynchronous=True)
                self._join()
                return False
        return True

    # ------------------------------------------------------------------ state
    def read(self) -> PandaState:
        pose = self.robot.current_cartesian_state.pose.end_effector_pose
        return PandaState(
            pos=np.asarray(pose.translation, dtype=np.float64).reshape(3),
            quat=np.asarray(pose.quaternion, dtype=np.float64).reshape(4),  # Eigen order: x y z w
            q=np.asarray(self.robot.current_joint_state.position, dtype=np.float64).reshape(7),
            gripper_width=self._grip.status().width,
            ext_force=np.asarray(self.robot.state.O_F_ext_hat_K, dtype=np.float64).reshape(6)[:3],
        )

    def stopping_distance(self, speed: float, period_s: float, hold_s: float) -> float:
        """Worst case after the last renewal: ``hold_s`` at ``speed``, then franky's ramp."""
        f = self.dynamics_factor
        return speed * hold_s + braking_distance(speed, f * self.limits.lin_accel, f * self.limits.lin_jerk)

    # ------------------------------------------------------------------ gripper
    def gripper(self, width: float, grasp: bool) -> None:
        self._grip.command(width, grasp)

    def gripper_status(self) -> GripperStatus:
        return self._grip.status()

    def close(self) -> None:
        """Let a running motion (the stop ramp) end before the connection goes."""
        try:
            if self._motion_type is not None:
                self._join()
        except Exception as exc:
            log.warning("franky: closing after %s: %s", type(exc).__name__, exc)
        finally:
            self._motion_type = None
            self._grip.close()
