"""Fakes of the only franky / panda-python objects that need an arm (checked: test_client_panda_fakes.py).

Only ``franky.Robot``, ``franky.Gripper``, ``panda_py.Panda`` and ``panda_py.libfranka.Gripper``
are faked; every motion, twist, duration, state and controller the backends build is the
library's own class (the fakes read them back: a franky fake runs the real motion's
waypoints, the panda-py fake follows the real controller subclass's targets). The fakes
behave like the real objects where the backends depend on it (read from franky 2.0's
``robot.hpp`` / ``cartesian_velocity_motion.cpp`` and panda-py 1.1's ``panda.cpp``):

* franky: the control signal type cannot change while a motion runs
  (``InvalidMotionTypeException``); an exception in an asynchronous motion is stored and
  rethrown by the next ``move`` / ``join_motion`` once the motion has ended; libfranka's
  error recovery is refused during control (``InvalidOperationException``); a
  ``CartesianVelocityMotion`` holds its target for at most its duration, then ramps to zero
  and holds 50 ms; speed changes are limited by the dynamics factor times 9 m/s^2;
* panda-py: ``recover()`` reads the state, which libfranka refuses while a controller runs
  (``RuntimeError``); a reflex ends the control thread and ``raise_error()`` rethrows it
  once; the arm follows the controller's 1 kHz-filtered target like a critically damped
  spring; ``move_to_joint_position`` stops the running controller;
* grippers: moves block for the finger travel; a width read blocks ~0.1 s, releasing the GIL
  in franky (its bindings' ``gil_scoped_release``) and holding it in panda-py
  (``read_once`` has no call guard), which is what stalls a control thread.

What the arm meets (issue 22), the same on both fakes:

* a **wall** (``wall_x``: a plane the hand pushes into along +x, ``wall_stiffness`` N/m):
  the contact force is the stiffness times the penetration, and above the arm's upper force
  threshold (``set_collision_behavior``; franky's constructor sets 30 N, an arm driven by
  panda-py keeps what the last program left, ``leftover_force``) the motion ends in
  libfranka's ``cartesian_reflex``;
* a **user stop** (:meth:`press_user_stop` / :meth:`release_user_stop`): a running motion
  ends with ``User Stop pressed!``, a motion sent while it is held is rejected in mode
  ``"User stopped"``, and once released the arm takes motions again without any recovery
  (which is why the client must not resume by itself);
* **real-time priority**: with ``realtime=True`` the constructor puts the creating thread on
  ``SCHED_FIFO`` as libfranka does (the policy is real, so threads started from it inherit
  it); without CAP_SYS_NICE on ``SCHED_BATCH`` instead (:func:`marker_policy`), which is
  inherited the same way. :func:`restore_policy` puts the thread back;
* franky 2.0.0's Cartesian limits (13 m/s^2, 6500 m/s^3, 25 rad/s^2, 12500 rad/s^3).

Time comes from a clock object: :class:`ManualClock` for exact unit tests, the monotonic
clock for runs of the real control loop. ``tests/test_client_panda_fakes.py`` checks the fakes
themselves: same call signatures as the real classes, and the behaviours above.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import functools
import importlib
import importlib.metadata
import json
import math
import os
import threading
import time
import types
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest


def require(module: str, dist: str) -> Any:
    """``module``, skipping when its distribution is not installed; when it is (the ``[panda]``
    or ``[dev]`` extra), a wheel that does not import fails the tests instead of skipping them."""
    try:
        importlib.metadata.distribution(dist)
    except importlib.metadata.PackageNotFoundError:
        return pytest.importorskip(module, reason=f"{dist} is not installed")
    return importlib.import_module(module)


franky = require("franky", "franky-control")
require("panda_py", "panda-python")
import panda_py.constants  # noqa: E402
import panda_py.controllers  # noqa: E402
import panda_py.libfranka  # noqa: E402

from csp_client.robots.panda.common import quat_exp, quat_mul, quat_slerp  # noqa: E402

HOME_Q = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
MAX_WIDTH = 0.08
INVALID_OPERATION = (
    "libfranka robot: Cannot perform this operation while another control or motion loop is running."
)

# ------------------------------------------------------------------------------ clocks


class RealClock:
    """The monotonic clock; ``sleep`` really sleeps."""

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        time.sleep(max(0.0, seconds))


class ManualClock:
    """A clock that moves only when told to; ``sleep`` advances it."""

    def __init__(self, t0: float = 100.0) -> None:
        self.t = float(t0)

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += max(0.0, seconds)

    advance = sleep


REFLEX_MESSAGE = 'libfranka: Move command aborted: motion aborted by reflex! ["cartesian_reflex"]'
USER_STOP_PRESSED = "libfranka: Move command aborted: User Stop pressed!"
USER_STOPPED_MODE = (
    'libfranka: Move command rejected: command not possible in the current mode ("User stopped")!'
)


def can_be_realtime() -> bool:
    """Whether this process may put a thread on SCHED_FIFO (CAP_SYS_NICE or an rtprio limit)."""
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (PermissionError, OSError, AttributeError):
        return False
    os.sched_setscheduler(0, old[0], old[1])
    return True


def marker_policy() -> int:
    """The policy the fakes put the robot's creating thread on: ``SCHED_FIFO`` as libfranka does
    where this process may (CAP_SYS_NICE), else ``SCHED_BATCH``: any process may set it, threads
    inherit it the same way, and a thread may leave it without privilege, so the tests that
    every client thread ends on ``SCHED_OTHER`` run without privilege too (CI as non-root).
    ``CSP_FAKE_RT_POLICY=batch`` forces the stand-in where FIFO would be allowed."""
    if os.environ.get("CSP_FAKE_RT_POLICY") == "batch" or not can_be_realtime():
        return os.SCHED_BATCH
    return os.SCHED_FIFO


def become_realtime() -> int:
    """What libfranka does to the thread that creates the robot: :func:`marker_policy` (FIFO at
    priority 1 here, the maximum in libfranka; the policy is what the tests check). Returns the
    thread's id."""
    policy = marker_policy()
    os.sched_setscheduler(0, policy, os.sched_param(1 if policy == os.SCHED_FIFO else 0))
    return threading.get_native_id()


