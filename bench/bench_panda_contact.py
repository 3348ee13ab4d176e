"""Issue 22's figures: a wall, Ctrl-C while homing, and the loop period with two cameras.

Runs the client's real-arm code (whichever ``csp_client`` is first on the path) against the
strict fakes of ``tests/support/franka_fakes.py`` of this checkout, so the code before a
change can be measured against the same fakes: put the old tree first on ``PYTHONPATH``::

    git worktree add /tmp/before <rev>
    PYTHONPATH=/tmp/before/client:/tmp/before/core .venv/bin/python bench/bench_panda_contact.py
    .venv/bin/python bench/bench_panda_contact.py          # this checkout

Figures (JSON on stdout):

* ``wall``: per backend, the hand pushed along +x at 0.05 m/s into a wall 1 cm ahead
  (20 kN/m; a 10 N reflex threshold on both fakes, the backend's own setting where it has
  one) for 8 s on an exact clock: reflexes, the time from the first reflex to the last
  movement of the hand, and the motions sent after the first reflex (goal 0);
* ``wall_default``: the same push at the backends' default thresholds (30 N, 20 Nm; the
  client's contact guard at its defaults where the code has one): panda_py's lag clamp bounds
  its push to ~12 N, so without the guard no reflex ever comes and the arm presses the wall
  for all 8 s. Reflexes, the client's faults (reflex or guard) and the tick of the first,
  seconds pressing the wall (contact force above 1 N), the largest force, motions sent after
  the client's fault (goal 0);
* ``homing``: Ctrl-C one second into a ~0.8 rad homing: how long until the arm stands
  (and the ``reset`` returns); before the change the homing could not be stopped;
* ``loop``: loop period p50/p99 (ms) at 20 Hz, 200 ticks, two file cameras (``--frame``,
  640x480 MJPG noise at 30 fps by default, decoded and resized to the policy's 96 px on their
  threads) on the real clock, the fake
  arm putting the creating thread on SCHED_FIFO as libfranka does (needs CAP_SYS_NICE;
  skipped without it). Medians of ``--repeats`` runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the fakes of this checkout

from support.franka_fakes import (  # noqa: E402
    FakePanda,
    ManualClock,
    can_be_realtime,
    franky_parts,
    panda_py_parts,
    restore_policy,
)

import csp_client  # noqa: E402
from csp_client.robots.panda import FrankyBackend, PandaPyBackend, PandaRobot  # noqa: E402

HZ = 20.0
DT = 1.0 / HZ
FAR_HOME = (0.8, -0.2, 0.3, -2.0, 0.2, 1.9, 0.5)
PUSH = np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])


def _accepted(cls: Any, kw: dict[str, Any]) -> dict[str, Any]:
    """The keyword arguments ``cls`` takes (the code before the change takes fewer)."""
    params = inspect.signature(cls).parameters
    return {k: v for k, v in kw.items() if k in params}


def backend(kind: str, clock: Any, force: float | None = 10.0, **fake_kw: Any) -> Any:
    """The backend on the fakes (collision thresholds of ``force`` N where the backend sets them;
    None: the backend's defaults)."""
    try:
        from csp_client.robots.panda.common import CollisionThresholds

        extra: dict[str, Any] = {} if force is None else {"collision": CollisionThresholds(force=force)}
    except ImportError:
        extra = {}
    if kind == "franky":
        parts = franky_parts(clock, time_scale=0.0, read_s=0.0, **fake_kw)
        return FrankyBackend("10.0.0.2", **_accepted(FrankyBackend, {**parts, **extra}))
    leftover = 10.0 if force is not None else 30.0
    parts = panda_py_parts(clock, time_scale=0.0, read_s=0.0, leftover_force=leftover, **fake_kw)
    return PandaPyBackend("10.0.0.2", **_accepted(PandaPyBackend, {**parts, **extra}))


def _arm(kind: str, be: Any) -> Any:
    return be.robot if kind == "franky" else be.panda


def _motions(kind: str, fake: Any) -> int:
    if kind == "franky":
        return len(fake.motions)
    return sum(len(c.targets) for c in fake.controllers)


def _force_threshold_10(kind: str, fake: Any) -> None:
    """Both fakes' reflex at 10 N (panda_py's lag clamp bounds its push to ~12 N)."""
    fake.force_threshold = 10.0


def wall(kind: str, seconds: float = 8.0) -> dict[str, Any]:
    clk = ManualClock()
    x0 = 0.45 if kind == "franky" else float(FakePanda("h", clock=ManualClock()).pos[0])
    be = backend(kind, clk, wall_x=x0 + 0.01)
    fake = _arm(kind, be)
    _force_threshold_10(kind, fake)
    robot = PandaRobot(be, HZ, max_stop_distance=None)
    robot.reset(0)
    t0 = clk.now()
    first_reflex = stopped_at = None
    sent_at_fault = 0
    errors = 0
    for _ in range(round(seconds * HZ)):
        try:
            robot.apply(PUSH)
        except Exception as exc:  # the client gave up (a RobotFault after the change)
            errors += 1
            if stopped_at is None:
                stopped_at = clk.now() - t0
                kind_of = type(exc).__name__
        if first_reflex is None and any(e[1] == "reflex" for e in fake.log):
            first_reflex = next(e[0] for e in fake.log if e[1] == "reflex")
            sent_at_fault = _motions(kind, fake)
        clk.advance(DT)
    reflexes = sum(1 for e in fake.log if e[1] == "reflex")
    moved = [
        t
        for (t, x), (_, x_prev) in zip(fake.trace[1:], fake.trace[:-1], strict=True)
        if abs(x - x_prev) > 1e-7
    ]
    last_move = max(moved) if moved else None
    out = {
        "reflexes": reflexes,
        "recoveries": robot.recoveries,
        "client_stopped_after_s": None if stopped_at is None else round(stopped_at, 3),
        "client_error": None if stopped_at is None else kind_of,
        "max_contact_force_n": round(fake.contact.max_force, 1),
        "first_reflex_to_standing_still_s": None
        if first_reflex is None or last_move is None
        else (
            "still moving at the end"
            if last_move > t0 + seconds - 0.5
            else round(max(0.0, last_move - first_reflex), 3)
        ),
        "motions_after_first_reflex": None if first_reflex is None else _motions(kind, fake) - sent_at_fault,
    }
    robot.close()
    return out


def wall_default(kind: str, seconds: float = 8.0) -> dict[str, Any]:
    """The wall at the default thresholds: does anything stop a slow push (see the module doc)?"""
    clk = ManualClock()
    x0 = 0.45 if kind == "franky" else float(FakePanda("h", clock=ManualClock()).pos[0])
    be = backend(kind, clk, force=None, wall_x=x0 + 0.01)
    fake = _arm(kind, be)
    robot = PandaRobot(be, HZ, max_stop_distance=None)
    robot.reset(0)
    t0 = clk.now()
    faults: list[str] = []
    first_tick = sent_at_fault = None
    for tick in range(round(seconds * HZ)):
        try:
            robot.apply(PUSH)
        except Exception as exc:
            faults.append(str(exc))
            if first_tick is None:
                first_tick, sent_at_fault = tick, _motions(kind, fake)
        clk.advance(DT)
    pressing = sum(1 for t, x in fake.trace if t > t0 and fake.contact.stiffness * (x - x0 - 0.01) > 1.0)
    out = {
        "reflexes": sum(1 for e in fake.log if e[1] == "reflex"),
        "client_fault": None if not faults else faults[0][:120],
        "guard_faults": int(any("client_contact_guard" in f for f in faults)),
        "first_fault_tick": first_tick,
        "pressing_wall_s": round(pressing * 0.001, 3),  # the fakes step 1 ms
        "max_contact_force_n": round(fake.contact.max_force, 1),
        "motions_after_fault": None if first_tick is None else _motions(kind, fake) - sent_at_fault,
    }
    robot.close()
    return out


class _StopAt(threading.Event):
    """A stop request (what the CLI's first Ctrl-C sets) at a time on the fake clock."""

    def __init__(self, clock: ManualClock, at: float) -> None:
        super().__init__()
        self.clock, self.at = clock, at

    def is_set(self) -> bool:
        return self.clock.now() >= self.at


def homing(kind: str, stop_after_s: float = 1.0) -> dict[str, Any]:
    clk = ManualClock()
    be = backend(kind, clk)
    fake = _arm(kind, be)
    t_stop = clk.now() + stop_after_s
    kw: dict[str, Any] = {"home_q": FAR_HOME, "max_stop_distance": None}
    stoppable = "stop" in inspect.signature(PandaRobot).parameters
    if stoppable:
        kw["stop"] = _StopAt(clk, t_stop)
    robot = PandaRobot(be, HZ, **kw)
    robot.reset(0)
    returned = clk.now()
    q = np.asarray(fake.q)
    clk.advance(0.5)
    still = bool(np.max(np.abs(np.asarray(fake.q) - q)) < 1e-3)
    out = {
        "stop_honoured": stoppable,
        "stop_to_standing_still_s": round(returned - t_stop, 3),
        "standing_still_after": still,
        "reached_home": bool(np.max(np.abs(q - np.asarray(FAR_HOME))) < 0.011),
    }
    robot.close()
    return out


def _video(path: Path, size: tuple[int, int] = (640, 480), fps: float = 30.0) -> Path:
    import cv2

    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    rng = np.random.default_rng(0)
    for _ in range(60):
        out.write(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))
    out.release()
    return path


