"""Meta-World behind our environment interface (csp_sim.suites.metaworld) and the suite registry.

Needs the ``metaworld`` extra (``make setup-metaworld``); without it these tests skip and say
why, unless ``CSP_EXTRAS_INSTALLED`` names metaworld (then a missing package is a failure).
The registry tests that need no Meta-World run everywhere.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from csp_sim.suites import SUITES, get_suite, make_env
from csp_sim.suites.metaworld_names import CAMERAS, DEV_TASKS, WORKSPACE, obs_key

try:
    import metaworld  # noqa: F401

    _MISSING = None
except ImportError as exc:  # pragma: no cover - depends on the install
    _MISSING = f"metaworld is not installed (make setup-metaworld): {exc}"

if _MISSING and "metaworld" in os.environ.get("CSP_EXTRAS_INSTALLED", "").split(","):
    raise RuntimeError(f"CSP_EXTRAS_INSTALLED names metaworld, but {_MISSING}")

needs_mw = pytest.mark.skipif(_MISSING is not None, reason=_MISSING or "")

PROPRIO = {
    "robot0_eef_pos": (3,),
    "robot0_eef_quat": (4,),
    "robot0_gripper_qpos": (2,),
    "robot0_joint_pos": (7,),
    "object": (17,),
}


@pytest.fixture
def reach():
    from csp_sim.suites.metaworld import MetaWorldEnv

    env = MetaWorldEnv("reach")
    yield env
    env.close()


# ----------------------------------------------------------------------------- registry
def test_registry_names_the_suites_and_refuses_others():
    assert set(SUITES) == {"csp", "metaworld"}
    with pytest.raises(ValueError, match="unknown suite 'robosuite'; choose from csp, metaworld"):
        get_suite("robosuite")
    with pytest.raises(ValueError, match="unknown suite"):
        make_env("robosuite", "reach")


def test_registry_csp_is_our_sim_with_its_defaults():
    from csp_sim.env import PandaEnv

    env = make_env("csp", "reach")
    try:
        assert isinstance(env, PandaEnv)
        assert env.control_hz == 20.0  # PandaEnv's own default when no rate is given
        assert env.cameras == ()
    finally:
        env.close()
    env = make_env("csp", "reach", control_hz=10.0, cameras=("agentview",), image_size=32)
    try:
        assert env.control_hz == 10.0 and env.cameras == ("agentview",) and env.image_size == 32
    finally:
        env.close()
    assert get_suite("csp").obs_key("eye_in_hand") == "robot0_eye_in_hand_image"
    assert get_suite("csp").workspace is None


def test_camera_keys_follow_the_robomimic_rule():
    assert obs_key("corner") == "corner_image"
    assert obs_key("topview") == "topview_image"
    assert obs_key("gripperPOV") == "robot0_gripperPOV_image"  # rides on the hand
    assert obs_key("behindGripper") == "robot0_behindGripper_image"
    with pytest.raises(ValueError, match="unknown Meta-World camera 'agentview'"):
        obs_key("agentview")
    assert get_suite("metaworld").video_camera in CAMERAS
    assert get_suite("metaworld").workspace == WORKSPACE
    assert len(DEV_TASKS) == 12 and len(set(DEV_TASKS)) == 12


# ----------------------------------------------------------------------------- the env
@needs_mw
def test_keys_shapes_dtypes_and_camera_size():
    env = make_env("metaworld", "push", cameras=("corner", "gripperPOV"), image_size=24)
    try:
        obs = env.reset(0)
        assert set(obs) == {*PROPRIO, "corner_image", "robot0_gripperPOV_image"}
        for k, shape in PROPRIO.items():
            assert obs[k].shape == shape, k
            assert obs[k].dtype == np.float64, k
        for k in ("corner_image", "robot0_gripperPOV_image"):
            assert obs[k].shape == (24, 24, 3) and obs[k].dtype == np.uint8
            assert obs[k].std() > 5  # a scene, not a blank buffer
        assert env.render("topview").shape == (24, 24, 3)
        # the hand's position is Meta-World's fingertip centre; the object part is its own
        np.testing.assert_allclose(obs["robot0_eef_pos"], env._env.tcp_center)
        np.testing.assert_allclose(obs["object"][:3], env._env._get_pos_objects()[:3])
        np.testing.assert_allclose(obs["object"][14:], env._env._target_pos)
        np.testing.assert_allclose(np.linalg.norm(obs["robot0_eef_quat"]), 1.0)
        with pytest.raises(ValueError, match="unknown camera 'agentview'"):
            env.render("agentview")
    finally:
        env.close()


@needs_mw
def test_construction_refuses_what_it_cannot_honour():
    from csp_sim.suites.metaworld import MetaWorldEnv

    with pytest.raises(ValueError, match="unknown Meta-World task 'peg_insert'"):
        MetaWorldEnv("peg_insert")
    with pytest.raises(ValueError, match="only the variant 'default'"):
        MetaWorldEnv("reach", "hard")
    with pytest.raises(ValueError, match="steps at 80 Hz"):
        MetaWorldEnv("reach", control_hz=20.0)
    with pytest.raises(ValueError, match="unknown Meta-World camera"):
        MetaWorldEnv("reach", cameras=("agentview",))
    env = MetaWorldEnv("reach", control_hz=80.0)  # the bundle's rate, when it is Meta-World's
    env.close()


@needs_mw
def test_seeded_reset_and_rollout_are_deterministic(reach):
    from csp_sim.suites.metaworld import MetaWorldEnv

    def rollout(env, seed, n=25):
        obs = [env.reset(seed)]
        for _ in range(n):
            obs.append(env.step(env.expert_action().action)[0])
        return obs

    a = rollout(reach, 3)
    other = MetaWorldEnv("reach")  # a second env: nothing carried over from the first one's history
    try:
        rollout(other, 8)
        b = rollout(other, 3)
    finally:
        other.close()
    for oa, ob in zip(a, b, strict=True):
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k], err_msg=k)
    c = reach.reset(4)
    assert not np.allclose(c["object"], a[0]["object"])  # another seed, another layout


@needs_mw
def test_action_mapping_moves_the_named_axis_at_the_named_speed(reach):
    from csp_sim.suites.metaworld import SPEED, from_metaworld, to_metaworld

    assert pytest.approx(0.8) == SPEED
    np.testing.assert_allclose(to_metaworld([0.4, -0.2, 0.8, 1.0, 1.0, 1.0, -0.5]), [0.5, -0.25, 1.0, -0.5])
    np.testing.assert_allclose(from_metaworld([0.5, -0.25, 1.0, -0.5]), [0.4, -0.2, 0.8, 0, 0, 0, -0.5])
    for axis in range(3):
        reach.reset(0)
        before = reach.data.mocap_pos[0].copy()
        act = np.zeros(7)
        act[axis] = 0.4  # m/s: 0.4 / 80 Hz = 5 mm of mocap motion this tick
        act[3:6] = 1.0  # rotation is not actuated: clipped to 0
        act[6] = 0.7
        reach.step(act)
        delta = reach.data.mocap_pos[0] - before
        want = np.zeros(3)
        want[axis] = 0.005
        np.testing.assert_allclose(delta, want, atol=1e-12, err_msg=f"axis {axis}")
        np.testing.assert_allclose(reach.data.ctrl[-2:], [0.7, -0.7])  # Meta-World's grip effort
    np.testing.assert_array_equal(reach.action_low[3:6], 0.0)
    np.testing.assert_array_equal(reach.action_high[3:6], 0.0)
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        reach.step(np.zeros(4))


@needs_mw
def test_expert_speaks_our_layout(reach):
    reach.reset(0)
    e = reach.expert_action()
    assert e.action.shape == (7,)
    np.testing.assert_array_equal(e.action[3:6], 0.0)
    assert np.all(e.action >= reach.action_low) and np.all(e.action <= reach.action_high)
    # reach's expert heads for the goal: its twist points from the hand to the goal
    goal = reach._env._target_pos
    hand = reach._obs_mw[:3]
    assert float(np.dot(e.action[:3], goal - hand)) > 0
    assert 0.0 <= e.progress <= 1.0


@needs_mw
def test_success_is_metaworlds_flag_latched(reach):
    reach.reset(0)
    flags = iter([0.0, 0.0, 1.0, 0.0, 0.0])
    inner = reach._env
    real = inner.evaluate_state

    def fake(obs, action):
        reward, info = real(obs, action)
        info = dict(info, success=next(flags), obj_to_target=0.123)
        return reward, info

    inner.evaluate_state = fake
    got = [reach.step(np.zeros(7)) for _ in range(5)]
    assert [g[3]["success"] for g in got] == [False, False, True, True, True]
    assert [g[2] for g in got] == [False, False, True, True, True]
    assert [g[1] for g in got] == [0.0, 0.0, 1.0, 1.0, 1.0]
    assert reach.success
    assert got[0][3]["precision_error"] == pytest.approx(0.123)
    reach.reset(1)  # a new episode starts unsuccessful
    assert not reach.success


@needs_mw
def test_episode_ends_at_max_steps_without_metaworlds_error(reach):
    reach.reset(0)
    reach.max_steps = 3
    dones = [reach.step(np.zeros(7))[2] for _ in range(3)]
    assert dones == [False, False, True]
    reach.step(np.zeros(7))  # past its own max_path_length Meta-World raises; ours goes on (tail ticks)


@needs_mw
def test_expert_succeeds_on_reach(reach):
    for seed in range(3):
        reach.reset(seed)
        done = False
        while not done:
            _, _, done, info = reach.step(reach.expert_action().action)
        assert info["success"], seed
        assert info["t"] < reach.max_steps


@needs_mw
def test_set_state_replays_the_rest_of_an_episode():
    env = make_env("metaworld", "push")
    try:
        env.reset(5)
        for _ in range(20):
            env.step(env.expert_action().action)
        s = env.get_state()
        assert s.shape == (env.state_dim,)
        first = []
        for _ in range(15):
            a = env.expert_action()
            first.append((a.action, env.step(a.action)[0]))
        env.reset(5)
        env.set_state(s)
        assert env.t == 20
        for action, obs in first:
            a = env.expert_action()
            np.testing.assert_array_equal(a.action, action)
            got = env.step(a.action)[0]
            for k in obs:
                np.testing.assert_array_equal(got[k], obs[k], err_msg=k)
        with pytest.raises(ValueError, match="must have length"):
            env.set_state(s[:-1])
    finally:
        env.close()


# ------------------------------------------------------------------ record, load, drive
@needs_mw
def test_recording_goes_through_the_registry_and_the_loader_reads_it(tmp_path):
    from csp_sim.record import record_dataset
    from csp_training.data import load_demos

    out = tmp_path / "mw_reach.hdf5"
    summary = record_dataset(
        suite="metaworld",
        task="reach",
        variant=None,
        episodes=2,
        seed=0,
        noise="low",
        out=out,
        cameras=("corner",),
        image_size=32,
    )
    assert summary.episodes_attempted == 2 and summary.episodes_kept == 2
    demos = load_demos([out], obs_keys=[*PROPRIO, "corner_image"])
    assert len(demos.episodes) == 2
    assert demos.action_dim == 7
    assert demos.control_hz == 80.0
    assert demos.env_args["type"] == "metaworld"
    assert demos.env_args["env_kwargs"]["suite"] == "metaworld"
    assert demos.instructions == ["move the gripper to the goal"]
    keys = {o.key: o for o in demos.obs_keys}
    assert keys["corner_image"].shape == (32, 32, 3) and keys["corner_image"].dtype == "uint8"
    assert keys["object"].shape == (17,)
    for ep in demos.episodes:
        acts = ep.actions
        np.testing.assert_array_equal(acts[:, 3:6], 0.0)  # rotation: no noise where nothing moves
        assert np.all(np.abs(acts[:, :3]) <= 0.8 + 1e-12)


@needs_mw
def test_noise_perturbs_the_executed_translation_only(reach):
    from csp_sim.record import noise_seed, record_episode

    clean = record_episode(reach, 2, "none", noise_seed(0, 2))
    noisy = record_episode(reach, 2, "low", noise_seed(0, 2))
    assert clean.success and noisy.success
    assert clean.perturbation_rms == 0.0
    assert noisy.perturbation_rms > 0.01
    n = min(len(clean.actions), len(noisy.actions))
    assert np.abs(noisy.actions[:n, :3] - clean.actions[:n, :3]).max() > 0.01
    np.testing.assert_array_equal(noisy.actions[:, 3:6], 0.0)


@needs_mw
def test_resume_refuses_a_journal_of_the_other_suite(tmp_path):
    from csp_sim.journal import EpisodeJournal, RecordSettings
    from csp_sim.record import RecordUsageError, record_dataset

    out = tmp_path / "r.hdf5"
    journal = EpisodeJournal(out)
    journal.start(RecordSettings("reach", "default", "none", 0, (), 96, "hdf5"))  # our sim's reach
    with pytest.raises(RecordUsageError, match="other settings"):
        record_dataset(
            suite="metaworld",
            task="reach",
            variant=None,
            episodes=2,
            seed=0,
            noise="none",
            out=out,
            resume=True,
        )


@needs_mw
def test_sim_robot_drives_metaworld():
    from csp_client.robots.sim import SimRobot

    robot = SimRobot("reach", suite="metaworld", control_hz=80.0, cameras=("corner",), image_size=16)
    try:
        assert robot.name == "metaworld"
        assert robot.workspace == WORKSPACE
        assert robot.max_steps == 500
        obs = robot.reset(0)
        assert obs["corner_image"].shape == (16, 16, 3)
        for _ in range(200):
            res = robot.apply(robot.env.expert_action().action)
            if res.done:
                break
        assert res.success
        assert robot.state() is not None
    finally:
        robot.close()


@needs_mw
def test_sim_robot_films_a_metaworld_camera():
    from csp_client.robots.sim import SimRobot
    from csp_sim.cameras import render_state

    robot = SimRobot("reach", suite="metaworld", control_hz=80.0, video_camera="corner", video_size=16)
    try:
        robot.reset(0)
        source = robot._frame_source()  # what the encoder thread draws each frame with
        try:
            frame = source.frame(render_state(robot.env.model, robot.env.data))
        finally:
            source.close()
        assert frame.shape == (16, 16, 3) and frame.std() > 5
    finally:
        robot.close()


@needs_mw
def test_eval_make_env_reaches_the_suite():
    from csp_sim.suites.metaworld import MetaWorldEnv
    from csp_training.eval import _camera_for
    from csp_training.eval import make_env as eval_make_env

    env = eval_make_env("drawer-open", None, 80.0, ["corner"], 16, "metaworld")
    try:
        assert isinstance(env, MetaWorldEnv)
        assert env.reset(0)["corner_image"].shape == (16, 16, 3)
    finally:
        env.close()
    assert _camera_for("corner2_image") == "corner2"
    assert _camera_for("robot0_gripperPOV_image") == "gripperPOV"
