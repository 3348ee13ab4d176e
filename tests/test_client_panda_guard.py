"""The client's contact guard (issue 22, left open): a slow push is a contact fault at the defaults.

panda_py's lag clamp bounds its push to ~12 N, below the default 30 N collision threshold,
so libfranka never reflexes and the arm pressed a wall (or a person) for as long as the
policy asked. The guard (``robots/panda/contact_guard.py``) ends that with the same sticky
``contact`` fault a reflex gives, on both backends; these tests push the fakes' wall at the
DEFAULT thresholds and drive free motion (reversals, turns, stop-and-go, random commands,
slow and fast dynamics, a carried payload) that must never trip it.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from support.franka_fakes import ManualClock, franky_parts, panda_py_parts
from support.panda_harness import arm_spec, fake_backend_factory, patched, served
from test_client_panda_contact import _motions, push_policy, wall_ahead

from csp_client.robots.base import RobotFault
from csp_client.robots.panda import FrankyBackend, PandaPyBackend, PandaRobot
from csp_client.robots.panda.common import CollisionThresholds
from csp_client.robots.panda.contact_guard import ContactGuard, ContactGuardConfig
from csp_client.runner import run_client

HZ = 20.0
DT = 1.0 / HZ
PUSH = np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
BACKENDS = ["franky", "panda_py"]
#: A fault must come within this many ticks of the first tick (the wall is 1 cm ahead at
#: 5 cm/s: contact after ~0.2 s, then the guard's 5 ticks and the lag building up).
BOUND_TICKS = 20


def _robot(kind: str, clk: ManualClock, *, f: float = 0.1, collision=None, **fake_kw):
    """Robot (default guard, default speed cap), its fake arm; the backend's default thresholds."""
    extra = {} if collision is None else {"collision": collision}
    if kind == "franky":
        be = FrankyBackend(
            "10.0.0.2", dynamics_factor=f, **franky_parts(clk, time_scale=0.0, read_s=0.0, **fake_kw), **extra
        )
        fake = be.robot
    else:
        parts = panda_py_parts(clk, time_scale=0.0, read_s=0.0, **fake_kw)
        be = PandaPyBackend("10.0.0.2", dynamics_factor=f, **parts, **extra)
        fake = be.panda
    return PandaRobot(be, HZ, workspace=None), fake


def _push_until_fault(
    robot: PandaRobot, clk: ManualClock, before_tick=lambda: None, ticks: int = 160
) -> tuple[int, RobotFault]:
    for i in range(ticks):
        before_tick()
        try:
            robot.apply(PUSH)
        except RobotFault as fault:
            return i, fault
        assert robot.fault is None, "a tick that returned left a fault standing (it was not raised)"
        clk.advance(DT)
    raise AssertionError(f"no fault in {ticks} ticks of pushing the wall")


@pytest.mark.parametrize("kind", BACKENDS)
def test_at_the_default_thresholds_a_slow_push_into_a_wall_is_a_contact_fault_and_nothing_moves_after(kind):
    clk = ManualClock()
    robot, fake = _robot(kind, clk, wall_x=wall_ahead(kind))
    try:
        assert fake.force_threshold == 30.0  # the default collision behaviour, set by the backend
        robot.reset(0)
        before: list[int] = []
        tick, fault = _push_until_fault(robot, clk, lambda: before.append(_motions(kind, fake)))
        assert fault.kind == "contact" and tick <= BOUND_TICKS
        if kind == "panda_py":  # no reflex at ~12 N: the guard is what stopped it
            assert _motions(kind, fake) == before[-1]  # before the tick's motion (franky's fake
            # counts the move that rethrows its reflex)
            assert "client_contact_guard" in str(fault) and fake.contact.max_force < 13.0
            assert [e[1] for e in fake.log].count("reflex") == 0
            assert robot.errors[-1].reasons == ("client_contact_guard",)
        sent = _motions(kind, fake)
        for _ in range(40):  # the loop would go on ticking: nothing more is sent
            with pytest.raises(RobotFault):
                robot.apply(PUSH)
            clk.advance(DT)
        robot.stop()
        with pytest.raises(RobotFault):
            robot.reset(1)
        assert _motions(kind, fake) == sent
        assert robot.recoveries == 0
    finally:
        robot.close()


def test_the_guard_stops_franky_too_when_its_reflex_threshold_is_set_high():
    """One implementation for both backends: with a 200 N reflex, franky's push into a rigid
    surface is the guard's (franky's own controller holds the measured hand back at it)."""
    clk = ManualClock()
    robot, fake = _robot(
        "franky",
        clk,
        collision=CollisionThresholds(force=200.0),
        wall_x=wall_ahead("franky"),
        wall_stiffness=2e5,  # a table: the hand stops at it
    )
    try:
        robot.reset(0)
        tick, fault = _push_until_fault(robot, clk)
        assert fault.kind == "contact" and "client_contact_guard" in str(fault) and tick <= BOUND_TICKS
        assert [e[1] for e in fake.log].count("reflex") == 0
    finally:
        robot.close()


