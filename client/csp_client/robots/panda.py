"""A real Franka arm behind the robot interface, through franky-control or panda-python.

Both libraries are optional (the ``panda`` extra documents them) and imported only when a
backend is created, so the client installs and runs without them.

Design: every tick sends a *short* motion that ends by itself, renewed by the next tick, so
if this process dies or stalls the arm stops on its own instead of running on:

* :class:`FrankyBackend` (franky-control; FR3, and the Panda with the libfranka-0.9 wheels):
  ``robot.move(CartesianVelocityMotion(Twist(v, w), Duration(ms)), asynchronous=True)``.
  franky replans with Ruckig (velocity/acceleration/jerk limited) whenever a new motion
  preempts the running one; when ``duration`` (a few ticks) passes without a renewal it
  brings the arm to rest.
* :class:`PandaPyBackend` (panda-python, libfranka 0.9; the Panda): panda-py runs torque
  controllers in its own 1 kHz thread, so the twist is integrated into the target of its
  ``CartesianImpedance`` controller one tick ahead of the previous target (kept within
  ``max_lag`` of the measured pose). Without renewals the target stays put and the arm
  settles there, at most one tick's travel away.

Errors (reflexes, ``communication_constraints_violation``) are recovered automatically
(``recover_from_errors`` / ``recover``) up to ``max_recoveries`` times in a row, after which
:class:`~csp_client.robots.base.RobotError` ends the run. The gripper is driven on a worker
thread (libfranka gripper calls block for the whole motion): the action's gripper value
``g`` in [-1, 1] maps to a width of ``max_width * clip(0.5 - g, 0, 1)`` metres, the same
saturated mapping the sim uses, and a new move is sent only when the width changes by more
than ``gripper_deadband``. Observations follow the sim's keys: ``robot0_eef_pos`` (m, base
frame), ``robot0_eef_quat`` (x y z w), ``robot0_joint_pos`` (rad), ``robot0_gripper_qpos``
(half the width per finger, m).

Running on the real arm (see also ``docs`` in the report): a PREEMPT_RT kernel, the user in
a ``realtime`` group with rtprio 99 / memlock limits, the arm's brakes unlocked and FCI
activated in the Franka web UI (Desk), the workstation wired directly to the control box
(not the arm base), and the matching library build: franky-control for FR3 (pip), franky's
``libfranka_0-9-2`` wheels or panda-python built for libfranka 0.9 for a Panda on system
4.x. Start slow: ``--dynamics-factor 0.05`` and a tight ``--workspace``; keep the user stop
button in hand.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from .base import Robot, RobotError, StepResult

__all__ = [
    "FakePandaBackend",
    "FrankyBackend",
    "PandaBackend",
    "PandaPyBackend",
    "PandaRobot",
    "PandaState",
    "gripper_width",
    "make_backend",
]

MAX_WIDTH = 0.08  # Franka Hand stroke, m
# Conservative box in the robot base frame (m): in front of the robot, above the table.
DEFAULT_WORKSPACE = ((0.25, -0.35, 0.02), (0.75, 0.35, 0.60))


def gripper_width(command: float, max_width: float = MAX_WIDTH) -> float:
    """Gripper command in [-1, 1] (+1 = close) -> target width in metres."""
    return max_width * float(np.clip(0.5 - command, 0.0, 1.0))


@dataclass
class PandaState:
    pos: np.ndarray  # (3,) m
    quat: np.ndarray  # (4,) x y z w
    q: np.ndarray  # (7,) rad
    gripper_width: float  # m


class PandaBackend(Protocol):
    """What :class:`PandaRobot` needs from a Franka library."""

    name: str
    max_width: float

    def read(self) -> PandaState: ...

    def send_twist(self, twist: np.ndarray, duration_s: float) -> None: ...

    def stop(self) -> None: ...

    def recover(self) -> None: ...

    def move_home(self, q: Sequence[float]) -> None: ...

    def gripper_move(self, width: float) -> None: ...

    def gripper_read(self) -> float: ...

    def close(self) -> None: ...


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
    d = abs(float(np.dot(a, b)))
    return 2.0 * math.acos(min(1.0, d))


def quat_slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    if float(np.dot(a, b)) < 0:
        b = -b
    d = min(1.0, float(np.dot(a, b)))
    th = math.acos(d)
    if th < 1e-9:
        return a.copy()
    out = (math.sin((1 - t) * th) * a + math.sin(t * th) * b) / math.sin(th)
    return out / np.linalg.norm(out)


# ------------------------------------------------------------------ gripper thread
class GripperWorker:
    """Runs blocking gripper moves and width reads off the control thread (latest wins)."""

    def __init__(self, move, read, period_s: float = 0.1) -> None:
        self._move, self._read = move, read
        self._target: float | None = None
        self._cv = threading.Condition()
        self._closed = False
        self.width = math.nan
        self.errors = 0
        self.period_s = period_s
        self._t = threading.Thread(target=self._run, name="gripper", daemon=True)
        self._t.start()

    def move(self, width: float) -> None:
        with self._cv:
            self._target = width
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                if self._target is None and not self._closed:
                    self._cv.wait(self.period_s)
                if self._closed:
                    return
                target, self._target = self._target, None
            try:
                if target is not None:
                    self._move(target)
                self.width = float(self._read())
            except Exception:
                self.errors += 1

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._t.join(timeout=2.0)


# ------------------------------------------------------------------------ franky
class FrankyBackend:
    """franky-control (``import franky``); see the module doc.

    API used (checked against franky's README and python bindings): ``Robot(host)``,
    ``robot.relative_dynamics_factor``, ``robot.recover_from_errors()``,
    ``robot.move(motion, asynchronous=True)``, ``CartesianVelocityMotion(Twist(lin, ang),
    Duration(ms))``, ``CartesianVelocityStopMotion()``, ``JointMotion(q)``,
    ``robot.current_cartesian_state.pose.end_effector_pose.translation/.quaternion``
    (Eigen coefficient order x y z w), ``robot.current_joint_state.position``,
    ``Gripper(host).move(width, speed)`` / ``.width``, ``franky.ControlException``.
    """

    name = "franky"

    def __init__(
        self,
        host: str,
        *,
        dynamics_factor: float = 0.1,
        gripper_speed: float = 0.05,
        franky_module: Any = None,
    ) -> None:
        if franky_module is None:
            try:
                import franky as franky_module  # type: ignore[import-not-found, no-redef]
            except ImportError as exc:
                raise RobotError(
                    "the franky backend needs franky-control (pip install franky-control; for a Panda on "
                    "libfranka 0.9 use franky's libfranka_0-9-2 wheels)"
                ) from exc
        self.fr = franky_module
        self.robot = self.fr.Robot(host)
        self.robot.relative_dynamics_factor = dynamics_factor
        self.robot.recover_from_errors()
        self.gripper = self.fr.Gripper(host)
        self.gripper_speed = gripper_speed
        self.max_width = MAX_WIDTH
        self._grip = GripperWorker(
            lambda w: self.gripper.move(w, self.gripper_speed), lambda: self.gripper.width
        )

    def read(self) -> PandaState:
        pose = self.robot.current_cartesian_state.pose.end_effector_pose
        return PandaState(
            pos=np.asarray(pose.translation, dtype=np.float64).reshape(3),
            quat=np.asarray(pose.quaternion, dtype=np.float64).reshape(4),
            q=np.asarray(self.robot.current_joint_state.position, dtype=np.float64).reshape(7),
            gripper_width=self._grip.width,
        )

    def send_twist(self, twist: np.ndarray, duration_s: float) -> None:
        fr = self.fr
        motion = fr.CartesianVelocityMotion(
            fr.Twist([float(v) for v in twist[:3]], [float(v) for v in twist[3:6]]),
            fr.Duration(max(1, round(1000 * duration_s))),
        )
        self.robot.move(motion, asynchronous=True)

    def stop(self) -> None:
        self.robot.move(self.fr.CartesianVelocityStopMotion(), asynchronous=True)

    def recover(self) -> None:
        self.robot.recover_from_errors()

    def move_home(self, q: Sequence[float]) -> None:
        self.robot.move(self.fr.JointMotion([float(v) for v in q]))

    def gripper_move(self, width: float) -> None:
        self._grip.move(width)

    def gripper_read(self) -> float:
        return self._grip.width

    def close(self) -> None:
        self._grip.close()


# ---------------------------------------------------------------------- panda-py
class PandaPyBackend:
    """panda-python (``import panda_py``); see the module doc.

    API used (checked against panda-py's ``_core.pyi`` / ``libfranka.pyi`` stubs and
    examples): ``Panda(host)``, ``panda.recover()``, ``panda.raise_error()``,
    ``panda.start_controller(ctrl)``, ``panda.get_position()``, ``panda.get_orientation()``
    (x y z w by default), ``panda.q``, ``panda.move_to_joint_position(q)``,
    ``controllers.CartesianImpedance(filter_coeff=...)``, ``ctrl.set_control(pos, quat)``,
    ``libfranka.Gripper(host).move(width, speed)`` / ``.read_once().width``.
    """

    name = "panda_py"

    def __init__(
        self,
        host: str,
        *,
        max_lag: float = 0.02,
        max_lag_rad: float = 0.1,
        gripper_speed: float = 0.05,
        filter_coeff: float = 1.0,
        panda_py_module: Any = None,
    ) -> None:
        if panda_py_module is None:
            try:
                import panda_py as panda_py_module  # type: ignore[import-not-found, no-redef]
                import panda_py.controllers  # type: ignore[import-not-found]
                import panda_py.libfranka  # type: ignore[import-not-found]
            except ImportError as exc:
                raise RobotError(
                    "the panda_py backend needs panda-python (pip install panda-python)"
                ) from exc
        self.pp = panda_py_module
        self.panda = self.pp.Panda(host)
        self.panda.recover()
        self.gripper = self.pp.libfranka.Gripper(host)
        self.gripper_speed = gripper_speed
        self.max_lag = max_lag
        self.max_lag_rad = max_lag_rad
        self.max_width = MAX_WIDTH
        self._filter = filter_coeff
        self._ctrl = None
        self._x = np.zeros(3)
        self._quat = np.array([0.0, 0.0, 0.0, 1.0])
        self._grip = GripperWorker(
            lambda w: self.gripper.move(w, self.gripper_speed), lambda: self.gripper.read_once().width
        )

    def _start(self) -> None:
        self._x = np.asarray(self.panda.get_position(), dtype=np.float64).reshape(3).copy()
        self._quat = np.asarray(self.panda.get_orientation(), dtype=np.float64).reshape(4).copy()
        self._ctrl = self.pp.controllers.CartesianImpedance(filter_coeff=self._filter)
        self.panda.start_controller(self._ctrl)
        self._ctrl.set_control(self._x, self._quat)

    def read(self) -> PandaState:
        return PandaState(
            pos=np.asarray(self.panda.get_position(), dtype=np.float64).reshape(3),
            quat=np.asarray(self.panda.get_orientation(), dtype=np.float64).reshape(4),
            q=np.asarray(self.panda.q, dtype=np.float64).reshape(7),
            gripper_width=self._grip.width,
        )

    def send_twist(self, twist: np.ndarray, duration_s: float) -> None:
        self.panda.raise_error()  # surfaces a reflex from panda-py's control thread
        if self._ctrl is None:
            self._start()
        dt = duration_s
        pos = np.asarray(self.panda.get_position(), dtype=np.float64).reshape(3)
        quat = np.asarray(self.panda.get_orientation(), dtype=np.float64).reshape(4)
        x = self._x + np.asarray(twist[:3], dtype=np.float64) * dt
        lag = x - pos
        n = float(np.linalg.norm(lag))
        if n > self.max_lag:  # pushing against something: do not wind the target up
            x = pos + lag * (self.max_lag / n)
        qd = quat_mul(quat_exp(np.asarray(twist[3:6], dtype=np.float64) * dt), self._quat)
        qd /= np.linalg.norm(qd)
        ang = quat_angle(qd, quat)
        if ang > self.max_lag_rad:
            qd = quat_slerp(quat, qd, self.max_lag_rad / ang)
        self._x, self._quat = x, qd
        self._ctrl.set_control(x, qd)

    def stop(self) -> None:
        if self._ctrl is not None:
            self._x = np.asarray(self.panda.get_position(), dtype=np.float64).reshape(3).copy()
            self._quat = np.asarray(self.panda.get_orientation(), dtype=np.float64).reshape(4).copy()
            self._ctrl.set_control(self._x, self._quat)

    def recover(self) -> None:
        self.panda.recover()
        self._ctrl = None  # restarted from the measured pose on the next command

    def move_home(self, q: Sequence[float]) -> None:
        self._ctrl = None
        self.panda.move_to_joint_position(np.asarray(q, dtype=np.float64))

    def gripper_move(self, width: float) -> None:
        self._grip.move(width)

    def gripper_read(self) -> float:
        return self._grip.width

    def close(self) -> None:
        self._grip.close()
        if self._ctrl is not None:
            self.panda.stop_controller()
            self._ctrl = None


# ---------------------------------------------------------------------- fake
class FakePandaBackend:
    """A recording stand-in for tests and dry runs: integrates twists, logs every call.

    ``fail_at`` lists call numbers of ``send_twist`` that raise (to exercise recovery).
    """

    name = "fake"

    def __init__(self, fail_at: Sequence[int] = (), start: Sequence[float] = (0.45, 0.0, 0.3)) -> None:
        self.calls: list[tuple[str, tuple]] = []
        self.max_width = MAX_WIDTH
        self.pos = np.asarray(start, dtype=np.float64).copy()
        self.quat = np.array([1.0, 0.0, 0.0, 0.0])
        self.q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
        self.width = MAX_WIDTH
        self.fail_at = set(fail_at)
        self._n_twist = 0
        self.errored = False

    def read(self) -> PandaState:
        self.calls.append(("read", ()))
        return PandaState(self.pos.copy(), self.quat.copy(), self.q.copy(), self.width)

    def send_twist(self, twist: np.ndarray, duration_s: float) -> None:
        self._n_twist += 1
        self.calls.append(("send_twist", (np.asarray(twist, dtype=np.float64).copy(), float(duration_s))))
        if self._n_twist in self.fail_at:
            self.errored = True
            raise RuntimeError("fake reflex: cartesian_reflex")
        if self.errored:
            raise RuntimeError("robot is in error state; recover first")
        self.last_twist = np.asarray(twist, dtype=np.float64).copy()

    def advance(self, dt: float) -> None:
        if hasattr(self, "last_twist"):
            self.pos += self.last_twist[:3] * dt

    def stop(self) -> None:
        self.calls.append(("stop", ()))

    def recover(self) -> None:
        self.calls.append(("recover", ()))
        self.errored = False

    def move_home(self, q: Sequence[float]) -> None:
        self.calls.append(("move_home", (tuple(q),)))

    def gripper_move(self, width: float) -> None:
        self.calls.append(("gripper_move", (float(width),)))
        self.width = float(width)

    def gripper_read(self) -> float:
        return self.width

    def close(self) -> None:
        self.calls.append(("close", ()))

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]


def make_backend(kind: str, host: str, *, dynamics_factor: float = 0.1) -> PandaBackend:
    if kind == "franky":
        return FrankyBackend(host, dynamics_factor=dynamics_factor)
    if kind in ("panda_py", "panda-python", "panda-py"):
        return PandaPyBackend(host)
    if kind == "fake":
        return FakePandaBackend()
    raise ValueError(f"unknown panda backend {kind!r}; valid: franky, panda_py, fake")


# --------------------------------------------------------------------- the robot
class PandaRobot(Robot):
    """A Franka arm at ``control_hz`` through ``backend`` (see the module doc).

    Args:
        backend: a :class:`PandaBackend`.
        control_hz: the policy's control rate.
        motion_ticks: each motion lasts this many ticks unless renewed (>= 2, so one late
            tick does not stop the arm; small, so a dead client stops it quickly).
        max_steps: episode length (a real arm has no success signal of its own).
        home_q: joint configuration to move to at each reset (None: start where it is).
        max_recoveries: consecutive error recoveries before giving up.
        gripper_deadband: minimum width change (m) that sends a new gripper move.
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
        workspace: tuple[tuple[float, float, float], tuple[float, float, float]] | None = DEFAULT_WORKSPACE,
        instruction: str | None = None,
    ) -> None:
        if motion_ticks < 2:
            raise ValueError("motion_ticks must be >= 2")
        self.backend = backend
        self.dt = 1.0 / float(control_hz)
        self.motion_s = motion_ticks * self.dt
        self.max_steps = max_steps
        self.home_q = None if home_q is None else tuple(home_q)
        self.max_recoveries = max_recoveries
        self.gripper_deadband = gripper_deadband
        self.workspace = workspace
        self.instruction = instruction
        self._last_width: float | None = None
        self._failures = 0
        self.recoveries = 0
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
            else (self._last_width or self.backend.max_width)
        )
        return {
            "robot0_eef_pos": s.pos,
            "robot0_eef_quat": s.quat,
            "robot0_joint_pos": s.q,
            "robot0_gripper_qpos": np.array([w / 2.0, w / 2.0]),
        }

    def apply(self, action: np.ndarray) -> StepResult:
        try:
            self.backend.send_twist(action[:6], self.motion_s)
            self._failures = 0
        except Exception as exc:
            self._failures += 1
            if self._failures > self.max_recoveries:
                raise RobotError(f"{self.backend.name}: {exc} ({self._failures} failures in a row)") from exc
            self.backend.recover()  # the next tick's motion restarts from rest
            self.recoveries += 1
        width = gripper_width(float(action[6]), self.backend.max_width)
        if self._last_width is None or abs(width - self._last_width) > self.gripper_deadband:
            self.backend.gripper_move(width)
            self._last_width = width
        self.t += 1
        return StepResult(done=self.t >= self.max_steps)

    def stop(self) -> None:
        try:
            self.backend.stop()
        except Exception:
            self.backend.recover()

    def close(self) -> None:
        self.backend.close()
