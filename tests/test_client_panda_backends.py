"""The franky and panda_py backends against fakes of only Robot / Gripper / Panda.

Every motion, twist, duration and controller here is the library's own class, so a wrong
keyword, type or argument order fails in the library's bindings. Each defect of issue 14 has
a test that fails on the code before the fix (noted in the docstrings).
"""

from __future__ import annotations

import functools
import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from support.franka_fakes import (
    FakeFrankyGripper,
    ManualClock,
    franky,
    franky_parts,
    panda_py_parts,
)

from csp_client.robots.base import RobotFault
from csp_client.robots.panda import FrankyBackend, PandaPyBackend, PandaRobot
from csp_client.robots.panda.common import braking_distance

HZ = 20.0
DT = 1.0 / HZ
ROOT = Path(__file__).resolve().parents[1]
BENT_HOME = (0.0, -0.6, 0.0, -2.2, 0.0, 1.6, 0.785)  # a little away from the fakes' start


def franky_setup(clock=None, *, f=0.1, gripper_factory=None, **robot_kw):
    parts = franky_parts(clock, time_scale=0.0, read_s=0.0)
    if gripper_factory is not None:
        parts["gripper_factory"] = gripper_factory
    be = FrankyBackend("10.0.0.2", dynamics_factor=f, **parts)
    return PandaRobot(be, HZ, **robot_kw), be, be.robot


def panda_py_setup(
    clock=None, *, f=0.1, read_s=0.0, time_scale=0.0, object_width=0.03, call_log=None, **robot_kw
):
    parts = panda_py_parts(
        clock, time_scale=time_scale, read_s=read_s, object_width=object_width, call_log=call_log
    )
    be = PandaPyBackend("10.0.0.2", dynamics_factor=f, **parts)
    return PandaRobot(be, HZ, **robot_kw), be, be.panda


def _twist(motion) -> np.ndarray:
    tw = motion.target.end_effector_twist
    return np.concatenate([np.asarray(tw.linear).reshape(3), np.asarray(tw.angular).reshape(3)])


def achieved_speed(
    robot: PandaRobot, clock: ManualClock, v: float, seconds: float = 2.0, settle: float = 1.0
):
    """Command ``v`` m/s along x for ``seconds``; the mean speed after ``settle`` seconds."""
    x0 = t0 = None
    for k in range(round(seconds * HZ)):
        robot.apply(np.array([v, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]))
        clock.advance(DT)
        if abs((k + 1) * DT - settle) < 1e-9:
            x0, t0 = float(robot.observe()["robot0_eef_pos"][0]), clock.now()
    x1 = float(robot.observe()["robot0_eef_pos"][0])
    return (x1 - x0) / (clock.now() - t0)


# ------------------------------------------------------------------------------ franky


def test_franky_sends_real_velocity_motions_that_expire_after_three_ticks():
    clk = ManualClock()
    robot, _be, fake = franky_setup(clk, max_stop_distance=None)
    try:
        assert fake.relative_dynamics_factor.acceleration == pytest.approx(0.1)
        obs = robot.reset(0)
        np.testing.assert_allclose(obs["robot0_eef_pos"], [0.45, 0.0, 0.3])
        np.testing.assert_allclose(obs["robot0_eef_quat"], [1.0, 0.0, 0.0, 0.0])
        robot.apply(np.array([0.1, -0.2, 0.0, 0.0, 0.3, 0.0, 1.0]))
        motion, asynchronous = fake.motions[-1]
        assert asynchronous is True and isinstance(motion, franky.CartesianVelocityMotion)
        np.testing.assert_allclose(_twist(motion), [0.1, -0.2, 0.0, 0.0, 0.3, 0.0])
        assert motion.duration.to_msec() == 150
        robot.stop()
        assert isinstance(fake.motions[-1][0], franky.CartesianVelocityStopMotion)
    finally:
        robot.close()
    assert not fake.is_in_control  # close() let the stop ramp end


