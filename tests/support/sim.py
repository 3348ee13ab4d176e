"""The sim as tests use it: whether offscreen GL works here, and an in-process expert policy.

Only a missing GL skips (:func:`require_offscreen_gl`, saying why); any other error of a test
fails it. Importing this module needs neither mujoco nor the sim; calling these does.
"""

from __future__ import annotations

import functools

import pytest

from csp_client.mailbox import Mailbox
from csp_client.messages import PolicySpec
from csp_client.policies import SimExpertPolicy, fake_spec
from csp_client.transports.inprocess import InProcessLink

__all__ = ["gl_errors", "no_offscreen_gl", "oracle_mailbox", "require_offscreen_gl"]


def gl_errors() -> tuple[type[BaseException], ...]:
    """What failing to get an offscreen GL context raises: no PyOpenGL or EGL platform
    (ImportError), no EGL device display or context (ImportError, RuntimeError), a GL library
    missing (PyOpenGL's errors), a backend without GL, e.g. GLFW with no display (MuJoCo's
    FatalError)."""
    import mujoco

    errors = (ImportError, RuntimeError, mujoco.FatalError)
    try:
        from OpenGL.error import Error as PyOpenGLError
    except ImportError:
        return errors
    return (*errors, PyOpenGLError)


@functools.cache
def no_offscreen_gl() -> str | None:
    """Why this process cannot render offscreen (None when it can): one 8 px frame of an empty
    scene through the sim's own renderer, with the GL backend MuJoCo picked at its import."""
    import mujoco

    from csp_sim.cameras import CameraRenderer

    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><camera name="agentview"/></worldbody></mujoco>'
    )
    renderer = CameraRenderer(model, 8)
    try:
        renderer.render(mujoco.MjData(model), "agentview")
    except gl_errors() as exc:
        return f"{type(exc).__name__}: {exc}"
    finally:
        renderer.close()
    return None


def require_offscreen_gl() -> None:
    """Skip the calling test when this process cannot render offscreen, saying why."""
    if why := no_offscreen_gl():
        pytest.skip(f"offscreen rendering unavailable: {why}")


def oracle_mailbox(task: str, hz: float = 20.0) -> tuple[Mailbox, PolicySpec]:
    """A mailbox around the sim task's scripted expert, in-process (not yet connected)."""
    from csp_sim.env import PandaEnv

    probe = PandaEnv(task, control_hz=hz)
    obj = int(probe.reset(0)["object"].shape[0])
    probe.close()
    spec = fake_spec(16, hz, object_dim=obj)
    return Mailbox(InProcessLink(SimExpertPolicy(task, None, spec), spec)), spec
