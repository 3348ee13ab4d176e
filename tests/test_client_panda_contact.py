"""The real arm meets the world (issue 22): a wall, a user stop, Ctrl-C while homing, a bad start.

Each test runs the real backends against the fakes of ``support.franka_fakes`` (a wall
the hand pushes into, raising libfranka's ``cartesian_reflex`` above the force threshold; a
user stop that refuses motions while held and takes them again once released), either
tick by tick on a :class:`ManualClock` or as whole ``csp-client`` runs on the real clock.
Each would have caught one finding of the issue (noted in the docstrings).
"""

from __future__ import annotations

import json
import logging
import threading

import numpy as np
import pytest
from support.franka_fakes import (
    FakePanda,
    ManualClock,
    franky,
    franky_parts,
    panda_py_parts,
    require,
)
from support.panda_harness import arm_spec, fake_backend_factory, patched, served
from test_client_panda_backends import franky_setup, panda_py_setup

from csp_client.loop import LoopConfig
from csp_client.robots.base import RobotError, RobotFault
from csp_client.robots.panda import FrankyBackend, PandaPyBackend, PandaRobot
from csp_client.robots.panda.common import CollisionThresholds
from csp_client.runner import ClientOptions, run_client

HZ = 20.0
DT = 1.0 / HZ
FAR_HOME = (0.8, -0.2, 0.3, -2.0, 0.2, 1.9, 0.5)  # ~0.8 rad from the fakes' start: a long homing
PUSH = np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
BACKENDS = ["franky", "panda_py"]


def push_policy(obs, tick, instruction=""):
    """Straight ahead along +x at 5 cm/s, whatever happens (a policy that does not see the wall)."""
    out = np.zeros((16, 7))
    out[:, 0] = 0.05
    out[:, 6] = -1.0
    return out


def _setup(kind: str, clk: ManualClock, **robot_kw):
    """The robot (``robot_kw``: PandaRobot's options), its backend and the fake arm."""
    if kind == "franky":
        return franky_setup(clk, max_stop_distance=None, **robot_kw)
    return panda_py_setup(clk, max_stop_distance=None, **robot_kw)


def _motions(kind: str, fake) -> int:
    """How many motions the client has sent: franky moves, panda_py controller targets."""
    if kind == "franky":
        return len(fake.motions)
    return sum(len(c.targets) for c in fake.controllers)


# ------------------------------------------------------------------------------ a wall


@pytest.mark.parametrize("kind", BACKENDS)
def test_pushing_into_a_wall_ends_in_one_reflex_and_nothing_moves_after(kind):
    """Finding 1: the reflex was recovered every ~100 ms (38 on franky, 74 on panda_py in 8 s)."""
    clk = ManualClock()
    robot, _be, fake = _setup_wall(kind, clk)
    try:
        robot.reset(0)
        with pytest.raises(RobotFault) as info:
            for _ in range(round(8.0 * HZ)):
                robot.apply(PUSH)
                clk.advance(DT)
        assert info.value.kind == "contact" and "cartesian_reflex" in str(info.value)
        sent = _motions(kind, fake)
        for _ in range(40):  # the loop would go on ticking: every call refuses, nothing is sent
            with pytest.raises(RobotFault):
                robot.apply(PUSH)
            clk.advance(DT)
        robot.stop()
        events = [e[1] for e in fake.log]
        assert events.count("reflex") == 1 and _motions(kind, fake) == sent
        assert robot.recoveries == 0 and fake.contact.max_force > 0
    finally:
        robot.close()


def wall_ahead(kind: str) -> float:
    """A wall 1 cm ahead of the fake hand's start (franky's fake starts at x = 0.45 m, panda-py's
    where ``fk`` puts its start joints)."""
    if kind == "franky":
        return 0.46
    return float(FakePanda("h", clock=ManualClock()).pos[0]) + 0.01


def _setup_wall(kind: str, clk: ManualClock):
    """Robot, backend and fake arm with a wall 1 cm ahead.

    panda_py's lag clamp bounds the spring force to ~600 N/m x 2 cm = 12 N, below franky's
    30 N default; the panda_py arm gets a 10 N threshold so that the push ends in a reflex."""
    wall = {"wall_x": wall_ahead(kind)}
    if kind == "franky":
        be = FrankyBackend("10.0.0.2", **franky_parts(clk, time_scale=0.0, read_s=0.0, **wall))
        return PandaRobot(be, HZ, max_stop_distance=None), be, be.robot
    parts = panda_py_parts(clk, time_scale=0.0, read_s=0.0, **wall)
    be = PandaPyBackend("10.0.0.2", collision=CollisionThresholds(force=10.0), **parts)
    return PandaRobot(be, HZ, max_stop_distance=None), be, be.panda


