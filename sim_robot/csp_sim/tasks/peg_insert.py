"""``peg_insert``: insert a held square peg into a square hole with 1.5 mm clearance per side.

The peg (20x20x70 mm, free body) STARTS ALREADY GRASPED: reset places it between the fingertips and
lets the closed fingers settle on it for a few physics steps (deterministic, part of reset), so the
grip is a real friction grasp.  The hole (23x23 mm, 40 mm deep, four walls on a fixed fixture) is
placed at a seeded position and yaw (+-30 deg); the grasp offset along the peg and the arm start are
jittered too.

Success (latched): the peg's bottom face is at least ``DEPTH`` (20 mm) below the fixture's top with its
centre within 5 mm of the hole axis.  Failure (latched): the peg leaves the hand (dropped) or tilts
more than 25 deg.  precision_error: lateral offset (m) of the peg's bottom centre from the hole axis
when it first reaches the hole's top height (before that: the current offset).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ..robot import RobotSpec
from .base import (
    SETTLE_S,
    ExpertAction,
    Sim,
    Task,
    add_box,
    add_material,
    body_yaw,
    funnel_height,
    make_action,
    phase_progress,
    servo,
    wrap,
)

PEG_HALF = (0.01, 0.01, 0.035)
HOLE_INNER = 0.0115  # half side of the square hole: 1.5 mm clearance per side
FIXTURE_OUTER = 0.04
FIXTURE_HEIGHT = 0.04
DEPTH = 0.02
PEG_TOP_ABOVE_EEF = 0.008  # the pads hold the top ~17 mm of the peg
MAX_TILT = math.radians(25.0)
QUARTER = 0.5 * math.pi


class PegInsertTask(Task):
    name = "peg_insert"
    variants = {"default": "insert the peg into the hole"}  # noqa: RUF012
    max_steps = 200
    object_dim = 18  # peg pos (3) quat xyzw (4), peg bottom (3), hole top centre (3), hole yaw cos/sin (2),
    #                  bottom - hole top centre (3)
    extra_state_dim = 1  # lateral offset latched when the peg bottom first reaches the hole top (-1 before)

    def build(self, spec: mujoco.MjSpec, robot: RobotSpec) -> None:
        add_material(spec, "peg", (0.9, 0.7, 0.15, 1.0))
        add_material(spec, "fixture", (0.35, 0.55, 0.4, 1.0))
        peg = spec.worldbody.add_body(name="peg", pos=[0.5, 0.0, 0.3])
        peg.add_freejoint(name="peg_free")
        add_box(
            peg, "peg_geom", (0, 0, 0), PEG_HALF, "peg", mass=0.05, condim=4, friction=[1.0, 0.01, 0.0002]
        )
        fix = spec.worldbody.add_body(name="hole_fixture", mocap=True, pos=[0.5, 0.0, 0.0])
        wall = 0.5 * (FIXTURE_OUTER - HOLE_INNER)
        mid = HOLE_INNER + wall
        hz = 0.5 * FIXTURE_HEIGHT
        for i, (x, y, sx, sy) in enumerate(
            [
                (mid, 0.0, wall, FIXTURE_OUTER),
                (-mid, 0.0, wall, FIXTURE_OUTER),
                (0.0, mid, HOLE_INNER, wall),
                (0.0, -mid, HOLE_INNER, wall),
            ]
        ):
            add_box(fix, f"hole_wall{i}", (x, y, hz), (sx, sy, hz), "fixture", friction=[0.6, 0.005, 0.0001])

    def bind(self, sim: Sim) -> None:
        super().bind(sim)
        m = sim.model
        self.peg_body = m.body("peg").id
        self.peg_qadr = int(m.joint("peg_free").qposadr[0])
        self.fixture_mocap = int(m.body("hole_fixture").mocapid[0])

    def reset(self, rng: np.random.Generator) -> float:
        s = self.s
        s.set_arm(self.arm_start(rng, 0.8), PEG_HALF[1] - 0.001)
        mujoco.mj_kinematics(s.model, s.data)
        hand = s.eef_mat
        along = PEG_HALF[2] - PEG_TOP_ABOVE_EEF + rng.uniform(-0.004, 0.004)
        centre = s.eef_pos + hand @ np.array([rng.uniform(-0.002, 0.002), 0.0, along])
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, (hand @ np.diag([1.0, -1.0, -1.0])).reshape(9))  # peg z = -hand z (up)
        s.data.qpos[self.peg_qadr : self.peg_qadr + 3] = centre
        s.data.qpos[self.peg_qadr + 3 : self.peg_qadr + 7] = quat
        d = s.data
        d.mocap_pos[self.fixture_mocap] = [rng.uniform(0.45, 0.6), rng.uniform(-0.15, 0.15), 0.0]
        yaw = rng.uniform(-math.radians(30.0), math.radians(30.0))
        d.mocap_quat[self.fixture_mocap] = [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]
        return 1.0

    def after_reset(self) -> None:
        self.s.settle(SETTLE_S)  # let the closed fingers take the peg's weight

    def on_episode_start(self) -> None:
        self.extra[0] = -1.0

    # ------------------------------------------------------------ geometry
    @property
    def hole_yaw(self) -> float:
        q = self.s.data.mocap_quat[self.fixture_mocap]
        return 2.0 * math.atan2(q[3], q[0])

    def hole_top(self) -> np.ndarray:
        p = self.s.data.mocap_pos[self.fixture_mocap]
        return np.array([p[0], p[1], p[2] + FIXTURE_HEIGHT])

    def peg_bottom(self) -> np.ndarray:
        d = self.s.data
        return d.xpos[self.peg_body] - d.xmat[self.peg_body].reshape(3, 3)[:, 2] * PEG_HALF[2]

    def _offset(self) -> float:
        return float(np.linalg.norm(self.peg_bottom()[:2] - self.hole_top()[:2]))

    # --------------------------------------------------------------- checks
    def update(self) -> None:
        s = self.s
        bottom, top = self.peg_bottom(), self.hole_top()
        offset = self._offset()
        if self.extra[0] < 0.0 and bottom[2] <= top[2] + 0.001:
            self.extra[0] = offset
        if bottom[2] < top[2] - DEPTH and offset < 0.005:
            self.mark_success()
        peg_mat = s.data.xmat[self.peg_body].reshape(3, 3)
        tilted = peg_mat[2, 2] < math.cos(MAX_TILT)
        dropped = float(np.linalg.norm(s.data.xpos[self.peg_body] - s.eef_pos)) > 0.08
        if tilted or dropped:
            self.mark_failure()

    def precision_error(self) -> float:
        return float(self.extra[0]) if self.extra[0] >= 0.0 else self._offset()

    def observe_object(self) -> np.ndarray:
        d = self.s.data
        bottom, top = self.peg_bottom(), self.hole_top()
        q = d.xquat[self.peg_body]
        yaw = self.hole_yaw
        return np.concatenate(
            [
                d.xpos[self.peg_body],
                [q[1], q[2], q[3], q[0]],
                bottom,
                top,
                [math.cos(yaw), math.sin(yaw)],
                bottom - top,
            ]
        )

    # --------------------------------------------------------------- expert
    def expert(self) -> ExpertAction:
        s = self.s
        eef = s.eef_pos
        peg_mat = s.data.xmat[self.peg_body].reshape(3, 3)
        bottom, top = self.peg_bottom(), self.hole_top()
        yaw_err = wrap(self.hole_yaw - body_yaw(peg_mat), QUARTER)
        xy_vec = top[:2] - bottom[:2]
        xy_err = float(np.linalg.norm(xy_vec))
        height = float(bottom[2] - top[2])
        inside = height < -0.002
        h = 0.0 if inside else funnel_height(xy_err, yaw_err, 0.04, xy_tol=0.001, yaw_tol=0.05, k_xy=4.0)
        z_goal = top[2] + h if h > 0.0 else top[2] - DEPTH - 0.01
        v_bottom = servo(np.array([xy_vec[0], xy_vec[1], z_goal - bottom[2]]), 5.0, 0.22)
        if height < 0.02:
            # Near the hole: descend slowly (rising stays fast), fine lateral moves once close.
            if xy_err < 0.01:
                v_bottom[:2] = servo(xy_vec, 8.0, 0.04)
            v_bottom[2] = float(np.clip(v_bottom[2], -0.05 if inside else -0.03, 0.15))
        # Keep the peg vertical (corrects slip in the grasp) and turn it to the hole's yaw.
        tilt = np.cross(-peg_mat[:, 2], np.array([0.0, 0.0, -1.0]))
        w = servo(3.0 * tilt + np.array([0.0, 0.0, 3.0 * yaw_err]), 1.0, 0.8)
        v = v_bottom - np.cross(w, bottom - eef)  # the peg is rigid in the hand: move its bottom
        critical = xy_err < 0.01 and height < 0.04  # final approach, inside the funnel
        frac = 1.0 - (xy_err + max(height, 0.0) + (height + DEPTH if inside else DEPTH)) / 0.45
        return ExpertAction(make_action(v, w, 1.0), phase_progress(0, 1, frac), bool(critical))
