"""Robots behind one interface (:class:`~csp_client.robots.base.Robot`).

``mock`` (tests) is always importable; ``sim`` needs mujoco (the ``sim`` extra) and
``panda`` needs franky-control or panda-python, both imported only when used.
"""

from __future__ import annotations

from .base import Robot, RobotError, StepResult
from .mock import MockRobot

__all__ = ["MockRobot", "Robot", "RobotError", "StepResult"]
