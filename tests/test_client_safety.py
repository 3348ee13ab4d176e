"""Safety filter: NaN/inf rejection, twist and acceleration limits, workspace, watchdog, starvation."""

import numpy as np
import pytest

from csp_client.safety import SafetyConfig, SafetyFilter, parse_workspace

DT = 0.05


def make(**kw):
    return SafetyFilter(SafetyConfig(**kw), DT)


def act(v=(0, 0, 0, 0, 0, 0), g=-1.0):
    return np.array([*v, g], dtype=np.float64)


def test_twist_is_clamped_and_acceleration_limited():
    f = make(max_accel=(2.0,) * 3 + (10.0,) * 3)
    cmds = [f.step(act((1.0, 0, 0, 0, 0, -5.0)), None, now=0.05 * i).copy() for i in range(10)]
    vx = [c[0] for c in cmds]
    assert vx[0] == pytest.approx(0.1)  # 2 m/s^2 * 50 ms
    assert max(vx) == pytest.approx(0.25)  # per-axis twist limit
    assert np.all(np.diff(vx) <= 0.1 + 1e-12)
    assert cmds[-1][5] == pytest.approx(-1.0)
    assert f.stats.twist_clamped > 0 and f.stats.accel_limited > 0


def test_nan_and_inf_are_rejected_as_missing_actions():
    f = make()
    for i in range(5):
        f.step(act((0.1, 0, 0, 0, 0, 0), g=0.7), None, now=0.05 * i)
    bad = act((np.nan, 0, 0, 0, 0, 0))
    cmd = f.step(bad, None, now=0.25)
    assert np.isfinite(cmd).all()
    assert f.stats.rejected == 1 and f.starving
    assert cmd[6] == pytest.approx(0.7)  # the gripper holds its command
    cmd = f.step(act((np.inf,) * 6), None, now=0.3)
    assert np.isfinite(cmd).all() and f.stats.rejected == 2


def test_starvation_decelerates_smoothly_to_zero_then_the_watchdog_holds_zero():
    f = make(watchdog_s=0.5)
    t = 0.0
    for _ in range(10):
        f.step(act((0.2, -0.2, 0.0, 0.0, 0.0, 0.5)), None, now=t)
        t += DT
    speeds = []
    for _ in range(12):
        speeds.append(np.abs(f.step(None, None, now=t)[:3]).max())
        t += DT
    assert speeds[0] < 0.2 and speeds[0] > 0.1  # a ramp, not a jump to zero
    assert np.all(np.diff(speeds) <= 1e-12)
    assert speeds[-1] == 0.0
    assert f.stats.starved == 12
    assert f.stats.watchdog_trips == 1 and f.watchdog_active


def test_watchdog_forces_exact_zero_even_mid_ramp():
    f = make(watchdog_s=0.1, starvation_decel=(0.1,) * 6)
    f.step(act((0.2,) * 3 + (0.0,) * 3), None, now=0.0)
    f.step(None, None, now=0.05)
    assert np.abs(f.cmd[:6]).max() > 0  # slow deceleration still moving
    cmd = f.step(None, None, now=0.11)
    assert np.all(cmd[:6] == 0.0)
    # a valid action ends the watchdog
    f.step(act((0.05, 0, 0, 0, 0, 0)), None, now=0.15)
    assert not f.watchdog_active and f.cmd[0] == pytest.approx(0.05)


def test_workspace_cuts_outward_motion_but_allows_inward():
    f = make(workspace_low=(0.0, -0.5, 0.0), workspace_high=(1.0, 0.5, 0.8), max_accel=(100.0,) * 6)
    pos = np.array([0.995, 0.0, 0.4])
    cmd = f.step(act((0.2, 0, 0, 0, 0, 0)), pos, now=0.0)
    assert cmd[0] == pytest.approx(0.1)  # exactly reaches the wall in one tick
    pos = np.array([1.0, 0.0, 0.4])
    cmd = f.step(act((0.2, 0, 0, 0, 0, 0)), pos, now=0.05)
    assert cmd[0] == 0.0
    cmd = f.step(act((-0.2, 0, -0.2, 0, 0, 0)), pos, now=0.1)
    assert cmd[0] == pytest.approx(-0.2) and cmd[2] == pytest.approx(-0.2)
    assert f.stats.workspace_limited == 2


