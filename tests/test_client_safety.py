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