@contextlib.contextmanager
def restore_policy() -> Any:
    """Put the calling thread back on SCHED_OTHER afterwards (a test's FIFO must not leak)."""
    try:
        yield
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


class FakeRobotState:
    """What the backends read of libfranka's ``RobotState`` (neither library lets Python build one):
    ``O_F_ext_hat_K``, read-only, the estimated external wrench in the base frame, positive
    for the force the robot applies to the world (libfranka's docstring). franky returns it
    as a (6,) ndarray, panda-py's ``libfranka.RobotState`` as a list of 6 floats."""

    def __init__(self, wrench: Any) -> None:
        self._wrench = wrench

    @property
    def O_F_ext_hat_K(self) -> Any:
        return self._wrench


class _Contact:
    """A wall at ``x = wall_x`` (None: no wall): the force the hand pushes it with.

    ``bias`` (3,) N is added to what the arm's estimate reads, as an unmodelled payload does
    (a held 1 kg object reads about +9.8 N along z: the hand holds it up)."""

    def __init__(self, wall_x: float | None, stiffness: float, bias: Any = (0.0, 0.0, 0.0)) -> None:
        self.wall_x = wall_x
        self.stiffness = stiffness
        self.bias = np.asarray(bias, dtype=np.float64).reshape(3)
        self.max_force = 0.0

    def force(self, x: float) -> float:
        if self.wall_x is None or x <= self.wall_x:
            return 0.0
        f = self.stiffness * (x - self.wall_x)
        self.max_force = max(self.max_force, f)
        return f

    def wrench(self, x: float) -> np.ndarray:
        """libfranka's ``O_F_ext_hat_K`` at hand position ``x``: the wall's push back, felt as the
        hand's push on it (+x), plus the bias; no moments."""
        out = np.zeros(6)
        out[0] = self.force(x)
        out[:3] += self.bias
        return out


_LIBC = ctypes.PyDLL(None)  # a PyDLL call keeps the GIL, like a binding without a call guard


def hold_gil(seconds: float) -> None:
    """Block for ``seconds`` without releasing the GIL (what ``read_once`` does)."""
    _LIBC.usleep(int(seconds * 1e6))