def test_gripper_is_clipped_and_zero_stops_at_once():
    f = make()
    cmd = f.step(act((0.1, 0, 0, 0, 0, 0), g=3.0), None, now=0.0)
    assert cmd[6] == 1.0
    cmd = f.zero()
    assert np.all(cmd[:6] == 0.0) and cmd[6] == 1.0


def test_config_validation_and_workspace_parsing():
    with pytest.raises(ValueError):
        SafetyConfig(max_twist=(0.1,) * 5)
    with pytest.raises(ValueError):
        SafetyConfig(workspace_low=(0, 0, 0))
    with pytest.raises(ValueError):
        SafetyConfig(workspace_low=(1, 0, 0), workspace_high=(0, 1, 1))
    with pytest.raises(ValueError):
        SafetyConfig(watchdog_s=0)
    assert parse_workspace("0,-1,0,1,1,2") == ([0.0, -1.0, 0.0], [1.0, 1.0, 2.0])
    with pytest.raises(ValueError):
        parse_workspace("1,2,3")


# --- the workspace box: every wall, not only +x (issue 15: the lower walls, the table floor) ----
BOX = {"workspace_low": (0.0, -0.5, 0.0), "workspace_high": (1.0, 0.5, 0.8), "max_accel": (100.0,) * 6}


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_every_lower_wall_cuts_motion_through_it_the_table_floor_included(axis):
    """5 mm above a lower wall, moving down at 0.2 m/s: one tick may only reach the wall."""
    f = make(**BOX)
    pos = np.array([0.5, 0.0, 0.4])
    pos[axis] = BOX["workspace_low"][axis] + 0.005
    v = np.zeros(6)
    v[axis] = -0.2
    cmd = f.step(act(v), pos, now=0.0)
    assert cmd[axis] == pytest.approx(-0.1)  # (wall - pos) / dt: exactly onto the wall
    assert pos[axis] + cmd[axis] * DT == pytest.approx(BOX["workspace_low"][axis])
    others = [i for i in range(3) if i != axis]
    assert np.all(cmd[others] == 0.0) and f.stats.workspace_limited == 1
    pos[axis] = BOX["workspace_low"][axis]  # on the floor: no further down at all
    cmd = f.step(act(v), pos, now=DT)
    assert cmd[axis] == 0.0 and f.stats.workspace_limited == 2


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_every_upper_wall_cuts_motion_through_it(axis):
    f = make(**BOX)
    pos = np.array([0.5, 0.0, 0.4])
    pos[axis] = BOX["workspace_high"][axis] - 0.005
    v = np.zeros(6)
    v[axis] = 0.2
    assert f.step(act(v), pos, now=0.0)[axis] == pytest.approx(0.1)
    assert f.stats.workspace_limited == 1


def test_outside_the_box_motion_back_in_is_allowed_and_standing_still_is_not_a_limit():
    f = make(**BOX)
    above = np.array([0.5, 0.0, 0.85])  # above the top wall (e.g. started there)
    cmd = f.step(act((0, 0, -0.2, 0, 0, 0)), above, now=0.0)
    assert cmd[2] == pytest.approx(-0.2)
    below = np.array([-0.05, 0.0, -0.01])  # behind the x wall and under the floor
    cmd = f.step(act((0.2, 0, 0.2, 0, 0, 0)), below, now=DT)
    assert cmd[0] == pytest.approx(0.2) and cmd[2] == pytest.approx(0.2)
    f.step(act(), above, now=2 * DT)  # outside, but not moving: nothing to cut
    f.step(act(), below, now=3 * DT)
    assert f.stats.workspace_limited == 0
    cmd = f.step(act((-0.2, 0, -0.2, 0, 0, 0)), below, now=4 * DT)  # further out: stopped, not pushed back
    assert cmd[0] == 0.0 and cmd[2] == 0.0
    cmd = f.step(act((0, 0, 0.2, 0, 0, 0)), above, now=5 * DT)
    assert cmd[2] == 0.0 and f.stats.workspace_limited == 2


