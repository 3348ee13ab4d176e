"""The real-arm robot, backend-neutral: ticks, gripper commands, recovery, the speed cap, the package.

These run without franky or panda-python (the library-free :class:`FakePandaBackend`); the
backends themselves are tested against the real libraries in ``test_client_panda_backends.py``.
"""

import subprocess
import sys
import threading

import numpy as np
import pytest

from csp_client.options import parse_home
from csp_client.robots.base import RobotError, RobotFault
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
from csp_client.robots.panda.fake import COMMUNICATION, REFLEX

HZ = 20.0
HOME = (0.0, -0.6, 0.0, -2.2, 0.0, 1.6, 0.785)


def test_every_tick_sends_a_short_motion_and_the_gripper_only_on_change():
    be = FakePandaBackend()
    robot = PandaRobot(be, HZ, motion_ticks=3)
    obs = robot.reset(0)
    assert be.names()[:3] == ["settle", "recover", "read"]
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


def test_communication_errors_are_recovered_and_the_tick_says_so():
    be = FakePandaBackend(fail_at=[2], error=COMMUNICATION)
    robot = PandaRobot(be, HZ, max_recoveries=2)
    robot.reset(0)
    steps = [robot.apply(np.zeros(7)) for _ in range(4)]
    assert [s.recovered for s in steps] == [False, True, False, False]
    assert robot.recoveries == 1 and be.names().count("recover") == 2  # reset + after the error
    assert robot.fault is None


def test_recoveries_are_limited_per_window_even_with_successes_in_between():
    """Finding 1: a success after each recovery reset "in a row", so a reflex every 100 ms was
    recovered forever. Every other send fails here; the fourth error is a fault."""
    clock = [0.0]
    be = FakePandaBackend(fail_at=range(2, 100, 2), error=COMMUNICATION)
    robot = PandaRobot(be, HZ, max_recoveries=3, recovery_window_s=60.0, clock=lambda: clock[0])
    robot.reset(0)
    with pytest.raises(RobotFault, match="4 errors within 60 s") as info:
        for _ in range(20):
            robot.apply(np.zeros(7))
            clock[0] += 0.1
    assert info.value.kind == "recoveries" and robot.recoveries == 3
    # the window slides: three errors a minute apart are each recovered
    clock[0] = 0.0
    be = FakePandaBackend(fail_at=(2, 4, 6, 8), error=COMMUNICATION)
    robot = PandaRobot(be, HZ, max_recoveries=1, recovery_window_s=60.0, clock=lambda: clock[0])
    robot.reset(0)
    for _ in range(9):
        robot.apply(np.zeros(7))
        clock[0] += 30.5
    assert robot.recoveries == 4 and robot.fault is None


@pytest.mark.parametrize(
    ("error", "kind"),
    [
        (REFLEX, "contact"),
        ('libfranka: Move command aborted: motion aborted by reflex! ["joint_reflex"]', "contact"),
        ("libfranka: Move command aborted: User Stop pressed!", "user_stop"),
        (
            'libfranka: Move command rejected: command not possible in the current mode ("User stopped")!',
            "user_stop",
        ),
        ("franky: the running motion did not end within 10 s", "unknown"),
    ],
)
def test_contact_and_user_stop_are_sticky_faults_that_only_a_reset_clears(error, kind):
    be = FakePandaBackend(fail_at=[3], error=error)
    robot = PandaRobot(be, HZ)
    robot.reset(0)
    robot.apply(np.zeros(7))
    robot.apply(np.zeros(7))
    with pytest.raises(RobotFault) as info:
        robot.apply(np.zeros(7))
    assert info.value.kind == kind and robot.fault is info.value and robot.recoveries == 0
    sent = be.names().count("send_twist")
    assert "halt" in be.names() and be.names().count("recover") == 1  # the reset's only
    with pytest.raises(RobotFault):
        robot.apply(np.zeros(7))  # no motion while the fault stands
    robot.stop()  # the exit path sends nothing either
    with pytest.raises(RobotFault):
        robot.reset(1)  # nor does a new episode start
    assert be.names().count("send_twist") == sent and "stop" not in be.names()
    robot.clear_fault()  # the explicit reset
    robot.reset(1)
    robot.apply(np.zeros(7))
    assert robot.fault is None and be.names().count("send_twist") == sent + 1


