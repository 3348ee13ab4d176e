"""The Franka fakes (tests/support/franka_fakes.py) are faithful: the real libraries' call
signatures, and the behaviours of franky 2.0 / panda-py 1.1 the backends depend on."""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from support.franka_fakes import (
    HOME_Q,
    MAX_WIDTH,
    FakeFrankyGripper,
    FakeFrankyRobot,
    FakeLibfrankaGripper,
    FakeLibfrankaRobot,
    FakePanda,
    FakeRobotState,
    ManualClock,
    RecordingCartesianImpedance,
    RecordingJointPosition,
    franky,
    panda_py,
)


def _signatures(doc: str, name: str) -> list[list[str]]:
    """Parameter names of every pybind11 signature of ``name`` in ``doc`` (without self)."""
    out = []
    for m in re.finditer(rf"{name}\((.*?)\) ->", doc or ""):
        depth, cur, parts = 0, "", []
        for ch in m.group(1):
            if ch in "[(" or ch == "{":
                depth += 1
            elif ch in "])}":
                depth -= 1
            if ch == "," and depth == 0:
                parts.append(cur)
                cur = ""
            else:
                cur += ch
        parts.append(cur)
        names = [p.strip().split(":")[0].split("=")[0].strip() for p in parts if p.strip()]
        out.append([n for n in names if n != "self"])
    return out


def _positional(fn: Callable[..., Any]) -> list[str]:
    import inspect

    return [
        p.name
        for p in inspect.signature(fn).parameters.values()
        if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.name != "self"
    ]


@pytest.mark.parametrize(
    ("real", "fake", "methods"),
    [
        (
            franky.Robot,
            FakeFrankyRobot,
            [
                "__init__",
                "move",
                "join_motion",
                "poll_motion",
                "recover_from_errors",
                "stop",
                "set_collision_behavior",
            ],
        ),
        (franky.Gripper, FakeFrankyGripper, ["__init__", "move", "grasp", "homing", "stop"]),
        (
            panda_py.Panda,
            FakePanda,
            [
                "__init__",
                "start_controller",
                "stop_controller",
                "recover",
                "raise_error",
                "get_position",
                "get_orientation",
                "get_state",
                "move_to_joint_position",
                "is_moving",
                "get_robot",
            ],
        ),
        (panda_py.libfranka.Robot, FakeLibfrankaRobot, ["set_collision_behavior"]),
        (panda_py.controllers.JointPosition, RecordingJointPosition, ["__init__", "set_control"]),
        (
            panda_py.libfranka.Gripper,
            FakeLibfrankaGripper,
            ["__init__", "move", "grasp", "homing", "read_once"],
        ),
        (
            panda_py.controllers.CartesianImpedance,
            RecordingCartesianImpedance,
            ["__init__", "set_control", "set_filter"],
        ),
    ],
)
def test_fakes_take_the_real_signatures(real, fake, methods):
    """The fake's positional parameters lead one real overload's: a wrong keyword fails here too.

    (A fake may leave out trailing optional parameters the backends never pass; its own
    extras, such as the clock, are keyword-only.)
    """
    for name in methods:
        variants = _signatures(getattr(real, name).__doc__, name)
        assert variants, f"no signature for {real.__name__}.{name}"
        mine = _positional(getattr(fake, name))
        assert any(v[: len(mine)] == mine for v in variants), (name, mine, variants)


def test_fake_properties_match_the_real_ones():
    for real, fake, props in (
        (
            franky.Robot,
            FakeFrankyRobot,
            ["current_cartesian_state", "current_joint_state", "has_errors", "state"],
        ),
        (franky.Gripper, FakeFrankyGripper, ["width", "is_grasped", "max_width"]),
        (panda_py.Panda, FakePanda, ["q"]),
    ):
        for p in props:
            assert isinstance(getattr(real, p), property) or "property" in type(getattr(real, p)).__name__
            assert isinstance(getattr(fake, p), property), p
    assert isinstance(FakeFrankyRobot.relative_dynamics_factor, property)