def loop_period(kind: str, video: Path, ticks: int = 200) -> dict[str, Any]:
    from support.panda_harness import arm_spec, patched, served

    from csp_client.loop import LoopConfig
    from csp_client.messages import ObservationField
    from csp_client.runner import ClientOptions, run_client

    keys = {"agentview_image": (96, 96, 3), "robot0_eye_in_hand_image": (96, 96, 3)}
    spec = arm_spec()
    spec = dataclasses.replace(
        spec, observation=(*spec.observation, *(ObservationField(k, s, "uint8") for k, s in keys.items()))
    )

    def still(obs: Any, tick: int, instruction: str = "") -> np.ndarray:
        out = np.zeros((16, 7))
        out[:, 6] = -1.0
        return out

    def make(kind_: str, host: str, **kw: Any) -> Any:
        clock = None
        if kind_ == "franky":
            parts = franky_parts(clock, time_scale=0.0, read_s=0.0, realtime=True)
            return FrankyBackend(host, **_accepted(FrankyBackend, parts))
        parts = panda_py_parts(clock, time_scale=0.0, read_s=0.0, realtime=True)
        return PandaPyBackend(host, **_accepted(PandaPyBackend, parts))

    opts = ClientOptions(
        robot="panda",
        server="fake://",
        panda_backend=kind,
        panda_host="10.0.0.2",
        episodes=1,
        camera=[f"{k}=file:{video}" for k in keys],
        loop=LoopConfig(max_steps=ticks),
    )
    with restore_policy(), patched(make_backend=make):
        out = run_client(opts, **served(still, spec))
    periods = 1000.0 * DT + out.results[0].period_error_ms
    return {"p50_ms": float(np.percentile(periods, 50)), "p99_ms": float(np.percentile(periods, 99))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="loop-period runs per backend (median)")
    ap.add_argument("--skip-loop", action="store_true")
    ap.add_argument("--frame", default="640x480", help="camera frame size WxH (noise, MJPG)")
    ap.add_argument("--fps", type=float, default=30.0, help="camera frame rate")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    figures: dict[str, Any] = {"csp_client": str(Path(csp_client.__file__).resolve().parents[1])}
    figures["wall"] = {k: wall(k) for k in ("franky", "panda_py")}
    figures["wall_default"] = {k: wall_default(k) for k in ("franky", "panda_py")}
    figures["homing"] = {k: homing(k) for k in ("franky", "panda_py")}
    if not args.skip_loop:
        if not can_be_realtime():
            figures["loop"] = "not measured: needs CAP_SYS_NICE"
        else:
            with tempfile.TemporaryDirectory() as d:
                w, h = (int(v) for v in args.frame.split("x"))
                video = _video(Path(d) / "cam.avi", (w, h), args.fps)
                figures["loop_cameras"] = f"2 x file {w}x{h} MJPG noise at {args.fps:g} fps"
                loop: dict[str, Any] = {}
                for k in ("franky", "panda_py"):
                    runs = [loop_period(k, video) for _ in range(args.repeats)]
                    loop[k] = {
                        m: round(float(np.median([r[m] for r in runs])), 2) for m in ("p50_ms", "p99_ms")
                    }
                figures["loop"] = loop
    figures["wall_s"] = round(time.process_time(), 1)
    print(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