def _mat_to_quat(r: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> x y z w."""
    w = math.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2.0
    x = math.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2.0
    y = math.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2.0
    z = math.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2.0
    x = math.copysign(x, r[2, 1] - r[1, 2])
    y = math.copysign(y, r[0, 2] - r[2, 0])
    z = math.copysign(z, r[1, 0] - r[0, 1])
    q = np.array([x, y, z, w])
    return q / np.linalg.norm(q)


# ------------------------------------------------------------------------------ franky.Robot


class _Limit:
    """Like ``franky.DoubleDynamicsLimit``: ``get()`` the current value, ``max`` Franka's."""

    def __init__(self, value: float) -> None:
        self.max = value
        self._value = value

    def get(self) -> float:
        return self._value


@dataclasses.dataclass
class _Waypoint:
    target: np.ndarray  # (6,) twist, or (7,) joint target
    hold_s: float
    max_total_s: float | None


@dataclasses.dataclass
class _Run:
    kind: str
    waypoints: list[_Waypoint]
    accel: np.ndarray  # (6,) per-axis acceleration limit of this motion
    t_wp: float
    idx: int = 0
    t_reached: float | None = None
    q_from: np.ndarray | None = None
    t_end: float = 0.0


def _signal_type(motion: Any) -> str:
    """The control signal type of a real franky motion (TypeError for anything else)."""
    for base, kind in (
        (franky.BaseCartesianVelocityMotion, "cartesian_velocity"),
        (franky.BaseJointPositionMotion, "joint_position"),
        (franky.BaseCartesianPoseMotion, "cartesian_pose"),
        (franky.BaseJointVelocityMotion, "joint_velocity"),
        (franky.BaseTorqueMotion, "torque"),
    ):
        if isinstance(motion, base):
            return kind
    raise TypeError(f"move(): incompatible function arguments: {type(motion).__name__}")


def _twist6(robot_velocity: Any) -> np.ndarray:
    tw = robot_velocity.end_effector_twist
    return np.concatenate([np.asarray(tw.linear, float).reshape(3), np.asarray(tw.angular, float).reshape(3)])


class FakeFrankyRobot:
    """``franky.Robot`` without an arm (see the module doc).

    A point in Cartesian space driven by the real motions' waypoints at 1 kHz; joint motions
    interpolate ``q`` and, there being no kinematics, bring the hand back to its start pose.
    ``reflex_at`` (clock time) makes the running motion end in a reflex; ``wall_x`` puts a
    wall in front of the hand; :meth:`press_user_stop` is the user stop.
    """

    def __init__(
        self,
        fci_hostname: str,
        *,
        clock: Any = None,
        start: tuple[float, float, float] = (0.45, 0.0, 0.3),
        q0: tuple[float, ...] = HOME_Q,
        joint_speed: float = 2.0,
        wall_x: float | None = None,
        wall_stiffness: float = 20000.0,
        hold_stiffness: float = 12000.0,
        force_bias: Any = (0.0, 0.0, 0.0),
        realtime: bool = False,
    ) -> None:
        self.fci_hostname = fci_hostname
        #: N/m: how stiffly libfranka's own controller holds the hand on the commanded pose
        #: (its default joint impedance, ~3000 Nm/rad, seen ~0.5 m out): a wall holds the
        #: measured hand back between the two springs while the commanded pose runs on.
        self.hold_stiffness = hold_stiffness
        self.realtime_thread = become_realtime() if realtime else None
        self.contact = _Contact(wall_x, wall_stiffness, force_bias)
        self.force_threshold = 30.0  # franky's Robot(default_force_threshold=30)
        self.torque_threshold = 20.0
        self.user_stopped = False
        self.clock = clock or RealClock()
        self._start = np.asarray(start, dtype=np.float64)
        self.pos = self._start.copy()
        self.cmd = self.pos.copy()  # the commanded position the motion generator integrates
        self.quat = np.array([1.0, 0.0, 0.0, 0.0])  # x y z w: the hand pointing down
        self.q = np.asarray(q0, dtype=np.float64).copy()
        self.vel = np.zeros(6)
        self.joint_speed = joint_speed
        self._rdf = franky.RelativeDynamicsFactor(1.0)
        self.translation_acceleration_limit = _Limit(13.0)  # franky 2.0.0's wheel (FR3)
        self.translation_jerk_limit = _Limit(6500.0)
        self.rotation_acceleration_limit = _Limit(25.0)
        self.rotation_jerk_limit = _Limit(12500.0)
        self._run: _Run | None = None
        self._exception: BaseException | None = None
        self._errors = False
        self._t = self.clock.now()
        self.reflex_at: float | None = None
        self.qd = np.zeros(7)
        self.log: list[tuple[float, str, Any]] = []
        self.motions: list[tuple[Any, bool]] = []  # (the real motion object, asynchronous)
        self.trace: list[tuple[float, float]] = []  # (t, x) every simulated millisecond

    # ---------------------------------------------------------------- properties
    @property
    def relative_dynamics_factor(self) -> Any:
        return self._rdf

    @relative_dynamics_factor.setter
    def relative_dynamics_factor(self, value: Any) -> None:
        self._rdf = (
            value
            if isinstance(value, franky.RelativeDynamicsFactor)
            else franky.RelativeDynamicsFactor(value)
        )

    @property
    def has_errors(self) -> bool:
        return self._errors

    @property
    def is_in_control(self) -> bool:
        self._advance()
        return self._run is not None

    @property
    def current_cartesian_state(self) -> Any:
        self._advance()
        return franky.CartesianState(franky.RobotPose(franky.Affine(self.pos.copy(), self.quat.copy())))

    @property
    def current_joint_state(self) -> Any:
        self._advance()
        return franky.JointState(self.q.copy())

    @property
    def state(self) -> FakeRobotState:
        """``Robot.state``: the external force as an ndarray (6,), as franky returns it."""
        self._advance()
        return FakeRobotState(self.contact.wrench(float(self.pos[0])))

    # ---------------------------------------------------------------- simulation
    def _plan(self, motion: Any, kind: str) -> _Run:
        now = self._t
        if kind == "cartesian_velocity":
            f = self._rdf.acceleration * motion.relative_dynamics_factor.acceleration
            if hasattr(motion, "waypoints"):
                wps = [
                    _Waypoint(
                        _twist6(w.target),
                        w.hold_target_duration.to_sec(),
                        None if w.max_total_duration is None else w.max_total_duration.to_sec(),
                    )
                    for w in motion.waypoints
                ]
            else:  # CartesianVelocityStopMotion: zero velocity, held 50 ms (franky's StopMotion)
                wps = [_Waypoint(np.zeros(6), 0.05, None)]
            lim = np.array(
                [self.translation_acceleration_limit.get()] * 3 + [self.rotation_acceleration_limit.get()] * 3
            )
            return _Run(kind, wps, f * lim, now)
        if kind == "joint_position" and isinstance(motion, franky.JointStopMotion):
            brake = 0.1  # s: the joints ramp down from their speed, covering half of it
            target = self.q + 0.5 * brake * self.qd
            return _Run(
                kind,
                [_Waypoint(target, 0.0, None)],
                np.zeros(6),
                now,
                q_from=self.q.copy(),
                t_end=now + brake,
            )
        if kind == "joint_position":
            target = np.asarray(motion.target.position, dtype=np.float64)
            speed = self.joint_speed * self._rdf.velocity * motion.relative_dynamics_factor.velocity
            dur = float(np.max(np.abs(target - self.q))) / speed
            return _Run(
                kind, [_Waypoint(target, 0.0, None)], np.zeros(6), now, q_from=self.q.copy(), t_end=now + dur
            )
        raise TypeError(f"the fake runs velocity and joint motions only, not {kind}")

    def _fail(self, reason: str) -> None:
        self._run = None
        self.vel[:] = 0.0
        self.qd[:] = 0.0
        self._errors = True
        self._exception = franky.ControlException(
            f'libfranka: Move command aborted: motion aborted by reflex! ["{reason}"]'
        )
        self.log.append((self._t, "reflex", reason))

    def press_user_stop(self) -> None:
        """The user stop: the running motion ends at once; motions are refused while held."""
        self._advance()
        self.user_stopped = True
        self.log.append((self._t, "user_stop", None))
        if self._run is not None:
            self._run = None
            self.vel[:] = 0.0
            self.qd[:] = 0.0
            self._exception = franky.ControlException(USER_STOP_PRESSED)

    def release_user_stop(self) -> None:
        """Released: the arm is idle, without errors, and takes the next motion."""
        self._advance()
        self.user_stopped = False
        self.log.append((self._t, "user_stop_released", None))

    def _step(self, h: float) -> None:
        run = self._run
        assert run is not None
        t1 = self._t + h
        if self.reflex_at is not None and t1 >= self.reflex_at:
            self.reflex_at = None
            self._fail("cartesian_reflex")
            return
        if run.kind == "joint_position":
            target = run.waypoints[0].target
            if t1 >= run.t_end:
                self.q = target.copy()
                self.qd[:] = 0.0
                self.pos, self.quat = self._start.copy(), np.array([1.0, 0.0, 0.0, 0.0])
                self.cmd = self.pos.copy()
                self._run = None
            else:
                s = (t1 - run.t_wp) / max(1e-9, run.t_end - run.t_wp)
                q = run.q_from + s * (target - run.q_from)
                self.qd = (q - self.q) / h
                self.q = q
            return
        wp = run.waypoints[run.idx]
        self.vel += np.clip(wp.target - self.vel, -run.accel * h, run.accel * h)
        self.cmd += self.vel[:3] * h
        self.pos = self.cmd.copy()
        wall = self.contact.wall_x
        if wall is not None and self.cmd[0] > wall:  # measured between the controller and the wall
            k_h, k_w = self.hold_stiffness, self.contact.stiffness
            self.pos[0] = (k_h * self.cmd[0] + k_w * wall) / (k_h + k_w)
        self.quat = quat_mul(quat_exp(self.vel[3:] * h), self.quat)
        self.quat /= np.linalg.norm(self.quat)
        if self.contact.force(float(self.pos[0])) > self.force_threshold:
            self._fail("cartesian_reflex")  # the hand pushed the wall harder than the threshold
            return
        if run.t_reached is None and np.allclose(self.vel, wp.target, atol=1e-12, rtol=0.0):
            run.t_reached = t1
        held = run.t_reached is not None and t1 - run.t_reached >= wp.hold_s - 1e-12
        expired = wp.max_total_s is not None and t1 - run.t_wp >= wp.max_total_s - 1e-12
        if held or expired:
            run.idx += 1
            run.t_wp, run.t_reached = t1, None
            if run.idx == len(run.waypoints):
                self._run = None

    def _advance(self) -> None:
        now = self.clock.now()
        while self._t < now - 1e-12:
            if self._run is None:
                self._t = now
                break
            h = min(0.001, now - self._t)
            self._step(h)
            self._t += h
            self.trace.append((self._t, float(self.pos[0])))

    # ---------------------------------------------------------------- franky API
    def move(
        self,
        motion: Any,
        asynchronous: bool = False,
        limit_rate: bool = False,
        cutoff_frequency: float = 100.0,
    ) -> None:
        kind = _signal_type(motion)
        self._advance()
        self.log.append((self._t, "move", type(motion).__name__))
        self.motions.append((motion, asynchronous))
        if self._run is not None:
            if kind != self._run.kind:
                raise franky.InvalidMotionTypeException(
                    "The type of motion cannot change during runtime. Please ensure that the previous "
                    "motion finished before using a new type of motion."
                )
            self._run = self._plan(motion, kind)  # franky's updateMotion: replan from here
        else:
            if self._exception is not None:  # joinMotionUnsafe rethrows what ended the last one
                exc, self._exception = self._exception, None
                raise exc
            if self.user_stopped:  # rejected in mode "User stopped"; surfaces on the next call
                self._exception = franky.ControlException(USER_STOPPED_MODE)
            elif self._errors:  # the control thread fails at once; surfaces on the next call
                self._exception = franky.ControlException(
                    'libfranka: Move command rejected: command not possible in the current mode ("Reflex")!'
                )
            else:
                self.cmd = self.pos.copy()  # a new motion starts from where the hand is
                self._run = self._plan(motion, kind)
        if not asynchronous:
            self.join_motion()

    def join_motion(self, timeout: float | None = None) -> bool:
        self._advance()
        waited = 0.0
        while self._run is not None:
            if timeout is not None and waited >= timeout:
                return False
            self.clock.sleep(0.002)
            waited += 0.002
            self._advance()
        if self._exception is not None:
            exc, self._exception = self._exception, None
            raise exc
        return True

    def poll_motion(self) -> bool:
        self._advance()
        if self._run is None and self._exception is not None:
            exc, self._exception = self._exception, None
            raise exc
        return self._run is not None

    def recover_from_errors(self) -> bool:
        self._advance()
        self.log.append((self._t, "recover_from_errors", None))
        if self._run is not None:
            raise franky.InvalidOperationException(INVALID_OPERATION)
        if self.user_stopped:
            raise franky.CommandException(
                "libfranka: Automatic Error Recovery command rejected: command not possible in the current "
                'mode ("User stopped")!'
            )
        self._errors = False
        return True

    def stop(self) -> None:
        """``Robot.stop``: preempts the running motion (libfranka's stop brakes the arm)."""
        self._advance()
        self.log.append((self._t, "stop", None))
        if self._run is not None:
            self._run = None
            self.vel[:] = 0.0
            self.qd[:] = 0.0
            self._exception = franky.ControlException("libfranka: motion preempted by Robot::stop")

    def set_collision_behavior(self, torque_thresholds: Any, force_thresholds: Any) -> None:
        """franky's first overload: each value is the lower and the upper threshold."""
        t = np.broadcast_to(np.asarray(torque_thresholds, dtype=np.float64), (7,))
        f = np.broadcast_to(np.asarray(force_thresholds, dtype=np.float64), (6,))
        self._advance()
        if self._run is not None:
            raise franky.InvalidOperationException(INVALID_OPERATION)
        self.torque_threshold, self.force_threshold = float(t.min()), float(f[:3].min())
        self.log.append((self._t, "set_collision_behavior", (t.tolist(), f.tolist())))

    def motions_after(self, t: float) -> int:
        """Motions sent after clock time ``t`` (the figure's "motions after the fault")."""
        return sum(1 for when, what, _ in self.log if what == "move" and when > t)


# ------------------------------------------------------------------------------ grippers


class _Fingers:
    """Finger travel shared by the two gripper fakes; ``call_log`` appends JSON lines."""

    def __init__(
        self,
        *,
        object_width: float | None = None,
        read_s: float = 0.1,
        time_scale: float = 1.0,
        call_log: str | None = None,
        start_width: float = MAX_WIDTH,
    ) -> None:
        self._d = float(start_width)
        self._grasped = False
        self.object_width = object_width
        self.read_s = read_s
        self.time_scale = time_scale
        self.call_log = call_log
        self.reads = 0

    def _note(self, op: str, **kw: Any) -> None:
        if self.call_log:
            with open(self.call_log, "a") as fh:
                fh.write(json.dumps({"op": op, **kw}) + "\n")

    def _travel(self, to: float, speed: float) -> None:
        time.sleep(abs(to - self._d) / speed * self.time_scale)  # the bindings release the GIL here
        self._d = to

    def move(self, width: float, speed: float) -> bool:
        self._note("move", width=width, speed=speed)
        self._travel(float(width), float(speed))
        self._grasped = False
        return True

    def grasp(
        self,
        width: float,
        speed: float,
        force: float,
        epsilon_inner: float = 0.005,
        epsilon_outer: float = 0.005,
    ) -> bool:
        self._note(
            "grasp", width=width, speed=speed, force=force, eps_in=epsilon_inner, eps_out=epsilon_outer
        )
        obj = self.object_width
        stop = max(float(width), obj) if obj is not None and obj <= self._d + 1e-9 else float(width)
        self._travel(stop, float(speed))
        self._grasped = width - epsilon_inner < self._d < width + epsilon_outer
        return self._grasped

    def homing(self) -> bool:
        self._note("homing")
        self._travel(MAX_WIDTH, 0.05)
        return True

    def stop(self) -> bool:
        return True


class FakeFrankyGripper(_Fingers):
    """``franky.Gripper``: blocking calls that release the GIL; reading the width takes ~0.1 s."""

    def __init__(self, fci_hostname: str, **kw: Any) -> None:
        super().__init__(**kw)
        self.fci_hostname = fci_hostname

    @property
    def width(self) -> float:
        self.reads += 1
        self._note("read")
        time.sleep(self.read_s)  # franky >= 1.1 releases the GIL around the read
        return self._d

    @property
    def is_grasped(self) -> bool:
        time.sleep(self.read_s)
        return self._grasped

    @property
    def max_width(self) -> float:
        return MAX_WIDTH


class FakeLibfrankaGripper(_Fingers):
    """panda-py's ``libfranka.Gripper``: ``read_once`` blocks ~0.1 s holding the GIL."""

    def __init__(self, franka_address: str, **kw: Any) -> None:
        super().__init__(**kw)
        self.franka_address = franka_address

    def read_once(self) -> Any:
        self.reads += 1
        self._note("read")
        hold_gil(self.read_s)
        return types.SimpleNamespace(
            width=self._d, max_width=MAX_WIDTH, is_grasped=self._grasped, temperature=30, time=0
        )

    def server_version(self) -> int:
        return 3


# ------------------------------------------------------------------------------ panda_py


class RecordingCartesianImpedance(panda_py.controllers.CartesianImpedance):
    """The real controller (its bindings check every argument), recording what it is told.

    panda-py's controllers have no getters, so the fake arm reads the targets from here.
    """

    def __init__(
        self,
        impedance: Any = None,
        damping_ratio: float = 1.0,
        nullspace_stiffness: float = 0.5,
        filter_coeff: float = 1.0,
    ) -> None:
        kw: dict[str, Any] = {
            "damping_ratio": damping_ratio,
            "nullspace_stiffness": nullspace_stiffness,
            "filter_coeff": filter_coeff,
        }
        if impedance is not None:
            kw["impedance"] = impedance
        super().__init__(**kw)
        self.filter_coeff = float(filter_coeff)
        self.targets: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.target: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def set_control(self, position: Any, orientation: Any, q_nullspace: Any = None) -> None:
        if q_nullspace is None:
            super().set_control(position, orientation)
            q_nullspace = panda_py.constants.JOINT_POSITION_START  # the binding's default
        else:
            super().set_control(position, orientation, q_nullspace)
        self.target = (
            np.asarray(position, float).reshape(3).copy(),
            np.asarray(orientation, float).reshape(4).copy(),
            np.asarray(q_nullspace, float).reshape(7).copy(),
        )
        self.targets.append(self.target)

    def set_filter(self, filter_coeff: float) -> None:
        super().set_filter(filter_coeff)
        self.filter_coeff = float(filter_coeff)


class RecordingJointPosition(panda_py.controllers.JointPosition):
    """The real joint controller (its bindings check every argument), recording its targets."""

    def __init__(self, stiffness: Any = None, damping: Any = None, filter_coeff: float = 1.0) -> None:
        kw: dict[str, Any] = {"filter_coeff": filter_coeff}
        if stiffness is not None:
            kw["stiffness"] = stiffness
        if damping is not None:
            kw["damping"] = damping
        super().__init__(**kw)
        self.targets: list[tuple[np.ndarray, np.ndarray]] = []
        self.target: tuple[np.ndarray, np.ndarray] | None = None

    def set_control(self, position: Any, velocity: Any = None) -> None:
        if velocity is None:
            super().set_control(position)
            velocity = np.zeros(7)
        else:
            super().set_control(position, velocity)
        self.target = (
            np.asarray(position, float).reshape(7).copy(),
            np.asarray(velocity, float).reshape(7).copy(),
        )
        self.targets.append(self.target)


class FakeLibfrankaRobot:
    """``panda_py.libfranka.Robot`` as ``Panda.get_robot()`` returns it: its collision behaviour."""

    def __init__(self, panda: FakePanda) -> None:
        self._panda = panda

    def set_collision_behavior(
        self,
        lower_torque_thresholds: Any,
        upper_torque_thresholds: Any,
        lower_force_thresholds: Any,
        upper_force_thresholds: Any,
    ) -> None:
        for v, n in (
            (lower_torque_thresholds, 7),
            (upper_torque_thresholds, 7),
            (lower_force_thresholds, 6),
            (upper_force_thresholds, 6),
        ):
            if len(v) != n:
                raise TypeError("set_collision_behavior(): incompatible function arguments")
        if self._panda._active:
            raise RuntimeError(INVALID_OPERATION)
        self._panda.force_threshold = float(min(upper_force_thresholds[:3]))
        self._panda.log.append((self._panda._t, "set_collision_behavior"))


class FakePanda:
    """``panda_py.Panda`` without an arm (see the module doc).

    The hand is a critically damped spring (``omega`` rad/s, an effective mass of 3 kg)
    pulled by the controller's target, which is filtered at 1 kHz with the controller's
    ``filter_coeff``, as panda-py does; a ``JointPosition`` controller pulls the joints the
    same way. Poses come from ``panda_py.fk``. ``reflex_at`` (clock time) ends control in a
    reflex; ``wall_x`` puts a wall in front of the hand; :meth:`press_user_stop`.
    """

    MASS = 3.0

    def __init__(
        self,
        hostname: str,
        name: str = "panda",
        realtime_config: Any = None,
        *,
        clock: Any = None,
        q0: tuple[float, ...] = HOME_Q,
        omega: float = 14.0,
        joint_omega: float = 20.0,
        joint_speed: float = 2.0,
        wall_x: float | None = None,
        wall_stiffness: float = 20000.0,
        leftover_force: float = 100.0,
        force_bias: Any = (0.0, 0.0, 0.0),
        realtime: bool = False,
    ) -> None:
        self.hostname = hostname
        self.realtime_config = realtime_config
        self.realtime_thread = become_realtime() if realtime else None
        self.clock = clock or RealClock()
        self.omega = omega
        self.joint_omega = joint_omega
        self.joint_speed = joint_speed
        self.contact = _Contact(wall_x, wall_stiffness, force_bias)
        self.force_threshold = leftover_force  # panda-py sets none: what the last program left
        self.user_stopped = False
        self._q = np.asarray(q0, dtype=np.float64).copy()
        self._dq = np.zeros(7)
        self.pos, self.quat = self._fk(self._q)
        self.vel = np.zeros(3)
        self.ctrl: Any = None
        self.controllers: list[Any] = []  # every controller started, in order
        self._stopped = True
        self._active = False  # libfranka's control loop runs
        self._error: str | None = None
        self._x_f = self.pos.copy()
        self._quat_f = self.quat.copy()
        self._t = self.clock.now()
        self.reflex_at: float | None = None
        self.log: list[tuple[float, str]] = []
        self.trace: list[tuple[float, float]] = []

    @staticmethod
    def _fk(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pose = np.asarray(panda_py.fk(q))
        return pose[:3, 3].copy(), _mat_to_quat(pose[:3, :3])

    def _end_control(self, error: str, event: str) -> None:
        self._active = False  # the control thread ends; the controller is not stopped
        self._error = error
        self.vel[:] = 0.0
        self._dq[:] = 0.0
        self.log.append((self._t, event))

    def _advance(self) -> None:
        now = self.clock.now()
        joints = False
        while self._t < now - 1e-12:
            if not (self._active and self.ctrl is not None and self.ctrl.target is not None):
                self.vel[:] = 0.0
                self._dq[:] = 0.0
                self._t = now
                break
            h = min(0.001, now - self._t)
            if self.reflex_at is not None and self._t + h >= self.reflex_at:
                self.reflex_at = None
                self._end_control(
                    'libfranka: Move command aborted: motion aborted by reflex! ["cartesian_reflex"]',
                    "reflex",
                )
                continue
            if isinstance(self.ctrl, RecordingJointPosition):
                q_t, dq_t = self.ctrl.target
                w = self.joint_omega
                self._dq += (w * w * (q_t - self._q) + 2.0 * w * (dq_t - self._dq)) * h
                self._q += self._dq * h
                joints = True
                self._t += h
                continue
            c = self.ctrl.filter_coeff
            x_t, q_t, _ = self.ctrl.target
            self._x_f += c * (x_t - self._x_f)
            self._quat_f = quat_slerp(self._quat_f, q_t, c)
            w = self.omega
            acc = w * w * (self._x_f - self.pos) - 2.0 * w * self.vel
            force = self.contact.force(float(self.pos[0]))
            acc[0] -= force / self.MASS
            self.vel += acc * h
            self.pos += self.vel * h
            self.quat = self._quat_f.copy()
            self._t += h
            self.trace.append((self._t, float(self.pos[0])))
            if force > self.force_threshold:
                self._end_control(
                    'libfranka: Move command aborted: motion aborted by reflex! ["cartesian_reflex"]',
                    "reflex",
                )
        if joints:
            self.pos, self.quat = self._fk(self._q)

    # ---------------------------------------------------------------- the world
    def press_user_stop(self) -> None:
        self._advance()
        self.user_stopped = True
        self.log.append((self._t, "user_stop"))
        if self._active:
            self._end_control(USER_STOP_PRESSED, "user_stop_abort")

    def release_user_stop(self) -> None:
        self._advance()
        self.user_stopped = False
        self.log.append((self._t, "user_stop_released"))

    # ---------------------------------------------------------------- panda-py API
    def get_robot(self) -> FakeLibfrankaRobot:
        return FakeLibfrankaRobot(self)

    def start_controller(self, controller: Any) -> None:
        if not isinstance(controller, panda_py.controllers.TorqueController):
            raise TypeError("start_controller(): incompatible function arguments")
        self.stop_controller()
        self.recover()  # panda-py's _startController recovers first
        self.log.append((self._t, "start_controller"))
        self.controllers.append(controller)
        self.ctrl = controller
        if isinstance(controller, RecordingJointPosition):
            controller.set_control(self._q.copy(), np.zeros(7))  # as its start() does
        else:
            controller.set_control(self.pos.copy(), self.quat.copy(), self._q.copy())
        self._x_f, self._quat_f = self.pos.copy(), self.quat.copy()
        self._stopped = False
        if self.user_stopped:  # libfranka's control() is rejected; raise_error reports it
            self._error = USER_STOPPED_MODE
            return
        self._active = True

    def stop_controller(self) -> None:
        self._advance()
        if self.ctrl is not None and not self._stopped:
            self.log.append((self._t, "stop_controller"))
        self._stopped = True
        self._active = False

    def is_moving(self) -> bool:
        return self.ctrl is not None and not self._stopped  # stays True after a reflex, as in panda-py

    def recover(self) -> None:
        self._advance()
        self.log.append((self._t, "recover"))
        if self._active:
            raise RuntimeError(INVALID_OPERATION)
        if self.user_stopped:
            raise RuntimeError(
                "libfranka: Automatic Error Recovery command rejected: command not possible in the current "
                'mode ("User stopped")!'
            )

    def raise_error(self) -> None:
        self._advance()
        if self._error is not None:
            err, self._error = self._error, None
            raise RuntimeError(err)

    def get_position(self) -> np.ndarray:
        self._advance()
        return self.pos.copy()

    def get_state(self) -> FakeRobotState:
        """``Panda.get_state()``: the external force as a list of 6 floats, as panda-py's
        ``libfranka.RobotState`` returns it."""
        self._advance()
        return FakeRobotState([float(v) for v in self.contact.wrench(float(self.pos[0]))])

    def get_orientation(self, scalar_first: bool = False) -> np.ndarray:
        self._advance()
        return np.roll(self.quat, 1) if scalar_first else self.quat.copy()

    @property
    def q(self) -> np.ndarray:
        self._advance()
        return self._q.copy()

    def move_to_joint_position(
        self,
        positions: Any,
        speed_factor: float = 0.2,
        stiffness: Any = None,
        damping: Any = None,
        dq_threshold: float = 0.001,
        success_threshold: float = 0.01,
    ) -> bool:
        """Blocks until done; nothing stops it (a reflex would make it return False)."""
        target = np.asarray(positions, dtype=np.float64).reshape(7)
        self.stop_controller()
        self.recover()
        self.log.append((self._t, "move_to_joint_position"))
        self.clock.sleep(float(np.max(np.abs(target - self._q))) / (self.joint_speed * speed_factor))
        self._t = self.clock.now()
        self._q = target.copy()
        self.pos, self.quat = self._fk(self._q)
        self.vel[:] = 0.0
        return True


# ------------------------------------------------------------------------------ wiring


class ModuleProxy:
    """A library module with some names replaced (for code that takes the module itself)."""

    def __init__(self, module: Any, **overrides: Any) -> None:
        self._module = module
        self.__dict__.update(overrides)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)


def franky_parts(
    clock: Any = None,
    *,
    object_width: float | None = 0.03,
    time_scale: float = 0.1,
    read_s: float = 0.1,
    **robot_kw: Any,
) -> dict[str, Callable[[str], Any]]:
    """``robot_factory`` / ``gripper_factory`` for :class:`FrankyBackend`."""
    return {
        "robot_factory": functools.partial(FakeFrankyRobot, clock=clock, **robot_kw),
        "gripper_factory": functools.partial(
            FakeFrankyGripper, object_width=object_width, time_scale=time_scale, read_s=read_s
        ),
    }


def panda_py_parts(
    clock: Any = None,
    *,
    object_width: float | None = 0.03,
    time_scale: float = 0.1,
    read_s: float = 0.1,
    call_log: str | None = None,
    **panda_kw: Any,
) -> dict[str, Callable[..., Any]]:
    """``panda_factory`` / ``gripper_factory`` / ``controller_factory`` for :class:`PandaPyBackend`."""
    return {
        "panda_factory": functools.partial(FakePanda, clock=clock, **panda_kw),
        "gripper_factory": functools.partial(
            FakeLibfrankaGripper,
            object_width=object_width,
            time_scale=time_scale,
            read_s=read_s,
            call_log=call_log,
        ),
        "controller_factory": RecordingCartesianImpedance,
        "joint_controller_factory": RecordingJointPosition,
        "realtime_kernel": lambda: True,  # the fake stands for a real-time workstation
        **({} if clock is None else {"clock": clock.now, "sleep": clock.sleep}),
    }