def test_franky_joins_the_stop_ramp_before_homing_every_episode():
    """Defect 2: ``reset()`` with ``--home`` started a JointMotion during the stop ramp.

    Before the fix the second reset raised (recover_from_errors, then JointMotion, while the
    asynchronous CartesianVelocityStopMotion still ran).
    """
    clk = ManualClock()
    robot, _be, fake = franky_setup(clk, home_q=BENT_HOME, max_stop_distance=None)
    try:
        for episode in range(3):
            robot.reset(episode)
            for _ in range(10):
                robot.apply(np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]))
                clk.advance(DT)
            robot.stop()  # the loop's exit path; the next reset follows at once
        robot.reset(3)
    finally:
        robot.close()
    kinds = [type(m).__name__ for m, _ in fake.motions]
    assert kinds.count("JointMotion") == 4 and kinds.count("CartesianVelocityStopMotion") == 3
    np.testing.assert_allclose(fake.q, BENT_HOME)


def test_franky_an_async_reflex_is_a_fault_and_nothing_moves_after():
    """Finding 1: the reflex was recovered and the next tick pushed on (into the obstacle)."""
    clk = ManualClock()
    robot, _be, fake = franky_setup(clk, max_stop_distance=None)
    try:
        robot.reset(0)
        robot.apply(np.array([0.05, 0, 0, 0, 0, 0, -1.0]))
        fake.reflex_at = clk.now() + 0.01
        clk.advance(DT)  # the motion ends in a reflex on franky's control thread
        with pytest.raises(RobotFault, match="contact: cartesian_reflex"):
            robot.apply(np.array([0.05, 0, 0, 0, 0, 0, -1.0]))
        sent = len(fake.motions)
        with pytest.raises(RobotFault):
            robot.apply(np.array([0.05, 0, 0, 0, 0, 0, -1.0]))
        robot.stop()
        assert len(fake.motions) == sent and robot.recoveries == 0 and fake.has_errors
        events = [e for _, e, _ in fake.log]
        assert "recover_from_errors" not in events[events.index("reflex") :]
    finally:
        robot.close()


def test_franky_achieves_the_commanded_speed():
    clk = ManualClock()
    robot, _be, _fake = franky_setup(clk, max_stop_distance=None)
    try:
        robot.reset(0)
        assert achieved_speed(robot, clk, 0.05) == pytest.approx(0.05, rel=0.02)
    finally:
        robot.close()


def test_franky_stopping_distance_and_the_default_speed_cap():
    """6.2 cm from 0.25 m/s, 0.85 cm from 0.05 m/s (franky 2.0.0's 13 m/s^2, 6500 m/s^3 at factor
    0.1); the default cap keeps a dead client's stop within 2 cm."""
    clk = ManualClock()
    robot, be, fake = franky_setup(clk)
    try:
        hold = 3 * DT
        assert be.stopping_distance(0.25, DT, hold) == pytest.approx(0.0618, abs=5e-4)
        assert be.stopping_distance(0.05, DT, hold) == pytest.approx(0.0085, abs=3e-4)
        assert robot.max_lin_speed == pytest.approx(0.1046, abs=1e-3)
        robot.reset(0)
        for _ in range(20):  # the policy asks for 0.25 m/s; the robot sends the capped speed
            clk.advance(DT)
            robot.apply(np.array([0.25, 0, 0, 0, 0, 0, -1.0]))
        assert np.linalg.norm(_twist(fake.motions[-1][0])[:3]) == pytest.approx(robot.max_lin_speed)
        x_last = float(fake.current_cartesian_state.pose.end_effector_pose.translation[0])
        assert fake.join_motion(5.0)  # the client dies: no renewal, the motion runs out
        x_rest = float(fake.current_cartesian_state.pose.end_effector_pose.translation[0])
        assert 0.018 < x_rest - x_last <= 0.02
    finally:
        robot.close()
    assert braking_distance(0.0, 1.0, 1.0) == 0.0


def test_franky_gripper_width_is_read_once_per_command_not_on_a_timer():
    """Defect 4: the worker read the width every 0.1 s (each read blocks ~0.1 s)."""
    made: list[FakeFrankyGripper] = []

    def gripper_factory(host: str) -> FakeFrankyGripper:
        made.append(FakeFrankyGripper(host, object_width=0.03, time_scale=0.0, read_s=0.02))
        return made[-1]

    robot, be, _fake = franky_setup(gripper_factory=gripper_factory, max_stop_distance=None)
    try:
        robot.reset(0)
        assert made[0].reads == 1  # the reading at start
        for _ in range(10):
            robot.apply(np.array([0.0, 0, 0, 0, 0, 0, -1.0]))  # open: as at start, one move
            time.sleep(0.03)
        _wait_idle(be)
        assert made[0].reads == 2
        robot.apply(np.array([0.0, 0, 0, 0, 0, 0, 1.0]))  # close: a grasp, then one read
        _wait_idle(be)
        st = be.gripper_status()
        assert made[0].reads == 3 and st.grasped is True and st.width == pytest.approx(0.03)
        assert robot.observe()["robot0_gripper_qpos"] == pytest.approx([0.015, 0.015])
    finally:
        robot.close()


