"""Task interface, shared scene pieces and closed-loop expert helpers.

A task owns (1) the scene objects it attaches to the robot's ``MjSpec``, (2) its seeded layout,
(3) latched success/failure bookkeeping and (4) a scripted expert on privileged state.

Rules that keep replays exact and the expert closed-loop:

* Everything the future depends on lives in MuJoCo's integration state (qpos, qvel, mocap poses...),
  in the controller targets, or in the task's latch vector (``get_state``).  Layouts move bodies
  through free joints or mocap poses, never through hidden Python attributes.
* ``expert()`` is read-only and (almost) stateless: it infers its phase from the current state every
  call, so noise injected into the executed actions, a dropped object or a restored state are all
  handled by the same code path.  Memory it does need is a latch updated by ``update()``, which runs
  every control step whoever produced the action.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

from ..controller import Q_HOME, CartesianController
from ..robot import RobotNames, RobotSpec

TABLE_TOP_Z = 0.0  # the table surface is the world z = 0 plane (robot base stands on it)
DOWN = np.diag([1.0, -1.0, -1.0])  # hand orientation at Q_HOME: x forward, z down
SETTLE_S = 0.12  # seconds of physics that pre-grasped tasks run at reset so the grip takes the load


@dataclass
class ExpertAction:
    """One expert decision.

    action: (7,) twist + gripper command, see ``csp_sim.controller``.
    progress: how far through the task the expert is, in [0, 1].
    critical: True on steps where no noise must be injected (grasp/release, final contact).
    """

    action: np.ndarray
    progress: float
    critical: bool


@dataclass
class TaskInfo:
    """What ``list_tasks`` reports for one task."""

    name: str
    instruction: str  # the default variant's instruction
    variants: list[str]
    instructions: dict[str, str]
    max_steps: int


class Sim:
    """Compiled model + data + robot lookups that tasks and experts read."""

    def __init__(
        self, model: mujoco.MjModel, data: mujoco.MjData, names: RobotNames, controller: CartesianController
    ) -> None:
        self.model = model
        self.data = data
        self.names = names
        self.controller = controller
        self.eef_site = model.site(names.eef_site).id
        self.hand_body = model.body(names.hand_body).id
        self.arm_qadr = controller.qadr
        self.finger_qadr = np.array([int(model.joint(n).qposadr[0]) for n in names.finger_joints])
        self.finger_dadr = np.array([int(model.joint(n).dofadr[0]) for n in names.finger_joints])
        fingers = [model.body(n).id for n in names.finger_bodies]
        self.finger_geoms = [self.body_geoms(b) for b in fingers]  # left, right
        self.robot_geoms = self._robot_geoms()

    # ------------------------------------------------------------- lookups
    def body_geoms(self, body_id: int) -> np.ndarray:
        return np.flatnonzero(self.model.geom_bodyid == body_id)

    def _robot_geoms(self) -> np.ndarray:
        root = self.model.body("link0").id
        bodies = [b for b in range(self.model.nbody) if self._is_descendant(b, root)]
        return np.flatnonzero(np.isin(self.model.geom_bodyid, bodies))

    def _is_descendant(self, body: int, root: int) -> bool:
        while body > 0:
            if body == root:
                return True
            body = int(self.model.body_parentid[body])
        return False

    def geom_mask(self, geoms: np.ndarray | list[int]) -> np.ndarray:
        mask = np.zeros(self.model.ngeom, dtype=bool)
        mask[np.asarray(geoms, dtype=int)] = True
        return mask

    # --------------------------------------------------------------- robot
    @property
    def eef_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.eef_site].copy()

    @property
    def eef_mat(self) -> np.ndarray:
        return self.data.site_xmat[self.eef_site].reshape(3, 3).copy()

    @property
    def finger_opening(self) -> float:
        """Mean opening of one finger (m): 0 closed, 0.04 fully open."""
        return float(np.mean(self.data.qpos[self.finger_qadr]))

    @property
    def finger_speed(self) -> float:
        return float(np.mean(np.abs(self.data.qvel[self.finger_dadr])))

    @property
    def gripper_closing(self) -> bool:
        """Whether the controller currently commands the fingers (mostly) closed."""
        return self.controller.finger_target < 0.01

    def set_arm(self, q: np.ndarray, finger: float) -> None:
        self.data.qpos[self.arm_qadr] = q
        self.data.qpos[self.finger_qadr] = finger

    def settle(self, seconds: float) -> None:
        """Run physics with the current targets (used by tasks that start with a grasped object)."""
        mujoco.mj_step(self.model, self.data, max(1, round(seconds / self.model.opt.timestep)))
        self.data.qvel[:] = 0.0  # start the episode at rest; deterministic, so replays stay exact
        mujoco.mj_forward(self.model, self.data)

    # ------------------------------------------------------------ contacts
    def contact_pairs(self) -> np.ndarray:
        n = self.data.ncon
        if n == 0:
            return np.zeros((0, 2), dtype=int)
        return self.data.contact.geom[:n]

    def touching(self, mask_a: np.ndarray, mask_b: np.ndarray) -> bool:
        """Any active contact between a geom in ``mask_a`` and one in ``mask_b``."""
        pairs = self.contact_pairs()
        if len(pairs) == 0:
            return False
        g1, g2 = pairs[:, 0], pairs[:, 1]
        return bool(np.any((mask_a[g1] & mask_b[g2]) | (mask_a[g2] & mask_b[g1])))

    def contact_points(self, mask_a: np.ndarray, mask_b: np.ndarray) -> np.ndarray:
        """World positions (k, 3) of contacts between the two geom sets."""
        pairs = self.contact_pairs()
        if len(pairs) == 0:
            return np.zeros((0, 3))
        g1, g2 = pairs[:, 0], pairs[:, 1]
        sel = (mask_a[g1] & mask_b[g2]) | (mask_a[g2] & mask_b[g1])
        return self.data.contact.pos[: self.data.ncon][sel].copy()

    def grasping(self, obj_mask: np.ndarray) -> bool:
        """Both fingers touch the object."""
        return all(self.touching(self.geom_mask(f), obj_mask) for f in self.finger_geoms)

    def fingers_touch(self, obj_mask: np.ndarray) -> bool:
        return any(self.touching(self.geom_mask(f), obj_mask) for f in self.finger_geoms)


class Task(ABC):
    """Base class; subclasses set the class variables and implement the abstract methods."""

    name: ClassVar[str]
    variants: ClassVar[dict[str, str]]  # variant -> instruction; the first is the default
    max_steps: ClassVar[int]
    object_dim: ClassVar[int]
    extra_state_dim: ClassVar[int] = 0  # task latches beyond success/failure

    def __init__(self, variant: str) -> None:
        self.variant = variant
        self.instruction = self.variants[variant]
        self.sim: Sim | None = None
        self.success = False
        self.failure = False
        self.extra = np.zeros(self.extra_state_dim)

    # ------------------------------------------------------------ lifecycle
    @abstractmethod
    def build(self, spec: mujoco.MjSpec, robot: RobotSpec) -> None:
        """Attach scene objects to the (uncompiled) spec."""

    def bind(self, sim: Sim) -> None:
        """Look up ids after compiling."""
        self.sim = sim

    @abstractmethod
    def reset(self, rng: np.random.Generator) -> float:
        """Set the seeded layout in ``sim.data`` (after mj_resetData); return the initial gripper command."""

    def after_reset(self) -> None:  # noqa: B027 - optional hook
        """Called once the controller is reset and kinematics are current (e.g. to settle a grasp)."""

    def on_episode_start(self) -> None:  # noqa: B027 - optional hook
        """Called after the latches are cleared at reset (e.g. to record initial distances)."""

    @abstractmethod
    def update(self) -> None:
        """Per control step: update latched success/failure and other latches."""

    @abstractmethod
    def precision_error(self) -> float: ...

    @abstractmethod
    def observe_object(self) -> np.ndarray: ...

    @abstractmethod
    def expert(self) -> ExpertAction: ...

    # ---------------------------------------------------------------- state
    @property
    def state_dim(self) -> int:
        return 2 + self.extra_state_dim

    def get_state(self) -> np.ndarray:
        return np.concatenate([[float(self.success), float(self.failure)], self.extra])

    def set_state(self, state: np.ndarray) -> None:
        self.success = bool(state[0] > 0.5)
        self.failure = bool(state[1] > 0.5)
        self.extra = np.array(state[2:], dtype=np.float64)

    def clear_latches(self) -> None:
        self.success = False
        self.failure = False
        self.extra = np.zeros(self.extra_state_dim)

    def mark_success(self) -> None:
        """Latch success (never after a failure: outcomes are exclusive)."""
        if not self.failure:
            self.success = True

    def mark_failure(self) -> None:
        if not self.success:
            self.failure = True

    @property
    def s(self) -> Sim:
        assert self.sim is not None, "task not bound to a simulation"
        return self.sim

    # -------------------------------------------------------------- helpers
    @staticmethod
    def arm_start(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
        """Seeded start configuration: Q_HOME plus a small joint jitter (rad)."""
        jitter = rng.uniform(-1.0, 1.0, 7) * scale * np.array([0.12, 0.10, 0.10, 0.12, 0.10, 0.10, 0.25])
        return Q_HOME + jitter


# ======================================================================= scene
def add_material(spec: mujoco.MjSpec, name: str, rgba: tuple[float, float, float, float]) -> str:
    if not any(m.name == name for m in spec.materials):
        spec.add_material(name=name, rgba=list(rgba), reflectance=0.0, specular=0.1, shininess=0.1)
    return name


def add_workspace(spec: mujoco.MjSpec) -> None:
    """Table (top at z=0), floor, lights and physics options shared by every task."""
    opt = spec.option
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = 10.0  # stiffer friction relative to normal force: grasps do not creep
    vis = spec.visual
    vis.quality.shadowsize = 0  # software rendering: no shadow maps
    vis.headlight.ambient = [0.35, 0.35, 0.35]
    vis.headlight.diffuse = [0.5, 0.5, 0.5]
    vis.headlight.specular = [0.0, 0.0, 0.0]
    add_material(spec, "table", (0.55, 0.42, 0.30, 1.0))
    add_material(spec, "floor", (0.25, 0.27, 0.30, 1.0))
    wb = spec.worldbody
    wb.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[0.45, 0.0, TABLE_TOP_Z - 0.025],
        size=[0.55, 0.6, 0.025],
        material="table",
        friction=[0.8, 0.005, 0.0001],
    )
    wb.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[0.0, 0.0, -0.75],
        size=[3.0, 3.0, 0.1],
        material="floor",
        contype=0,
        conaffinity=0,
    )
    wb.add_light(
        name="top_light",
        pos=[0.5, 0.0, 1.6],
        dir=[0.0, 0.0, -1.0],
        castshadow=False,
        diffuse=[0.6, 0.6, 0.6],
        specular=[0.1, 0.1, 0.1],
    )


def add_box(
    parent: mujoco.MjsBody,
    name: str,
    pos: tuple[float, float, float],
    half: tuple[float, float, float],
    material: str,
    **kw: object,
) -> mujoco.MjsGeom:
    return parent.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(pos), size=list(half), material=material, **kw
    )


# ====================================================================== expert
def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def down_rotation(yaw: float) -> np.ndarray:
    """Gripper pointing down, its x axis at ``yaw`` in the world xy plane."""
    return rot_z(yaw) @ DOWN


def gripper_yaw(mat: np.ndarray) -> float:
    """Yaw of the hand x axis projected on the world xy plane."""
    return math.atan2(mat[1, 0], mat[0, 0])


def body_yaw(mat: np.ndarray) -> float:
    return math.atan2(mat[1, 0], mat[0, 0])


def wrap(angle: float, period: float = 2.0 * math.pi) -> float:
    """Wrap to [-period/2, period/2)."""
    return (angle + 0.5 * period) % period - 0.5 * period


def rot_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame rotation vector taking ``current`` to ``target`` (axis * angle, rad)."""
    rel = target @ current.T
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rel.reshape(9))
    if quat[0] < 0.0:
        quat = -quat
    vec = np.zeros(3)
    mujoco.mju_quat2Vel(vec, quat, 1.0)
    return vec