@pytest.mark.slow
@pytest.mark.parametrize("kind", BACKENDS)
def test_a_run_pushed_into_a_wall_ends_with_the_fault_in_the_summary_json_and_recording(
    kind, tmp_path, capsys, monkeypatch
):
    """The fault is everywhere a user looks; the remaining episodes do not run."""
    from csp_client import cli

    wall_x = wall_ahead(kind)
    made: list = []
    record = tmp_path / "run.hdf5"
    link_kw = served(push_policy, arm_spec())
    monkeypatch.setattr(cli, "run_client", lambda opts, **kw: run_client(opts, **kw, **link_kw))
    argv = ["--robot", "panda", "--server", "fake://", "--panda-backend", kind, "--episodes", "3",
            "--max-steps", "200", "--record", str(record), "--json", "--collision-force", "10"]  # fmt: skip
    with patched(make_backend=fake_backend_factory(made, time_scale=0.0, read_s=0.0, wall_x=wall_x)):
        code = cli.main(argv)
    cap = capsys.readouterr()
    summary = json.loads(cap.out.strip().splitlines()[-1])
    assert code == 1 and summary["arm_faults"] == 1 and summary["episodes"] == 1  # no second episode
    first = summary["per_episode"][0]
    assert first["fault"] == "contact" and "cartesian_reflex" in first["error"] and first["steps"] < 200
    assert "cartesian_reflex" in summary["fault"] and "ARM FAULT" in cap.err
    h5py = pytest.importorskip("h5py")
    with h5py.File(record) as f:
        attrs = dict(f["data"]["demo_0"].attrs)
    assert attrs["fault"] == "contact" and "cartesian_reflex" in attrs["error"]
    fake = made[0].robot if kind == "franky" else made[0].panda
    assert [e[1] for e in fake.log].count("reflex") == 1


# ------------------------------------------------------------------------------ a user stop


@pytest.mark.parametrize("kind", BACKENDS)
def test_a_brief_user_stop_is_a_fault_and_the_arm_is_not_resumed_after_release(kind):
    """Finding 1: a brief press of the user stop was recovered and the policy went on."""
    clk = ManualClock()
    robot, _be, fake = _setup(kind, clk)
    try:
        robot.reset(0)
        for _ in range(5):
            robot.apply(PUSH)
            clk.advance(DT)
        fake.press_user_stop()
        clk.advance(0.3)
        fake.release_user_stop()  # the arm would take motions again now
        with pytest.raises(RobotFault) as info:
            robot.apply(PUSH)
        assert info.value.kind == "user_stop"
        sent = _motions(kind, fake)
        for _ in range(10):
            with pytest.raises(RobotFault):
                robot.apply(PUSH)
            clk.advance(DT)
        with pytest.raises(RobotFault):
            robot.reset(1)
        assert _motions(kind, fake) == sent
        robot.clear_fault()  # the operator's reset, then the arm moves again
        robot.reset(1)
        robot.apply(PUSH)
        assert _motions(kind, fake) > sent
    finally:
        robot.close()


# ------------------------------------------------------------------------------ homing


@pytest.mark.parametrize("kind", BACKENDS)
def test_one_stop_request_stops_homing_and_the_arm_stands_short_of_home(kind):
    """Finding 4: the first Ctrl-C during homing did nothing (franky stopped on the second,
    panda_py's ``move_to_joint_position`` could not be stopped)."""
    clk = ManualClock()
    robot, _be, fake = _setup(kind, clk, home_q=FAR_HOME)
    t_stop = clk.now() + 1.0

    class StopAt(threading.Event):
        """Ctrl-C one second into the homing (on the fake clock)."""

        def is_set(self) -> bool:
            return clk.now() >= t_stop

    robot.stop_event = StopAt()
    try:
        robot.reset(0)
        q = np.asarray(fake.q)
        assert clk.now() - t_stop < 0.5  # the fake clock: homing returned soon after the stop
        assert float(np.max(np.abs(q - np.asarray(FAR_HOME)))) > 0.1  # short of home
        clk.advance(0.5)
        q_later = np.asarray(fake.q)
        np.testing.assert_allclose(q_later, q, atol=1e-3)  # and it stands there
    finally:
        robot.close()


@pytest.mark.parametrize("kind", BACKENDS)
def test_homing_without_a_stop_reaches_home(kind):
    clk = ManualClock()
    robot, _be, fake = _setup(kind, clk, home_q=FAR_HOME)
    try:
        robot.reset(0)
        np.testing.assert_allclose(np.asarray(fake.q), FAR_HOME, atol=0.011)
    finally:
        robot.close()


@pytest.mark.parametrize("kind", BACKENDS)
def test_a_reflex_while_homing_ends_the_run_on_both_backends(kind):
    """Finding 4: a panda_py reflex while homing was a warning, and the episode started there."""
    clk = ManualClock()
    robot, _be, fake = _setup(kind, clk, home_q=FAR_HOME)
    fake.reflex_at = clk.now() + 0.5
    try:
        with pytest.raises(RobotFault, match="homing: contact: cartesian_reflex"):
            robot.reset(0)
        with pytest.raises(RobotFault):
            robot.reset(1)
    finally:
        robot.close()