def _wait_idle(be, timeout: float = 10.0) -> None:
    t0 = time.monotonic()
    while be.gripper_status().busy:
        assert time.monotonic() - t0 < timeout, "the gripper worker did not finish"
        time.sleep(0.005)


# ------------------------------------------------------------------------------ panda_py


def test_panda_py_achieves_the_commanded_speed():
    """Defect 1: the target advanced by speed x 3 ticks every tick (0.05 m/s ran at ~0.14 m/s)."""
    clk = ManualClock()
    robot, _be, _fake = panda_py_setup(clk, max_stop_distance=None)
    try:
        robot.reset(0)
        assert achieved_speed(robot, clk, 0.05) == pytest.approx(0.05, rel=0.03)
    finally:
        robot.close()


def test_panda_py_stops_the_controller_before_recovering_every_episode():
    """Defect 3: the second reset called ``panda.recover()`` while the controller ran."""
    clk = ManualClock()
    robot, _be, fake = panda_py_setup(clk, home_q=BENT_HOME, max_stop_distance=None)
    try:
        for episode in range(3):
            robot.reset(episode)
            for _ in range(5):
                robot.apply(np.array([0.03, 0, 0, 0, 0, 0, -1.0]))
                clk.advance(DT)
            robot.stop()
    finally:
        robot.close()
    events = [e for _, e in fake.log]
    # each episode: the homing controller (JointPosition), then the Cartesian one
    assert events.count("move_to_joint_position") == 0 and events.count("start_controller") == 6
    for i, e in enumerate(events):
        if e == "recover" and i and "start_controller" in events[:i]:
            last = max(j for j in range(i) if events[j] in ("start_controller", "stop_controller"))
            assert events[last] == "stop_controller"  # never a recover while one runs


def test_panda_py_reflex_is_a_fault_and_the_controller_is_not_restarted():
    """Finding 1: the reflex was recovered and a new controller pushed on."""
    clk = ManualClock()
    robot, _be, fake = panda_py_setup(clk, max_stop_distance=None)
    try:
        robot.reset(0)
        robot.apply(np.array([0.03, 0, 0, 0, 0, 0, -1.0]))
        fake.reflex_at = clk.now() + 0.01
        clk.advance(DT)
        with pytest.raises(RobotFault, match="contact: cartesian_reflex"):
            robot.apply(np.array([0.03, 0, 0, 0, 0, 0, -1.0]))
        n_targets = len(fake.ctrl.targets)
        with pytest.raises(RobotFault):
            robot.apply(np.array([0.03, 0, 0, 0, 0, 0, -1.0]))
        robot.stop()
        events = [e for _, e in fake.log]
        assert events.count("start_controller") == 1 and events[-1] == "stop_controller"
        assert len(fake.ctrl.targets) == n_targets and robot.recoveries == 0
    finally:
        robot.close()


def test_panda_py_nullspace_filter_and_dynamics_factor():
    """The home posture is the null space, targets are smoothed, the twist ramps at f x 13 m/s^2."""
    clk = ManualClock()
    robot, _be, fake = panda_py_setup(clk, f=0.02, home_q=BENT_HOME, max_stop_distance=None)
    try:
        robot.reset(0)
        for _ in range(10):
            robot.apply(np.array([0.05, 0, 0, 0, 0, 0, -1.0]))
            clk.advance(DT)
        ctrl = fake.ctrl
        assert ctrl.filter_coeff == pytest.approx(1.0 - math.exp(-0.001 / DT))
        targets = ctrl.targets
        np.testing.assert_allclose(targets[-1][2], BENT_HOME)  # not panda-py's default pose
        steps = np.diff([t[0][0] for t in targets[1:]])  # x advance per tick (targets[0]: start())
        dv = 0.02 * 13.0 * DT  # the commanded speed may grow by 13 mm/s per tick
        np.testing.assert_allclose(steps[:3], np.arange(1, 4) * dv * DT, rtol=1e-6)  # then 0.05 m/s
        assert steps[-1] == pytest.approx(0.05 * DT)
    finally:
        robot.close()


