"""Meta-World (the ``metaworld`` package, v3 tasks) behind :class:`csp_sim.env.PandaEnv`'s interface.

Why: a policy recipe judged only on our own renders says little about a real arm's cameras;
Meta-World is a standard benchmark with its own scenes, renderer settings and scripted experts
(``metaworld.policies``). ``csp-sim record``, ``csp-eval`` and the client's ``SimRobot`` reach it
through :func:`csp_sim.suites.make_env`, with no control loop of its own.

The environment: the task's goal-observable class (``ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE``, so
the expert sees the goal, as in Meta-World's MT benchmarks), with its per-reset randomisation
drawn from the env's own seeded generator (``seeded_rand_vec``): ``reset(seed)`` seeds it, so the
same seed gives the same layout and the same first observation. 80 Hz control (Meta-World's
``frame_skip=5`` x 2.5 ms), 500 steps (``max_path_length``); success is Meta-World's
``info["success"]``, latched from the first tick it is true (its check can drop again later).

Actions (our 7-D layout ``vx vy vz wx wy wz gripper``, m/s, rad/s, [-1, 1]):

* ``xyz``: Meta-World moves its mocap by ``a * action_scale`` (0.01 m) per step at 80 Hz, so
  ``a = v / SPEED`` with ``SPEED = 0.01 * 80 = 0.8`` m/s; ``action_low/high`` are +-0.8 m/s,
  which is exactly Meta-World's [-1, 1].
* rotation: Meta-World's hand orientation is fixed; its limits are [0, 0], so any commanded
  rotation is clipped to 0 and the teleoperation noise leaves those dims alone.
* gripper: as is (Meta-World's effort, +1 = close, as ours).

Observations (float64 unless noted): ``robot0_eef_pos`` the fingertip centre (Meta-World's
``tcp_center``), ``robot0_eef_quat`` the hand's orientation (x y z w), ``robot0_gripper_qpos``
the finger slide joints ``r_close``, ``l_close`` (m), ``robot0_joint_pos`` the Sawyer's 7 arm
joints, ``object`` (17,) Meta-World's object part of its observation (positions and quaternions
of up to two objects, zero-padded, 14) and the goal position (3), and the requested cameras'
``HxWx3`` uint8 images (:mod:`csp_sim.suites.metaworld_names` for the keys), drawn by
:class:`csp_sim.cameras.CameraRenderer` as our sim's are (supersampled, no shadows).

The expert: Meta-World's scripted policy for the task, on Meta-World's own 39-D observation of
the last tick. ``progress`` for the noise model's ramp-down is Meta-World's shaped reward / 10
(its reward is 10 at the goal); ``critical`` (no noise) while the fingers move (grasp, release).

``get_state``/``set_state`` hold MuJoCo's integration state, Meta-World's frame-stack buffer and
last observation, its step counter, and ours; the episode's constants (goal, initial object
pose) are the reset's, so a recorded tick is replayed with ``reset(seed); set_state(s)`` as in
our sim.
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Sequence
from typing import Any

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # before the first ``import mujoco``

import mujoco
import numpy as np

from csp_sim.cameras import CameraRenderer
from csp_sim.tasks.base import ExpertAction, wxyz_to_xyzw

from .metaworld_names import CAMERAS, instruction_for, obs_key

__all__ = ["CONTROL_HZ", "MAX_STEPS", "SPEED", "MetaWorldEnv", "from_metaworld", "to_metaworld"]

CONTROL_HZ = 80.0  # 1 / (frame_skip 5 * timestep 0.0025 s)
MAX_STEPS = 500  # Meta-World's max_path_length
ACTION_SCALE = 0.01  # m of mocap motion per step for a = 1 (SawyerXYZEnv.action_scale)
SPEED = ACTION_SCALE * CONTROL_HZ  # m/s for a = 1
ACTION_HIGH = np.array([SPEED] * 3 + [0.0] * 3 + [1.0])
ACTION_LOW = np.array([-SPEED] * 3 + [0.0] * 3 + [-1.0])
#: finger joint speed (m/s) above which the gripper counts as closing/opening (no noise then)
FINGER_MOVING = 0.02
_STATE_SIG = mujoco.mjtState.mjSTATE_INTEGRATION
_ARM_JOINTS = tuple(f"right_j{i}" for i in range(7))
_FINGER_JOINTS = ("r_close", "l_close")
_OBS_DIM = 39  # Meta-World's observation: 18 now, 18 previous tick, 3 goal


def to_metaworld(action: np.ndarray) -> np.ndarray:
    """Our 7-D action -> Meta-World's 4-D ``(dx, dy, dz, grip)`` in its [-1, 1] units."""
    a = np.asarray(action, dtype=np.float64)
    out = np.empty(4)
    out[:3] = a[:3] / SPEED
    out[3] = a[6]
    return out