def limit_norm(vec: np.ndarray, max_norm: float) -> np.ndarray:
    n = float(np.linalg.norm(vec))
    return vec * (max_norm / n) if n > max_norm else vec


def servo(err: np.ndarray, gain: float, max_speed: float) -> np.ndarray:
    """Proportional command with a speed limit that keeps the direction."""
    return limit_norm(gain * np.asarray(err, dtype=np.float64), max_speed)


def make_action(v: np.ndarray, w: np.ndarray, gripper: float) -> np.ndarray:
    return np.concatenate([v, w, [gripper]]).astype(np.float64)


def yaw_servo(
    current: np.ndarray, target_yaw: float, gain: float = 3.0, max_speed: float = 0.8
) -> np.ndarray:
    """Angular velocity that turns the gripper to point down at ``target_yaw``."""
    return servo(rot_error(down_rotation(target_yaw), current), gain, max_speed)


def nearest_yaw(current: float, target: float, period: float) -> float:
    """The member of ``target + k * period`` closest to ``current`` (symmetric objects)."""
    return current + wrap(target - current, period)


def funnel_height(
    xy_err: float,
    yaw_err: float,
    hover: float,
    *,
    xy_tol: float = 0.002,
    yaw_tol: float = 0.03,
    k_xy: float = 3.0,
    k_yaw: float = 0.3,
) -> float:
    """Allowed height above a precision target given the current misalignment.

    Experts descend along this funnel instead of waiting for a hard "aligned" gate, so with
    perturbations they keep making progress and they rise again if pushed off-axis while low.
    """
    excess = k_xy * max(xy_err - xy_tol, 0.0) + k_yaw * max(abs(yaw_err) - yaw_tol, 0.0)
    return float(min(hover, excess))


def phase_progress(index: int, count: int, frac: float) -> float:
    """Progress in [0, 1] from a phase index and the fraction done within it."""
    return float(np.clip((index + float(np.clip(frac, 0.0, 1.0))) / count, 0.0, 1.0))


def mat_to_quat_xyzw(mat: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(mat, dtype=np.float64).reshape(9))
    return np.array([q[1], q[2], q[3], q[0]])


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.array([q[1], q[2], q[3], q[0]], dtype=np.float64)
