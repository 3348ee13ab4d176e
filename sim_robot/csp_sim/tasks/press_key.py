"""``press_key``: press one named key of a small keyboard with the closed fingertips.

The keyboard has 2 rows x 4 keys (letters A-D in the far row, E-H in the near row, A/E on the
robot's left), 18 mm pitch, 12 mm square caps protruding 8 mm, each on a sprung slide joint with
5 mm travel.  The closed fingertips have a 16x16 mm footprint, so the fingertip must be centred
within about +-4 mm of the key (and yaw-aligned with the keyboard) to avoid touching a neighbour.

Layout (seeded): keyboard position and yaw (+-20 deg) on the table; jittered arm start; gripper
starts closed.  Variant = the key letter.

Success (latched): the target key is depressed past ``PRESS_DEPTH`` (3 mm) while no other key was
ever depressed past it.  Failure (latched): any other key depressed past ``PRESS_DEPTH``.
precision_error: horizontal distance (m) of the fingertip centre from the target key centre at the
moment of the first press (before any press: the current distance).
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
    funnel_height,
    gripper_yaw,
    make_action,
    nearest_yaw,
    phase_progress,
    rot_z,
    servo,
    wrap,
    yaw_servo,
)

LETTERS = "ABCDEFGH"
PITCH = 0.018
CAP_HALF = (0.006, 0.006, 0.004)
BASE_HALF = (0.027, 0.045, 0.01)
TRAVEL = 0.005
PRESS_DEPTH = 0.003
CAP_TOP_REST = 2 * BASE_HALF[2] + 2 * CAP_HALF[2]  # key-cap top above the keyboard origin, at rest
PAD_BELOW_EEF = 0.009  # fingertip pads' lowest point below the eef site
PRESS_GOAL = 0.006  # how far below the resting cap top the expert pushes the pads (travel is 5 mm)
KEY_COLORS = [
    (0.85, 0.25, 0.2),
    (0.9, 0.6, 0.15),
    (0.85, 0.85, 0.2),
    (0.3, 0.75, 0.3),
    (0.2, 0.6, 0.85),
    (0.3, 0.3, 0.85),
    (0.6, 0.3, 0.8),
    (0.85, 0.4, 0.65),
]


def key_offset(index: int) -> np.ndarray:
    """Key centre in the keyboard frame: row 0 far (+x), column 0 on the robot's left (+y)."""
    row, col = divmod(index, 4)
    return np.array([(0.5 - row) * PITCH, (1.5 - col) * PITCH])


