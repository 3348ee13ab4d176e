"""``conveyor_pick``: grasp a block riding a conveyor and lift it 5 cm off the belt.

The world does not wait for the robot: the block keeps moving while the hand approaches and
closes, so a grasp commanded for where the block was closes on nothing.

Scene: a conveyor line along world y in front of the robot (a long static frame, visual only) and
the belt segment under the block: a 12 x 30 cm slab on a frictionless, undamped slide joint along y
with a large armature (the belt's drive inertia), floating 2 mm above the table so nothing but the
block and the robot touch it.  Its velocity is integration state (``qvel``), advanced by
``env.step`` like every body; the block (40 mm cube, free body) rides on it by real friction, so
the grasp and the lift-off are contacts, nothing is welded.  The segment carries the block for
the whole episode (the block does not reach the segment's ends): no bound to handle.

Layout (seeded): belt speed in [``SPEED_LOW``, ``SPEED_HIGH``] = [3, 8] cm/s, direction +y or -y,
the block starting upstream of the robot (``START_Y``), offset +-2 cm across the belt and at a
random yaw in [-45, 45] deg; it starts moving with the belt (no slip transient).  The arm starts at
a jittered home pose with the gripper open.

Success (latched): both fingers touch the block and its bottom is at least ``LIFT`` (5 cm,
inclusive) above the belt's top.  Failure (latched): the block falls off the belt (its bottom more
than 1 cm below the belt top, or more than 8 cm across it) or tips over (its z axis more than
~45 deg from vertical).  precision_error: horizontal distance (m) between the fingertip centre and
the block centre when success latched (before: the current one).

Expert: closed loop on the block's current pose and velocity every tick: it aims where the block
will be ``LEAD_TICKS`` control periods ahead and feeds its velocity forward while approaching,
descending and closing (the hand moves with the block, so the fingers close around it), lifts
straight up once the grip has settled, and opens and retries from above if it closed on nothing.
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
    add_box,
    add_material,
    body_yaw,
    funnel_height,
    gripper_yaw,
    make_action,
    nearest_yaw,
    phase_progress,
    servo,
    wrap,
    wxyz_to_xyzw,
    yaw_servo,
)

LIFT = 0.05
SPEED_LOW, SPEED_HIGH = 0.03, 0.08  # m/s
BLOCK_HALF = (0.02, 0.02, 0.02)
BELT_X = 0.5
BELT_HALF = (0.06, 0.15, 0.01)
BELT_CLEARANCE = 0.002  # the belt segment floats above the table: no contact with it
BELT_TOP = BELT_CLEARANCE + 2.0 * BELT_HALF[2]
START_Y = (0.12, 0.2)  # |y| of the block's start, on the upstream side
CROSS_JITTER = 0.02
LEAD_TICKS = 2.0
QUARTER = 0.5 * math.pi
N_PHASES = 3  # approach, grasp, lift


def lifted(height: float) -> bool:
    """The lift test on the block bottom's height above the belt top: ``LIFT`` included."""
    return height >= LIFT


