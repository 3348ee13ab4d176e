"""Fast tests of the MuJoCo Panda simulation (csp_sim): interface, determinism, experts, models."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from csp_sim.controller import ACTION_HIGH, ACTION_LOW
from csp_sim.env import PandaEnv, list_tasks

TASKS = [t.name for t in list_tasks()]
_REPO = Path(__file__).resolve().parents[1]
_MENAGERIE_CANDIDATES = [
    *([Path(os.environ["MENAGERIE_ROOT"])] if os.environ.get("MENAGERIE_ROOT") else []),
    _REPO / "shared" / "third_party" / "menagerie",  # the checkout's shared/ ...
    _REPO.parent / "shared" / "third_party" / "menagerie",  # ... or the one beside it; no absolute path
]
MENAGERIE = next(
    (p for p in _MENAGERIE_CANDIDATES if (p / "franka_emika_panda" / "panda.xml").is_file()),
    _MENAGERIE_CANDIDATES[-1],
)
OBS_SHAPES = {
    "robot0_eef_pos": (3,),
    "robot0_eef_quat": (4,),
    "robot0_gripper_qpos": (2,),
    "robot0_joint_pos": (7,),
}


def run_expert(
    env: PandaEnv, seed: int, noise: float = 0.0
) -> tuple[dict, list[np.ndarray], list[np.ndarray]]:
    """Expert episode; returns the last info, the states (before each step + final) and actions."""
    env.reset(seed)
    rng = np.random.default_rng(seed + 12345)
    states, actions = [env.get_state()], []
    info: dict = {}
    for _ in range(env.max_steps):
        act = env.expert_action().action.copy()
        if noise:
            act[:6] += noise * rng.standard_normal(6) * env.action_high[:6]
        actions.append(act)
        _, _, done, info = env.step(act)
        states.append(env.get_state())
        if done:
            break
    return info, states, actions


@pytest.fixture(scope="module", params=TASKS)
def env(request: pytest.FixtureRequest) -> PandaEnv:
    e = PandaEnv(request.param)
    yield e
    e.close()


def test_task_list() -> None:
    infos = {t.name: t for t in list_tasks()}
    assert {"reach", "press_key", "stack_thin", "peg_insert", "dart"} <= set(infos)
    press = infos["press_key"]
    assert len(press.variants) == 8 and press.instructions["C"] == "press the C key"
    for info in infos.values():
        assert info.variants and info.instruction == info.instructions[info.variants[0]]
        assert info.max_steps > 0


def test_bad_task_or_variant_raises() -> None:
    with pytest.raises(ValueError, match="stack_thin"):
        PandaEnv("no_such_task")
    with pytest.raises(ValueError, match=r"'Z'.*press_key.*'A'"):
        PandaEnv("press_key", "Z")
    with pytest.raises(ValueError, match="camera"):
        PandaEnv("reach", cameras=("nope",))


def test_interface_and_observations(env: PandaEnv) -> None:
    obs = env.reset(0)
    assert env.action_dim == 7 and env.action_low.shape == env.action_high.shape == (7,)
    np.testing.assert_array_equal(env.action_low, ACTION_LOW)
    np.testing.assert_array_equal(env.action_high, ACTION_HIGH)
    for key, shape in OBS_SHAPES.items():
        assert obs[key].shape == shape, key
    assert obs["object"].ndim == 1 and obs["object"].dtype == np.float64
    assert obs["object"].shape == (env.task.object_dim,)
    assert abs(np.linalg.norm(obs["robot0_eef_quat"]) - 1.0) < 1e-9
    assert not any(k.endswith("_image") for k in obs)
    exp = env.expert_action()
    assert exp.action.shape == (7,) and 0.0 <= exp.progress <= 1.0 and isinstance(exp.critical, bool)
    _, reward, done, info = env.step(exp.action)
    assert set(info) >= {"success", "failure", "precision_error", "t"} and info["t"] == 1
    assert isinstance(info["precision_error"], float) and reward in (0.0, 1.0) and not done
    assert env.get_state().shape == (env.state_dim,)
    with pytest.raises(ValueError):
        env.set_state(np.zeros(3))


def test_reset_is_deterministic(env: PandaEnv) -> None:
    obs_a = env.reset(3)
    state_a = env.get_state()
    env.step(env.expert_action().action)
    env.reset(4)
    state_other = env.get_state()
    obs_b = env.reset(3)
    np.testing.assert_array_equal(state_a, env.get_state())
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_b[key])
    assert not np.array_equal(state_a, state_other), "different seeds should give different layouts"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_expert_succeeds_clean(env: PandaEnv, seed: int) -> None:
    info, _, _ = run_expert(env, seed)
    assert info["success"] and not info["failure"], info
    assert env.success and info["precision_error"] < 0.01


def test_replay_from_initial_state_is_exact(env: PandaEnv) -> None:
    info, states, actions = run_expert(env, 5, noise=0.03)
    replay = PandaEnv(env.task_name, env.variant)
    replay.reset(5)
    replay.set_state(states[0])
    for act in actions:
        _, _, _, rinfo = replay.step(act)
    np.testing.assert_array_equal(replay.get_state(), states[-1])
    assert rinfo["success"] == info["success"]
    # Restoring a mid-episode state continues identically too.
    k = len(actions) // 2
    replay.reset(5)
    replay.set_state(states[k])
    for act in actions[k:]:
        replay.step(act)
    np.testing.assert_array_equal(replay.get_state(), states[-1])
    replay.close()


def test_press_neighbour_key_is_failure() -> None:
    env = PandaEnv("press_key", "B")
    env.task.expert_key = "C"  # aim the expert at the neighbouring key
    info, _, _ = run_expert(env, 0)
    assert info["failure"] and not info["success"], info
    env.task.expert_key = None
    info, _, _ = run_expert(env, 0)
    assert info["success"], info
    env.close()


def test_own_model_kinematics_and_limits() -> None:
    import mujoco

    from csp_sim.robot import load_robot_spec

    model = load_robot_spec("own").spec.compile()
    expected = {
        "joint1": (-2.8973, 2.8973),
        "joint2": (-1.7628, 1.7628),
        "joint3": (-2.8973, 2.8973),
        "joint4": (-3.0718, -0.0698),
        "joint5": (-2.8973, 2.8973),
        "joint6": (-0.0175, 3.7525),
        "joint7": (-2.8973, 2.8973),
        "finger_joint1": (0.0, 0.04),
        "finger_joint2": (0.0, 0.04),
    }
    for name, rng in expected.items():
        np.testing.assert_allclose(model.joint(name).range, rng, atol=1e-9, err_msg=name)
    offsets = {
        "link1": (0, 0, 0.333),
        "link3": (0, -0.316, 0),
        "link4": (0.0825, 0, 0),
        "link5": (-0.0825, 0.384, 0),
        "link7": (0.088, 0, 0),
        "hand": (0, 0, 0.107),
        "left_finger": (0, 0, 0.0584),
    }
    for name, pos in offsets.items():
        np.testing.assert_allclose(model.body(name).pos, pos, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(model.site("eef").pos, (0, 0, 0.1034), atol=1e-12)
    assert model.nmesh == 0 and np.all(model.body_gravcomp[1:] == 1.0)
    # Home pose: gripper straight down at the familiar Panda "ready" position.
    data = mujoco.MjData(model)
    data.qpos[:7] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(data.site("eef").xpos, (0.307, 0.0, 0.487), atol=2e-3)
    assert data.site("eef").xmat.reshape(3, 3)[2, 2] < -0.999


@pytest.mark.skipif(
    not (MENAGERIE / "franka_emika_panda" / "panda.xml").is_file(),
    reason="no Menagerie: set MENAGERIE_ROOT",
)
def test_menagerie_model_loads_and_matches(monkeypatch: pytest.MonkeyPatch) -> None:
    import mujoco

    from csp_sim.robot import load_robot_spec

    own = load_robot_spec("own").spec.compile()
    men = load_robot_spec("menagerie", MENAGERIE).spec.compile()
    d_own, d_men = mujoco.MjData(own), mujoco.MjData(men)
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(own.jnt_range[:7, 0], own.jnt_range[:7, 1])
        d_own.qpos[:7] = d_men.qpos[:7] = q
        mujoco.mj_kinematics(own, d_own)
        mujoco.mj_kinematics(men, d_men)
        np.testing.assert_allclose(d_own.site("eef").xpos, d_men.site("eef").xpos, atol=1e-9)
    monkeypatch.setenv("MENAGERIE_ROOT", str(MENAGERIE))
    env = PandaEnv("reach")
    assert env.robot_source == "menagerie"
    info, _, _ = run_expert(env, 0)
    assert info["success"], info
    env.close()


def test_render_shapes() -> None:
    """Rendering runs in a subprocess so MUJOCO_GL=egl is set before MuJoCo is imported."""
    code = textwrap.dedent(
        """
        from csp_sim.env import PandaEnv
        env = PandaEnv("stack_thin", cameras=("agentview", "eye_in_hand"), image_size=64)
        obs = env.reset(0)
        for key in ("agentview_image", "robot0_eye_in_hand_image"):
            img = obs[key]
            assert img.shape == (64, 64, 3) and img.dtype.name == "uint8", (key, img.shape, img.dtype)
            assert img.std() > 1.0, key
        assert env.render("agentview").shape == (64, 64, 3)
        assert env.render_supersample == 2
        # supersampling: the frame is the 2x2 block mean of a 128 px render without MSAA
        import numpy as np
        from csp_sim.cameras import CameraRenderer
        env.model.vis.quality.offsamples = 0
        big = CameraRenderer(env.model, 128).render(env.data, "agentview").astype(int)
        want = (big.reshape(64, 2, 64, 2, 3).sum(axis=(1, 3)) + 2) // 4
        assert np.abs(want - env.render("agentview").astype(int)).max() <= 1
        env.close()
        print("RENDER_OK")
        """
    )
    envvars = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=envvars
    )
    if "RENDER_OK" not in proc.stdout:
        gl_errors = ("OpenGL platform library", "EGL", "Failed to import OpenGL backend", "mjr_makeContext")
        if "AssertionError" not in proc.stderr and any(e in proc.stderr for e in gl_errors):
            pytest.skip(f"offscreen OpenGL unavailable: {proc.stderr.strip().splitlines()[-1:]}")
        pytest.fail(proc.stderr)


def test_stack_thin_observes_the_yaw_offsets_modulo_the_blocks_symmetry() -> None:
    """The square blocks look the same every 90 deg, and what the task turns on is the yaw of
    the thin block relative to the gripper (to grasp) and to the base (to place). The object
    vector ends with those offsets as (sin 4d, cos 4d) and the thin-to-gripper position: a
    quarter turn of a block changes nothing, a small turn shows up with its sign."""
    import mujoco

    env = PandaEnv("stack_thin")
    env.reset(3)
    task, sim = env.task, env.task.s

    def observe_with_thin_yaw(yaw: float) -> np.ndarray:
        sim.data.qpos[task.thin_qadr + 3 : task.thin_qadr + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        mujoco.mj_forward(sim.model, sim.data)
        return env.observe()["object"]

    base = observe_with_thin_yaw(0.1)
    assert base.shape == (task.object_dim,) == (24,)
    np.testing.assert_allclose(base[17:20], base[0:3] - env.observe()["robot0_eef_pos"], atol=1e-9)
    quarter = observe_with_thin_yaw(0.1 + np.pi / 2)
    np.testing.assert_allclose(quarter[-4:], base[-4:], atol=1e-9)  # symmetric: same offsets
    turned = observe_with_thin_yaw(0.15)  # thin block turned +0.05 rad
    sin_base_minus_thin, sin_thin_minus_gripper = turned[-4], turned[-2]
    assert sin_base_minus_thin < base[-4] and sin_thin_minus_gripper > base[-2]
    np.testing.assert_allclose(turned[-4:] ** 2 @ np.ones(4), 2.0)  # two unit (sin, cos) pairs
    env.close()
