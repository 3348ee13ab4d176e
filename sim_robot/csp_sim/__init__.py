"""MuJoCo Franka Panda simulation: robot model, Cartesian controller, precision tasks, ``csp-sim``."""

import os
import sys

# MuJoCo picks its OpenGL backend on first import; headless Linux needs EGL, and this must be
# set before anything imports mujoco, so it lives at the package root.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
