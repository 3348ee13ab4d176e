"""Real-arm robot against fake backends: the calls franky / panda-python would receive.

The fake ``franky`` and ``panda_py`` modules below record every call with the names and
argument forms of the real libraries' Python APIs (franky's bindings: CartesianVelocityMotion
(target, duration), Twist(linear, angular), Duration(ms), Robot.move(m, asynchronous=True),
recover_from_errors; panda-py's stubs: Panda, controllers.CartesianImpedance.set_control,
libfranka.Gripper.move/read_once), so a typo in our use of them fails here.
"""

import types

import numpy as np
import pytest

from csp_client.robots.base import RobotError
from csp_client.robots.panda import (
    FakePandaBackend,
    FrankyBackend,
    PandaPyBackend,
    PandaRobot,
    gripper_width,
    quat_exp,
    quat_mul,
)

HZ = 20.0


def test_every_tick_sends_a_short_motion_and_the_gripper_only_on_change():
    be = FakePandaBackend()
    robot = PandaRobot(be, HZ, motion_ticks=3)
    obs = robot.reset(0)
    assert be.names()[:2] == ["recover", "read"]
    assert obs["robot0_gripper_qpos"] == pytest.approx([0.04, 0.04])
    for g in (-1.0, -1.0, 1.0, 1.0):
        robot.apply(np.array([0.1, 0, 0, 0, 0, 0.2, g]))
    twists = [c for c in be.calls if c[0] == "send_twist"]
    assert len(twists) == 4
    assert all(c[1][1] == pytest.approx(3 / HZ) for c in twists)  # expires by itself after 3 ticks
    np.testing.assert_allclose(twists[0][1][0], [0.1, 0, 0, 0, 0, 0.2])
    grips = [c[1][0] for c in be.calls if c[0] == "gripper_move"]
    assert grips == pytest.approx([0.08, 0.0])  # open once, then close once
    robot.stop()
    assert be.names()[-1] == "stop"


def test_errors_are_recovered_then_give_up():
    be = FakePandaBackend(fail_at=[2])
    robot = PandaRobot(be, HZ, max_recoveries=2)
    robot.reset(0)
    for _ in range(4):
        robot.apply(np.zeros(7))
    assert robot.recoveries == 1 and be.names().count("recover") == 2  # reset + after the reflex
    bad = FakePandaBackend(fail_at=range(1, 100))
    robot = PandaRobot(bad, HZ, max_recoveries=2)
    robot.reset(0)
    with pytest.raises(RobotError, match="failures in a row"):
        for _ in range(5):
            robot.apply(np.zeros(7))


def test_home_and_workspace_defaults():
    be = FakePandaBackend()
    robot = PandaRobot(be, HZ, home_q=[0.0] * 7)
    robot.reset(0)
    assert ("move_home", ((0.0,) * 7,)) in be.calls
    assert robot.workspace is not None and robot.max_steps == 600
    assert gripper_width(-1.0) == pytest.approx(0.08) and gripper_width(1.0) == 0.0
    assert gripper_width(0.25) == pytest.approx(0.02)


def fake_franky():
    log = []

    class Twist:
        def __init__(self, linear, angular):
            self.linear, self.angular = list(linear), list(angular)

    class Duration:
        def __init__(self, ms):
            assert isinstance(ms, int)
            self.ms = ms

    class CartesianVelocityMotion:
        def __init__(self, target, duration):
            self.target, self.duration = target, duration

    class CartesianVelocityStopMotion:
        pass

    class JointMotion:
        def __init__(self, q):
            self.q = q

    class Robot:
        def __init__(self, host):
            log.append(("Robot", host))
            self.relative_dynamics_factor = 1.0
            pose = types.SimpleNamespace(
                translation=np.array([0.4, 0.0, 0.3]), quaternion=np.array([1.0, 0, 0, 0])
            )
            self.current_cartesian_state = types.SimpleNamespace(
                pose=types.SimpleNamespace(end_effector_pose=pose)
            )
            self.current_joint_state = types.SimpleNamespace(position=np.zeros(7))

        def move(self, motion, asynchronous=False):
            log.append(("move", motion, asynchronous))

        def recover_from_errors(self):
            log.append(("recover_from_errors",))

    class Gripper:
        def __init__(self, host):
            self.width = 0.08

        def move(self, width, speed):
            log.append(("gripper.move", width, speed))
            self.width = width
            return True

    mod = types.SimpleNamespace(
        Twist=Twist,
        Duration=Duration,
        CartesianVelocityMotion=CartesianVelocityMotion,
        CartesianVelocityStopMotion=CartesianVelocityStopMotion,
        JointMotion=JointMotion,
        Robot=Robot,
        Gripper=Gripper,
    )
    return mod, log


