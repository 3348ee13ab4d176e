"""Camera names on the command line: one vocabulary for every command.

Why: ``csp-sim record --cameras`` and ``csp-client --cameras`` take the sim's short camera
names (``agentview``, ``eye_in_hand``) while ``csp-client --camera KEY=SOURCE`` took only the
policy's image key (``agentview_image``), so ``--camera agentview=uvc:0`` was refused and
``--cameras agentview_image`` failed late. The rule now:

* a **camera name** (``agentview``, ``eye_in_hand``) is accepted by every camera flag;
* ``--camera`` also takes the policy's image key itself (a real robot's policy may have keys
  the sim does not know), and maps a camera name to its key (:func:`camera_key`);
* ``--cameras`` (which cameras to render or record) takes camera names only; a policy key
  there is a usage error saying which name to write (:func:`parse_camera_names`).

Pure standard library (the robot client imports it without the sim).
"""

from __future__ import annotations

__all__ = ["CAMERA_KEYS", "CAMERA_NAMES", "camera_key", "camera_name", "parse_camera_names"]

#: Camera name -> the observation (policy image) key its frames are stored and sent under.
#: The sim's table (csp_sim.cameras.OBS_KEYS) must say the same (tests/test_cli_vocabulary.py).
CAMERA_KEYS: dict[str, str] = {"agentview": "agentview_image", "eye_in_hand": "robot0_eye_in_hand_image"}
CAMERA_NAMES: tuple[str, ...] = tuple(CAMERA_KEYS)
_NAME_OF_KEY = {v: k for k, v in CAMERA_KEYS.items()}


def camera_key(name_or_key: str) -> str:
    """A camera name -> its policy key; anything else (a policy key) is returned unchanged."""
    return CAMERA_KEYS.get(name_or_key, name_or_key)


def camera_name(key: str) -> str | None:
    """A policy image key -> the camera name that renders it (None when no sim camera does)."""
    return _NAME_OF_KEY.get(key)


def parse_camera_names(
    text: str, flag: str = "--cameras", cameras: tuple[str, ...] = CAMERA_NAMES
) -> tuple[str, ...]:
    """``"agentview,eye_in_hand"`` -> the names; ValueError naming the flag, the value and what
    to write instead (the camera name for a policy key, the known names otherwise).

    ``cameras``: the names the simulation has (our sim's by default; another suite's, e.g.
    Meta-World's ``corner,gripperPOV``, where the command runs that suite)."""
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    known = ", ".join(cameras)
    for n in names:
        if n in cameras:
            continue
        if n in _NAME_OF_KEY:
            raise ValueError(
                f"{flag} {n}: that is the policy key; {flag} takes camera names: write {_NAME_OF_KEY[n]}"
            )
        raise ValueError(f"{flag} {n}: unknown camera (cameras: {known})")
    if len(set(names)) != len(names):
        raise ValueError(f"{flag} {text}: a camera named twice")
    return names