@pytest.mark.slow
@pytest.mark.parametrize("kind", BACKENDS)
def test_a_stop_while_homing_interrupts_the_run_before_any_request(kind):
    """The run's stop event (what one Ctrl-C sets) reaches the homing; nothing is asked for."""
    made: list = []
    stop = threading.Event()
    opts = ClientOptions(robot="panda", server="fake://", panda_backend=kind, panda_host="10.0.0.2",
                         home_q=FAR_HOME, episodes=2, loop=LoopConfig(max_steps=40))  # fmt: skip

    def ctrl_c_while_homing() -> None:
        """One Ctrl-C 0.3 s after the homing motion started (what the CLI's first SIGINT sets)."""
        for _ in range(3000):
            fake = None if not made else (made[0].robot if kind == "franky" else made[0].panda)
            started = fake is not None and (fake.motions if kind == "franky" else fake.controllers)
            if started:
                threading.Event().wait(0.3)
                break
            threading.Event().wait(0.005)
        stop.set()

    watcher = threading.Thread(target=ctrl_c_while_homing, daemon=True)
    with patched(make_backend=fake_backend_factory(made, time_scale=0.0, read_s=0.0)):
        watcher.start()
        out = run_client(opts, stop=stop, **served(push_policy, arm_spec()))
    watcher.join()
    assert len(out.results) == 1 and out.results[0].interrupted and out.results[0].requests == 0
    fake = made[0].robot if kind == "franky" else made[0].panda
    assert float(np.max(np.abs(np.asarray(fake.q) - np.asarray(FAR_HOME)))) > 0.05


@pytest.mark.slow
@pytest.mark.parametrize("start", [(0.95, 0.0, 0.3), (0.45, 0.0, -0.05)], ids=["beyond", "under-the-table"])
def test_a_start_pose_outside_the_workspace_is_refused_before_any_motion(start):
    """Finding 4: homing ignored the workspace box; here the arm starts 20 cm beyond it, or
    5 cm under its floor."""
    made: list = []
    opts = ClientOptions(robot="panda", server="fake://", panda_backend="franky", panda_host="10.0.0.2",
                         episodes=1, loop=LoopConfig(max_steps=40))  # fmt: skip
    with patched(make_backend=fake_backend_factory(made, time_scale=0.0, read_s=0.0, start=start)):
        out = run_client(opts, **served(push_policy, arm_spec()))
    res = out.results[0]
    assert "outside the workspace box" in (res.error or "") and res.steps == 0 and res.requests == 0
    assert not any(isinstance(m, franky.CartesianVelocityMotion) for m, _ in made[0].robot.motions)


# ------------------------------------------------------------------------------ panda_py set-up


def test_panda_py_sets_the_collision_thresholds_it_is_given():
    """Finding 5: panda-py sets none; the arm kept what the last program left (100 N here)."""
    clk = ManualClock()
    _robot, be, fake = panda_py_setup(clk)
    try:
        assert fake.force_threshold == 30.0  # franky's default, not the fake's leftover 100 N
    finally:
        be.close()
    parts = panda_py_parts(clk, time_scale=0.0, read_s=0.0)
    be = PandaPyBackend("10.0.0.2", collision=CollisionThresholds(torque=15.0, force=12.0), **parts)
    try:
        assert be.panda.force_threshold == 12.0
    finally:
        be.close()
    with pytest.raises(ValueError, match="positive"):
        CollisionThresholds(force=0.0)


def test_franky_sets_the_collision_thresholds_it_is_given():
    clk = ManualClock()
    _robot, be, fake = franky_setup(clk)
    be.close()
    assert (fake.torque_threshold, fake.force_threshold) == (20.0, 30.0)
    calls = [x for _, e, x in fake.log if e == "set_collision_behavior"]
    assert calls == [([20.0] * 7, [30.0] * 6)]


def test_panda_py_refuses_to_run_without_real_time_unless_allowed(caplog):
    """Finding 5: panda-py's Panda ignores a missing real-time kernel silently."""
    parts = panda_py_parts(ManualClock(), time_scale=0.0, read_s=0.0)
    parts["realtime_kernel"] = lambda: False
    with pytest.raises(RobotError, match=r"not real-time.*--allow-no-realtime"):
        PandaPyBackend("10.0.0.2", **parts)
    with caplog.at_level(logging.WARNING):
        be = PandaPyBackend("10.0.0.2", require_realtime=False, **parts)
    try:
        lf = pytest.importorskip("panda_py.libfranka")
        assert be.panda.realtime_config == lf.RealtimeConfig.kIgnore
        assert any("NO REAL-TIME KERNEL" in r.getMessage() for r in caplog.records)
    finally:
        be.close()
    parts["realtime_kernel"] = lambda: True
    be = PandaPyBackend("10.0.0.2", **parts)
    try:
        assert be.panda.realtime_config == lf.RealtimeConfig.kEnforce
    finally:
        be.close()


# ------------------------------------------------------------------------------ the wheels


def test_an_installed_but_broken_wheel_fails_instead_of_skipping():
    """When the [panda] extra is installed (its distribution is there), an import that fails
    is an error; only a missing distribution skips."""
    with pytest.raises(ImportError):
        require("franky_not_a_module", "franky-control")  # the distribution exists here
    with pytest.raises(pytest.skip.Exception):
        require("franky_not_a_module", "not-a-distribution-csp")
