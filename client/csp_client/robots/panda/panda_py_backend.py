"""panda-python (``import panda_py``, bundles libfranka 0.9.2: the Panda) behind the backend API.

panda-py runs torque controllers on its own 1 kHz thread. This backend runs one
``controllers.CartesianImpedance`` and moves its target once per tick:

* **Integration over the tick period.** Each renewal advances the target by
  ``twist * period_s``, so the target, and the arm behind it, moves at the commanded speed.
  The expiry is separate and implicit: without renewals the target stays where it is and the
  arm settles there. (The target once advanced by the whole expiry, three ticks, on every
  tick: three times the commanded speed, up to the lag clamp.)
* **Lag clamp.** The target stays within ``max_lag`` (m) / ``max_lag_rad`` of the measured
  pose, so pushing against something does not wind the spring up, and a stop (or a dead
  client) ends within ``max_lag`` of where the arm was.
* **Smooth targets.** New targets arrive every tick (50 ms at 20 Hz); with panda-py's
  ``filter_coeff=1.0`` each would step the torque. The controller's first-order filter runs
  at 1 kHz; ``filter_coeff = 1 - exp(-1 ms / smoothing_s)`` with ``smoothing_s`` one tick by
  default turns the staircase into a continuous target.
* **Null space.** ``set_control`` without ``q_nullspace`` pulls the elbow toward panda-py's
  default pose (``constants.JOINT_POSITION_START``). The home posture (``--home``) is passed
  instead, or the joint configuration the controller started from.
* **Dynamics factor** means what it means in franky's velocity motions: the fraction of the
  Cartesian acceleration limits (franky's 9 m/s^2, 17 rad/s^2) the commanded twist may change
  by, here per renewal; and homing runs at ``speed_factor = dynamics_factor``.
* **Errors and recovery.** A reflex ends panda-py's control thread; ``panda.raise_error()``
  rethrows it once on the next renewal (or in :meth:`settle`). ``panda.recover()`` reads the
  robot state, which libfranka refuses while a controller runs, so :meth:`recover` stops the
  controller first.
* **Homing** runs panda-py's ``controllers.JointPosition`` along a minimum-jerk path
  (peak joint speed ``dynamics_factor`` x the Panda's joint speed limits), renewed every
  ``poll_s`` from this thread: between renewals a reflex surfaces (``raise_error``) and
  ``should_stop()`` is polled; a stop holds the measured joints until the arm stands.
  ``Panda.move_to_joint_position`` blocks in C++ until it ends, cannot be stopped, and
  returns False on a reflex, after which the episode started wherever the arm was.
* **Collision thresholds** are set at connection (``libfranka.Robot.set_collision_behavior``,
  lower = upper, as franky does), so the arm does not keep whatever the last program left.
* **Real time.** panda-py's ``Panda`` ignores a missing real-time kernel by default. This
  backend asks libfranka to enforce it (``RealtimeConfig.kEnforce``) and refuses to connect
  without one unless ``require_realtime=False`` (``--allow-no-realtime``), then warns loudly.
"""

from __future__ import annotations

import logging
import math
import time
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
    limit_norm,
    quat_angle,
    quat_exp,
    quat_mul,
    quat_slerp,
)
from .gripper import ProcessGripperWorker, libfranka_width
from .joints import PANDA_LIMITS

__all__ = ["PandaPyBackend", "import_panda_py"]

log = logging.getLogger(__name__)

#: panda-py's default Cartesian stiffness (N/m) and an effective end-effector mass (kg) for
#: estimating how far the arm lags the target: the time constant of a critically damped
#: spring is about 2 * sqrt(m / K) (~0.14 s).
_STIFFNESS = 600.0
_EFFECTIVE_MASS = 3.0
#: The Panda's joint speed limits (rad/s, libfranka's ``kMaxJointVelocity``); homing peaks at
#: ``dynamics_factor`` times these.
_JOINT_SPEED = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
#: Homing has reached the pose within this many radians per joint (panda-py's default).
_HOME_TOLERANCE = 0.01


