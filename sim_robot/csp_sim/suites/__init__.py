"""Simulation suites behind one environment interface: our own sim (``csp``) and external ones.

Why a registry: ``csp-sim record``, ``csp-eval`` and the client's ``SimRobot`` run one control
loop each; an external benchmark must plug into those loops, not bring a copy of them. Every
suite's environment has :class:`PandaEnv`'s interface (``reset(seed)`` -> observation dict,
``step(action)`` -> ``(obs, reward, done, info)`` with ``info["success"]``, ``expert_action()``,
``success``, ``render(camera)``, ``get_state``/``set_state``, ``close()``, ``control_hz``,
``max_steps``, ``instruction``, ``action_low``/``action_high`` in the 7-D layout ``vx vy vz wx
wy wz gripper``), and its observation keys follow the same rules (robomimic's: ``robot0_eef_pos``,
``robot0_gripper_qpos``, ``object``, ``<camera>_image``, ``robot0_<camera>_image`` for a camera
that rides on the robot). What differs between suites is declared in a :class:`Suite`.

``metaworld`` needs the ``metaworld`` extra (``make setup-metaworld``); it is imported only when
one of its environments is made.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["SUITES", "Suite", "get_suite", "make_env"]

Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class Suite:
    """What a control loop needs to know about a suite besides its environment.

    ``make(task, variant, control_hz, cameras, image_size)`` builds the environment
    (``control_hz=None``: the suite's own rate). ``obs_key(camera)`` is the observation key of a
    camera's image. ``workspace`` is the hand's box in the suite's world frame (m) for the client's
    safety filter (None: the client's default for our sim). ``env_args(env)`` is the dataset's
    ``data.env_args`` JSON for a recording made in ``env``.
    """

    name: str
    make: Callable[[str, str | None, float | None, Sequence[str], int], Any]
    cameras: tuple[str, ...]
    obs_key: Callable[[str], str]
    video_camera: str
    workspace: Box | None
    env_args: Callable[[Any], dict[str, Any]]


def _make_csp(
    task: str, variant: str | None, control_hz: float | None, cameras: Sequence[str], image_size: int
) -> Any:
    from csp_sim.env import PandaEnv

    rate = {} if control_hz is None else {"control_hz": control_hz}
    return PandaEnv(task, variant, cameras=tuple(cameras), image_size=image_size, **rate)


def _csp_obs_key(camera: str) -> str:
    from csp_sim.cameras import OBS_KEYS

    return OBS_KEYS[camera]


def _csp_env_args(env: Any) -> dict[str, Any]:
    from csp_sim.record import env_args_for

    return env_args_for(env)


def _make_metaworld(
    task: str, variant: str | None, control_hz: float | None, cameras: Sequence[str], image_size: int
) -> Any:
    from csp_sim.suites.metaworld import MetaWorldEnv

    return MetaWorldEnv(task, variant, control_hz=control_hz, cameras=cameras, image_size=image_size)


def _metaworld_obs_key(camera: str) -> str:
    from csp_sim.suites.metaworld_names import obs_key

    return obs_key(camera)


def _metaworld_env_args(env: Any) -> dict[str, Any]:
    return env.env_args()


def _suites() -> dict[str, Suite]:
    from csp_sim.cameras import CAMERA_NAMES
    from csp_sim.suites.metaworld_names import CAMERAS, WORKSPACE

    return {
        "csp": Suite("csp", _make_csp, CAMERA_NAMES, _csp_obs_key, "agentview", None, _csp_env_args),
        "metaworld": Suite(
            "metaworld",
            _make_metaworld,
            CAMERAS,
            _metaworld_obs_key,
            "corner",
            WORKSPACE,
            _metaworld_env_args,
        ),
    }


#: The suites by name (``--suite``); ``csp`` is our own sim and the default everywhere.
SUITES: dict[str, Suite] = _suites()


def get_suite(name: str) -> Suite:
    """The suite called ``name``; ValueError naming the valid ones otherwise."""
    try:
        return SUITES[name]
    except KeyError:
        raise ValueError(f"unknown suite {name!r}; choose from {', '.join(SUITES)}") from None


def make_env(
    suite: str,
    task: str,
    variant: str | None = None,
    *,
    control_hz: float | None = None,
    cameras: Sequence[str] = (),
    image_size: int = 96,
) -> Any:
    """An environment of ``suite`` on ``task`` (the one call every control loop makes)."""
    return get_suite(suite).make(task, variant, control_hz, tuple(cameras), int(image_size))