def test_landing_exactly_on_a_wall_is_allowed_and_not_counted():
    """dt = 0.25 s keeps the arithmetic exact: 0.5 + 1.0 * 0.25 == 0.75."""
    f = SafetyFilter(SafetyConfig(workspace_low=(0.25, 0.0, 0.0), workspace_high=(0.75, 1.0, 1.0),
                                  max_twist=(2.0,) * 6, max_accel=(100.0,) * 6), dt=0.25)  # fmt: skip
    assert f.step(act((1.0, 0, 0, 0, 0, 0)), np.array([0.5, 0.5, 0.5]), now=0.0)[0] == 1.0
    assert f.step(act((-1.0, 0, 0, 0, 0, 0)), np.array([0.5, 0.5, 0.5]), now=0.25)[0] == -1.0
    assert f.stats.workspace_limited == 0


def test_the_box_needs_a_position_and_no_box_ignores_it():
    boxed = make(**BOX)
    assert boxed.step(act((0.2, 0, 0, 0, 0, 0)), None, now=0.0)[0] == pytest.approx(0.2)  # no eef_pos
    free = make(max_accel=(100.0,) * 6)
    far = np.array([50.0, -50.0, -50.0])
    np.testing.assert_allclose(
        free.step(act((0.2, -0.2, -0.2, 0, 0, 0)), far, now=0.0)[:3], (0.2, -0.2, -0.2)
    )
    assert boxed.stats.workspace_limited == free.stats.workspace_limited == 0


# --- limits: exact counts and boundaries ---------------------------------------------------
def test_a_twist_exactly_at_its_limit_is_not_clamped_and_every_clamp_is_counted():
    f = make(max_accel=(100.0,) * 6)
    f.step(act((0.25, -0.25, 0, 1.0, 0, 0)), None, now=0.0)
    assert f.stats.twist_clamped == 0
    f.step(act((0.3, 0, 0, 0, 0, 0)), None, now=DT)
    f.step(act((0, 0, 0, 0, 0, -1.5)), None, now=2 * DT)
    assert f.stats.twist_clamped == 2 and f.cmd[5] == -1.0


def test_a_ramp_planned_at_the_acceleration_limit_is_not_counted_as_limited():
    """0.1 m/s per 50 ms tick = 2 m/s^2; float rounding of the ramp must not count as limiting."""
    f = make(max_twist=(1.0,) * 6, max_accel=(2.0,) * 6)
    for i in range(1, 10):
        assert f.step(act((0.1 * i, 0, 0, 0, 0, 0)), None, now=DT * i)[0] == pytest.approx(0.1 * i)
    assert f.stats.accel_limited == 0
    # a step of exactly the tolerance above the limit is still not limited
    g = make(max_twist=(1.0,) * 6, max_accel=(2.0,) * 6)
    tol = 2.0 * DT + 1e-12
    assert g.step(act((tol, 0, 0, 0, 0, 0)), None, now=0.0)[0] == tol and g.stats.accel_limited == 0
    g.step(act((tol + 0.2, 0, 0, 0, 0, 0)), None, now=DT)
    g.step(act((0.9, 0, 0, 0, 0, 0)), None, now=2 * DT)
    assert g.stats.accel_limited == 2