def test_franky_fake_refuses_a_type_switch_while_a_motion_runs_and_rethrows_async_errors():
    clk = ManualClock()
    r = FakeFrankyRobot("h", clock=clk)
    r.move(
        franky.CartesianVelocityMotion(franky.Twist([0.05, 0, 0], [0, 0, 0]), franky.Duration(150)),
        asynchronous=True,
    )
    clk.advance(0.01)
    with pytest.raises(franky.InvalidMotionTypeException):
        r.move(franky.JointMotion(np.asarray(HOME_Q)))
    with pytest.raises(franky.InvalidOperationException):
        r.recover_from_errors()
    assert r.join_motion(5.0) and not r.is_in_control
    r.move(franky.JointMotion(np.asarray(HOME_Q)))  # after the join: fine
    # a reflex in an asynchronous motion surfaces on the next move, then recovery is needed
    r.move(
        franky.CartesianVelocityMotion(franky.Twist([0.05, 0, 0], [0, 0, 0]), franky.Duration(150)),
        asynchronous=True,
    )
    r.reflex_at = clk.now() + 0.02
    clk.advance(0.05)
    with pytest.raises(franky.ControlException, match="reflex"):
        r.move(franky.CartesianVelocityStopMotion(), asynchronous=True)
    assert r.has_errors
    assert r.recover_from_errors() and not r.has_errors
    with pytest.raises(TypeError):
        r.move("not a motion")


def test_franky_fake_holds_a_velocity_motion_for_its_duration_then_ramps_down():
    clk = ManualClock()
    r = FakeFrankyRobot("h", clock=clk)
    r.relative_dynamics_factor = 0.1  # 0.9 m/s^2
    x0 = float(r.pos[0])
    r.move(
        franky.CartesianVelocityMotion(franky.Twist([0.09, 0, 0], [0, 0, 0]), franky.Duration(150)),
        asynchronous=True,
    )
    clk.advance(0.15)
    assert r.is_in_control and float(r.vel[0]) == pytest.approx(0.09)  # 0.1 s ramp, then holding
    assert r.join_motion(5.0)
    # 0.1 s ramp up + 0.05 s at speed + 0.1 s ramp down: 0.45 + 0.45 + 0.45 cm
    assert float(r.pos[0]) - x0 == pytest.approx(0.0135, abs=2e-4)


def test_panda_fake_refuses_recover_during_control_and_reports_a_reflex_once():
    clk = ManualClock()
    p = FakePanda("h", clock=clk)
    ctrl = RecordingCartesianImpedance(filter_coeff=1.0)
    p.start_controller(ctrl)
    with pytest.raises(RuntimeError, match="Cannot perform this operation"):
        p.recover()
    p.reflex_at = clk.now() + 0.01
    clk.advance(0.02)
    with pytest.raises(RuntimeError, match="reflex"):
        p.raise_error()
    p.raise_error()  # once
    assert p.is_moving()  # panda-py does not stop the controller on a reflex
    p.recover()  # the control loop is gone: libfranka reads the state again
    with pytest.raises(TypeError):
        p.start_controller("not a controller")


def test_panda_fake_follows_the_filtered_target():
    clk = ManualClock()
    p = FakePanda("h", clock=clk)
    ctrl = RecordingCartesianImpedance(filter_coeff=0.02)
    p.start_controller(ctrl)
    x0 = p.get_position()
    ctrl.set_control(x0 + np.array([0.01, 0.0, 0.0]), p.get_orientation(), np.asarray(HOME_Q))
    clk.advance(2.0)
    np.testing.assert_allclose(p.get_position(), x0 + np.array([0.01, 0.0, 0.0]), atol=1e-4)
    np.testing.assert_allclose(x0, panda_py.fk(np.asarray(HOME_Q))[:3, 3])


@pytest.mark.parametrize("holds_gil", [False, True])
def test_gripper_reads_block_and_the_libfranka_one_holds_the_gil(holds_gil):
    g = FakeLibfrankaGripper("h") if holds_gil else FakeFrankyGripper("h")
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
    time.sleep(0.02)
    t0 = time.monotonic()
    width = g.read_once().width if holds_gil else g.width
    took = time.monotonic() - t0
    done.set()
    t.join()
    assert width == pytest.approx(MAX_WIDTH) and took >= 0.09
    assert (max(gaps) >= 0.09) is holds_gil  # only a GIL-holding read stops the other thread


def test_grasp_window_and_finger_travel():
    g = FakeFrankyGripper("h", object_width=0.03, time_scale=0.0)
    assert g.grasp(0.0, 0.05, 20.0, epsilon_inner=0.005, epsilon_outer=0.08)
    assert g._d == pytest.approx(0.03)
    assert not g.grasp(0.0, 0.05, 20.0, epsilon_inner=0.005, epsilon_outer=0.005)  # 3 cm is outside
    empty = FakeFrankyGripper("h", object_width=None, time_scale=0.0)
    assert empty.grasp(0.0, 0.05, 20.0, epsilon_inner=0.005, epsilon_outer=0.08)  # libfranka says yes...
    assert empty._d == 0.0  # ...but the fingers met nothing


