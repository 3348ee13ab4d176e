"""A library-free stand-in backend: ``--panda-backend fake`` dry runs and robot-level tests.

It needs neither franky nor panda-python, records every call, and integrates the last twist
when told to (:meth:`FakePandaBackend.advance`). It does not model either library's rules;
the tests that check those run the real backends against fakes of only the objects that
need an arm (``tests/support/franka_fakes.py``). Its errors carry libfranka's messages
(a reflex by default, ``communication_constraints_violation`` with ``error=``), so
:class:`~.robot.PandaRobot` reads them as it reads the real ones.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from .common import FRANKY_LIMITS, MAX_WIDTH, GripperStatus, PandaState, braking_distance
from .joints import COMMON_LIMITS

REFLEX = 'libfranka: Move command aborted: motion aborted by reflex! ["cartesian_reflex"]'
REJECTED = 'libfranka: Move command rejected: command not possible in the current mode ("Reflex")!'
COMMUNICATION = (
    'libfranka: Move command aborted: motion aborted by reflex! ["communication_constraints_violation"]'
)

__all__ = ["FakePandaBackend"]


class FakePandaBackend:
    """A recording stand-in (see the module doc).

    ``fail_at`` lists call numbers of ``send_twist`` that raise ``RuntimeError(error)`` (to
    exercise faults and recovery); after one, every call raises until :meth:`recover`, as a
    reflex does. ``follow``: each accepted twist moves the hand by one period at once, as a
    free arm would (``--panda-backend fake`` dry runs; a hand that never moved would look
    held back to the contact guard and end the run in a contact fault); otherwise the hand
    moves only on :meth:`advance`.
    """

    name = "fake"

    def __init__(
        self,
        fail_at: Sequence[int] = (),
        start: Sequence[float] = (0.45, 0.0, 0.3),
        dynamics_factor: float = 0.1,
        error: str = REFLEX,
        follow: bool = False,
    ) -> None:
        self.follow = follow
        self.joint_limits = COMMON_LIMITS
        self.error = error
        self.calls: list[tuple[str, tuple]] = []
        self.max_width = MAX_WIDTH
        self.dynamics_factor = float(dynamics_factor)
        self.lin_accel = self.dynamics_factor * FRANKY_LIMITS.lin_accel
        self.pos = np.asarray(start, dtype=np.float64).copy()
        self.quat = np.array([1.0, 0.0, 0.0, 0.0])  # x y z w: pointing down
        self.q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
        self.width = MAX_WIDTH
        self.failed_grasps = 0
        self.fail_at = set(fail_at)
        self._n_twist = 0
        self.errored = False
        self.last_twist = np.zeros(6)

    def read(self) -> PandaState:
        self.calls.append(("read", ()))
        return PandaState(self.pos.copy(), self.quat.copy(), self.q.copy(), self.width)

    def send_twist(self, twist: np.ndarray, period_s: float, hold_s: float) -> None:
        self._n_twist += 1
        twist = np.asarray(twist, dtype=np.float64).copy()
        self.calls.append(("send_twist", (twist, float(period_s), float(hold_s))))
        if self._n_twist in self.fail_at:
            self.errored = True
            raise RuntimeError(self.error)
        if self.errored:
            raise RuntimeError(REJECTED)
        self.last_twist = twist
        if self.follow:
            self.pos += twist[:3] * float(period_s)

    def advance(self, dt: float) -> None:
        """Move by the last twist for ``dt`` seconds (tests drive the clock)."""
        self.pos += self.last_twist[:3] * dt

    def stop(self) -> None:
        self.calls.append(("stop", ()))
        self.last_twist = np.zeros(6)

    def settle(self) -> None:
        self.calls.append(("settle", ()))

    def halt(self) -> None:
        self.calls.append(("halt", ()))
        self.last_twist = np.zeros(6)

    def recover(self) -> None:
        self.calls.append(("recover", ()))
        self.errored = False

    def move_home(self, q: Sequence[float], should_stop: Callable[[], bool]) -> bool:
        self.calls.append(("move_home", (tuple(q),)))
        if should_stop():
            return False
        self.q = np.asarray(q, dtype=np.float64).copy()
        return True

    def gripper(self, width: float, grasp: bool) -> None:
        self.calls.append(("gripper", (float(width), bool(grasp))))
        self.width = float(width)

    def gripper_status(self) -> GripperStatus:
        return GripperStatus(self.width, True, self.width, False, None, self.failed_grasps, 0)

    def stopping_distance(self, speed: float, period_s: float, hold_s: float) -> float:
        """franky's model (hold, then a jerk-limited ramp), so dry runs get the same speed cap."""
        f, lim = self.dynamics_factor, FRANKY_LIMITS
        return speed * hold_s + braking_distance(speed, f * lim.lin_accel, f * lim.lin_jerk)

    def close(self) -> None:
        self.calls.append(("close", ()))

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]
