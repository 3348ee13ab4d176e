"""What every Franka backend shares: state, the backend interface, limits, gripper types, math.

This module imports nothing from its sibling modules but :mod:`.joints` (the joint limits,
which import nothing), and they import only from these two (never from the package
``__init__`` or from :mod:`.robot`). That is what keeps the package free of
import cycles: :mod:`.robot` builds backends, the backends need :class:`PandaState` and the
quaternion helpers, so those live here rather than next to :class:`~.robot.PandaRobot`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .joints import JointLimits

__all__ = [
    "DEFAULT_WORKSPACE",
    "FRANKY_LIMITS",
    "MAX_WIDTH",
    "CartesianLimits",
    "CollisionThresholds",
    "GripperConfig",
    "GripperStatus",
    "PandaBackend",
    "PandaState",
    "braking_distance",
    "gripper_width",
    "limit_norm",
    "max_speed_within",
    "quat_angle",
    "quat_exp",
    "quat_mul",
    "quat_slerp",
]

MAX_WIDTH = 0.08  # Franka Hand stroke, m
# Conservative box in the robot base frame (m): in front of the robot, above the table.
DEFAULT_WORKSPACE = ((0.25, -0.35, 0.02), (0.75, 0.35, 0.60))


@dataclass(frozen=True)
class CartesianLimits:
    """Cartesian acceleration and jerk limits of the arm (before the dynamics factor)."""

    lin_accel: float  # m/s^2
    lin_jerk: float  # m/s^3
    ang_accel: float  # rad/s^2
    ang_jerk: float  # rad/s^3


#: franky 2.0.0's defaults (``Robot.translation_acceleration_limit`` etc. of the PyPI wheel, the
#: FR3's Cartesian limits; older builds had 9 m/s^2 and 4500 m/s^3): the panda_py backend uses
#: the same numbers, so ``--dynamics-factor`` means one thing on both.
FRANKY_LIMITS = CartesianLimits(lin_accel=13.0, lin_jerk=6500.0, ang_accel=25.0, ang_jerk=12500.0)


@dataclass(frozen=True)
class CollisionThresholds:
    """libfranka's collision behaviour, set explicitly by both backends (franky's meaning).

    franky's ``Robot(default_torque_threshold=20, default_force_threshold=30)`` calls
    ``setCollisionBehavior`` with each value as both the lower (contact reported) and the
    upper (reflex) threshold, for every joint (Nm) and every Cartesian axis (N). panda-py
    sets none, so an arm kept whatever the last program left; the panda_py backend now sets
    these, and the franky backend sets them too, so ``--collision-force`` means one thing.
    """

    torque: float = 20.0  # Nm, every joint
    force: float = 30.0  # N (and Nm about the axes), every Cartesian axis

    def __post_init__(self) -> None:
        if not (self.torque > 0 and self.force > 0 and math.isfinite(self.torque + self.force)):
            raise ValueError("collision thresholds must be positive and finite")

    def torques(self) -> list[float]:
        return [float(self.torque)] * 7

    def forces(self) -> list[float]:
        return [float(self.force)] * 6


def gripper_width(command: float, max_width: float = MAX_WIDTH) -> float:
    """Gripper command in [-1, 1] (+1 = close) -> target width in metres (the sim's mapping)."""
    return max_width * float(np.clip(0.5 - command, 0.0, 1.0))


@dataclass
class PandaState:
    """One reading of the arm; the gripper width comes from the gripper worker's cache."""

    pos: np.ndarray  # (3,) m, base frame
    quat: np.ndarray  # (4,) x y z w
    q: np.ndarray  # (7,) rad
    gripper_width: float  # m; nan before the first gripper reading
    #: (3,) N: libfranka's ``O_F_ext_hat_K[:3]``, the force the hand applies to the world (base
    #: frame; franky's ``Robot.state``, panda-py's ``Panda.get_state()``); NaN when unknown.
    ext_force: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))


@dataclass(frozen=True)
class GripperConfig:
    """How gripper commands become libfranka calls.

    Closing commands are grasps (``grasp(width, speed, force, epsilon_inner, epsilon_outer)``)
    so the hand holds the object with ``force`` instead of merely being position-controlled
    to a width it cannot reach; opening commands are plain ``move(width, speed)``. libfranka
    judges a grasp by the window ``width - epsilon_inner < d < width + epsilon_outer`` on the
    final finger distance ``d``; a hand that closes on nothing ends at ``d ~ width``, inside
    any window, so a grasp also counts as failed when ``d - width < min_object_width``.
    """

    speed: float = 0.05  # m/s
    force: float = 20.0  # N
    epsilon_inner: float = 0.005  # m
    epsilon_outer: float = MAX_WIDTH  # m: any object up to the full stroke
    min_object_width: float = 0.002  # m