def test_action_dim_six_is_twist_only_and_five_is_refused():
    f = SafetyFilter(SafetyConfig(), DT, action_dim=6)
    assert f.action_dim == 6 and f.step(np.full(6, 0.05), None, now=0.0).shape == (6,)
    assert SafetyFilter(SafetyConfig(), DT).action_dim == 7
    with pytest.raises(ValueError, match=r"action_dim must be >= 6 \(twist first\), got 5"):
        SafetyFilter(SafetyConfig(), DT, action_dim=5)


def test_the_gripper_is_clipped_to_both_ends_of_its_range():
    f = make(gripper_range=(-0.5, 0.8))
    assert f.step(act(g=-3.0), None, now=0.0)[6] == -0.5
    assert f.step(act(g=3.0), None, now=DT)[6] == 0.8
    assert f.step(act(g=0.1), None, now=2 * DT)[6] == 0.1


# --- watchdog, starvation, reset ------------------------------------------------------------
def test_the_watchdog_trips_exactly_at_watchdog_s_and_reports_it():
    f = make(watchdog_s=0.25)
    f.reset(now=10.0)  # times exact in binary: 10.25 - 10.0 == 0.25
    f.step(None, None, now=10.125)
    assert not f.watchdog_active and f.stats.watchdog_trips == 0
    f.step(None, None, now=10.25)
    assert f.watchdog_active and f.stats.watchdog_trips == 1
    assert f.stats.events == ["watchdog: no valid action for 0.250 s"]
    f.step(None, None, now=10.375)
    f.step(None, None, now=10.5)
    assert f.stats.watchdog_ticks == 3 and f.stats.watchdog_trips == 1  # one trip, three ticks
    f.step(act(), None, now=10.625)
    assert f.watchdog_active is False and f.starving is False
    f.step(None, None, now=10.875)
    assert f.stats.watchdog_trips == 2 and f.stats.watchdog_ticks == 4
    assert f.stats.events[-1] == "watchdog: no valid action for 0.250 s"


def test_a_new_filter_counts_the_watchdog_from_time_zero():
    f = make(watchdog_s=0.25)
    assert f.last_valid_at == 0.0
    f.step(None, None, now=0.25)
    assert f.watchdog_active and f.stats.watchdog_trips == 1


def test_the_watchdog_holds_the_gripper_within_its_range():
    """reset() takes the gripper from the first planned action, which may be out of range."""
    for raw, held in ((3.0, 1.0), (-3.0, -1.0), (0.4, 0.4)):
        f = make(watchdog_s=0.1)
        f.reset(now=0.0, gripper=raw)
        cmd = f.step(None, None, now=0.2)
        assert f.watchdog_active and np.all(cmd[:6] == 0.0) and cmd[6] == held


def test_reset_starts_from_rest_with_the_given_gripper():
    f = make(watchdog_s=0.1)
    for i in range(4):
        f.step(act((0.2, 0, 0, 0, 0, 0.5), g=0.9), None, now=DT * i)
    f.step(None, None, now=1.0)  # starving, watchdog on
    assert f.starving and f.watchdog_active
    f.reset(now=2.0, gripper=0.3)
    assert np.all(f.cmd[:6] == 0.0) and f.cmd[6] == 0.3 and f.last_valid_at == 2.0
    assert f.starving is False and f.watchdog_active is False
    cmd = f.step(None, None, now=2.05)  # starving from rest: stays at rest, the gripper held
    assert np.all(cmd[:6] == 0.0) and cmd[6] == 0.3 and not f.watchdog_active
    f.reset(now=3.0)  # no gripper given: everything at zero
    assert np.all(f.cmd == 0.0)
    assert f.step(None, None, now=3.05)[6] == 0.0
    cmd = f.step(act((0.2, 0, 0, 0, 0, 0)), None, now=3.1)  # accelerates from rest again
    assert cmd[0] == pytest.approx(0.125)  # 2.5 m/s^2 * 50 ms


