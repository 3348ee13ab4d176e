"""``dart``: press the tip of a held dart onto the bullseye of a vertical target board.

Mirrors the paper's dart experiment.  The dart (120 mm shaft, 10x10 mm section, 3 mm spherical tip,
free body) STARTS ALREADY GRASPED, pointing forward along the hand's x axis; reset lets the closed
fingers settle on it for a few physics steps (deterministic).  The board stands upright facing the
robot at a seeded position (x, y, height) and yaw (+-15 deg); the grasp point along the shaft and
the arm start are jittered.

Success (latched): the first contact between the dart/robot and the board is made by the tip, within
``BULLSEYE_RADIUS`` (10 mm) of the board centre.  Failure (latched): that first contact is outside the
bullseye or made by anything but the tip, or the dart leaves the hand.
precision_error: distance (m) in the board plane from the board centre to the first tip contact
(before contact: to the tip's projection onto the board).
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
    funnel_height,
    make_action,
    phase_progress,
    servo,
)

SHAFT_HALF = (0.06, 0.005, 0.005)
TIP_RADIUS = 0.003
TIP_X = SHAFT_HALF[0] + TIP_RADIUS  # tip sphere centre along the dart axis from the dart origin
BOARD_HALF = (0.006, 0.1, 0.1)
BULLSEYE_RADIUS = 0.01


class DartTask(Task):
    name = "dart"
    variants = {"default": "hit the bullseye with the dart"}  # noqa: RUF012
    max_steps = 200
    object_dim = 16  # dart pos (3) quat xyzw (4), tip (3), board centre (3), tip - centre (3)
    extra_state_dim = 2  # first board contact happened (0/1), precision error latched at it (-1 before)

    def build(self, spec: mujoco.MjSpec, robot: RobotSpec) -> None:
        add_material(spec, "dart", (0.85, 0.85, 0.9, 1.0))
        add_material(spec, "dart_tip", (0.9, 0.1, 0.1, 1.0))
        add_material(spec, "board", (0.92, 0.9, 0.8, 1.0))
        add_material(spec, "ring", (0.1, 0.3, 0.8, 1.0))
        add_material(spec, "bull", (0.85, 0.1, 0.1, 1.0))
        dart = spec.worldbody.add_body(name="dart", pos=[0.4, 0.0, 0.4])
        dart.add_freejoint(name="dart_free")
        add_box(
            dart,
            "dart_shaft",
            (0, 0, 0),
            SHAFT_HALF,
            "dart",
            mass=0.02,
            condim=4,
            friction=[1.0, 0.01, 0.0002],
        )
        dart.add_geom(
            name="dart_tip",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            pos=[TIP_X, 0, 0],
            size=[TIP_RADIUS, 0, 0],
            material="dart_tip",
            mass=0.001,
        )
        board = spec.worldbody.add_body(name="board", mocap=True, pos=[0.75, 0.0, 0.2])
        add_box(board, "board_geom", (0, 0, 0), BOARD_HALF, "board")
        flat = [0.0, 0.7071068, 0.0, 0.7071068]  # cylinder axis along the board normal (x)
        rings = (("ring", 0.035, "ring", 0.0004), ("bull", BULLSEYE_RADIUS, "bull", 0.0008))
        for name, radius, mat, depth in rings:
            board.add_geom(
                name=f"board_{name}",
                type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                pos=[-BOARD_HALF[0] - depth, 0, 0],
                quat=flat,
                size=[radius, depth, 0],
                material=mat,
                contype=0,
                conaffinity=0,
            )

    def bind(self, sim: Sim) -> None:
        super().bind(sim)
        m = sim.model
        self.dart_body = m.body("dart").id
        self.dart_qadr = int(m.joint("dart_free").qposadr[0])
        self.board_mocap = int(m.body("board").mocapid[0])
        self.tip_mask = sim.geom_mask([m.geom("dart_tip").id])
        self.board_mask = sim.geom_mask([m.geom("board_geom").id])
        self.others_mask = sim.geom_mask([m.geom("dart_shaft").id, *sim.robot_geoms])

    def reset(self, rng: np.random.Generator) -> float:
        s = self.s
        s.set_arm(self.arm_start(rng, 0.8), SHAFT_HALF[1] - 0.001)
        mujoco.mj_kinematics(s.model, s.data)
        hand = s.eef_mat
        centre = s.eef_pos + hand @ np.array([0.02 + rng.uniform(-0.01, 0.01), 0.0, 0.0])
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, hand.reshape(9))  # dart frame = hand frame: axis along hand x
        s.data.qpos[self.dart_qadr : self.dart_qadr + 3] = centre
        s.data.qpos[self.dart_qadr + 3 : self.dart_qadr + 7] = quat
        d = s.data
        d.mocap_pos[self.board_mocap] = [
            rng.uniform(0.70, 0.78),
            rng.uniform(-0.12, 0.12),
            rng.uniform(0.15, 0.30),
        ]
        yaw = rng.uniform(-math.radians(15.0), math.radians(15.0))
        d.mocap_quat[self.board_mocap] = [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]
        return 1.0

    def after_reset(self) -> None:
        self.s.settle(SETTLE_S)

    def on_episode_start(self) -> None:
        self.extra[1] = -1.0

    # ------------------------------------------------------------ geometry
    def board_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre of the board's front face and the unit normal pointing INTO the board."""
        d = self.s.data
        q = d.mocap_quat[self.board_mocap]
        yaw = 2.0 * math.atan2(q[3], q[0])
        inward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        return d.mocap_pos[self.board_mocap] - inward * BOARD_HALF[0], inward

    def tip(self) -> np.ndarray:
        d = self.s.data
        return d.xpos[self.dart_body] + d.xmat[self.dart_body].reshape(3, 3)[:, 0] * TIP_X

    def _in_plane(self, point: np.ndarray) -> float:
        centre, inward = self.board_frame()
        rel = point - centre
        return float(np.linalg.norm(rel - (rel @ inward) * inward))

    # --------------------------------------------------------------- checks
    def update(self) -> None:
        s = self.s
        if self.extra[0] < 0.5:
            tip_pts = s.contact_points(self.tip_mask, self.board_mask)
            other = s.touching(self.others_mask, self.board_mask)
            if len(tip_pts) or other:
                self.extra[0] = 1.0
                err = self._in_plane(tip_pts.mean(axis=0)) if len(tip_pts) else self._in_plane(self.tip())
                self.extra[1] = err
                if len(tip_pts) and not other and err <= BULLSEYE_RADIUS:
                    self.mark_success()
                else:
                    self.mark_failure()
        if float(np.linalg.norm(s.data.xpos[self.dart_body] - s.eef_pos)) > 0.1:
            self.mark_failure()

    def precision_error(self) -> float:
        return float(self.extra[1]) if self.extra[1] >= 0.0 else self._in_plane(self.tip())

    def observe_object(self) -> np.ndarray:
        d = self.s.data
        q = d.xquat[self.dart_body]
        tip = self.tip()
        centre, _ = self.board_frame()
        return np.concatenate([d.xpos[self.dart_body], [q[1], q[2], q[3], q[0]], tip, centre, tip - centre])

    # --------------------------------------------------------------- expert
    def expert(self) -> ExpertAction:
        s = self.s
        eef, mat = s.eef_pos, s.eef_mat
        dart_mat = s.data.xmat[self.dart_body].reshape(3, 3)
        axis = dart_mat[:, 0]
        tip = self.tip()
        centre, inward = self.board_frame()
        rel = centre - tip
        along = float(rel @ inward)  # > 0: tip in front of the board
        lateral = rel - along * inward
        lat_err = float(np.linalg.norm(lateral))
        # Point the dart into the board; keep the hand's z axis as close to straight down as possible.
        w_align = np.cross(axis, inward)
        down_err = np.cross(mat[:, 2], np.array([0.0, 0.0, -1.0]))
        w = servo(3.0 * w_align + 3.0 * float(down_err @ axis) * axis, 1.0, 0.8)
        ang_err = float(np.linalg.norm(w_align))
        stand = funnel_height(lat_err, ang_err, 0.05, xy_tol=0.002, yaw_tol=0.05)
        goal_along = stand if stand > 0.0 else -0.003  # push slightly past the surface to make contact
        v_tip = servo(lateral + (along - goal_along) * inward, 5.0, 0.22)
        if along < 0.02:
            # Near the board: advance slowly (backing off stays fast), fine lateral moves once close.
            v_lat = servo(lateral, 5.0, 0.04) if lat_err < 0.01 else servo(lateral, 5.0, 0.22)
            v_in = float(np.clip((along - goal_along) * 5.0, -0.15, 0.03))
            v_tip = v_lat + v_in * inward
        v = v_tip - np.cross(w, tip - eef)  # the dart is rigid in the hand: steer its tip
        critical = lat_err < 0.01 and along < 0.03  # final approach, inside the funnel
        frac = 1.0 - (lat_err + max(along, 0.0)) / 0.45
        return ExpertAction(make_action(v, w, 1.0), phase_progress(0, 1, frac), bool(critical))
