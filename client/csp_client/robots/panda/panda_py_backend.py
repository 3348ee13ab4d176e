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
  rethrows it once on the next renewal. ``panda.recover()`` reads the robot state, which
  libfranka refuses while a controller runs, so :meth:`recover` stops the controller first.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..base import RobotError
from .common import (
    FRANKY_LIMITS,
    MAX_WIDTH,
    CartesianLimits,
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

__all__ = ["PandaPyBackend", "import_panda_py"]

log = logging.getLogger(__name__)

#: panda-py's default Cartesian stiffness (N/m) and an effective end-effector mass (kg) for
#: estimating how far the arm lags the target: the time constant of a critically damped
#: spring is about 2 * sqrt(m / K) (~0.14 s).
_STIFFNESS = 600.0
_EFFECTIVE_MASS = 3.0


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
        panda_factory, gripper_factory, controller_factory: ``panda_py.Panda``,
            ``panda_py.libfranka.Gripper`` and ``panda_py.controllers.CartesianImpedance`` by
            default. Tests fake the first two (they need an arm); the gripper factory is
            called in the gripper process, so it must be picklable.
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
        panda_factory: Callable[[str], Any] | None = None,
        gripper_factory: Callable[[str], Any] | None = None,
        controller_factory: Callable[..., Any] | None = None,
    ) -> None:
        if not 0.0 < dynamics_factor <= 1.0:
            raise ValueError("dynamics_factor must be in (0, 1]")
        self.pp = import_panda_py()
        self.dynamics_factor = float(dynamics_factor)
        self.max_lag = float(max_lag)
        self.max_lag_rad = float(max_lag_rad)
        self.smoothing_s = smoothing_s
        self.limits = limits
        self.max_width = MAX_WIDTH
        self._controller_factory = controller_factory or self.pp.controllers.CartesianImpedance
        self.panda = (panda_factory or self.pp.Panda)(host)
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

    def recover(self) -> None:
        """Stop the controller (libfranka refuses to read state during control), then recover."""
        self._stop_controller()
        try:
            self.panda.raise_error()  # drop the stale error: it is what we recover from
        except RuntimeError as exc:
            log.warning("panda_py: the controller ended with %s", exc)
        self.panda.recover()

    def move_home(self, q: Sequence[float]) -> None:
        """Joint motion to ``q``; ``q`` is the null-space posture from then on."""
        self._stop_controller()
        self._posture = np.asarray(q, dtype=np.float64).reshape(7).copy()
        if not self.panda.move_to_joint_position(self._posture, speed_factor=self.dynamics_factor):
            log.warning("panda_py: homing ended away from the home posture")

    # ------------------------------------------------------------------ state
    def read(self) -> PandaState:
        return PandaState(
            pos=_as(self.panda.get_position(), 3),
            quat=_as(self.panda.get_orientation(), 4),  # x y z w (panda-py's default order)
            q=_as(self.panda.q, 7),
            gripper_width=self._grip.status().width,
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
