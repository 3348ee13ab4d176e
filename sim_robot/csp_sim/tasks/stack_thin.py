"""``stack_thin``: pick a thin 40x40x10 mm block and place it squarely on a 50x50x30 mm base block.

Layout (seeded): both blocks lie on the table with random positions on opposite sides (which side is
random) and random yaw in [-45, 45] deg; the arm starts at a jittered home pose.  Both blocks are free
bodies: the grasp is a real friction grasp, nothing is welded.

Success (latched): the thin block touches the base, no finger touches the thin block (released), it
lies flat at the base's top height (+-2 mm), centres within ``XY_TOL`` = 6 mm, yaw difference (mod 90
deg, both are square) within ``YAW_TOL`` = 5 deg, and it is at rest.  Failure (latched): either block
falls off the table, the base tips over, or the thin block ends up on its edge.
precision_error: horizontal distance between the two block centres (m).

Expert: stateless phase inference each step -- approach/descend/close on the thin block, lift,
carry with the *block's* measured pose aligned to the base (so slip in the grasp is corrected),
lower, release when touching and aligned, back off.  A block left misaligned is simply re-grasped.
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

THIN_HALF = (0.02, 0.02, 0.005)
BASE_HALF = (0.025, 0.025, 0.015)
XY_TOL = 0.006
YAW_TOL = math.radians(5.0)
HEIGHT_TOL = 0.002
QUARTER = 0.5 * math.pi
N_PHASES = 5  # approach, grasp, carry, lower, release


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)])


class StackThinTask(Task):
    name = "stack_thin"
    variants = {"default": "put the thin red block on top of the blue block"}  # noqa: RUF012
    max_steps = 400
    # thin pos (3) quat xyzw (4), base pos (3) quat xyzw (4), thin - base (3), thin - gripper (3),
    # then the two yaw offsets the task turns on, mod 90 deg, as (sin 4d, cos 4d): base - thin,
    # thin - gripper.
    object_dim = 24

    def build(self, spec: mujoco.MjSpec, robot: RobotSpec) -> None:
        add_material(spec, "block_red", (0.85, 0.15, 0.12, 1.0))
        add_material(spec, "block_blue", (0.15, 0.3, 0.85, 1.0))
        thin = spec.worldbody.add_body(name="thin_block", pos=[0.5, 0.1, THIN_HALF[2]])
        thin.add_freejoint(name="thin_block_free")
        add_box(
            thin,
            "thin_block_geom",
            (0, 0, 0),
            THIN_HALF,
            "block_red",
            mass=0.03,
            condim=4,
            friction=[1.0, 0.01, 0.0002],
        )
        base = spec.worldbody.add_body(name="base_block", pos=[0.5, -0.1, BASE_HALF[2]])
        base.add_freejoint(name="base_block_free")
        add_box(
            base,
            "base_block_geom",
            (0, 0, 0),
            BASE_HALF,
            "block_blue",
            mass=0.3,
            condim=4,
            friction=[1.0, 0.01, 0.0002],
        )

    def bind(self, sim: Sim) -> None:
        super().bind(sim)
        m = sim.model
        self.thin_body = m.body("thin_block").id
        self.base_body = m.body("base_block").id
        self.thin_qadr = int(m.joint("thin_block_free").qposadr[0])
        self.base_qadr = int(m.joint("base_block_free").qposadr[0])
        self.thin_dadr = int(m.joint("thin_block_free").dofadr[0])
        self.thin_mask = sim.geom_mask([m.geom("thin_block_geom").id])
        self.base_mask = sim.geom_mask([m.geom("base_block_geom").id])

    def reset(self, rng: np.random.Generator) -> float:
        s = self.s
        s.set_arm(self.arm_start(rng), 0.04)
        side = 1.0 if rng.random() < 0.5 else -1.0
        thin_xy = np.array([rng.uniform(0.42, 0.58), side * rng.uniform(0.06, 0.18)])
        base_xy = np.array([rng.uniform(0.42, 0.58), -side * rng.uniform(0.06, 0.18)])
        q = s.data.qpos
        q[self.thin_qadr : self.thin_qadr + 3] = [*thin_xy, THIN_HALF[2]]
        q[self.thin_qadr + 3 : self.thin_qadr + 7] = _yaw_quat(rng.uniform(-0.25 * math.pi, 0.25 * math.pi))
        q[self.base_qadr : self.base_qadr + 3] = [*base_xy, BASE_HALF[2]]
        q[self.base_qadr + 3 : self.base_qadr + 7] = _yaw_quat(rng.uniform(-0.25 * math.pi, 0.25 * math.pi))
        return -1.0

    # ------------------------------------------------------------ geometry
    def _pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        d = self.s.data
        return d.xpos[body].copy(), d.xmat[body].reshape(3, 3).copy()

    def _geometry(self) -> dict[str, float | np.ndarray | bool]:
        p_t, r_t = self._pose(self.thin_body)
        p_b, r_b = self._pose(self.base_body)
        base_top = p_b[2] + BASE_HALF[2]
        return {
            "p_t": p_t,
            "r_t": r_t,
            "p_b": p_b,
            "r_b": r_b,
            "base_top": base_top,
            "xy_err": float(np.linalg.norm(p_t[:2] - p_b[:2])),
            "yaw_err": wrap(body_yaw(r_b) - body_yaw(r_t), QUARTER),
            "height_err": float(p_t[2] - (base_top + THIN_HALF[2])),
            "on_base": self.s.touching(self.thin_mask, self.base_mask),
        }

    # --------------------------------------------------------------- checks
    def update(self) -> None:
        s = self.s
        g = self._geometry()
        p_t, r_t, p_b, r_b = g["p_t"], g["r_t"], g["p_b"], g["r_b"]
        speed = float(np.linalg.norm(s.data.qvel[self.thin_dadr : self.thin_dadr + 3]))
        if (
            g["on_base"]
            and not s.fingers_touch(self.thin_mask)
            and abs(g["height_err"]) < HEIGHT_TOL
            and g["xy_err"] < XY_TOL
            and abs(g["yaw_err"]) < YAW_TOL
            and r_t[2, 2] > 0.99
            and speed < 0.05
        ):
            self.mark_success()
        off_table = min(p_t[2], p_b[2]) < -0.02
        base_tipped = r_b[2, 2] < 0.9
        thin_on_edge = abs(r_t[2, 2]) < 0.7 and not s.fingers_touch(self.thin_mask)
        if off_table or base_tipped or thin_on_edge:
            self.mark_failure()

    def precision_error(self) -> float:
        d = self.s.data
        return float(np.linalg.norm(d.xpos[self.thin_body][:2] - d.xpos[self.base_body][:2]))

    def observe_object(self) -> np.ndarray:
        """Poses of both blocks, their offset, and the yaw offsets that decide the task.

        Both blocks are square, so what matters is yaw modulo 90 deg, and a quaternion does not
        show that symmetry: the rotation the expert commands (turn the gripper to the nearest
        of the thin block's four grasp yaws, later the block to the nearest of the base's) is a
        sawtooth of the quaternion components with one sample per demonstration. Trained on
        100 demos, every method memorised it (held-out R^2 of the yaw command 0.05) and closed
        on the block misaligned. The offsets as ``(sin 4d, cos 4d)`` are continuous and
        symmetric; with them the held-out R^2 is 0.87 (the relative yaws are what help: the
        blocks' own yaws encoded the same way left it at 0.05). ``thin - gripper`` does for the
        grasp what ``thin - base`` does for the placement: without it the policies stopped 7 cm
        short of the block and closed on nothing.
        """
        d = self.s.data
        p_t, p_b = d.xpos[self.thin_body], d.xpos[self.base_body]
        r_t, r_b = d.xmat[self.thin_body].reshape(3, 3), d.xmat[self.base_body].reshape(3, 3)
        yaw_t = body_yaw(r_t)
        offsets = np.array([body_yaw(r_b) - yaw_t, yaw_t - gripper_yaw(self.s.eef_mat)])
        return np.concatenate(
            [
                p_t,
                wxyz_to_xyzw(d.xquat[self.thin_body]),
                p_b,
                wxyz_to_xyzw(d.xquat[self.base_body]),
                p_t - p_b,
                p_t - self.s.eef_pos,
                np.stack([np.sin(4.0 * offsets), np.cos(4.0 * offsets)], axis=1).reshape(-1),
            ]
        )

    # --------------------------------------------------------------- expert
    def expert(self) -> ExpertAction:
        s = self.s
        g = self._geometry()
        p_t, r_t = g["p_t"], g["r_t"]
        eef, mat = s.eef_pos, s.eef_mat
        gyaw = gripper_yaw(mat)
        closing = s.gripper_closing

        # Placed and aligned: open (or stay open) and back off upwards.
        if (
            g["on_base"]
            and abs(g["height_err"]) < HEIGHT_TOL
            and g["xy_err"] < 0.004
            and abs(g["yaw_err"]) < 0.04
        ):
            v = np.array([0.0, 0.0, 0.0 if closing or s.finger_opening < 0.024 else 0.05])
            return ExpertAction(make_action(v, np.zeros(3), -1.0), phase_progress(4, N_PHASES, 0.5), True)

        if closing and s.grasping(self.thin_mask) and s.finger_speed < 0.01:
            return self._carry(g, mat, gyaw, p_t[2] - THIN_HALF[2])

        grasp_z = p_t[2] + 0.0055
        grasp_yaw = nearest_yaw(gyaw, body_yaw(r_t), QUARTER)
        xy_vec = p_t[:2] - eef[:2]
        xy_err = float(np.linalg.norm(xy_vec))
        height = float(eef[2] - grasp_z)
        at_grasp = xy_err < 0.005 and abs(height) < 0.004

        if closing and at_grasp and s.finger_opening > 0.003:
            # Fingers are closing on the block: hold still until the grip settles.
            hold = make_action(np.zeros(3), np.zeros(3), 1.0)
            return ExpertAction(hold, phase_progress(1, N_PHASES, 0.8), True)
        if closing:
            # Closed on nothing (or pushed away while closing): open and retry from above.
            v = np.array([0.0, 0.0, 0.05])
            return ExpertAction(make_action(v, np.zeros(3), -1.0), phase_progress(0, N_PHASES, 0.0), False)

        # Approach along a funnel above the block, aligning yaw; close once at the grasp pose.
        yaw_err = wrap(grasp_yaw - gyaw)
        z_goal = grasp_z + funnel_height(xy_err, yaw_err, 0.06)
        v = servo(np.array([xy_vec[0], xy_vec[1], z_goal - eef[2]]), 5.0, 0.22)
        if height < 0.03:
            v[2] = float(np.clip(v[2], -0.06, 0.15))  # descend slowly near the block, rise fast
        w = yaw_servo(mat, grasp_yaw)
        close = xy_err < 0.003 and abs(height) < 0.002 and abs(yaw_err) < 0.05
        critical = xy_err < 0.015 and height < 0.045  # final approach, inside the funnel
        frac = 1.0 - (xy_err + max(height, 0.0)) / 0.4
        act = make_action(v, w, 1.0 if close else -1.0)
        return ExpertAction(act, phase_progress(0, N_PHASES, frac), critical)

    def _carry(self, g: dict, mat: np.ndarray, gyaw: float, thin_bottom: float) -> ExpertAction:
        """Grasped: lift, carry the block over the base, align it, lower it, release."""
        p_t, p_b, base_top = g["p_t"], g["p_b"], g["base_top"]
        d_xy = p_b[:2] - p_t[:2]
        xy_err = float(np.linalg.norm(d_xy))
        yaw_err = g["yaw_err"]
        w = yaw_servo(mat, gyaw + yaw_err)
        above = float(thin_bottom - base_top)
        if g["on_base"] and xy_err < 0.003 and abs(yaw_err) < 0.04:
            # Resting on the base and aligned: let go.
            return ExpertAction(
                make_action(np.zeros(3), np.zeros(3), -1.0), phase_progress(4, N_PHASES, 0.0), True
            )
        if xy_err > 0.01 and above < 0.012:
            # Lift before moving sideways so the block never drags over the base's edge.
            v = np.array([0.0, 0.0, 0.12])
            lifting_off = thin_bottom < 0.015 or abs(above) < 0.015  # just picked up: no noise yet
            return ExpertAction(make_action(v, w, 1.0), phase_progress(2, N_PHASES, 0.0), bool(lifting_off))
        h = funnel_height(xy_err, yaw_err, 0.04, xy_tol=0.0015, yaw_tol=0.03)
        bottom_goal = base_top + h if h > 0.0 else base_top - 0.002  # press lightly: contact triggers release
        v = servo(np.array([d_xy[0], d_xy[1], bottom_goal - thin_bottom]), 5.0, 0.22)
        if above < 0.02:
            v[2] = float(np.clip(v[2], -0.04, 0.15))
        critical = xy_err < 0.015 and above < 0.045
        phase = 3 if xy_err < 0.015 else 2
        frac = 1.0 - xy_err / 0.3 if phase == 2 else 1.0 - above / 0.04
        return ExpertAction(make_action(v, w, 1.0), phase_progress(phase, N_PHASES, frac), bool(critical))
