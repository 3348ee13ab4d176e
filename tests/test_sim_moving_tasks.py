"""The tasks whose world moves on its own (intercept, conveyor_pick): motion, checks, experts, replay."""

from __future__ import annotations

import math

import numpy as np
import pytest

from csp_sim.env import PandaEnv, list_tasks
from csp_sim.record import record_episode
from csp_sim.tasks import conveyor_pick, intercept

MOVING = ("intercept", "conveyor_pick")


@pytest.fixture(scope="module", params=MOVING)
def env(request: pytest.FixtureRequest) -> PandaEnv:
    e = PandaEnv(request.param)
    yield e
    e.close()


def _speed(env: PandaEnv) -> np.ndarray:
    t = env.task
    if isinstance(t, intercept.InterceptTask):
        return t.target_velocity
    return t.block_velocity


def _position(env: PandaEnv) -> np.ndarray:
    t = env.task
    return t.target if isinstance(t, intercept.InterceptTask) else t.block_pos


def test_registered_and_listed() -> None:
    infos = {t.name: t for t in list_tasks()}
    assert set(MOVING) <= set(infos)
    assert infos["intercept"].instruction == "touch the sliding puck"
    assert infos["conveyor_pick"].max_steps == conveyor_pick.ConveyorPickTask.max_steps


def test_seeded_starts_are_deterministic_and_differ(env: PandaEnv) -> None:
    obs_a = env.reset(7)
    state_a = env.get_state()
    env.step(env.expert_action().action)
    obs_b = env.reset(7)
    np.testing.assert_array_equal(state_a, env.get_state())
    np.testing.assert_array_equal(obs_a["object"], obs_b["object"])
    speeds = set()
    for seed in range(6):
        env.reset(seed)
        speeds.add(round(float(np.linalg.norm(_speed(env))), 9))
    assert len(speeds) == 6, "each seed draws its own speed"


@pytest.mark.parametrize("seed", range(8))
def test_intercept_speed_in_range_and_the_puck_moves_at_it(seed: int) -> None:
    env = PandaEnv("intercept")
    env.reset(seed)
    task = env.task
    v = task.target_velocity
    speed = float(np.linalg.norm(v))
    assert intercept.SPEED_LOW <= speed <= intercept.SPEED_HIGH
    p0 = task.target
    n = 5
    for _ in range(n):
        env.step(np.zeros(7))
    moved = task.target - p0
    if np.all(np.abs(task.target_velocity - v) == 0.0):  # no bounce in between
        np.testing.assert_allclose(moved, v * n / env.control_hz, rtol=0, atol=1e-12)
    env.close()


def test_intercept_object_vector_carries_pose_and_velocity() -> None:
    env = PandaEnv("intercept")
    obs = env.reset(3)
    task = env.task
    np.testing.assert_array_equal(obs["object"][:3], task.target)
    np.testing.assert_array_equal(obs["object"][3:6], task.target_velocity)
    assert np.linalg.norm(obs["object"][3:6]) > 0.0
    np.testing.assert_allclose(obs["object"][6:9], task.target - obs["robot0_eef_pos"])
    env.close()


def test_intercept_bounces_off_the_bounds() -> None:
    env = PandaEnv("intercept")
    env.reset(0)
    task = env.task
    d = env.data
    d.qpos[task.qadr] = [intercept.BOUNDS_HIGH[0] - 0.001, intercept.BOUNDS_LOW[1] + 0.001]
    d.qvel[task.dadr] = [0.1, -0.1]
    env.step(np.zeros(7))
    x, y = d.qpos[task.qadr]
    assert intercept.BOUNDS_LOW[1] <= y and x <= intercept.BOUNDS_HIGH[0]
    np.testing.assert_allclose(
        x, 2 * intercept.BOUNDS_HIGH[0] - (intercept.BOUNDS_HIGH[0] - 0.001 + 0.1 / 20)
    )
    np.testing.assert_array_equal(d.qvel[task.dadr], [-0.1, 0.1])
    np.testing.assert_array_equal(env.observe()["object"][:2], [x, y])  # observed where it now is
    env.close()


@pytest.mark.parametrize("seed", range(8))
def test_conveyor_speed_in_range_and_the_block_rides_the_belt(seed: int) -> None:
    env = PandaEnv("conveyor_pick")
    env.reset(seed)
    task = env.task
    v = task.block_velocity
    speed = float(np.linalg.norm(v))
    assert conveyor_pick.SPEED_LOW <= speed <= conveyor_pick.SPEED_HIGH
    assert abs(v[0]) == 0.0 and v[1] == task.belt_velocity
    p0 = task.block_pos
    n = 20
    for _ in range(n):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    moved = task.block_pos - p0
    np.testing.assert_allclose(moved[1], v[1] * n / env.control_hz, atol=2e-4)  # carried by friction
    assert abs(moved[0]) < 2e-4 and abs(moved[2]) < 2e-4
    env.close()


def test_intercept_success_boundary_is_inclusive() -> None:
    tol = intercept.TOLERANCE
    assert intercept.reached(tol) and intercept.reached(0.0)
    assert not intercept.reached(math.nextafter(tol, 1.0))


