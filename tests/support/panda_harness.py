"""A real ``csp-client --robot panda`` run against the Franka fakes, for the tests that need one.

``run_client`` builds the robot exactly as the command does; :func:`patched` swaps only
``make_backend`` for :func:`fake_backend_factory`'s, whose backends talk to
:mod:`support.franka_fakes` on the real clock (gripper moves and 0.1 s width reads included).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

import csp_client.robots.panda as panda_pkg
from csp_client.policies import fake_spec
from csp_client.robots.panda import FrankyBackend, PandaPyBackend
from csp_client.transports.inprocess import InProcessLink
from support.franka_fakes import franky_parts, panda_py_parts

__all__ = ["CHUNK", "HOME", "HZ", "arm_spec", "circle_policy", "fake_backend_factory", "patched", "served"]

HZ = 20.0
CHUNK = 16
HOME = (0.0, -0.6, 0.0, -2.2, 0.0, 1.6, 0.785)


def circle_policy(obs: Any, tick: int, instruction: str = "") -> np.ndarray:
    """4 cm/s circles (period 2 s), the gripper closing and opening every second."""
    k = np.arange(CHUNK) + tick
    out = np.zeros((CHUNK, 7))
    phase = 2 * np.pi * k / (2.0 * HZ)
    out[:, 0], out[:, 1] = 0.04 * np.cos(phase), 0.04 * np.sin(phase)
    out[:, 6] = np.where((k // round(HZ)) % 2 == 0, -1.0, 1.0)
    return out


def arm_spec() -> Any:
    """The fake spec without the mock robot's ``object`` key: what a real arm observes."""
    spec = fake_spec(CHUNK, HZ)
    keep = tuple(
        f for f in spec.observation if "object" not in (getattr(f, "key", None), getattr(f, "name", None))
    )
    return dataclasses.replace(spec, observation=keep, coarse_available=False)


def served(policy: Callable[..., np.ndarray], spec: Any) -> dict[str, Any]:
    """``run_client``'s in-process policy argument: ``run_client(opts, **served(policy, spec))``."""
    return {"link": InProcessLink(policy, spec)}


def fake_backend_factory(
    made: list[Any], *, time_scale: float = 0.25, read_s: float = 0.1, **fake_kw: Any
) -> Callable[..., Any]:
    """A ``make_backend`` whose backends drive the fakes on the real clock (``fake_kw``: the
    fake arm's own options, a wall, real-time priority)."""

    def make(
        kind: str,
        host: str,
        *,
        dynamics_factor: float = 0.1,
        collision: Any = None,
        allow_no_realtime: bool = False,
    ) -> Any:
        if kind == "franky":
            be = FrankyBackend(
                host,
                dynamics_factor=dynamics_factor,
                collision=collision,
                **franky_parts(None, time_scale=time_scale, read_s=read_s, **fake_kw),
            )
        elif kind == "panda_py":
            be = PandaPyBackend(
                host,
                dynamics_factor=dynamics_factor,
                collision=collision,
                require_realtime=not allow_no_realtime,
                **panda_py_parts(None, time_scale=time_scale, read_s=read_s, **fake_kw),
            )
        else:
            raise ValueError(kind)
        made.append(be)
        return be

    return make


@contextmanager
def patched(**names: Any) -> Iterator[None]:
    old = {n: getattr(panda_pkg, n) for n in names}
    for n, v in names.items():
        setattr(panda_pkg, n, v)
    try:
        yield
    finally:
        for n, v in old.items():
            setattr(panda_pkg, n, v)
