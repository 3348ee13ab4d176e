"""Cartesian velocity controller for the Panda: a 7-D action -> joint position targets.

Action layout (all in the WORLD frame, at the fingertip-centre site ``eef``):

====  ===========================  ==========================================
idx   meaning                      units / range (clipped)
====  ===========================  ==========================================
0-2   linear velocity vx, vy, vz   m/s, |v_i| <= MAX_LIN_SPEED (0.25)
3-5   angular velocity wx, wy, wz  rad/s, |w_i| <= MAX_ANG_SPEED (1.0)
6     gripper command              [-1, 1]: -1 fully open, +1 close
====  ===========================  ==========================================

Why velocities integrated into position targets: the joints are driven by stiff position servos
(like the real Panda's joint impedance controller), so holding still needs no action and contacts
stay stable.  Each control step solves damped least squares IK for joint velocities, adds a
null-space pull towards ``Q_HOME`` (keeps the redundant elbow away from limits), clamps joint speed,
integrates over one control period into the joint targets and clamps those to the joint limits and
to within ``max_lag`` of the measured joints (so pushing against an obstacle cannot wind the targets
up without bound).

Gripper mapping: each finger's target opening is ``0.04 * clip(0.5 - g, 0, 1)`` metres, so g <= -0.5
is fully open, g >= 0.5 fully closed with the servo's full (force-limited) squeeze, linear between.
The saturation on both ends means small noise on a +-1 command never changes the grip.

The controller's only state is the target vector (7 joint targets + finger target); it is part of
``PandaEnv.get_state`` so replays are exact.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .robot import FINGER_MAX_OPENING, RobotNames

ACTION_DIM = 7
MAX_LIN_SPEED = 0.25  # m/s per axis
MAX_ANG_SPEED = 1.0  # rad/s per axis
ACTION_HIGH = np.array([MAX_LIN_SPEED] * 3 + [MAX_ANG_SPEED] * 3 + [1.0], dtype=np.float64)
ACTION_LOW = -ACTION_HIGH
GRIPPER_OPEN = -1.0
GRIPPER_CLOSE = 1.0

# Home configuration: gripper pointing down, fingers along world y, elbow up.
Q_HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], dtype=np.float64)
# 60 % of the Panda's rated joint speeds (rad/s).
MAX_JOINT_SPEED = 0.6 * np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61], dtype=np.float64)


def gripper_opening(command: float) -> float:
    """Target opening of each finger (m) for a gripper command in [-1, 1]."""
    return FINGER_MAX_OPENING * float(np.clip(0.5 - command, 0.0, 1.0))


class CartesianController:
    """Damped-least-squares Cartesian velocity controller writing position-servo targets.

    Args:
        model, names: compiled model and the robot's element names.
        control_dt: control period in seconds (1 / control_hz).
        damping: DLS damping lambda (m or rad); trades accuracy near singularities for smoothness.
        null_gain: 1/s gain of the null-space pull towards ``Q_HOME``.
        max_lag: rad, how far a target may run ahead of the measured joint angle.
        limit_margin: rad kept free from each joint limit.
    """

    STATE_DIM = 8

    def __init__(
        self,
        model: mujoco.MjModel,
        names: RobotNames,
        control_dt: float,
        *,
        damping: float = 0.03,
        null_gain: float = 1.0,
        max_lag: float = 0.15,
        limit_margin: float = 0.01,
    ) -> None:
        self.model = model
        self.names = names
        self.dt = float(control_dt)
        self.damping = float(damping)
        self.null_gain = float(null_gain)
        self.max_lag = float(max_lag)
        self.site_id = model.site(names.eef_site).id
        joints = [model.joint(n) for n in names.arm_joints]
        self.qadr = np.array([int(j.qposadr[0]) for j in joints])
        self.dadr = np.array([int(j.dofadr[0]) for j in joints])
        rng = np.array([j.range for j in joints], dtype=np.float64)
        self.q_lo = rng[:, 0] + limit_margin
        self.q_hi = rng[:, 1] - limit_margin
        self.arm_act = np.array([model.actuator(n).id for n in names.arm_actuators])
        self.grip_act = model.actuator(names.gripper_actuator).id
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._eye7 = np.eye(7)
        self._lam2 = self.damping**2 * np.eye(6)
        self.q_target = Q_HOME.copy()
        self.finger_target = FINGER_MAX_OPENING

    # ----------------------------------------------------------------- state
    def reset(self, data: mujoco.MjData, gripper_command: float = GRIPPER_OPEN) -> None:
        """Targets = current joints, fingers from the command; writes ``data.ctrl``."""
        self.q_target = np.clip(data.qpos[self.qadr].copy(), self.q_lo, self.q_hi)
        self.finger_target = gripper_opening(gripper_command)
        self._write_ctrl(data)

    def get_state(self) -> np.ndarray:
        return np.concatenate([self.q_target, [self.finger_target]])

    def set_state(self, state: np.ndarray, data: mujoco.MjData) -> None:
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.STATE_DIM,):
            raise ValueError(f"controller state must have shape ({self.STATE_DIM},), got {state.shape}")
        self.q_target = state[:7].copy()
        self.finger_target = float(state[7])
        self._write_ctrl(data)

    # --------------------------------------------------------------- control
    def jacobian(self, data: mujoco.MjData) -> np.ndarray:
        """6x7 world-frame Jacobian (linear; angular) of the eef site w.r.t. the arm joints."""
        mujoco.mj_jacSite(self.model, data, self._jacp, self._jacr, self.site_id)
        return np.vstack([self._jacp[:, self.dadr], self._jacr[:, self.dadr]])

    def joint_velocity(self, data: mujoco.MjData, twist: np.ndarray) -> np.ndarray:
        """DLS joint velocities (rad/s) realising ``twist`` (6,) plus the null-space home pull."""
        jac = self.jacobian(data)
        a = jac @ jac.T + self._lam2
        sol = np.linalg.solve(a, np.column_stack([twist, jac]))
        dq = jac.T @ sol[:, 0]
        null = self._eye7 - jac.T @ sol[:, 1:]
        dq += null @ (self.null_gain * (Q_HOME - self.q_target))
        peak = float(np.max(np.abs(dq) / MAX_JOINT_SPEED))
        if peak > 1.0:
            dq /= peak  # uniform scaling keeps the direction of the commanded twist
        return dq

    def apply(self, data: mujoco.MjData, action: np.ndarray) -> np.ndarray:
        """Clip ``action``, update the targets and write ``data.ctrl``; returns the clipped action.

        ``data`` must have up-to-date kinematics (``mj_forward`` after the last step).
        """
        act = np.asarray(action, dtype=np.float64).reshape(ACTION_DIM)
        if not np.all(np.isfinite(act)):
            raise ValueError(f"action must be finite, got {act}")
        act = np.clip(act, ACTION_LOW, ACTION_HIGH)
        dq = self.joint_velocity(data, act[:6])
        q = data.qpos[self.qadr]
        target = self.q_target + dq * self.dt
        target = np.clip(target, q - self.max_lag, q + self.max_lag)
        self.q_target = np.clip(target, self.q_lo, self.q_hi)
        self.finger_target = gripper_opening(act[6])
        self._write_ctrl(data)
        return act

    def _write_ctrl(self, data: mujoco.MjData) -> None:
        data.ctrl[self.arm_act] = self.q_target
        data.ctrl[self.grip_act] = self.finger_target * self.names.gripper_ctrl_per_m