def _min_jerk(tau: float) -> tuple[float, float]:
    """Minimum-jerk position and speed profile on [0, 1] (speed per unit of ``tau``)."""
    tau = min(max(tau, 0.0), 1.0)
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5, 30 * tau**2 - 60 * tau**3 + 30 * tau**4


def import_panda_py() -> Any:
    """The panda_py module (with its controllers and libfranka submodules), or a RobotError."""
    try:
        import panda_py  # type: ignore[import-not-found]
        import panda_py.controllers  # type: ignore[import-not-found]
        import panda_py.libfranka  # type: ignore[import-not-found]
    except ImportError as exc:
        raise RobotError("the panda_py backend needs panda-python (pip install 'panda-python>=1.1')") from exc
    return panda_py


def _as(vec: Any, n: int) -> np.ndarray:
    return np.asarray(vec, dtype=np.float64).reshape(n).copy()


class PandaPyBackend:
    """A Franka Panda through panda-python (see the module doc).

    Args:
        host: the FCI address of the control box.
        dynamics_factor: fraction of the Cartesian acceleration limits, and homing speed factor.
        max_lag, max_lag_rad: how far the target may lead the measured pose.
        smoothing_s: time constant of the controller's target filter (None: one tick).
        limits: the acceleration limits the dynamics factor scales.
        gripper: how gripper commands become calls.
        collision: libfranka's collision thresholds (set at connection).
        require_realtime: refuse to connect without a real-time kernel (False: warn).
        poll_s: the homing controller's renewal period.
        panda_factory, gripper_factory, controller_factory, joint_controller_factory:
            ``panda_py.Panda``, ``panda_py.libfranka.Gripper``,
            ``panda_py.controllers.CartesianImpedance`` and ``...JointPosition`` by default.
            Tests fake the first two (they need an arm); the gripper factory is called in
            the gripper process, so it must be picklable.
        realtime_kernel: ``panda_py.libfranka.has_realtime_kernel`` by default.
        clock, sleep: the time homing runs on.
    """

    name = "panda_py"

    def __init__(
        self,
        host: str,
        *,
        dynamics_factor: float = 0.1,
        max_lag: float = 0.02,
        max_lag_rad: float = 0.1,
        smoothing_s: float | None = None,
        limits: CartesianLimits = FRANKY_LIMITS,
        gripper: GripperConfig | None = None,
        collision: CollisionThresholds | None = None,
        require_realtime: bool = True,
        poll_s: float = 0.01,
        panda_factory: Callable[..., Any] | None = None,
        gripper_factory: Callable[[str], Any] | None = None,
        controller_factory: Callable[..., Any] | None = None,
        joint_controller_factory: Callable[..., Any] | None = None,
        realtime_kernel: Callable[[], bool] | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not 0.0 < dynamics_factor <= 1.0:
            raise ValueError("dynamics_factor must be in (0, 1]")
        self.pp = import_panda_py()
        self.dynamics_factor = float(dynamics_factor)
        self.max_lag = float(max_lag)
        self.max_lag_rad = float(max_lag_rad)
        self.smoothing_s = smoothing_s
        self.limits = limits
        self.lin_accel = self.dynamics_factor * self.limits.lin_accel
        self.max_width = MAX_WIDTH
        self.joint_limits = PANDA_LIMITS
        self.collision = collision or CollisionThresholds()
        self.poll_s = float(poll_s)
        self._now, self._sleep = clock, sleep
        self._controller_factory = controller_factory or self.pp.controllers.CartesianImpedance
        self._joint_controller_factory = joint_controller_factory or self.pp.controllers.JointPosition
        lf = self.pp.libfranka
        self.realtime = bool((realtime_kernel or lf.has_realtime_kernel)())
        if not self.realtime:
            if require_realtime:
                raise RobotError(
                    "panda_py: this kernel is not real-time (libfranka's has_realtime_kernel() is False): "
                    "the 1 kHz loop would miss deadlines (communication_constraints_violation); install a "
                    "PREEMPT_RT kernel, or pass --allow-no-realtime to run anyway"
                )
            log.warning(
                "panda_py: NO REAL-TIME KERNEL: running the 1 kHz control loop without real-time "
                "scheduling (--allow-no-realtime); expect communication_constraints_violation under load"
            )
        config = lf.RealtimeConfig.kEnforce if self.realtime else lf.RealtimeConfig.kIgnore
        self.panda = (panda_factory or self.pp.Panda)(host, realtime_config=config)
        c = self.collision
        self.panda.get_robot().set_collision_behavior(c.torques(), c.torques(), c.forces(), c.forces())
        self.panda.recover()
        self._ctrl: Any = None
        self._x = np.zeros(3)
        self._quat = np.array([0.0, 0.0, 0.0, 1.0])
        self._v = np.zeros(6)  # the twist the target moves with (acceleration limited)
        self._posture: np.ndarray | None = None  # home posture; None: where the controller starts
        self._nullspace = np.zeros(7)  # the null-space target of the running controller
        self._grip = ProcessGripperWorker(
            gripper_factory or self.pp.libfranka.Gripper, host, libfranka_width, gripper or GripperConfig()
        )

    # ------------------------------------------------------------------ controller
    def filter_coeff(self, period_s: float) -> float:
        """panda-py's per-millisecond target filter coefficient for a tick of ``period_s``."""
        tau = self.smoothing_s if self.smoothing_s is not None else period_s
        return 1.0 - math.exp(-0.001 / tau) if tau > 0 else 1.0

    def _start(self, period_s: float) -> None:
        self._x = _as(self.panda.get_position(), 3)
        self._quat = _as(self.panda.get_orientation(), 4)
        posture = self._posture if self._posture is not None else _as(self.panda.q, 7)
        self._nullspace = posture
        self._v = np.zeros(6)
        self._ctrl = self._controller_factory(filter_coeff=self.filter_coeff(period_s))
        self.panda.start_controller(self._ctrl)
        self._ctrl.set_control(self._x, self._quat, self._nullspace)

    def _stop_controller(self) -> None:
        if self._ctrl is not None:
            self._ctrl = None
            self.panda.stop_controller()

    def send_twist(self, twist: np.ndarray, period_s: float, hold_s: float) -> None:
        """Advance the impedance target by one tick of ``twist`` (``hold_s`` is implicit)."""
        self.panda.raise_error()  # a reflex on panda-py's control thread surfaces here, once
        if self._ctrl is None:
            self._start(period_s)
        f = self.dynamics_factor
        cmd = np.asarray(twist[:6], dtype=np.float64)
        dv = cmd - self._v
        dv[:3] = limit_norm(dv[:3], f * self.limits.lin_accel * period_s)
        dv[3:] = limit_norm(dv[3:], f * self.limits.ang_accel * period_s)
        self._v = self._v + dv
        pos = _as(self.panda.get_position(), 3)
        quat = _as(self.panda.get_orientation(), 4)
        x = pos + limit_norm(self._x + self._v[:3] * period_s - pos, self.max_lag)
        qd = quat_mul(quat_exp(self._v[3:] * period_s), self._quat)
        qd /= np.linalg.norm(qd)
        ang = quat_angle(qd, quat)
        if ang > self.max_lag_rad:  # pushing against something: do not wind the target up
            qd = quat_slerp(quat, qd, self.max_lag_rad / ang)
        self._x, self._quat = x, qd
        self._ctrl.set_control(x, qd, self._nullspace)

    def stop(self) -> None:
        """Hold the measured pose (the controller keeps running until recover / home / close)."""
        if self._ctrl is not None:
            self._x = _as(self.panda.get_position(), 3)
            self._quat = _as(self.panda.get_orientation(), 4)
            self._v = np.zeros(6)
            self._ctrl.set_control(self._x, self._quat, self._nullspace)

    def settle(self) -> None:
        """Raise the error that ended panda-py's control thread, if one did (once)."""
        self.panda.raise_error()

    def halt(self) -> None:
        """Stop the controller: no new target reaches the arm."""
        self._stop_controller()

    def recover(self) -> None:
        """Stop the controller (libfranka refuses to read state during control), then recover.

        The caller has read the error being recovered from; one that arrives in between is
        logged here.
        """
        self._stop_controller()
        try:
            self.panda.raise_error()
        except RuntimeError as exc:
            log.warning("panda_py: the controller ended with %s", exc)
        self.panda.recover()

    def move_home(self, q: Sequence[float], should_stop: Callable[[], bool]) -> bool:
        """Joint motion to ``q`` with a stoppable controller; ``q`` is the null-space posture after."""
        self._stop_controller()
        target = np.asarray(q, dtype=np.float64).reshape(7).copy()
        self._posture = target
        q0 = _as(self.panda.q, 7)
        delta = target - q0
        duration = max(0.1, float(np.max(1.875 * np.abs(delta) / (self.dynamics_factor * _JOINT_SPEED))))
        self._ctrl = ctrl = self._joint_controller_factory()
        self.panda.start_controller(ctrl)
        t0 = self._now()
        try:
            while True:
                self.panda.raise_error()  # a reflex ends the homing here
                if should_stop():
                    self._hold(ctrl)
                    return False
                t = self._now() - t0
                pos, speed = _min_jerk(t / duration)
                ctrl.set_control(q0 + pos * delta, (speed / duration) * delta)
                if t >= duration and float(np.max(np.abs(_as(self.panda.q, 7) - target))) < _HOME_TOLERANCE:
                    return True
                if t > duration + 5.0:
                    raise RobotError("panda_py: homing did not reach the home pose within 5 s of its end")
                self._sleep(self.poll_s)
        finally:
            self._stop_controller()

    def _hold(self, ctrl: Any, timeout_s: float = 2.0) -> None:
        """Hold the measured joints until the arm stands (moves < 0.1 mrad per renewal)."""
        t_end = self._now() + timeout_s
        last = _as(self.panda.q, 7)
        while True:
            ctrl.set_control(last, np.zeros(7))
            self._sleep(self.poll_s)
            self.panda.raise_error()
            now_q = _as(self.panda.q, 7)
            if float(np.max(np.abs(now_q - last))) < 1e-4 or self._now() > t_end:
                return
            last = now_q

    # ------------------------------------------------------------------ state
    def read(self) -> PandaState:
        return PandaState(
            pos=_as(self.panda.get_position(), 3),
            quat=_as(self.panda.get_orientation(), 4),  # x y z w (panda-py's default order)
            q=_as(self.panda.q, 7),
            gripper_width=self._grip.status().width,
            ext_force=_as(self.panda.get_state().O_F_ext_hat_K, 6)[:3],
        )

    def stopping_distance(self, speed: float, period_s: float, hold_s: float) -> float:
        """How far the arm runs on after the last renewal: its lag behind the target.

        The lag is the target filter's time constant plus the spring's (~2 sqrt(m/K)) times
        the speed, bounded by the lag clamp, plus the one tick the target leads by.
        """
        tau = (self.smoothing_s if self.smoothing_s is not None else period_s) + 2.0 * math.sqrt(
            _EFFECTIVE_MASS / _STIFFNESS
        )
        return min(self.max_lag, speed * tau) + speed * period_s

    # ------------------------------------------------------------------ gripper
    def gripper(self, width: float, grasp: bool) -> None:
        self._grip.command(width, grasp)

    def gripper_status(self) -> GripperStatus:
        return self._grip.status()

    def close(self) -> None:
        try:
            self._stop_controller()
        finally:
            self._grip.close()