@dataclass(frozen=True)
class GripperStatus:
    """What the control thread knows about the gripper, without ever waiting for it.

    ``width`` is the reading taken after the last finished move or grasp; while one is
    running it is extrapolated from the previous reading at the commanded finger speed
    (``measured`` is then False), so observations move smoothly instead of jumping once the
    slow libfranka read returns.
    """

    width: float  # m, nan before the first reading
    measured: bool
    target: float | None
    busy: bool
    grasped: bool | None  # the last grasp held an object (None: no grasp yet)
    failed_grasps: int
    errors: int
    last_error: str | None = None


class PandaBackend(Protocol):
    """What :class:`~.robot.PandaRobot` needs from a Franka library.

    ``send_twist`` gets the tick period and the expiry separately: the period is how far a
    twist carries the arm per renewal, the expiry (``hold_s``) how long a motion runs on
    without one. Mixing them up moved the panda_py arm three times faster than commanded.

    Errors are the library's own exceptions, raised as they come (``send_twist``,
    ``settle``, ``move_home``); :class:`~.robot.PandaRobot` reads them
    (:func:`~.arm_errors.classify`) and decides: a sticky fault, or ``recover``.
    ``settle`` waits for the running motion to end and raises what ended it; ``halt`` ends
    control without sending a motion (after a reflex the arm has stopped by itself).
    ``move_home`` returns False when ``should_stop()`` became true first (the arm then stands
    where it was stopped); it polls ``should_stop`` while the arm moves.
    """

    name: str
    max_width: float
    joint_limits: JointLimits
    #: m/s^2: how fast a commanded linear velocity is reached (the dynamics factor times the
    #: arm's limit), for the client's contact guard.
    lin_accel: float

    def read(self) -> PandaState: ...

    def send_twist(self, twist: np.ndarray, period_s: float, hold_s: float) -> None: ...

    def stop(self) -> None: ...

    def settle(self) -> None: ...

    def halt(self) -> None: ...

    def recover(self) -> None: ...

    def move_home(self, q: Sequence[float], should_stop: Callable[[], bool]) -> bool: ...

    def gripper(self, width: float, grasp: bool) -> None: ...

    def gripper_status(self) -> GripperStatus: ...

    def stopping_distance(self, speed: float, period_s: float, hold_s: float) -> float: ...

    def close(self) -> None: ...


# ------------------------------------------------------------------- stopping distance
def braking_distance(speed: float, accel: float, jerk: float) -> float:
    """Distance (m) to brake from ``speed`` with a jerk-limited trapezoidal deceleration.

    The deceleration ramps up in ``accel / jerk`` seconds, so braking takes
    ``speed / accel + accel / jerk`` seconds at an average of half the speed.
    """
    if speed <= 0.0:
        return 0.0
    return 0.5 * speed * (speed / accel + accel / jerk)


def max_speed_within(
    distance_of: Callable[[float], float], budget: float, *, top: float = 3.0, iters: int = 60
) -> float:
    """Largest speed whose stopping distance ``distance_of(v)`` stays within ``budget`` (m).

    ``distance_of`` must grow with the speed; returns ``inf`` when even ``top`` (franky's
    Cartesian velocity limit) stops within the budget, so no cap is needed.
    """
    if distance_of(top) <= budget:
        return math.inf
    lo, hi = 0.0, top
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if distance_of(mid) <= budget:
            lo = mid
        else:
            hi = mid
    return lo


# ------------------------------------------------------------------- quaternions
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of x y z w quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) -> unit quaternion x y z w."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = rotvec / angle
    s = math.sin(angle / 2)
    return np.array([axis[0] * s, axis[1] * s, axis[2] * s, math.cos(angle / 2)])


def quat_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) of the rotation between two unit quaternions."""
    d = abs(float(np.dot(a, b)))
    return 2.0 * math.acos(min(1.0, d))


def quat_slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation from ``a`` (t = 0) to ``b`` (t = 1) along the short arc."""
    if float(np.dot(a, b)) < 0:
        b = -b
    d = min(1.0, float(np.dot(a, b)))
    th = math.acos(d)
    if th < 1e-9:
        return a.copy()
    out = (math.sin((1 - t) * th) * a + math.sin(t * th) * b) / math.sin(th)
    return out / np.linalg.norm(out)


def limit_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` scaled down to norm ``limit`` if longer (direction kept)."""
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v
