"""The Franka arm behind the robot interface: ticks become short motions, the gripper a worker.

:class:`PandaRobot` is backend-neutral: every tick it sends one twist that ends by itself
(so if this process dies or stalls the arm stops on its own), posts a gripper command only
when the width changes, and reads the arm plus the gripper worker's cached width.

Errors (:mod:`.arm_errors`). A reflex (the arm met something, or broke a safety limit), a
user stop, and any error that cannot be read are **sticky faults**: the arm has stopped (or
is stopped, without a new motion), the episode ends with
:class:`~csp_client.robots.base.RobotFault`, and no motion is sent, no episode starts,
until :meth:`PandaRobot.clear_fault` (an operator's explicit reset). Only errors that say
nothing about contact (``communication_constraints_violation``, signal discontinuities)
are recovered automatically, at most ``max_recoveries`` within ``recovery_window_s``
(a sliding window: a success in between does not reset it, as "in a row" once did, which
let a reflex every 100 ms be recovered forever); the tick that recovers reports
``StepResult.recovered`` so the loop drops its plan and waits for a fresh chunk.

The client's own contact check (:mod:`.contact_guard`, ``--contact-guard-*``): each tick,
before the new motion, the hand's measured position and external force are read; a hand held
back while it is told to move, ``ticks`` ticks in a row, is the same sticky ``contact`` fault
as a reflex (reason ``client_contact_guard``). It covers what the reflex cannot: panda_py's
lag clamp bounds its push to ~12 N, below the default 30 N threshold.

Homing (``--home``): the pose is checked (7 finite values inside the arm's joint limits,
:func:`.joints.check_home`) when the robot is built; each reset lets the last motion end,
refuses to start over a sticky fault, recovers, then homes with a motion that polls the
``stop`` event (one Ctrl-C stops it; the episode is then interrupted); a reflex while homing
is a sticky fault like any other.

Speed cap from the stopping distance. After the last renewal the arm runs on for the
motion's expiry and then brakes; at franky 2.0.0's limits (13 m/s^2, 6500 m/s^3), the
default dynamics factor 0.1 and a 3-tick (0.15 s) expiry that is 6.2 cm from 0.25 m/s per
axis and 0.85 cm from 0.05 m/s. The robot therefore caps the linear speed so that the
backend's worst-case stopping distance stays within ``max_stop_distance`` (2 cm by default:
about 0.105 m/s on franky at factor 0.1). The cap comes on top of the safety filter's
``--max-lin-speed``.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from ..base import Robot, RobotFault, StepResult
from .arm_errors import ArmFault, ArmFaultKind, classify
from .common import DEFAULT_WORKSPACE, CollisionThresholds, PandaBackend, gripper_width, max_speed_within
from .contact_guard import ContactGuard, ContactGuardConfig
from .joints import check_home

__all__ = ["PandaRobot", "make_backend"]

log = logging.getLogger(__name__)


def make_backend(
    kind: str,
    host: str,
    *,
    dynamics_factor: float = 0.1,
    collision: CollisionThresholds | None = None,
    allow_no_realtime: bool = False,
) -> PandaBackend:
    """The backend ``--panda-backend`` names; the library is imported only here."""
    collision = collision or CollisionThresholds()
    if kind == "franky":
        from .franky_backend import FrankyBackend

        return FrankyBackend(host, dynamics_factor=dynamics_factor, collision=collision)
    if kind in ("panda_py", "panda-python", "panda-py"):
        from .panda_py_backend import PandaPyBackend

        return PandaPyBackend(
            host, dynamics_factor=dynamics_factor, collision=collision, require_realtime=not allow_no_realtime
        )
    if kind == "fake":
        from .fake import FakePandaBackend

        return FakePandaBackend(dynamics_factor=dynamics_factor, follow=True)
    raise ValueError(f"unknown panda backend {kind!r}; valid: franky, panda_py, fake")


class PandaRobot(Robot):
    """A Franka arm at ``control_hz`` through ``backend`` (see the module doc).

    Args:
        backend: a :class:`~.common.PandaBackend`.
        control_hz: the policy's control rate.
        motion_ticks: each motion expires after this many ticks unless renewed (>= 2, so one
            late tick does not stop the arm; small, so a dead client stops it quickly).
        max_steps: episode length (a real arm has no success signal of its own).
        home_q: joint configuration to move to at each reset (None: start where it is);
            checked against the backend's joint limits here (ValueError naming the joint).
        max_recoveries: automatic recoveries of non-contact errors allowed within
            ``recovery_window_s``; one more is a sticky fault.
        recovery_window_s: the sliding window of ``max_recoveries``.
        gripper_deadband: minimum width change (m) that sends a new gripper command.
        max_stop_distance: worst-case stopping distance (m) the linear speed is capped for;
            None for no cap.
        workspace: default box for the safety filter.
        instruction: the task instruction, when the caller knows it.
        stop: the run's stop event (Ctrl-C); homing polls it.
        clock: monotonic seconds, for the recovery window.
        contact_guard: the client's own contact check (:mod:`.contact_guard`; its defaults
            when None): a hand held back while told to move is a ``contact`` fault, as a
            reflex is, also where the arm pushes too softly to reflex (panda_py).
    """

    name = "panda"
    checks_start_pose = True

    def __init__(
        self,
        backend: PandaBackend,
        control_hz: float = 20.0,
        *,
        motion_ticks: int = 3,
        max_steps: int = 600,
        home_q: Sequence[float] | None = None,
        max_recoveries: int = 3,
        recovery_window_s: float = 60.0,
        gripper_deadband: float = 0.005,
        max_stop_distance: float | None = 0.02,
        workspace: tuple[tuple[float, float, float], tuple[float, float, float]] | None = DEFAULT_WORKSPACE,
        instruction: str | None = None,
        stop: threading.Event | None = None,
        clock: Callable[[], float] = time.monotonic,
        contact_guard: ContactGuardConfig | None = None,
    ) -> None:
        if motion_ticks < 2:
            raise ValueError("motion_ticks must be >= 2")
        if max_recoveries < 0 or not recovery_window_s > 0:
            raise ValueError("max_recoveries must be >= 0 and recovery_window_s > 0")
        self.backend = backend
        self.dt = 1.0 / float(control_hz)
        self.motion_s = motion_ticks * self.dt
        self.max_steps = max_steps
        self.home_q = None if home_q is None else check_home(home_q, backend.joint_limits)
        self.max_recoveries = max_recoveries
        self.recovery_window_s = float(recovery_window_s)
        self.gripper_deadband = gripper_deadband
        self.workspace = workspace
        self.instruction = instruction
        self.stop_event = stop or threading.Event()
        self._clock = clock
        self.max_lin_speed = (
            math.inf
            if max_stop_distance is None
            else max_speed_within(
                lambda v: backend.stopping_distance(v, self.dt, self.motion_s), float(max_stop_distance)
            )
        )
        self._last_width: float | None = None
        self._failed_grasps_seen = 0
        self._recovered_at: collections.deque[float] = collections.deque()
        self._fault: RobotFault | None = None
        self.guard = ContactGuard(contact_guard or ContactGuardConfig(), self.dt, backend.lin_accel)
        #: Every error the arm reported, read (the sticky one last), for the run's summary.
        self.errors: list[ArmFault] = []
        self.recoveries = 0
        self.speed_capped = 0
        self.t = 0

    # ------------------------------------------------------------------ faults
    @property
    def fault(self) -> RobotFault | None:
        return self._fault

    def clear_fault(self) -> None:
        """The operator's explicit reset: libfranka's recovery, then motions are allowed again."""
        self.backend.recover()
        if self._fault is not None:
            log.warning("%s: fault cleared by an explicit reset (%s)", self.backend.name, self._fault)
        self._fault = None
        self._recovered_at.clear()

    def _sticky(self, kind: str, message: str) -> RobotFault:
        """Enter the sticky fault: control ends without a new motion; nothing moves until a reset."""
        self._fault = RobotFault(kind, message)
        log.error("%s: %s; the arm stays stopped until an explicit reset", self.backend.name, message)
        try:
            self.backend.halt()
        except Exception as exc:  # the arm has stopped already; this only releases control
            log.warning("%s: halting after the fault: %s: %s", self.backend.name, type(exc).__name__, exc)
        return self._fault

    def _on_error(self, exc: BaseException, where: str) -> bool:
        """Read an error: a sticky fault (raised), or a recovery (True: the arm restarted from rest)."""
        err = classify(exc)
        self.errors.append(err)
        if err.sticky or where == "homing":
            raise self._sticky(err.kind.value, f"{where}: {err.describe()}") from exc
        now = self._clock()
        window = self._recovered_at
        while window and now - window[0] > self.recovery_window_s:
            window.popleft()
        if len(window) >= self.max_recoveries:
            raise self._sticky(
                "recoveries",
                f"{len(window) + 1} errors within {self.recovery_window_s:g} s, the last {err.describe()}",
            ) from exc
        log.warning("%s: %s; recovering (the plan is dropped)", self.backend.name, err.describe())
        self.backend.recover()  # the next tick's motion restarts from rest
        self.guard.reset()
        window.append(now)
        self.recoveries += 1
        return True

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int) -> dict[str, np.ndarray]:
        if self._fault is not None:
            raise self._fault
        try:
            self.backend.settle()  # what ended the last motion (its stop ramp) is read, not swallowed
        except Exception as exc:
            self._on_error(exc, "the last motion")
        self.backend.recover()
        if self.home_q is not None:
            try:
                reached = self.backend.move_home(self.home_q, self.stop_event.is_set)
            except Exception as exc:
                self._on_error(exc, "homing")
            if not reached:
                log.warning("%s: homing stopped (stop requested); the arm stands there", self.backend.name)
        self.guard.reset()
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
        if self._fault is not None:
            raise self._fault  # no motion while a fault stands
        s = self.backend.read()
        contact = self.guard.check(s.pos, s.ext_force)
        if contact is not None:  # held back: the same sticky fault as a reflex, before any motion
            self.errors.append(
                ArmFault(ArmFaultKind.CONTACT, ("client_contact_guard",), contact, "ContactGuard")
            )
            raise self._sticky(ArmFaultKind.CONTACT.value, f"motion: contact: {contact}")
        twist = self._twist(action)
        recovered = False
        try:
            self.backend.send_twist(twist, self.dt, self.motion_s)
        except Exception as exc:
            recovered = self._on_error(exc, "motion")
        if recovered:
            self.guard.reset()
        else:
            self.guard.commanded(s.pos, twist[:3])
        info = {"grasp_failed": True} if self._gripper(float(action[6])) else {}
        self.t += 1
        return StepResult(done=self.t >= self.max_steps, info=info, recovered=recovered)

    def stop(self) -> None:
        """Brake to rest; with a fault standing, nothing is sent (the arm has stopped itself)."""
        if self._fault is not None:
            return
        try:
            self.backend.stop()
        except Exception as exc:  # the error that ended the last motion: read it, never resume
            err = classify(exc)
            self.errors.append(err)
            if err.sticky:
                self._sticky(err.kind.value, f"stop: {err.describe()}")
            else:
                log.warning("%s: stop: %s (recovered at the next reset)", self.backend.name, err.describe())

    def close(self) -> None:
        self.backend.close()
