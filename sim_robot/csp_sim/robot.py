"""Load the Franka Panda as an editable ``mujoco.MjSpec``.

Two sources give the same names to the rest of the package:

* ``own`` (default): ``assets/panda.xml``, primitive geoms only, shipped with the package, so a user's
  machine needs nothing else.
* ``menagerie``: MuJoCo Menagerie's ``franka_emika_panda/panda.xml``, used when the environment variable
  ``MENAGERIE_ROOT`` points at a Menagerie checkout (or when asked for explicitly).  Its finger actuator
  takes 0..255 instead of metres, which :class:`RobotNames` records as ``gripper_ctrl_per_m``.

Gravity compensation is switched on for every robot body here, *before* any task attaches objects,
so held objects are not compensated (their weight is felt by the servos, as on the real arm).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    # MuJoCo picks its OpenGL backend when it is first imported; headless Linux needs EGL.
    os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco

ASSETS_DIR = Path(__file__).resolve().parent / "assets"
OWN_PANDA_XML = ASSETS_DIR / "panda.xml"
MENAGERIE_ENV = "MENAGERIE_ROOT"
MENAGERIE_PANDA = Path("franka_emika_panda") / "panda.xml"

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
ARM_ACTUATORS = tuple(f"actuator{i}" for i in range(1, 8))
EEF_SITE = "eef"
HAND_BODY = "hand"
FINGER_BODIES = ("left_finger", "right_finger")
# Distance from the hand origin to the centre of the finger pads (the "fingertip centre").
EEF_OFFSET = 0.1034
FINGER_MAX_OPENING = 0.04  # metres per finger
# Gripper servo on the mean finger opening (same values as assets/panda.xml): N/m, N s/m, N.
GRIPPER_KP = 8000.0
GRIPPER_KV = 100.0
GRIPPER_FORCE = 80.0
MENAGERIE_GRIPPER = "actuator8"

# Robot geoms collide with the scene (contype 1 / conaffinity 1) but never with each other.
ROBOT_CONTYPE = 2
ROBOT_CONAFFINITY = 1

# Official Panda joint limits (rad), also used by tests to check the own model.
JOINT_LIMITS = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)


@dataclass(frozen=True)
class RobotNames:
    """Element names shared by both robot sources, plus the gripper's control scaling."""

    arm_joints: tuple[str, ...] = ARM_JOINTS
    finger_joints: tuple[str, str] = FINGER_JOINTS
    arm_actuators: tuple[str, ...] = ARM_ACTUATORS
    gripper_actuator: str = "gripper"
    eef_site: str = EEF_SITE
    hand_body: str = HAND_BODY
    finger_bodies: tuple[str, str] = FINGER_BODIES
    gripper_ctrl_per_m: float = 1.0  # ctrl units per metre of opening of one finger


@dataclass
class RobotSpec:
    """An uncompiled robot: tasks add their scene to ``spec`` and compile it."""

    spec: mujoco.MjSpec
    names: RobotNames
    source: str  # "own" or "menagerie"


def menagerie_root() -> Path | None:
    """The Menagerie checkout named by ``$MENAGERIE_ROOT``, or None when unset/empty."""
    root = os.environ.get(MENAGERIE_ENV, "").strip()
    return Path(root) if root else None


def load_robot_spec(source: str | None = None, root: str | Path | None = None) -> RobotSpec:
    """Load the robot.

    Args:
        source: "own", "menagerie" or None (= "menagerie" if ``$MENAGERIE_ROOT`` is set, else "own").
        root: Menagerie checkout for source="menagerie"; defaults to ``$MENAGERIE_ROOT``.
    """
    if source is None:
        source = "menagerie" if menagerie_root() is not None else "own"
    if source == "own":
        spec = mujoco.MjSpec.from_file(str(OWN_PANDA_XML))
        names = RobotNames()
    elif source == "menagerie":
        base = Path(root) if root is not None else menagerie_root()
        if base is None:
            raise ValueError(f"robot source 'menagerie' needs root= or ${MENAGERIE_ENV}")
        spec = _load_menagerie(base)
        names = RobotNames(gripper_actuator=MENAGERIE_GRIPPER, gripper_ctrl_per_m=255.0 / FINGER_MAX_OPENING)
    else:
        raise ValueError(f"unknown robot source {source!r}; valid: 'own', 'menagerie'")
    for body in spec.bodies:
        if body.name and body.name != "world":
            body.gravcomp = 1.0
    return RobotSpec(spec=spec, names=names, source=source)


def _load_menagerie(root: Path) -> mujoco.MjSpec:
    """Menagerie's Panda with the shared names added: an ``eef`` site; no keyframes, no self-collision."""
    path = root / MENAGERIE_PANDA
    if not path.is_file():
        raise FileNotFoundError(f"Menagerie Panda not found at {path} (from ${MENAGERIE_ENV}={root})")
    spec = mujoco.MjSpec.from_file(str(path))
    for key in list(spec.keys):
        spec.delete(key)  # keyframes would no longer match nq once tasks add objects
    hand = spec.body(HAND_BODY)
    hand.add_site(name=EEF_SITE, pos=[0.0, 0.0, EEF_OFFSET], size=[0.004, 0.004, 0.004], group=4)
    for geom in spec.geoms:
        if geom.contype or geom.conaffinity:
            geom.contype = ROBOT_CONTYPE
            geom.conaffinity = ROBOT_CONAFFINITY
    for name in FINGER_BODIES:
        for geom in spec.body(name).geoms:
            if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
                # Only the box pads touch the world, as on the own model: mesh-vs-box contacts on
                # the finger hulls are many, slow, and make pre-grasped objects wobble.
                geom.contype = geom.conaffinity = 0
            else:  # pads: the own model's rubber-like contact parameters
                geom.priority = 1
                geom.condim = 6
                geom.friction = [1.6, 0.03, 0.001]
                geom.solref = [0.004, 1.0]
                geom.solimp = [0.95, 0.99, 0.001, 0.5, 2.0]
    # Menagerie's gripper servo squeezes with at most ~4 N (kp = 100 N/m); give it the own model's
    # stiffer, force-limited servo so held pegs/darts do not slip.  Its ctrl stays 0..255.
    grip = spec.actuator(MENAGERIE_GRIPPER)
    per_m = 255.0 / FINGER_MAX_OPENING
    grip.gainprm[0] = GRIPPER_KP / per_m
    grip.biasprm[1] = -GRIPPER_KP
    grip.biasprm[2] = -GRIPPER_KV
    grip.forcerange = [-GRIPPER_FORCE, GRIPPER_FORCE]
    return spec