def test_zero_restarts_the_acceleration_ramp_from_rest():
    f = make(max_accel=(2.0,) * 6)
    for i in range(3):
        f.step(act((0.2, 0, 0, 0, 0, 0), g=0.5), None, now=DT * i)
    f.zero()
    cmd = f.step(act((0.2, 0, 0, 0, 0, 0), g=0.5), None, now=3 * DT)
    assert cmd[0] == pytest.approx(0.1) and cmd[6] == 0.5


def test_a_valid_action_after_starvation_ends_it():
    f = make()
    f.step(None, None, now=0.0)
    assert f.starving is True
    f.step(act(), None, now=DT)
    assert f.starving is False and f.stats.starved == 1


# --- configuration -----------------------------------------------------------------------------
@pytest.mark.parametrize("field", ["max_twist", "max_accel", "starvation_decel"])
@pytest.mark.parametrize("bad", [(0.1,) * 5, *((0.1,) * 5 + (v,) for v in (0.0, -1.0, np.inf, np.nan))])
def test_limits_must_be_six_positive_finite_numbers(field, bad):
    with pytest.raises(ValueError, match=rf"^{field} must be 6 positive finite numbers$"):
        SafetyConfig(**{field: bad})


@pytest.mark.parametrize(
    ("low", "high", "msg"),
    [
        ((0, 0, 0), None, "^workspace needs both low and high corners$"),
        (None, (1, 1, 1), "^workspace needs both low and high corners$"),
        ((0, 0), (1, 1, 1), "^workspace corners must be 3 numbers each with low < high$"),
        ((0, 0, 0), (1, 1), "^workspace corners must be 3 numbers each with low < high$"),
        ((0, 0, 0), (1, 0, 1), "^workspace corners must be 3 numbers each with low < high$"),  # flat in y
        ((0, 0, 2), (1, 1, 1), "^workspace corners must be 3 numbers each with low < high$"),
    ],
)
def test_workspace_corners_are_checked(low, high, msg):
    with pytest.raises(ValueError, match=msg):
        SafetyConfig(workspace_low=low, workspace_high=high)


@pytest.mark.parametrize("bad", [0.0, -0.1, np.inf, np.nan])
def test_watchdog_must_be_positive_and_finite(bad):
    with pytest.raises(ValueError, match=r"^watchdog_s must be positive$"):
        SafetyConfig(watchdog_s=bad)


def test_workspace_text_errors_name_the_expected_form():
    for bad in ("1,2,3", "0,0,0,1,1,x", ""):
        with pytest.raises(ValueError, match=rf"^workspace must be 6 comma-separated numbers, got '{bad}'$"):
            parse_workspace(bad)


def test_clamped_says_whether_a_limit_changed_this_ticks_valid_action():
    f = make(**BOX)
    assert f.clamped is False
    inside = np.array([0.5, 0.0, 0.4])
    f.step(act((0.1, 0, 0, 0, 0, 0)), inside, now=0.0)
    assert f.clamped is False
    f.step(act((0.4, 0, 0, 0, 0, 0)), inside, now=DT)  # over the twist limit only
    assert f.clamped is True and f.stats.accel_limited == 0
    f.step(act((0.1, 0, 0, 0, 0, 0)), inside, now=2 * DT)
    assert f.clamped is False  # every step starts unclamped
    f.step(act((0, 0, -0.2, 0, 0, 0)), np.array([0.5, 0.0, 0.005]), now=3 * DT)  # the table floor only
    assert f.clamped is True and f.stats.twist_clamped == 1 and f.stats.accel_limited == 0
    g = make(max_accel=(2.0,) * 6)
    g.step(act((0.2, 0, 0, 0, 0, 0)), None, now=0.0)  # the acceleration limit only
    assert g.clamped is True and g.stats.twist_clamped == 0
    g.step(None, None, now=DT)  # starving: the deceleration ramp is the filter's own, not a clamp
    assert g.clamped is False and g.starving
    g.reset(now=1.0)
    g.step(act((0.2, 0, 0, 0, 0, 0)), None, now=1.0)
    g.reset(now=2.0)
    assert g.clamped is False