def test_with_the_guard_off_panda_py_presses_the_wall_for_as_long_as_it_is_told():
    """What the guard closes (``--contact-guard-ticks 0``): no reflex, no fault, ~12 N for 8 s."""
    clk = ManualClock()
    parts = panda_py_parts(clk, time_scale=0.0, read_s=0.0, wall_x=wall_ahead("panda_py"))
    be = PandaPyBackend("10.0.0.2", **parts)
    robot = PandaRobot(be, HZ, workspace=None, contact_guard=ContactGuardConfig(ticks=0))
    try:
        robot.reset(0)
        for _ in range(160):
            robot.apply(PUSH)
            clk.advance(DT)
        assert robot.fault is None and 11.0 < be.panda.contact.max_force < 13.0
    finally:
        robot.close()


def _free_motions(rng: np.random.Generator) -> dict[str, list[np.ndarray]]:
    """Commands the speed cap clips (0.3 m/s asked): the hardest free motion the client sends."""
    v = 0.3
    seqs = {f"square wave {p} ticks": [np.array([v if (k // p) % 2 == 0 else -v, 0, 0]) for k in range(80)]
            for p in (1, 2, 3, 4, 6, 10, 20)}  # fmt: skip
    seqs["random"] = [rng.uniform(-v, v, 3) for _ in range(120)]
    seqs["random directions"] = [v * d / np.linalg.norm(d) for d in rng.normal(size=(120, 3))]
    seqs["stop and go"] = [np.array([v, 0, 0]) if (k // 5) % 3 else np.zeros(3) for k in range(90)]
    seqs["90 degree turns"] = [
        np.array([v, 0, 0]) if (k // 10) % 2 else np.array([0, v, 0]) for k in range(80)
    ]
    seqs["slow ramp"] = [np.array([0.002 * k, 0, 0]) for k in range(60)]
    return seqs


@pytest.mark.slow
@pytest.mark.parametrize("f", [0.02, 0.1, 1.0], ids=lambda f: f"factor {f}")
@pytest.mark.parametrize("kind", BACKENDS)
def test_free_motion_never_trips_the_guard(kind, f):
    """Reversals, turns and accelerations at the speed cap, slow or fast dynamics: no fault.

    (At factor 0.02 a guard that judged the raw command, not the acceleration-limited one,
    faulted on square waves of 6 ticks and more.)"""
    clk = ManualClock()
    robot, _fake = _robot(kind, clk, f=f)
    rng = np.random.default_rng(0)
    try:
        for i, (name, seq) in enumerate(_free_motions(rng).items()):
            robot.reset(i)
            for v in seq:
                step = robot.apply(np.r_[v, 0.0, 0.0, 0.0, -1.0])
                assert not step.recovered, name
                clk.advance(DT)
            robot.stop()
            clk.advance(0.5)
        assert robot.fault is None and robot.guard.max_streak < robot.guard.config.ticks
    finally:
        robot.close()


@pytest.mark.parametrize("kind", BACKENDS)
def test_a_carried_payload_reads_as_force_but_a_moving_hand_is_not_held_back(kind):
    """An unmodelled 2 kg object reads +19.6 N along z (the hand holds it up): lifting it is free
    motion at any speed, up or down."""
    clk = ManualClock()
    robot, _fake = _robot(kind, clk, force_bias=(0.0, 0.0, 19.6))
    try:
        robot.reset(0)
        np.testing.assert_allclose(robot.backend.read().ext_force, [0.0, 0.0, 19.6])
        for v in (0.02, 0.05, 0.3):
            for _ in range(30):
                robot.apply(np.array([0.0, 0.0, v, 0.0, 0.0, 0.0, -1.0]))
                clk.advance(DT)
            for _ in range(10):
                robot.apply(np.array([0.0, 0.0, -v, 0.0, 0.0, 0.0, -1.0]))
                clk.advance(DT)
        assert robot.fault is None
    finally:
        robot.close()


@pytest.mark.slow
def test_a_run_at_the_default_thresholds_ends_with_the_guard_fault_everywhere(tmp_path, capsys, monkeypatch):
    """The CLI at its defaults on panda_py: the fault in the summary, --json and the recording;
    with ``--contact-guard-ticks 0`` the same run presses on to its last step (the flag is wired)."""
    from csp_client import cli

    link_kw = served(push_policy, arm_spec())
    monkeypatch.setattr(cli, "run_client", lambda opts, **kw: run_client(opts, **kw, **link_kw))
    for ticks, record in (("5", tmp_path / "on.hdf5"), ("0", tmp_path / "off.hdf5")):
        argv = ["--robot", "panda", "--server", "fake://", "--panda-backend", "panda_py", "--episodes", "2",
                "--max-steps", "120", "--record", str(record), "--json",
                "--contact-guard-ticks", ticks]  # fmt: skip
        wall = {"wall_x": wall_ahead("panda_py")}
        with patched(make_backend=fake_backend_factory([], time_scale=0.0, read_s=0.0, **wall)):
            code = cli.main(argv)
        cap = capsys.readouterr()
        summary = json.loads(cap.out.strip().splitlines()[-1])
        if ticks == "0":
            assert code == 0 and summary["arm_faults"] == 0 and summary["per_episode"][0]["steps"] == 120
            continue
        assert code == 1 and summary["arm_faults"] == 1 and summary["episodes"] == 1
        first = summary["per_episode"][0]
        assert (
            first["fault"] == "contact" and "client_contact_guard" in first["error"] and first["steps"] < 40
        )
        assert "client_contact_guard" in summary["fault"] and "ARM FAULT" in cap.err
        h5py = pytest.importorskip("h5py")
        with h5py.File(record) as fh:
            attrs = dict(fh["data"]["demo_0"].attrs)
        assert attrs["fault"] == "contact" and "client_contact_guard" in attrs["error"]


def test_a_dry_run_on_the_fake_backend_moves_freely_and_never_faults():
    """``--panda-backend fake`` (no library, no arm): its hand follows the commands, so a policy
    that moves is not a hand held back (it once faulted after 9 ticks)."""
    from csp_client.loop import LoopConfig
    from csp_client.runner import ClientOptions

    opts = ClientOptions(robot="panda", server="fake://", panda_backend="fake", episodes=1,
                         loop=LoopConfig(max_steps=60))  # fmt: skip
    res = run_client(opts, **served(push_policy, arm_spec())).results[0]
    assert res.fault is None and res.error is None and res.steps == 60


# ------------------------------------------------------------------------------ the guard alone


def _guard(**kw) -> ContactGuard:
    return ContactGuard(ContactGuardConfig(**kw), DT, lin_accel=100.0)


NO_FORCE = np.full(3, np.nan)


def _held(
    g: ContactGuard, ticks: int, force=NO_FORCE, v=(0.05, 0.0, 0.0), move: float = 0.0
) -> list[str | None]:
    """``ticks`` ticks told to move at ``v`` while the hand advances ``move`` m per tick."""
    pos = np.zeros(3)
    out = []
    g.check(pos, force)
    g.commanded(pos, np.asarray(v))
    for _ in range(ticks):
        pos = pos + np.array([move, 0.0, 0.0])
        out.append(g.check(pos, force))
        g.commanded(pos, np.asarray(v))
    return out


def test_the_guard_counts_held_ticks_in_a_row_and_a_free_tick_starts_over():
    g = _guard()
    seen = _held(g, 8)  # lag grows 2.5 mm a tick: >= 1 cm from the 4th tick on
    assert seen[:7] == [None] * 7 and seen[7] is not None and "held back for 5 ticks" in seen[7]
    g.reset()
    seen = _held(g, 30, move=0.0025)  # it moves as told: never held
    assert seen == [None] * 30 and g.streak == 0


def test_the_force_alone_counts_while_the_hand_is_held_and_an_unknown_force_does_not():
    g = _guard(lag_m=0.019)  # the lag never reaches it in 5 ticks
    assert _held(g, 5, force=np.array([12.0, 0.0, 0.0]))[-1] is not None
    g.reset()
    assert _held(g, 5, force=np.array([-12.0, 0.0, 0.0])) == [None] * 5  # pulled, not pushing
    g.reset()
    assert _held(g, 5, force=np.array([12.0, 0.0, 0.0]), move=0.0025) == [None] * 5  # moving
    g.reset()
    assert _held(g, 5) == [None] * 5  # NaN: the lag alone decides


def test_slow_commands_are_not_judged_and_zero_ticks_turn_the_guard_off():
    assert _held(_guard(), 40, v=(0.004, 0.0, 0.0)) == [None] * 40  # under min_speed (5 mm/s)
    assert _held(_guard(ticks=0), 40) == [None] * 40
    assert _held(_guard(min_speed=0.001), 80, v=(0.004, 0.0, 0.0))[-1] is not None


@pytest.mark.parametrize(
    "kw",
    [{"lag_m": 0.0}, {"force_n": float("nan")}, {"ticks": -1}, {"lag_m": 0.02}, {"progress": -0.1}],
    ids=["no lag", "nan force", "negative ticks", "lag at the lead", "negative progress"],
)
def test_bad_guard_settings_are_refused(kw):
    with pytest.raises(ValueError):
        ContactGuardConfig(**kw)
