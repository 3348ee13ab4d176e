"""``intercept``: touch the top of a puck that slides across the table on its own.

The world does not wait for the robot: a late action is a wrong action.

Layout (seeded): the puck (a 24 mm disc, 30 mm tall, its top centre the target) starts at a random
point of the table in front of the robot and slides at a random speed in [``SPEED_LOW``,
``SPEED_HIGH``] = [3, 12] cm/s in a random direction; the arm starts at a jittered home pose with the
gripper closed.

Motion: the puck rides two frictionless, undamped slide joints (world x and y), so its velocity is
part of MuJoCo's integration state (``qvel``) and ``env.step`` advances it like every other body
(``qpos += qvel * dt`` exactly, no force acts along the joints).  It stays inside the rectangle
``BOUNDS_LOW .. BOUNDS_HIGH``: when a control step leaves the puck beyond a bound, ``update`` mirrors
its position about the bound and flips that velocity component (an elastic bounce, resolved at the
control step; the position and velocity written are the integration state, so replays stay exact).
The puck does not collide with anything (contype 0): the hand cannot knock it off its course, so the
only way to succeed is to be at the right place at the right time.

Success (latched): the fingertip centre within ``TOLERANCE`` (1.5 cm, inclusive) of the puck's top
centre at the end of a control step.  Failure (latched): any robot geom touches the table.
precision_error: the touch's horizontal offset, fingertip to target centre (m), when success latched
(before: the current one); the vertical is the approach direction, the offset the aim.

Expert: closed loop on the puck's current position and velocity every tick.  It aims where the puck
will be at the end of the step it commands (``LEAD_TICKS``) and feeds the puck's velocity
forward, so the horizontal error converges at the servo's rate whatever the puck's speed; it
descends along a funnel that narrows with the horizontal error.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ..robot import RobotSpec
from .base import (
    ExpertAction,
    Sim,
    Task,
    add_material,
    funnel_height,
    gripper_yaw,
    make_action,
    phase_progress,
    servo,
    yaw_servo,
)

TOLERANCE = 0.015
SPEED_LOW, SPEED_HIGH = 0.03, 0.12  # m/s
PUCK_RADIUS = 0.012
PUCK_HALF_HEIGHT = 0.015
TARGET_Z = 2.0 * PUCK_HALF_HEIGHT  # the puck's top face above the table
START_LOW = np.array([0.40, -0.16])
START_HIGH = np.array([0.60, 0.16])
BOUNDS_LOW = np.array([0.34, -0.24])
BOUNDS_HIGH = np.array([0.68, 0.24])
LEAD_TICKS = 1.0  # aim where the puck will be when the step this action drives ends
HOVER = 0.08  # height above the target the expert approaches at before descending
AIM_ABOVE = 0.004  # the expert's final fingertip height above the target


def reached(distance: float) -> bool:
    """The success test: within ``TOLERANCE``, the boundary included."""
    return distance <= TOLERANCE


class InterceptTask(Task):
    name = "intercept"
    variants = {"default": "touch the sliding puck"}  # noqa: RUF012
    max_steps = 160
    object_dim = 9  # target (puck top centre) position (3), its velocity (3), target - fingertip (3)
    extra_state_dim = 2  # initial distance (for progress), horizontal offset latched at success (-1 before)

    def build(self, spec: mujoco.MjSpec, robot: RobotSpec) -> None:
        add_material(spec, "puck", (0.9, 0.15, 0.1, 1.0))
        puck = spec.worldbody.add_body(name="puck", pos=[0.0, 0.0, PUCK_HALF_HEIGHT])
        for axis, name in (([1, 0, 0], "puck_x"), ([0, 1, 0], "puck_y")):
            puck.add_joint(
                name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis, damping=0.0, frictionloss=0.0
            )
        puck.add_geom(
            name="puck_geom",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[PUCK_RADIUS, PUCK_HALF_HEIGHT, 0],
            material="puck",
            mass=0.05,
            contype=0,
            conaffinity=0,
        )

    def bind(self, sim: Sim) -> None:
        super().bind(sim)
        m = sim.model
        self.qadr = np.array([int(m.joint(n).qposadr[0]) for n in ("puck_x", "puck_y")])
        self.dadr = np.array([int(m.joint(n).dofadr[0]) for n in ("puck_x", "puck_y")])
        self.table = sim.geom_mask([m.geom("table").id])
        self.robot = sim.geom_mask(sim.robot_geoms)

    def reset(self, rng: np.random.Generator) -> float:
        s = self.s
        s.set_arm(self.arm_start(rng), 0.0)
        speed = rng.uniform(SPEED_LOW, SPEED_HIGH)
        heading = rng.uniform(-math.pi, math.pi)
        s.data.qpos[self.qadr] = rng.uniform(START_LOW, START_HIGH)
        s.data.qvel[self.dadr] = speed * np.array([math.cos(heading), math.sin(heading)])
        return 1.0

    # ------------------------------------------------------------ geometry
    @property
    def target(self) -> np.ndarray:
        xy = self.s.data.qpos[self.qadr]
        return np.array([xy[0], xy[1], TARGET_Z])

    @property
    def target_velocity(self) -> np.ndarray:
        v = self.s.data.qvel[self.dadr]
        return np.array([v[0], v[1], 0.0])

    def on_episode_start(self) -> None:
        self.extra[0] = float(np.linalg.norm(self.target - self.s.eef_pos))
        self.extra[1] = -1.0

    def _bounce(self) -> bool:
        """Mirror the puck back inside the bounds (see the module doc); whether it bounced."""
        q, v = self.s.data.qpos, self.s.data.qvel
        bounced = False
        for i in range(2):
            qa, da = self.qadr[i], self.dadr[i]
            if q[qa] > BOUNDS_HIGH[i]:
                q[qa] = 2.0 * BOUNDS_HIGH[i] - q[qa]
                v[da] = -abs(v[da])
                bounced = True
            elif q[qa] < BOUNDS_LOW[i]:
                q[qa] = 2.0 * BOUNDS_LOW[i] - q[qa]
                v[da] = abs(v[da])
                bounced = True
        return bounced

    # --------------------------------------------------------------- checks
    def update(self) -> None:
        if self._bounce():
            mujoco.mj_kinematics(self.s.model, self.s.data)  # the puck's geom where its joints now are
        reach = reached(self._distance())
        if reach and not self.success and not self.failure:
            self.extra[1] = self._xy_error()
        if reach:
            self.mark_success()
        if self.s.touching(self.robot, self.table):
            self.mark_failure()

    def _distance(self) -> float:
        return float(np.linalg.norm(self.target - self.s.eef_pos))

    def _xy_error(self) -> float:
        return float(np.linalg.norm(self.target[:2] - self.s.eef_pos[:2]))

    def precision_error(self) -> float:
        return float(self.extra[1]) if self.extra[1] >= 0.0 else self._xy_error()

    def observe_object(self) -> np.ndarray:
        target = self.target
        return np.concatenate([target, self.target_velocity, target - self.s.eef_pos])

    # --------------------------------------------------------------- expert
    def expert(self) -> ExpertAction:
        s = self.s
        eef, mat = s.eef_pos, s.eef_mat
        vel = self.target_velocity
        dt = s.controller.dt
        aim = self.target + LEAD_TICKS * dt * vel  # where the puck will be when the hand gets there
        xy_vec = aim[:2] - eef[:2]
        xy_err = float(np.linalg.norm(xy_vec))
        z_goal = aim[2] + AIM_ABOVE + funnel_height(xy_err, 0.0, HOVER, xy_tol=0.002, k_xy=8.0)
        v = servo(np.array([xy_vec[0], xy_vec[1], z_goal - eef[2]]), 5.0, 0.22)
        v[:2] += vel[:2]  # feed the puck's velocity forward: track it, do not chase it
        height = float(eef[2] - aim[2])
        if height < 0.03:
            v[2] = float(np.clip(v[2], -0.08, 0.15))  # descend slowly near the table, rise fast
        w = yaw_servo(mat, gripper_yaw(mat))  # keep pointing down, keep the yaw
        dist = float(np.linalg.norm(self.target - eef))
        progress = 1.0 - dist / max(float(self.extra[0]), 1e-6)
        critical = xy_err < 0.02 and height < 0.03
        return ExpertAction(make_action(v, w, 1.0), phase_progress(0, 1, progress), bool(critical))
