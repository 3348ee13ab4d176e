"""The real-arm robot, backend-neutral: ticks, gripper commands, recovery, the speed cap, the package.

These run without franky or panda-python (the library-free :class:`FakePandaBackend`); the
backends themselves are tested against the real libraries in ``test_client_panda_backends.py``.
"""

import subprocess
import sys

import numpy as np
import pytest

from csp_client.robots.base import RobotError
from csp_client.robots.panda import (
    FakePandaBackend,
    FrankyBackend,
    PandaPyBackend,
    PandaRobot,
    gripper_width,
    make_backend,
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
        robot.apply(np.array([0.05, 0, 0, 0, 0, 0.2, g]))
    twists = [c[1] for c in be.calls if c[0] == "send_twist"]
    assert len(twists) == 4
    # integrated over one tick, expiring by itself after three
    assert all(t[1] == pytest.approx(1 / HZ) and t[2] == pytest.approx(3 / HZ) for t in twists)
    np.testing.assert_allclose(twists[0][0], [0.05, 0, 0, 0, 0, 0.2])
    grips = [c[1] for c in be.calls if c[0] == "gripper"]
    assert grips == [(pytest.approx(0.08), False), (0.0, True)]  # open once (a move), close once (a grasp)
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
    assert be.names().index("recover") < be.names().index("move_home")
    assert robot.workspace is not None and robot.max_steps == 600
    assert gripper_width(-1.0) == pytest.approx(0.08) and gripper_width(1.0) == 0.0
    assert gripper_width(0.25) == pytest.approx(0.02)


def test_the_linear_speed_is_capped_for_a_two_centimetre_stop():
    be = FakePandaBackend()
    robot = PandaRobot(be, HZ)
    assert robot.max_lin_speed == pytest.approx(0.0975, abs=1e-3)
    assert be.stopping_distance(robot.max_lin_speed, 1 / HZ, 3 / HZ) == pytest.approx(0.02, abs=1e-6)
    robot.reset(0)
    robot.apply(np.array([0.2, 0.2, 0.0, 0.0, 0.0, 0.5, -1.0]))
    sent = be.calls[-2][1][0]
    assert np.linalg.norm(sent[:3]) == pytest.approx(robot.max_lin_speed)
    np.testing.assert_allclose(sent[:3] / np.linalg.norm(sent[:3]), [2**-0.5, 2**-0.5, 0.0])  # direction kept
    assert sent[5] == 0.5 and robot.speed_capped == 1
    free = PandaRobot(FakePandaBackend(), HZ, max_stop_distance=None)
    assert free.max_lin_speed == np.inf


def test_quaternion_helpers():
    q = quat_exp(np.array([0.0, 0.0, np.pi]))
    np.testing.assert_allclose(q, [0, 0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(quat_mul(q, q), [0, 0, 0, -1], atol=1e-12)


def test_make_backend():
    be = make_backend("fake", "10.0.0.2", dynamics_factor=0.05)
    assert isinstance(be, FakePandaBackend) and be.dynamics_factor == 0.05
    with pytest.raises(ValueError, match="valid: franky, panda_py, fake"):
        make_backend("ros", "10.0.0.2")


def test_missing_libraries_are_a_clear_error(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_franka(name, *a, **kw):
        if name in ("franky", "panda_py") or name.startswith("panda_py."):
            raise ImportError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_franka)
    with pytest.raises(RobotError, match=r"franky-control >= 1\.1"):
        FrankyBackend("10.0.0.2")
    with pytest.raises(RobotError, match="panda-python"):
        PandaPyBackend("10.0.0.2")


@pytest.mark.parametrize(
    "module",
    ["common", "gripper", "fake", "franky_backend", "panda_py_backend", "robot"],
)
def test_each_module_imports_first_without_a_cycle_or_a_franka_library(module):
    code = (
        f"import csp_client.robots.panda.{module}, sys; "
        "from csp_client.robots.panda import PandaRobot, make_backend, FakePandaBackend; "
        "assert not {'franky', 'panda_py'} & set(sys.modules), 'a Franka library was imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