class PressKeyTask(Task):
    name = "press_key"
    variants = {c: f"press the {c} key" for c in LETTERS}  # noqa: RUF012
    max_steps = 200
    object_dim = 21  # target key centre (3), keyboard yaw cos/sin (2), depressions (8), target one-hot (8)
    extra_state_dim = 9  # ever-pressed flags (8), precision error latched at the first press (or -1)

    def __init__(self, variant: str) -> None:
        super().__init__(variant)
        self.target = LETTERS.index(variant)
        self.expert_key: str | None = None  # tests may aim the expert at another key

    def build(self, spec: mujoco.MjSpec, robot: RobotSpec) -> None:
        add_material(spec, "keyboard_base", (0.2, 0.2, 0.22, 1.0))
        board = spec.worldbody.add_body(name="keyboard", mocap=True, pos=[0.5, 0.0, 0.0])
        add_box(board, "keyboard_base", (0, 0, BASE_HALF[2]), BASE_HALF, "keyboard_base")
        for i, letter in enumerate(LETTERS):
            mat = add_material(spec, f"key_{letter}", (*KEY_COLORS[i], 1.0))
            off = key_offset(i)
            key = board.add_body(name=f"key_{letter}", pos=[off[0], off[1], 2 * BASE_HALF[2]])
            key.add_joint(
                name=f"key_{letter}_slide",
                type=mujoco.mjtJoint.mjJNT_SLIDE,
                axis=[0, 0, 1],
                range=[-TRAVEL, 0.0],
                stiffness=300.0,
                springref=0.0,
                damping=0.5,
                armature=0.002,
            )
            add_box(key, f"key_{letter}_cap", (0, 0, CAP_HALF[2]), CAP_HALF, mat, mass=0.005)

    def bind(self, sim: Sim) -> None:
        super().bind(sim)
        m = sim.model
        self.board_mocap = int(m.body("keyboard").mocapid[0])
        self.key_qadr = np.array([int(m.joint(f"key_{c}_slide").qposadr[0]) for c in LETTERS])

    def reset(self, rng: np.random.Generator) -> float:
        s = self.s
        s.set_arm(self.arm_start(rng), 0.0)
        d = s.data
        d.mocap_pos[self.board_mocap] = [rng.uniform(0.45, 0.6), rng.uniform(-0.15, 0.15), 0.0]
        yaw = rng.uniform(-math.radians(20.0), math.radians(20.0))
        d.mocap_quat[self.board_mocap] = [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]
        return 1.0

    def on_episode_start(self) -> None:
        self.extra[8] = -1.0

    # ------------------------------------------------------------ geometry
    @property
    def board_yaw(self) -> float:
        q = self.s.data.mocap_quat[self.board_mocap]
        return 2.0 * math.atan2(q[3], q[0])

    def key_center(self, index: int) -> np.ndarray:
        """World position of the key's resting cap-top centre."""
        base = self.s.data.mocap_pos[self.board_mocap]
        xy = base[:2] + (rot_z(self.board_yaw)[:2, :2] @ key_offset(index))
        return np.array([xy[0], xy[1], base[2] + CAP_TOP_REST])

    def depressions(self) -> np.ndarray:
        return -self.s.data.qpos[self.key_qadr]

    # --------------------------------------------------------------- checks
    def update(self) -> None:
        pressed = self.depressions() > PRESS_DEPTH
        if pressed.any() and self.extra[8] < 0.0:
            self.extra[8] = self._xy_error()
        self.extra[:8] = np.maximum(self.extra[:8], pressed.astype(np.float64))
        ever = self.extra[:8] > 0.5
        if np.delete(ever, self.target).any():
            self.mark_failure()
        elif ever[self.target]:
            self.mark_success()

    def _xy_error(self) -> float:
        return float(np.linalg.norm(self.s.eef_pos[:2] - self.key_center(self.target)[:2]))

    def precision_error(self) -> float:
        return float(self.extra[8]) if self.extra[8] >= 0.0 else self._xy_error()

    def observe_object(self) -> np.ndarray:
        yaw = self.board_yaw
        onehot = np.zeros(8)
        onehot[self.target] = 1.0
        return np.concatenate(
            [self.key_center(self.target), [math.cos(yaw), math.sin(yaw)], self.depressions(), onehot]
        )

    # --------------------------------------------------------------- expert
    def expert(self) -> ExpertAction:
        s = self.s
        index = LETTERS.index(self.expert_key) if self.expert_key else self.target
        key = self.key_center(index)
        eef, mat = s.eef_pos, s.eef_mat
        gyaw = gripper_yaw(mat)
        target_yaw = nearest_yaw(gyaw, self.board_yaw, 0.5 * math.pi)
        yaw_err = wrap(target_yaw - gyaw)
        xy_vec = key[:2] - eef[:2]
        xy_err = float(np.linalg.norm(xy_vec))
        contact_z = key[2] + PAD_BELOW_EEF
        height = float(eef[2] - contact_z)
        # Press depth shrinks with misalignment: a full press within 2 mm, no press past the
        # threshold beyond ~3 mm (neighbours are touched only beyond ~4 mm).
        h = funnel_height(xy_err, yaw_err, 0.05 + PRESS_GOAL, xy_tol=0.002, yaw_tol=0.05)
        z_goal = contact_z - PRESS_GOAL + h
        v = servo(np.array([xy_vec[0], xy_vec[1], z_goal - eef[2]]), 5.0, 0.22)
        if height < 0.02:
            # Near the keys: descend slowly (rising stays fast), fine lateral moves once close.
            if xy_err < 0.01:
                v[:2] = servo(xy_vec, 8.0, 0.05)
            v[2] = float(np.clip(v[2], -0.04, 0.15))
        w = yaw_servo(mat, target_yaw)
        critical = xy_err < 0.01 and height < 0.03  # final approach, inside the funnel
        frac = 1.0 - (xy_err + max(height, 0.0)) / 0.45
        return ExpertAction(make_action(v, w, 1.0), phase_progress(0, 1, 0.95 * frac), bool(critical))
