"""Meta-World's names and constants that need no ``metaworld`` install (the registry, CLIs, docs).

Cameras are the ones its scene defines (``metaworld/assets/objects/assets/xyz_base.xml``): four
fixed views and two that ride on the hand (``mode="track"``), whose keys get the ``robot0_``
prefix as our ``eye_in_hand`` does, so one policy recipe reads either suite.
"""

from __future__ import annotations

__all__ = [
    "CAMERAS",
    "DEV_TASKS",
    "HAND_CAMERAS",
    "INSTRUCTIONS",
    "WORKSPACE",
    "instruction_for",
    "obs_key",
]

FIXED_CAMERAS = ("corner", "corner2", "corner3", "topview")
HAND_CAMERAS = ("behindGripper", "gripperPOV")
CAMERAS = FIXED_CAMERAS + HAND_CAMERAS

#: Issue 29's development tasks; every other Meta-World task is a held-out check, so nothing
#: here (or in the adapter) is tuned on them. The adapter runs any v3 task all the same.
DEV_TASKS = (
    "reach",
    "push",
    "door-open",
    "drawer-open",
    "drawer-close",
    "button-press-topdown",
    "window-open",
    "window-close",
    "basketball",
    "coffee-push",
    "lever-pull",
    "sweep-into",
)

#: Meta-World has no language; these say what its success check tests (other tasks: the name).
INSTRUCTIONS = {
    "reach": "move the gripper to the goal",
    "push": "push the puck to the goal",
    "door-open": "open the door",
    "drawer-open": "open the drawer",
    "drawer-close": "close the drawer",
    "button-press-topdown": "press the button from the top",
    "window-open": "slide the window open",
    "window-close": "slide the window closed",
    "basketball": "put the ball into the hoop",
    "coffee-push": "push the mug under the coffee machine",
    "lever-pull": "pull the lever up",
    "sweep-into": "sweep the cube into the hole",
}

#: The hand's box in Meta-World's world frame (m): its observation space's hand bounds
#: (``SawyerXYZEnv._HAND_SPACE``), for the client's workspace check.
WORKSPACE = ((-0.525, 0.348, -0.0525), (0.525, 1.025, 0.7))


def obs_key(camera: str) -> str:
    """``corner`` -> ``corner_image``; a camera on the hand -> ``robot0_<camera>_image``."""
    if camera not in CAMERAS:
        raise ValueError(f"unknown Meta-World camera {camera!r}; valid: {list(CAMERAS)}")
    return f"robot0_{camera}_image" if camera in HAND_CAMERAS else f"{camera}_image"


def instruction_for(task: str) -> str:
    return INSTRUCTIONS.get(task, task.replace("-", " "))
