"""Whole runs of the real control loop on each backend's fake: several episodes with ``--home``.

``run_client`` builds the robot exactly as ``csp-client --robot panda --home ...`` does, with
only ``make_backend`` swapped for one whose backend talks to the fakes of
``support.franka_fakes`` on the real clock (:mod:`support.panda_harness`).

Run as a script it prints the figures of issue 14 (add ``--before REV`` to measure the
robot module as it was at git revision REV against the same fakes)::

    .venv/bin/python tests/test_client_panda_loop.py [--before 1e1eb81]
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run as a script: support/ beside it

from support.franka_fakes import (
    FakeFrankyGripper,
    FakeFrankyRobot,
    FakeLibfrankaGripper,
    FakePanda,
    ManualClock,
    ModuleProxy,
    RecordingCartesianImpedance,
    RecordingJointPosition,
    franky,
    franky_parts,
    panda_py,
    panda_py_parts,
)
from support.panda_harness import HOME, HZ, arm_spec, circle_policy, fake_backend_factory, patched, served

from csp_client.loop import LoopConfig
from csp_client.robots.panda import FrankyBackend, PandaPyBackend, PandaRobot
from csp_client.runner import ClientOptions, run_client

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass
class Run:
    kind: str
    episodes: list[dict[str, Any]]
    error: str | None
    period_p50_ms: float
    period_p99_ms: float
    period_max_ms: float
    homings: int
    gripper: dict[str, Any] | None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _homings(backend: Any) -> int:
    if hasattr(backend.__dict__.get("robot"), "motions"):  # the franky fake
        return sum(isinstance(m, franky.JointMotion) for m, _ in backend.robot.motions)
    return sum(isinstance(c, RecordingJointPosition) for c in backend.panda.controllers)


def run_episodes(
    kind: str,
    *,
    episodes: int = 3,
    steps: int = 60,
    factory: Callable[[list[Any]], Callable[..., Any]] = fake_backend_factory,
) -> Run:
    """``csp-client --robot panda --panda-backend KIND --home ... --episodes N`` on the fakes."""
    made: list[Any] = []
    done: list[Any] = []
    opts = ClientOptions(
        robot="panda",
        server="fake://",
        panda_backend=kind,
        panda_host="10.0.0.2",
        home_q=HOME,
        episodes=episodes,
        loop=LoopConfig(max_steps=steps),
    )
    error = None
    with patched(make_backend=factory(made)):
        try:
            run_client(opts, on_episode=lambda i, res: done.append(res), **served(circle_policy, arm_spec()))
        except Exception as exc:
            error = f"{type(exc).__name__}: {exc}"
    errs = [r.period_error_ms for r in done]
    periods = 1000.0 / HZ + np.concatenate(errs) if errs else np.array([math.nan])
    status = made[0].gripper_status() if made and hasattr(made[0], "gripper_status") else None
    return Run(
        kind=kind,
        episodes=[{"steps": r.steps, "starvation_ticks": r.starvation_ticks} for r in done],
        error=error,
        period_p50_ms=round(float(np.percentile(periods, 50)), 1),
        period_p99_ms=round(float(np.percentile(periods, 99)), 1),
        period_max_ms=round(float(np.max(periods)), 1),
        homings=sum(_homings(be) for be in made),
        gripper=None
        if status is None
        else {"width": round(status.width, 4), "grasped": status.grasped, "errors": status.errors},
    )


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["franky", "panda_py"])
def test_three_episodes_with_home_on_each_backend_fake(kind):
    """Defects 2 and 3 end a real run at the second reset; defect 4 stalls every tick's period."""
    run = run_episodes(kind, episodes=3, steps=40)
    assert run.error is None
    assert [e["steps"] for e in run.episodes] == [40, 40, 40]
    assert run.homings == 3
    assert run.period_p99_ms < 90.0  # a 0.1 s GIL-holding read on this process would exceed 100 ms


# ------------------------------------------------------------------------------ figures


def _module_before(rev: str) -> Any:
    """``csp_client.robots.panda`` as it was at ``rev`` (one module then), loaded under another name."""
    src = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:client/csp_client/robots/panda.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    spec = importlib.util.spec_from_loader("csp_client.robots._panda_before", loader=None)
    assert spec is not None
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "csp_client.robots"
    sys.modules[spec.name] = mod
    exec(compile(src, f"{rev}:panda.py", "exec"), mod.__dict__)
    return mod