def test_franky_fake_wall_reflexes_at_the_force_threshold_and_user_stop_refuses_while_held():
    clk = ManualClock()
    r = FakeFrankyRobot("h", clock=clk, wall_x=0.46)
    r.set_collision_behavior(20.0, 10.0)
    push = franky.CartesianVelocityMotion(franky.Twist([0.05, 0, 0], [0, 0, 0]), franky.Duration(150))
    raised = []
    for _ in range(40):
        try:
            r.move(push, asynchronous=True)
        except franky.ControlException as exc:  # the next move rethrows what ended the last one
            raised.append(str(exc))
            break
        clk.advance(0.05)
    assert r.has_errors and 10.0 < r.contact.max_force < 11.0  # 20 kN/m: 0.5 mm past the wall
    assert len(raised) == 1 and "cartesian_reflex" in raised[0]
    assert r.recover_from_errors()
    r.contact.wall_x = None  # the obstacle is taken away
    r.move(push, asynchronous=True)
    r.press_user_stop()
    with pytest.raises(franky.ControlException, match="User Stop pressed"):
        r.join_motion(1.0)
    r.move(push, asynchronous=True)  # held: rejected, reported on the next call
    with pytest.raises(franky.ControlException, match="User stopped"):
        r.join_motion(1.0)
    with pytest.raises(franky.CommandException, match="User stopped"):
        r.recover_from_errors()
    r.release_user_stop()
    r.move(push, asynchronous=True)  # released: the arm moves again without any recovery
    assert r.is_in_control


def test_panda_fake_wall_reflexes_at_the_threshold_it_was_given_and_user_stop_ends_control():
    clk = ManualClock()
    p = FakePanda("h", clock=clk)
    x0 = p.get_position()
    p = FakePanda("h", clock=clk, wall_x=float(x0[0]) + 0.005)
    assert p.force_threshold == 100.0  # panda-py sets none: the last program's (here 100 N)
    p.get_robot().set_collision_behavior([20.0] * 7, [20.0] * 7, [8.0] * 6, [8.0] * 6)
    ctrl = RecordingCartesianImpedance(filter_coeff=1.0)
    p.start_controller(ctrl)
    ctrl.set_control(x0 + np.array([0.02, 0.0, 0.0]), p.get_orientation(), np.asarray(HOME_Q))
    clk.advance(2.0)
    with pytest.raises(RuntimeError, match="cartesian_reflex"):
        p.raise_error()
    assert p.contact.max_force > 8.0
    with pytest.raises(TypeError):
        p.get_robot().set_collision_behavior([1.0] * 6, [1.0] * 7, [1.0] * 6, [1.0] * 6)
    p.stop_controller()
    p.start_controller(RecordingCartesianImpedance(filter_coeff=1.0))
    p.press_user_stop()
    with pytest.raises(RuntimeError, match="User Stop pressed"):
        p.raise_error()
    with pytest.raises(RuntimeError, match="User stopped"):
        p.recover()
    p.release_user_stop()
    p.recover()


def test_the_fakes_report_the_external_force_as_the_libraries_do():
    """``O_F_ext_hat_K`` is a read-only property of both libraries' ``RobotState`` (franky: an
    ndarray, panda-py: a list of 6 floats); pushing the wall along +x reads positive x (libfranka:
    the force the robot applies to the world)."""
    lf_state = panda_py.libfranka.RobotState
    for cls, kind in ((franky.RobotState, "NDArray"), (lf_state, "list[float]")):
        prop = cls.O_F_ext_hat_K
        assert isinstance(prop, property) and prop.fset is None and kind in prop.fget.__doc__
    assert isinstance(franky.Robot.state, property) and isinstance(FakeFrankyRobot.state, property)
    assert isinstance(FakeRobotState.O_F_ext_hat_K, property) and FakeRobotState.O_F_ext_hat_K.fset is None
    clk = ManualClock()
    r = FakeFrankyRobot("h", clock=clk, wall_x=0.451)
    r.move(
        franky.CartesianVelocityMotion(franky.Twist([0.05, 0, 0], [0, 0, 0]), franky.Duration(150)),
        asynchronous=True,
    )
    clk.advance(0.1)
    w = r.state.O_F_ext_hat_K
    assert isinstance(w, np.ndarray) and w.shape == (6,) and w[0] > 1.0 and np.all(w[1:] == 0)
    assert float(r.current_cartesian_state.pose.end_effector_pose.translation[0]) < float(r.cmd[0])
    p = FakePanda("h", clock=clk, force_bias=(0.0, 0.0, 9.8))
    w = p.get_state().O_F_ext_hat_K
    assert isinstance(w, list) and len(w) == 6 and w[2] == pytest.approx(9.8)
