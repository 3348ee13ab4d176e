"""``reach``: move the fingertip centre to a marked point in free space (smoke-test task).

Layout: the target (a mocap marker without collision) is drawn uniformly in a box in front of the
robot; the arm starts at a jittered home pose.  Success: fingertip within ``TOLERANCE`` (1 cm) of the
target.  Failure: any robot geom touches the table.  precision_error: fingertip-target distance (m).
"""

from __future__ import annotations

import mujoco
import numpy as np

from ..robot import RobotSpec
from .base import (
    ExpertAction,
    Sim,
    Task,
    add_material,
    gripper_yaw,
    make_action,
    servo,
    yaw_servo,
)

TOLERANCE = 0.01
TARGET_LOW = np.array([0.35, -0.22, 0.08])
TARGET_HIGH = np.array([0.62, 0.22, 0.32])


class ReachTask(Task):
    name = "reach"
    variants = {"default": "move the gripper to the red marker"}  # noqa: RUF012
    max_steps = 100
    object_dim = 6  # target position (3), target - fingertip (3)
    extra_state_dim = 1  # initial distance (for progress)

    def build(self, spec: mujoco.MjSpec, robot: RobotSpec) -> None:
        add_material(spec, "marker_red", (0.9, 0.1, 0.1, 0.8))
        body = spec.worldbody.add_body(name="reach_target", mocap=True, pos=[0.5, 0.0, 0.2])
        body.add_geom(
            name="reach_target_marker",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[0.012, 0, 0],
            material="marker_red",
            contype=0,
            conaffinity=0,
        )

    def bind(self, sim: Sim) -> None:
        super().bind(sim)
        self.mocap = int(sim.model.body("reach_target").mocapid[0])
        self.table = sim.geom_mask([sim.model.geom("table").id])
        self.robot = sim.geom_mask(sim.robot_geoms)

    def reset(self, rng: np.random.Generator) -> float:
        s = self.s
        s.set_arm(self.arm_start(rng), 0.04)
        s.data.mocap_pos[self.mocap] = rng.uniform(TARGET_LOW, TARGET_HIGH)
        return -1.0

    @property
    def target(self) -> np.ndarray:
        return self.s.data.mocap_pos[self.mocap].copy()

    def on_episode_start(self) -> None:
        self.extra[0] = float(np.linalg.norm(self.target - self.s.eef_pos))

    def update(self) -> None:
        if self.precision_error() < TOLERANCE:
            self.mark_success()
        if self.s.touching(self.robot, self.table):
            self.mark_failure()

    def precision_error(self) -> float:
        return float(np.linalg.norm(self.target - self.s.eef_pos))

    def observe_object(self) -> np.ndarray:
        return np.concatenate([self.target, self.target - self.s.eef_pos])

    def expert(self) -> ExpertAction:
        s = self.s
        err = self.target - s.eef_pos
        dist = float(np.linalg.norm(err))
        v = servo(err, 4.0, 0.22)
        mat = s.eef_mat
        w = yaw_servo(mat, gripper_yaw(mat))  # keep pointing down, keep the yaw
        progress = 1.0 - dist / max(float(self.extra[0]), 1e-6)
        return ExpertAction(make_action(v, w, -1.0), float(progress), dist < 0.02)