def test_panda_py_old_default_nullspace_would_pull_to_panda_py_start():
    """Why the null space is passed: the binding's default is panda-py's start pose."""
    from support.franka_fakes import RecordingCartesianImpedance, panda_py

    c = RecordingCartesianImpedance()
    c.set_control(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(c.target[2], panda_py.constants.JOINT_POSITION_START)


def test_panda_py_gripper_runs_in_its_own_process_and_never_stalls_this_one(tmp_path):
    """Defect 4: ``read_once`` holds the GIL ~0.1 s; a thread reading it stalled the loop."""
    log = tmp_path / "gripper.jsonl"
    robot, be, _fake = panda_py_setup(read_s=0.1, time_scale=0.05, call_log=str(log), max_stop_distance=None)
    gaps: list[float] = []
    done = threading.Event()

    def ticker() -> None:
        last = time.monotonic()
        while not done.is_set():
            time.sleep(0.002)
            now = time.monotonic()
            gaps.append(now - last)
            last = now

    t = threading.Thread(target=ticker, name="ticker", daemon=True)
    t.start()
    try:
        robot.reset(0)
        for g in (1.0, -1.0, 1.0, -1.0):  # four commands: four reads in the gripper process
            robot.apply(np.array([0.0, 0, 0, 0, 0, 0, g]))
            _wait_idle(be)
    finally:
        done.set()
        t.join()
        robot.close()
    ops = [json.loads(line)["op"] for line in log.read_text().splitlines()]
    assert ops == ["read", "grasp", "read", "move", "read", "grasp", "read", "move", "read"]
    assert max(gaps) < 0.06  # a GIL-holding read in this process would leave a 0.1 s gap


def test_closing_grasps_with_force_and_an_empty_grasp_is_reported(tmp_path):
    log = tmp_path / "gripper.jsonl"
    robot, be, _fake = panda_py_setup(object_width=None, call_log=str(log), max_stop_distance=None)
    try:
        robot.reset(0)
        robot.apply(np.array([0.0, 0, 0, 0, 0, 0, 1.0]))
        _wait_idle(be)
        step = robot.apply(np.array([0.0, 0, 0, 0, 0, 0, 1.0]))
        st = be.gripper_status()
        assert st.grasped is False and st.failed_grasps == 1 and step.info == {"grasp_failed": True}
        assert robot.apply(np.array([0.0, 0, 0, 0, 0, 0, 1.0])).info == {}  # reported once
    finally:
        robot.close()
    grasp = next(json.loads(line) for line in log.read_text().splitlines() if '"grasp"' in line)
    assert grasp == {
        "op": "grasp",
        "width": 0.0,
        "speed": 0.05,
        "force": 20.0,
        "eps_in": 0.005,
        "eps_out": 0.08,
    }


def test_gripper_process_reports_a_connection_failure():
    from csp_client.robots.base import RobotError
    from csp_client.robots.panda.gripper import GripperConfig, ProcessGripperWorker, libfranka_width

    with pytest.raises(RobotError, match="cannot connect to the gripper"):
        ProcessGripperWorker(functools.partial(int, base=7), "10.0.0.2", libfranka_width, GripperConfig())


# ------------------------------------------------------------------------------ packaging


def test_extras_admit_only_versions_with_the_motions_used_and_a_gil_free_gripper_read():
    """Defect 5: ``franky-control>=0.9`` admitted versions without CartesianVelocityMotion; issue
    22 finding 3: ``>=1.1`` admitted 1.1.0-1.1.3, whose ``Gripper.width`` holds the GIL."""
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert "franky-control>=1.1.4" in extras["panda"]
    assert {"franky-control>=1.1.4", "panda-python>=1.1"} <= set(extras["dev"])
    pins = (ROOT / "constraints" / "dev.txt").read_text().split()
    assert "franky-control==2.0.0" in pins and "panda-python==1.1.1" in pins