class ConveyorPickTask(Task):
    name = "conveyor_pick"
    variants = {"default": "pick up the block from the moving belt"}  # noqa: RUF012
    max_steps = 240
    # block pos (3) quat xyzw (4), block linear velocity (3), block - fingertip (3),
    # yaw offset block - gripper mod 90 deg as (sin 4d, cos 4d) (2)
    object_dim = 15
    extra_state_dim = 1  # precision error latched at success (-1 before)

    def build(self, spec: mujoco.MjSpec, robot: RobotSpec) -> None:
        add_material(spec, "belt", (0.12, 0.12, 0.13, 1.0))
        add_material(spec, "belt_frame", (0.5, 0.5, 0.55, 1.0))
        add_material(spec, "block_green", (0.2, 0.75, 0.3, 1.0))
        add_box(
            spec.worldbody,
            "belt_frame",
            (BELT_X, 0.0, 0.5 * BELT_CLEARANCE),
            (BELT_HALF[0] + 0.01, 0.55, 0.5 * BELT_CLEARANCE),
            "belt_frame",
            contype=0,
            conaffinity=0,
        )
        belt = spec.worldbody.add_body(name="belt", pos=[BELT_X, 0.0, BELT_CLEARANCE + BELT_HALF[2]])
        belt.add_joint(
            name="belt_slide",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0, 1, 0],
            damping=0.0,
            frictionloss=0.0,
            armature=200.0,
        )
        add_box(belt, "belt_geom", (0, 0, 0), BELT_HALF, "belt", mass=5.0, friction=[1.0, 0.01, 0.0002])
        block = spec.worldbody.add_body(name="conveyor_block", pos=[BELT_X, 0.0, BELT_TOP + BLOCK_HALF[2]])
        block.add_freejoint(name="conveyor_block_free")
        add_box(
            block,
            "conveyor_block_geom",
            (0, 0, 0),
            BLOCK_HALF,
            "block_green",
            mass=0.05,
            condim=4,
            friction=[1.0, 0.01, 0.0002],
        )

    def bind(self, sim: Sim) -> None:
        super().bind(sim)
        m = sim.model
        self.block_body = m.body("conveyor_block").id
        self.block_qadr = int(m.joint("conveyor_block_free").qposadr[0])
        self.block_dadr = int(m.joint("conveyor_block_free").dofadr[0])
        self.belt_qadr = int(m.joint("belt_slide").qposadr[0])
        self.belt_dadr = int(m.joint("belt_slide").dofadr[0])
        self.block_mask = sim.geom_mask([m.geom("conveyor_block_geom").id])

    def reset(self, rng: np.random.Generator) -> float:
        s = self.s
        s.set_arm(self.arm_start(rng), 0.04)
        speed = rng.uniform(SPEED_LOW, SPEED_HIGH)
        direction = 1.0 if rng.random() < 0.5 else -1.0
        y0 = -direction * rng.uniform(*START_Y)  # upstream
        yaw = rng.uniform(-0.25 * math.pi, 0.25 * math.pi)
        q, v = s.data.qpos, s.data.qvel
        q[self.belt_qadr] = y0
        v[self.belt_dadr] = direction * speed
        b = self.block_qadr
        q[b : b + 3] = [BELT_X + rng.uniform(-CROSS_JITTER, CROSS_JITTER), y0, BELT_TOP + BLOCK_HALF[2]]
        q[b + 3 : b + 7] = [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]
        d = self.block_dadr
        v[d : d + 3] = [0.0, direction * speed, 0.0]
        return -1.0

    def on_episode_start(self) -> None:
        self.extra[0] = -1.0

    # ------------------------------------------------------------ geometry
    @property
    def block_pos(self) -> np.ndarray:
        return self.s.data.xpos[self.block_body].copy()

    @property
    def block_velocity(self) -> np.ndarray:
        d = self.block_dadr
        return self.s.data.qvel[d : d + 3].copy()  # a free joint's linear velocity is world-frame

    @property
    def belt_velocity(self) -> float:
        return float(self.s.data.qvel[self.belt_dadr])

    def block_bottom_height(self) -> float:
        """The block bottom's height above the belt top (m): 0 resting on the belt."""
        return float(self.s.data.xpos[self.block_body][2] - BLOCK_HALF[2] - BELT_TOP)

    def _xy_error(self) -> float:
        return float(np.linalg.norm(self.block_pos[:2] - self.s.eef_pos[:2]))

    # --------------------------------------------------------------- checks
    def update(self) -> None:
        s = self.s
        height = self.block_bottom_height()
        if lifted(height) and s.grasping(self.block_mask):
            if not self.success and not self.failure:
                self.extra[0] = self._xy_error()
            self.mark_success()
        r = s.data.xmat[self.block_body].reshape(3, 3)
        across = abs(float(s.data.xpos[self.block_body][0]) - BELT_X)
        fell = height < -0.01 or (across > 0.08 and height < LIFT)
        if fell or abs(r[2, 2]) < 0.7:
            self.mark_failure()

    def precision_error(self) -> float:
        return float(self.extra[0]) if self.extra[0] >= 0.0 else self._xy_error()

    def observe_object(self) -> np.ndarray:
        d = self.s.data
        p = d.xpos[self.block_body]
        offset = body_yaw(d.xmat[self.block_body].reshape(3, 3)) - gripper_yaw(self.s.eef_mat)
        return np.concatenate(
            [
                p,
                wxyz_to_xyzw(d.xquat[self.block_body]),
                self.block_velocity,
                p - self.s.eef_pos,
                [math.sin(4.0 * offset), math.cos(4.0 * offset)],
            ]
        )

    # --------------------------------------------------------------- expert
    def expert(self) -> ExpertAction:
        s = self.s
        eef, mat = s.eef_pos, s.eef_mat
        p = self.block_pos
        vel = self.block_velocity
        gyaw = gripper_yaw(mat)
        closing = s.gripper_closing
        height = self.block_bottom_height()
        carried = vel.copy()
        carried[2] = 0.0

        if closing and s.grasping(self.block_mask) and s.finger_speed < 0.01:
            # Gripped: lift straight up (keep moving with the belt until clear of it).
            v = np.array([0.0, 0.0, 0.1])
            if height < 0.01:
                v[:2] = carried[:2]
            frac = height / LIFT
            return ExpertAction(
                make_action(v, np.zeros(3), 1.0), phase_progress(2, N_PHASES, frac), bool(height < 0.01)
            )

        dt = s.controller.dt
        aim = p + LEAD_TICKS * dt * carried
        grasp_z = aim[2] - 0.004  # the pads over the middle of the block, clear of the belt
        grasp_yaw = nearest_yaw(gyaw, body_yaw(s.data.xmat[self.block_body].reshape(3, 3)), QUARTER)
        yaw_err = wrap(grasp_yaw - gyaw)
        xy_vec = aim[:2] - eef[:2]
        xy_err = float(np.linalg.norm(xy_vec))
        hover = float(eef[2] - grasp_z)
        at_grasp = xy_err < 0.006 and abs(hover) < 0.006

        if closing and at_grasp and s.finger_opening > 0.003:
            # Fingers closing on the block: ride along with it until the grip settles.
            v = carried + servo(np.array([xy_vec[0], xy_vec[1], grasp_z - eef[2]]), 5.0, 0.05)
            hold = make_action(v, np.zeros(3), 1.0)
            return ExpertAction(hold, phase_progress(1, N_PHASES, 0.8), True)
        if closing:
            # Closed on nothing (or the block slipped away): open and retry from above.
            v = carried + np.array([0.0, 0.0, 0.06])
            return ExpertAction(make_action(v, np.zeros(3), -1.0), phase_progress(0, N_PHASES, 0.0), False)

        z_goal = grasp_z + funnel_height(xy_err, yaw_err, 0.07, xy_tol=0.003, yaw_tol=0.05)
        v = servo(np.array([xy_vec[0], xy_vec[1], z_goal - eef[2]]), 5.0, 0.22)
        v[:2] += carried[:2]  # move with the block: track it, do not chase it
        if hover < 0.03:
            v[2] = float(np.clip(v[2], -0.06, 0.15))  # descend slowly near the belt, rise fast
        w = yaw_servo(mat, grasp_yaw)
        close = xy_err < 0.004 and abs(hover) < 0.003 and abs(yaw_err) < 0.05
        critical = xy_err < 0.015 and hover < 0.045
        frac = 1.0 - (xy_err + max(hover, 0.0)) / 0.45
        return ExpertAction(
            make_action(v, w, 1.0 if close else -1.0), phase_progress(0, N_PHASES, frac), critical
        )
