"""``PandaEnv``: the one simulation class the rest of the project uses.

One control step = clip the 7-D action, Cartesian IK into joint targets (``csp_sim.controller``),
``physics_hz / control_hz`` MuJoCo steps (default 500 Hz / 20 Hz = 25), ``mj_forward`` so every
derived quantity (site poses, contacts) matches the new state, then the task's latched checks.

Observations (robomimic/LIBERO key names, float64 unless noted):

* ``robot0_eef_pos`` (3,) fingertip-centre site position, m, world frame.
* ``robot0_eef_quat`` (4,) its orientation as a quaternion in **x y z w** order.
* ``robot0_gripper_qpos`` (2,) finger joint positions, m (0 closed .. 0.04 open each).
* ``robot0_joint_pos`` (7,) arm joint angles, rad.
* ``object`` (task-specific fixed length) privileged object state, see each task's ``observe_object``.
* ``agentview_image`` / ``robot0_eye_in_hand_image`` (HxWx3 uint8) only for the requested cameras.

Determinism: ``get_state`` = MuJoCo integration state (``mjSTATE_INTEGRATION``: time, qpos, qvel,
act, warm start, ctrl, applied forces, mocap poses, ...) + controller targets + task latches + step
counter.  Nothing else influences the future, so ``reset(seed); set_state(s0)`` followed by the same
actions reproduces a recorded episode bit for bit on the same machine.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Sequence

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # before the first ``import mujoco``: headless rendering

import mujoco
import numpy as np

from .cameras import CAMERA_NAMES, OBS_KEYS, CameraRenderer, add_cameras
from .controller import ACTION_DIM, ACTION_HIGH, ACTION_LOW, CartesianController
from .robot import load_robot_spec
from .tasks import list_tasks as _list_tasks
from .tasks import make_task
from .tasks.base import ExpertAction, Sim, Task, TaskInfo, add_workspace, mat_to_quat_xyzw

__all__ = ["ExpertAction", "PandaEnv", "TaskInfo", "list_tasks"]

_STATE_SIG = mujoco.mjtState.mjSTATE_INTEGRATION


def list_tasks() -> list[TaskInfo]:
    """All registered tasks with their variants and instructions."""
    return _list_tasks()


class PandaEnv:
    """Franka Panda in MuJoCo with one precision task.

    Args:
        task: task name, see ``list_tasks()``.
        variant: task variant (None = the task's default variant).
        control_hz: action rate (Hz).
        physics_hz: MuJoCo rate (Hz); must be an integer multiple of ``control_hz``.
        cameras: subset of ("agentview", "eye_in_hand") whose images go into observations.
        image_size: side of the square camera images (pixels).
        render_supersample: camera anti-aliasing, rendered at this multiple of ``image_size``
            and area-averaged down (see ``csp_sim.cameras``); 1 = MuJoCo's multisampling.
    """

    action_dim: int = ACTION_DIM

    def __init__(
        self,
        task: str,
        variant: str | None = None,
        *,
        control_hz: float = 20.0,
        physics_hz: float = 500.0,
        cameras: Sequence[str] = (),
        image_size: int = 96,
        render_supersample: int = 2,
    ) -> None:
        self._task = make_task(task, variant)
        self.task_name: str = self._task.name
        self.variant: str = self._task.variant
        self.instruction: str = self._task.instruction
        self.max_steps: int = self._task.max_steps
        self.control_hz = float(control_hz)
        self.physics_hz = float(physics_hz)
        ratio = self.physics_hz / self.control_hz
        if self.control_hz <= 0 or ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(
                f"physics_hz ({physics_hz}) must be an integer multiple of control_hz ({control_hz})"
            )
        self.n_substeps = round(ratio)
        bad = [c for c in cameras if c not in CAMERA_NAMES]
        if bad:
            raise ValueError(f"unknown camera(s) {bad}; valid: {list(CAMERA_NAMES)}")
        self.cameras = tuple(cameras)
        self.image_size = int(image_size)
        self.action_low = ACTION_LOW.copy()
        self.action_high = ACTION_HIGH.copy()

        robot = load_robot_spec()
        self.robot_source = robot.source
        spec = robot.spec
        add_workspace(spec)
        add_cameras(spec, robot.names)
        self._task.build(spec, robot)
        spec.option.timestep = 1.0 / self.physics_hz
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.controller = CartesianController(self.model, robot.names, 1.0 / self.control_hz)
        self.sim = Sim(self.model, self.data, robot.names, self.controller)
        self._task.bind(self.sim)
        self.render_supersample = int(render_supersample)
        self._renderer = CameraRenderer(self.model, self.image_size, self.render_supersample)
        self._mj_state_size = mujoco.mj_stateSize(self.model, _STATE_SIG)
        self._mj_state = np.zeros(self._mj_state_size)
        self.t = 0
        self._seed: int | None = None

    # ---------------------------------------------------------------- episode
    def reset(self, seed: int) -> dict[str, np.ndarray]:
        """Seeded layout + robot start; the same seed always gives the identical state."""
        self._seed = int(seed)
        mujoco.mj_resetData(self.model, self.data)
        rng = np.random.default_rng(self._seed)
        grip = self._task.reset(rng)
        mujoco.mj_forward(self.model, self.data)
        self.controller.reset(self.data, grip)
        self._task.after_reset()
        mujoco.mj_forward(self.model, self.data)
        self._task.clear_latches()
        self._task.on_episode_start()
        self.t = 0
        return self.observe()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, dict]:
        """Apply one action for one control period; see the module docstring."""
        self.controller.apply(self.data, action)
        mujoco.mj_step(self.model, self.data, self.n_substeps)
        mujoco.mj_forward(self.model, self.data)
        self.t += 1
        self._task.update()
        success, failure = self._task.success, self._task.failure
        done = success or failure or self.t >= self.max_steps
        info = {"success": success, "failure": failure, "precision_error": self.precision_error, "t": self.t}
        return self.observe(), 1.0 if success else 0.0, done, info

    def observe(self) -> dict[str, np.ndarray]:
        sim = self.sim
        obs = {
            "robot0_eef_pos": sim.eef_pos,
            "robot0_eef_quat": mat_to_quat_xyzw(sim.eef_mat),
            "robot0_gripper_qpos": self.data.qpos[sim.finger_qadr].copy(),
            "robot0_joint_pos": self.data.qpos[sim.arm_qadr].copy(),
            "object": np.asarray(self._task.observe_object(), dtype=np.float64),
        }
        for cam in self.cameras:
            obs[OBS_KEYS[cam]] = self.render(cam)
        return obs

    # ------------------------------------------------------------------ state
    @property
    def state_dim(self) -> int:
        return self._mj_state_size + CartesianController.STATE_DIM + self._task.state_dim + 1

    def get_state(self) -> np.ndarray:
        mujoco.mj_getState(self.model, self.data, self._mj_state, _STATE_SIG)
        return np.concatenate(
            [self._mj_state, self.controller.get_state(), self._task.get_state(), [float(self.t)]]
        )

    def set_state(self, state: np.ndarray) -> None:
        state = np.asarray(state, dtype=np.float64).ravel()
        if state.shape != (self.state_dim,):
            raise ValueError(
                f"state for task {self.task_name!r} must have length {self.state_dim}, got {state.shape[0]}"
            )
        n = self._mj_state_size
        c = n + CartesianController.STATE_DIM
        k = c + self._task.state_dim
        mujoco.mj_setState(self.model, self.data, state[:n], _STATE_SIG)
        self.controller.set_state(state[n:c], self.data)
        self._task.set_state(state[c:k])
        self.t = round(float(state[k]))
        mujoco.mj_forward(self.model, self.data)

    # ----------------------------------------------------------------- expert
    def expert_action(self) -> ExpertAction:
        """Scripted closed-loop expert's action for the current state (reads only)."""
        exp = self._task.expert()
        act = np.clip(np.asarray(exp.action, dtype=np.float64), self.action_low, self.action_high)
        progress = float(np.clip(exp.progress, 0.0, 1.0)) if math.isfinite(exp.progress) else 0.0
        return ExpertAction(action=act, progress=progress, critical=bool(exp.critical))

    @property
    def success(self) -> bool:
        return self._task.success

    @property
    def failure(self) -> bool:
        return self._task.failure

    @property
    def precision_error(self) -> float:
        return float(self._task.precision_error())

    @property
    def task(self) -> Task:
        """The task object (tests and tools may read task-specific details from it)."""
        return self._task

    # ---------------------------------------------------------------- cameras
    def render(self, camera: str) -> np.ndarray:
        """HxWx3 uint8 image of ``camera``; the renderer is created on first use."""
        return self._renderer.render(self.data, camera)

    def close(self) -> None:
        self._renderer.close()