def test_conveyor_lift_boundary_is_inclusive() -> None:
    lift = conveyor_pick.LIFT
    assert conveyor_pick.lifted(lift) and conveyor_pick.lifted(0.2)
    assert not conveyor_pick.lifted(math.nextafter(lift, 0.0))


@pytest.mark.parametrize(("offset", "expect"), [(0.0149, True), (0.0151, False)])
def test_intercept_update_uses_the_tolerance(offset: float, expect: bool) -> None:
    """From a state where the hand is down at the puck, the puck put ``offset`` away in 3-D."""
    import mujoco

    env = PandaEnv("intercept")
    env.reset(0)
    for _ in range(env.max_steps):
        _, _, done, _ = env.step(env.expert_action().action)
        if done:
            break
    task, d = env.task, env.data
    task.clear_latches()
    task.on_episode_start()
    d.qvel[task.dadr] = 0.0
    eef = env.sim.eef_pos
    dz = eef[2] - intercept.TARGET_Z
    assert 0.0 < dz < offset
    d.qpos[task.qadr] = eef[:2] + np.array([math.sqrt(offset**2 - dz**2), 0.0])
    mujoco.mj_forward(env.model, d)
    assert float(np.linalg.norm(task.target - env.sim.eef_pos)) == pytest.approx(offset, abs=1e-9)
    task.update()
    assert task.success is expect
    env.close()


def test_conveyor_lift_check_needs_the_grasp() -> None:
    env = PandaEnv("conveyor_pick")
    env.reset(2)
    task = env.task
    d = env.data
    b = task.block_qadr
    d.qpos[b + 2] += conveyor_pick.LIFT + 0.01  # lifted, but nothing holds it
    import mujoco

    mujoco.mj_forward(env.model, d)
    assert conveyor_pick.lifted(task.block_bottom_height())
    task.update()
    assert not task.success
    env.close()


def test_experts_read_the_velocity_and_lead(env: PandaEnv) -> None:
    """Same pose, another velocity: the expert's command changes in the velocity's direction."""
    env.reset(4)
    task = env.task
    base = env.expert_action().action.copy()
    d = env.data
    if isinstance(task, intercept.InterceptTask):
        dv = np.array([0.04, 0.0])
        d.qvel[task.dadr] += dv
    else:
        dv = np.array([0.0, 0.03])
        d.qvel[task.block_dadr : task.block_dadr + 2] += dv
    moved = env.expert_action().action
    change = (moved - base)[:2]
    assert float(change @ dv) > 0.9 * float(dv @ dv), (change, dv)


@pytest.mark.parametrize("seed", [0, 5, 11, 23])
def test_expert_succeeds_clean(env: PandaEnv, seed: int) -> None:
    env.reset(seed)
    info: dict = {}
    for _ in range(env.max_steps):
        _, _, done, info = env.step(env.expert_action().action)
        if done:
            break
    assert info["success"] and not info["failure"], info
    assert info["precision_error"] < 0.01


def test_expert_catches_the_fastest_puck() -> None:
    env = PandaEnv("intercept")
    fast = []
    for seed in range(60):
        env.reset(seed)
        if np.linalg.norm(env.task.target_velocity) > 0.11:
            fast.append(seed)
        if len(fast) == 2:
            break
    assert fast
    for seed in fast:
        env.reset(seed)
        for _ in range(env.max_steps):
            _, _, done, info = env.step(env.expert_action().action)
            if done:
                break
        assert info["success"], (seed, info)
    env.close()


def test_noisy_demo_replays_bit_for_bit(env: PandaEnv) -> None:
    rec = record_episode(env, 9, "low", 1234)
    replay = PandaEnv(env.task_name)
    replay.reset(9)
    replay.set_state(rec.states[0])
    info: dict = {}
    for i, act in enumerate(rec.actions):
        _, _, _, info = replay.step(act)
        if i + 1 < len(rec.states):
            np.testing.assert_array_equal(replay.get_state(), rec.states[i + 1])
    assert info["success"] == rec.success
    k = len(rec.actions) // 2
    replay.reset(9)
    replay.set_state(rec.states[k])
    for act in rec.actions[k:-1]:
        replay.step(act)
    np.testing.assert_array_equal(replay.get_state(), rec.states[-1])
    replay.close()


def test_late_actions_miss_the_moving_target() -> None:
    """The world does not wait: the expert's actions replayed a few ticks late fail where on time
    they succeed (a static task would merely finish later)."""
    env = PandaEnv("intercept")
    env.reset(5)
    acts = []
    for _ in range(env.max_steps):
        a = env.expert_action().action
        acts.append(a)
        _, _, done, info = env.step(a)
        if done:
            break
    assert info["success"]
    env.reset(5)
    late = [np.array([0, 0, 0, 0, 0, 0, 1.0])] * 10 + acts
    for a in late[: len(acts) + 10]:
        _, _, done, info = env.step(a)
        if done:
            break
    assert not info["success"]
    env.close()


def test_cameras_render_the_moving_scene() -> None:
    env = PandaEnv("intercept", cameras=("agentview",), image_size=48)
    a = env.reset(0)["agentview_image"]
    for _ in range(20):
        env.step(np.zeros(7))
    b = env.observe()["agentview_image"]
    assert a.shape == (48, 48, 3) and a.dtype == np.uint8
    assert np.any(a != b), "the puck moved: the picture changes with the arm still"
    env.close()