def test_a_reflex_read_at_the_next_reset_is_a_fault_not_a_recovery():
    """The stop ramp at the end of an episode ended in a reflex: the next reset refuses."""
    be = FakePandaBackend()
    robot = PandaRobot(be, HZ)
    robot.reset(0)

    def settle() -> None:
        raise RuntimeError(REFLEX)

    be.settle = settle  # type: ignore[method-assign]
    with pytest.raises(RobotFault, match="the last motion: contact: cartesian_reflex"):
        robot.reset(1)
    assert be.names().count("recover") == 1


@pytest.mark.parametrize(
    ("home", "match"),
    [
        ((0.0, -0.785, float("nan"), -2.356, 0.0, 1.571, 0.785), "joint 3 is nan"),
        ((0, -45, 0, -135, 0, 90, 45), r"joint 2 is -45 rad.*look like degrees.*-0\.7854,0\.0000,-2\.35"),
        (
            (0.0, -0.785, 0.0, -2.356, 0.0, 0.2, 0.785),
            r"joint 6 is 0\.2 rad, outside the Panda and FR3 limits",
        ),
        ((0.0,) * 6, "must be 7 (comma-separated )?joint angles"),
    ],
)
def test_a_bad_home_pose_is_refused_before_any_motion(home, match):
    be = FakePandaBackend()
    with pytest.raises(ValueError, match=match):
        PandaRobot(be, HZ, home_q=home)
    assert be.names() == []  # nothing was sent, not even a recovery
    with pytest.raises(ValueError, match=match):
        parse_home(",".join(str(v) for v in home))


def test_homing_polls_the_stop_event_and_a_faulted_homing_ends_the_run():
    stop = threading.Event()
    be = FakePandaBackend()
    robot = PandaRobot(be, HZ, home_q=HOME, stop=stop)
    stop.set()
    robot.reset(0)
    assert np.allclose(be.q, [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])  # it did not move
    stop.clear()
    robot.reset(1)
    np.testing.assert_allclose(be.q, HOME)

    def reflex(q, should_stop):
        raise RuntimeError('libfranka: Move command aborted: motion aborted by reflex! ["joint_reflex"]')

    be.move_home = reflex  # type: ignore[method-assign]
    with pytest.raises(RobotFault, match="homing: contact: joint_reflex"):
        robot.reset(2)
    assert robot.fault is not None


def test_home_and_workspace_defaults():
    be = FakePandaBackend()
    robot = PandaRobot(be, HZ, home_q=HOME)
    robot.reset(0)
    assert ("move_home", (HOME,)) in be.calls
    assert be.names().index("recover") < be.names().index("move_home")
    assert robot.workspace is not None and robot.max_steps == 600
    assert gripper_width(-1.0) == pytest.approx(0.08) and gripper_width(1.0) == 0.0
    assert gripper_width(0.25) == pytest.approx(0.02)


def test_the_linear_speed_is_capped_for_a_two_centimetre_stop():
    be = FakePandaBackend()
    robot = PandaRobot(be, HZ)
    assert robot.max_lin_speed == pytest.approx(0.1046, abs=1e-3)  # franky 2.0.0: 13 m/s^2, 6500 m/s^3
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
    with pytest.raises(RobotError, match=r"franky-control >= 1\.1\.4"):
        FrankyBackend("10.0.0.2")
    with pytest.raises(RobotError, match="panda-python"):
        PandaPyBackend("10.0.0.2")


@pytest.mark.parametrize(
    "module",
    ["common", "gripper", "fake", "franky_backend", "panda_py_backend", "robot", "joints", "arm_errors"],
)
def test_each_module_imports_first_without_a_cycle_or_a_franka_library(module):
    code = (
        f"import csp_client.robots.panda.{module}, sys; "
        "from csp_client.robots.panda import PandaRobot, make_backend, FakePandaBackend; "
        "assert not {'franky', 'panda_py'} & set(sys.modules), 'a Franka library was imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_fake_backend_that_follows_moves_its_hand_by_each_twist_for_one_period():
    """``--panda-backend fake`` dry runs: a hand that did not move would look held back to the
    contact guard; one that moved by the raw twist (no period) would outrun every command."""
    be = FakePandaBackend(follow=True)
    start = be.pos.copy()
    be.send_twist(np.array([0.05, -0.02, 0.01, 0.0, 0.0, 0.0]), 0.05, 0.1)
    np.testing.assert_allclose(be.pos - start, [0.0025, -0.001, 0.0005])
    still = FakePandaBackend()
    still.send_twist(np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0]), 0.05, 0.1)
    np.testing.assert_array_equal(still.pos, start)