def from_metaworld(action: np.ndarray) -> np.ndarray:
    """Meta-World's 4-D action -> our 7-D layout (rotation 0)."""
    a = np.asarray(action, dtype=np.float64)
    out = np.zeros(7)
    out[:3] = a[:3] * SPEED
    out[6] = a[3]
    return out


def _import_metaworld() -> tuple[Any, Any]:
    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
        from metaworld.policies import ENV_POLICY_MAP
    except ImportError as exc:
        raise RuntimeError(
            "Meta-World is not installed: `make setup-metaworld` in a checkout (it installs"
            " constraints/metaworld.txt with --no-deps), or"
            f" pip install 'causal-spectral-policy[metaworld]' ({exc})"
        ) from None
    return ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE, ENV_POLICY_MAP


class MetaWorldEnv:
    """One Meta-World v3 task; see the module docstring.

    Args:
        task: the task's name without ``-v3`` (``reach``, ``door-open``, ...).
        variant: None or ``"default"`` (Meta-World's tasks have one).
        control_hz: None or 80 (Meta-World's rate; its experts' gains are per step).
        cameras: subset of :data:`csp_sim.suites.metaworld_names.CAMERAS`.
        image_size: side of the square camera images (pixels).
        render_supersample: as :class:`csp_sim.env.PandaEnv`'s.
    """

    action_dim: int = 7
    suite: str = "metaworld"

    def __init__(
        self,
        task: str,
        variant: str | None = None,
        *,
        control_hz: float | None = None,
        cameras: Sequence[str] = (),
        image_size: int = 96,
        render_supersample: int = 2,
    ) -> None:
        envs, policies = _import_metaworld()
        name = f"{task}-v3"
        if name not in policies:
            known = sorted(k.removesuffix("-v3") for k in policies)
            raise ValueError(f"unknown Meta-World task {task!r}; valid: {known}")
        if variant not in (None, "default"):
            raise ValueError(f"Meta-World task {task!r} has only the variant 'default', not {variant!r}")
        if control_hz is not None and abs(float(control_hz) - CONTROL_HZ) > 1e-9:
            raise ValueError(
                f"Meta-World steps at {CONTROL_HZ:g} Hz (its experts' gains are per step), not {control_hz}"
            )
        bad = [c for c in cameras if c not in CAMERAS]
        if bad:
            raise ValueError(f"unknown Meta-World camera(s) {bad}; valid: {list(CAMERAS)}")
        self.task_name = task
        self.variant = "default"
        self.instruction = instruction_for(task)
        self.max_steps = MAX_STEPS
        self.control_hz = CONTROL_HZ
        self.cameras = tuple(cameras)
        self.image_size = int(image_size)
        self.render_supersample = int(render_supersample)
        self.action_low = ACTION_LOW.copy()
        self.action_high = ACTION_HIGH.copy()
        self._env = envs[f"{name}-goal-observable"](seed=0)
        self._env._freeze_rand_vec = False  # a new layout at every reset ...
        self._env.seeded_rand_vec = True  # ... drawn from env.np_random, which reset(seed) seeds
        self._env.max_path_length = sys.maxsize  # our max_steps ends episodes (and the record tail)
        self._expert = policies[name]()
        model, data = self._env.model, self._env.data
        self._arm_qadr = np.array([model.joint(j).qposadr[0] for j in _ARM_JOINTS])
        self._finger_qadr = np.array([model.joint(j).qposadr[0] for j in _FINGER_JOINTS])
        self._finger_dadr = np.array([model.joint(j).dofadr[0] for j in _FINGER_JOINTS])
        self._hand = data.body("hand")
        self._renderer = CameraRenderer(model, self.image_size, self.render_supersample, names=CAMERAS)
        self._mj_state = np.zeros(mujoco.mj_stateSize(model, _STATE_SIG))
        self._obs_mw = np.zeros(_OBS_DIM)
        self._reward = 0.0
        self._success = False
        self._info: dict[str, Any] = {}
        self.t = 0

    # ---------------------------------------------------------------- episode
    @property
    def model(self) -> mujoco.MjModel:
        return self._env.model

    @property
    def data(self) -> mujoco.MjData:
        return self._env.data

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        """Seeded layout; the same seed always gives the identical state."""
        self._env.seed(int(seed))
        obs, _ = self._env.reset()
        self._obs_mw = np.asarray(obs, dtype=np.float64)
        self._reward = 0.0
        self._success = False
        self._info = {}
        self.t = 0
        return self.observe()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, dict]:
        """One control tick: the clipped 7-D action, mapped to Meta-World's 4-D one."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,):
            raise ValueError(f"action must have shape (7,), got {a.shape}")
        a = np.clip(a, self.action_low, self.action_high)
        obs, reward, _, _, info = self._env.step(to_metaworld(a))
        self._obs_mw = np.asarray(obs, dtype=np.float64)
        self._reward = float(reward)
        self._info = info
        self.t += 1
        self._success = self._success or bool(info["success"])
        done = self._success or self.t >= self.max_steps
        out = {
            "success": self._success,
            "failure": False,
            "precision_error": self.precision_error,
            "t": self.t,
            "shaped_reward": self._reward,
        }
        return self.observe(), 1.0 if self._success else 0.0, done, out

    def observe(self) -> dict[str, np.ndarray]:
        data = self._env.data
        obs = {
            "robot0_eef_pos": np.array(self._env.tcp_center, dtype=np.float64),
            "robot0_eef_quat": wxyz_to_xyzw(self._hand.xquat),
            "robot0_gripper_qpos": data.qpos[self._finger_qadr].copy(),
            "robot0_joint_pos": data.qpos[self._arm_qadr].copy(),
            "object": np.concatenate([self._obs_mw[4:18], self._obs_mw[36:39]]),
        }
        for cam in self.cameras:
            obs[obs_key(cam)] = self.render(cam)
        return obs

    # ----------------------------------------------------------------- expert
    def expert_action(self) -> ExpertAction:
        """Meta-World's scripted policy on its observation of the last tick (reads only)."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # its move() warns whenever a gain saturates
            raw = self._expert.get_action(self._obs_mw)
        act = np.clip(from_metaworld(np.clip(raw, -1.0, 1.0)), self.action_low, self.action_high)
        moving = float(np.max(np.abs(self._env.data.qvel[self._finger_dadr]))) > FINGER_MOVING
        progress = float(np.clip(self._reward / 10.0, 0.0, 1.0))
        return ExpertAction(action=act, progress=progress, critical=moving)

    @property
    def success(self) -> bool:
        return self._success

    @property
    def failure(self) -> bool:
        return False

    @property
    def precision_error(self) -> float:
        """Meta-World's ``obj_to_target`` of the last tick (m; NaN before the first)."""
        return float(self._info.get("obj_to_target", float("nan")))

    # ------------------------------------------------------------------ state
    @property
    def state_dim(self) -> int:
        return self._mj_state.size + _OBS_DIM + 18 + 4

    def get_state(self) -> np.ndarray:
        env = self._env
        mujoco.mj_getState(env.model, env.data, self._mj_state, _STATE_SIG)
        counters = [float(env.curr_path_length), float(self.t), float(self._success), self._reward]
        return np.concatenate([self._mj_state, self._obs_mw, env._prev_obs, counters])

    def set_state(self, state: np.ndarray) -> None:
        state = np.asarray(state, dtype=np.float64).ravel()
        if state.shape != (self.state_dim,):
            raise ValueError(
                f"state for Meta-World {self.task_name!r} must have length {self.state_dim},"
                f" got {state.shape[0]}"
            )
        env = self._env
        n = self._mj_state.size
        mujoco.mj_setState(env.model, env.data, state[:n], _STATE_SIG)
        self._obs_mw = state[n : n + _OBS_DIM].copy()
        env._prev_obs = state[n + _OBS_DIM : n + _OBS_DIM + 18].copy()
        path, t, success, reward = state[n + _OBS_DIM + 18 :]
        env.curr_path_length = round(path)
        self.t = round(t)
        self._success = bool(success)
        self._reward = float(reward)
        mujoco.mj_forward(env.model, env.data)

    # ---------------------------------------------------------------- cameras
    def render(self, camera: str) -> np.ndarray:
        """HxWx3 uint8 image of one of Meta-World's cameras."""
        return self._renderer.render(self._env.data, camera)

    def env_args(self) -> dict[str, Any]:
        """The dataset's ``data.env_args``: enough to rebuild this env."""
        return {
            "env_name": f"metaworld/{self.task_name}-v3",
            "type": "metaworld",
            "robot": "sawyer",
            "robot_model": "metaworld",
            "control_hz": self.control_hz,
            "env_kwargs": {
                "suite": "metaworld",
                "task": self.task_name,
                "variant": self.variant,
                "control_hz": self.control_hz,
                "cameras": list(self.cameras),
                "image_size": self.image_size,
                "render_supersample": self.render_supersample,
            },
            "action_layout": {
                "dims": ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"],
                "units": ["m/s", "m/s", "m/s", "rad/s", "rad/s", "rad/s", "[-1 open, +1 close]"],
                "low": [float(x) for x in self.action_low],
                "high": [float(x) for x in self.action_high],
                "metaworld": f"a_xyz = v / {SPEED:g} m/s, a_grip = gripper; rotation not actuated",
            },
        }

    def close(self) -> None:
        self._renderer.close()
        self._env.close()
