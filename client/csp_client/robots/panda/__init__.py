"""A real Franka arm behind the robot interface, through franky-control or panda-python.

One module per job; the library of a backend is imported only when that backend is created,
so the client installs and runs without either:

==========================  ==========================================================
``common``                  state, the backend interface, limits, gripper types, math
``joints``                  joint limits (Panda, FR3) and the home pose check
``arm_errors``              what an error of the arm means: a sticky fault or a recovery
``gripper``                 the gripper off the control thread (thread or process)
``franky_backend``          :class:`FrankyBackend`: franky-control >= 1.1.4 (FR3; Panda wheels)
``panda_py_backend``        :class:`PandaPyBackend`: panda-python (Panda, libfranka 0.9.2)
``fake``                    :class:`FakePandaBackend`: library-free dry runs
``robot``                   :class:`PandaRobot` and :func:`make_backend`
==========================  ==========================================================

The backends import only ``common`` and ``gripper``; ``robot`` imports a backend only inside
:func:`make_backend`. A flat split (``robots/franky.py`` beside ``robots/panda.py``) would
cycle: the backends need ``PandaState`` and the quaternion helpers from the robot module,
and the robot module's ``make_backend`` needs the backends. Here the shared part is a
module of its own that imports none of its siblings.
"""

from __future__ import annotations

from .common import (
    DEFAULT_WORKSPACE,
    MAX_WIDTH,
    GripperConfig,
    GripperStatus,
    PandaBackend,
    PandaState,
    gripper_width,
    quat_angle,
    quat_exp,
    quat_mul,
    quat_slerp,
)
from .fake import FakePandaBackend
from .franky_backend import FrankyBackend
from .panda_py_backend import PandaPyBackend
from .robot import PandaRobot, make_backend

__all__ = [
    "DEFAULT_WORKSPACE",
    "MAX_WIDTH",
    "FakePandaBackend",
    "FrankyBackend",
    "GripperConfig",
    "GripperStatus",
    "PandaBackend",
    "PandaPyBackend",
    "PandaRobot",
    "PandaState",
    "gripper_width",
    "make_backend",
    "quat_angle",
    "quat_exp",
    "quat_mul",
    "quat_slerp",
]