def test_franky_backend_uses_franky_velocity_motions():
    fr, log = fake_franky()
    be = FrankyBackend("10.0.0.2", dynamics_factor=0.05, franky_module=fr)
    try:
        assert be.robot.relative_dynamics_factor == 0.05
        robot = PandaRobot(be, HZ, motion_ticks=3)
        obs = robot.reset(0)
        np.testing.assert_allclose(obs["robot0_eef_pos"], [0.4, 0.0, 0.3])
        robot.apply(np.array([0.1, -0.2, 0.0, 0.0, 0.3, 0.0, 1.0]))
        moves = [e for e in log if e[0] == "move"]
        motion, asynchronous = moves[-1][1], moves[-1][2]
        assert asynchronous is True
        assert isinstance(motion, fr.CartesianVelocityMotion)
        assert motion.target.linear == pytest.approx([0.1, -0.2, 0.0])
        assert motion.target.angular == pytest.approx([0.0, 0.3, 0.0])
        assert motion.duration.ms == 150
        robot.stop()
        assert isinstance([e for e in log if e[0] == "move"][-1][1], fr.CartesianVelocityStopMotion)
    finally:
        be.close()
    assert ("recover_from_errors",) in log


def fake_panda_py():
    log = []

    class CartesianImpedance:
        def __init__(self, filter_coeff=1.0):
            self.targets = []

        def set_control(self, position, orientation):
            self.targets.append((np.array(position), np.array(orientation)))

    class Panda:
        def __init__(self, host):
            self.pos = np.array([0.4, 0.0, 0.3])
            self.quat = np.array([1.0, 0.0, 0.0, 0.0])
            self.q = np.zeros(7)
            self.ctrl = None

        def recover(self):
            log.append("recover")

        def raise_error(self):
            pass

        def start_controller(self, ctrl):
            log.append("start_controller")
            self.ctrl = ctrl

        def stop_controller(self):
            log.append("stop_controller")

        def get_position(self):
            return self.pos.copy()

        def get_orientation(self):
            return self.quat.copy()

        def move_to_joint_position(self, q):
            log.append("move_to_joint_position")

    class Gripper:
        def __init__(self, host):
            self.w = 0.08

        def move(self, width, speed):
            self.w = width
            return True

        def read_once(self):
            return types.SimpleNamespace(width=self.w)

    mod = types.SimpleNamespace(
        Panda=Panda,
        controllers=types.SimpleNamespace(CartesianImpedance=CartesianImpedance),
        libfranka=types.SimpleNamespace(Gripper=Gripper),
    )
    return mod, log


def test_panda_py_backend_integrates_the_twist_into_the_impedance_target():
    pp, log = fake_panda_py()
    be = PandaPyBackend("10.0.0.2", max_lag=0.02, panda_py_module=pp)
    try:
        robot = PandaRobot(be, HZ, motion_ticks=2)
        robot.reset(0)
        robot.apply(np.array([0.1, 0, 0, 0, 0, 1.0, -1.0]))
        ctrl = be.panda.ctrl
        assert log.count("start_controller") == 1
        pos, quat = ctrl.targets[-1]
        dt = 2 / HZ
        np.testing.assert_allclose(pos, [0.4 + 0.1 * dt, 0.0, 0.3])
        np.testing.assert_allclose(
            quat, quat_mul(quat_exp(np.array([0, 0, 1.0]) * dt), np.array([1.0, 0, 0, 0]))
        )
        for _ in range(10):  # the arm does not move (fake): the target stays within max_lag
            robot.apply(np.array([0.1, 0, 0, 0, 0, 0, -1.0]))
        pos, _ = ctrl.targets[-1]
        assert np.linalg.norm(pos - be.panda.pos) <= 0.02 + 1e-12
        robot.stop()
        np.testing.assert_allclose(ctrl.targets[-1][0], be.panda.pos)  # hold where it is
    finally:
        be.close()
    assert "stop_controller" in log


def test_quaternion_helpers():
    q = quat_exp(np.array([0.0, 0.0, np.pi]))
    np.testing.assert_allclose(q, [0, 0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(quat_mul(q, q), [0, 0, 0, -1], atol=1e-12)


def test_missing_libraries_are_a_clear_error(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_franka(name, *a, **kw):
        if name in ("franky", "panda_py") or name.startswith("panda_py."):
            raise ImportError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_franka)
    with pytest.raises(RobotError, match="franky-control"):
        FrankyBackend("10.0.0.2")
    with pytest.raises(RobotError, match="panda-python"):
        PandaPyBackend("10.0.0.2")