def _proxies(clock: Any, *, time_scale: float = 0.25, read_s: float = 0.1) -> dict[str, Any]:
    """The same fakes, as the module objects the code before the split took."""
    import functools

    return {
        "franky": ModuleProxy(
            franky,
            Robot=functools.partial(FakeFrankyRobot, clock=clock),
            Gripper=functools.partial(
                FakeFrankyGripper, object_width=0.03, time_scale=time_scale, read_s=read_s
            ),
        ),
        "panda_py": ModuleProxy(
            panda_py,
            Panda=functools.partial(FakePanda, clock=clock),
            controllers=ModuleProxy(panda_py.controllers, CartesianImpedance=RecordingCartesianImpedance),
            libfranka=ModuleProxy(
                panda_py.libfranka,
                Gripper=functools.partial(
                    FakeLibfrankaGripper, object_width=0.03, time_scale=time_scale, read_s=read_s
                ),
            ),
        ),
    }


def _speed(robot: Any, clock: ManualClock, v: float, seconds: float = 2.0, settle: float = 1.0) -> float:
    x0 = t0 = 0.0
    for k in range(round(seconds * HZ)):
        robot.apply(np.array([v, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]))
        clock.advance(1.0 / HZ)
        if abs((k + 1) / HZ - settle) < 1e-9:
            x0, t0 = float(robot.observe()["robot0_eef_pos"][0]), clock.now()
    return (float(robot.observe()["robot0_eef_pos"][0]) - x0) / (clock.now() - t0)


def speed_table(before: Any | None, speeds: tuple[float, ...] = (0.02, 0.05, 0.1)) -> dict[str, Any]:
    """Commanded vs achieved speed (mean over the second second), exact clock, no speed cap."""
    out: dict[str, Any] = {}
    for kind in ("franky", "panda_py"):
        rows = []
        for v in speeds:
            clk = ManualClock()
            parts = (franky_parts if kind == "franky" else panda_py_parts)(clk, time_scale=0.0, read_s=0.0)
            be = (FrankyBackend if kind == "franky" else PandaPyBackend)("10.0.0.2", **parts)
            robot = PandaRobot(be, HZ, max_stop_distance=None)
            robot.reset(0)
            row = {"commanded": v, "achieved": round(_speed(robot, clk, v), 4)}
            robot.close()
            if before is not None:
                clk = ManualClock()
                mods = _proxies(clk, time_scale=0.0, read_s=0.0)
                if kind == "franky":
                    old = before.FrankyBackend("10.0.0.2", franky_module=mods["franky"])
                else:
                    old = before.PandaPyBackend("10.0.0.2", panda_py_module=mods["panda_py"])
                robot = before.PandaRobot(old, HZ)
                robot.reset(0)
                row["achieved_before"] = round(_speed(robot, clk, v), 4)
                robot.close()
            rows.append(row)
        out[kind] = rows
    return out


def _before_factory(before: Any) -> Callable[[list[Any]], Callable[..., Any]]:
    """Like :func:`fake_backend_factory`, for the robot module at an older revision."""

    def factory(made: list[Any]) -> Callable[..., Any]:
        def make(kind: str, host: str, *, dynamics_factor: float = 0.1) -> Any:
            mods = _proxies(None)
            if kind == "franky":
                be = before.FrankyBackend(host, dynamics_factor=dynamics_factor, franky_module=mods["franky"])
            else:
                be = before.PandaPyBackend(host, panda_py_module=mods["panda_py"])
            made.append(be)
            return be

        return make

    return factory


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", help="also measure the robot module at this git revision")
    ap.add_argument("--steps", type=int, default=60, help="ticks per episode (20 Hz)")
    args = ap.parse_args()
    before = _module_before(args.before) if args.before else None
    figures: dict[str, Any] = {"speed_m_per_s": speed_table(before), "runs": {}}
    for kind in ("franky", "panda_py"):
        t0 = time.monotonic()
        figures["runs"][kind] = run_episodes(kind, steps=args.steps).as_dict() | {
            "wall_s": round(time.monotonic() - t0, 1)
        }
        if before is not None:
            with patched(PandaRobot=before.PandaRobot):
                figures["runs"][f"{kind}_before"] = run_episodes(
                    kind, steps=args.steps, factory=_before_factory(before)
                ).as_dict()
    figures["threads_at_exit"] = sorted(t.name for t in threading.enumerate())
    print(json.dumps(figures, indent=1, default=float))


if __name__ == "__main__":
    main()
