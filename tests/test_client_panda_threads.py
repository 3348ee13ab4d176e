"""Only the arm's control thread is real-time (issue 22 finding 2).

libfranka puts the thread that creates the robot on ``SCHED_FIFO`` and Linux threads inherit
their creator's policy, so every thread the client started afterwards (cameras, the
gripper worker, encoders) ran at the control thread's priority. The fakes here do what
libfranka does, for real (``realtime=True``: ``sched_setscheduler`` on the creating
thread): ``SCHED_FIFO`` with CAP_SYS_NICE, else ``SCHED_BATCH``, an inherited policy any
process may set (``marker_policy``), so the same tests run without privilege: every thread
the client starts must end on ``SCHED_OTHER`` either way. The policy of every task of the
process (``/proc/self/task``, C threads included) and of the gripper process is read with
``os.sched_getscheduler``.
"""

from __future__ import annotations

import dataclasses
import os
import threading
from pathlib import Path

import numpy as np
import pytest
from support.franka_fakes import can_be_realtime, marker_policy, restore_policy
from support.panda_harness import arm_spec, fake_backend_factory, patched, served

from csp_client.loop import LoopConfig
from csp_client.messages import ObservationField
from csp_client.runner import ClientOptions, run_client
from csp_client.threads import CLIENT_POLICY, demote_current_thread, start_thread

MARKERS = [
    pytest.param(
        os.SCHED_FIFO, id="fifo", marks=pytest.mark.skipif(not can_be_realtime(), reason="needs CAP_SYS_NICE")
    ),
    pytest.param(os.SCHED_BATCH, id="batch"),
]

CAMERAS = {"agentview_image": (32, 32, 3), "robot0_eye_in_hand_image": (24, 24, 3)}


def _policy_of(native_id: int) -> int:
    return os.sched_getscheduler(native_id)


def _tasks(pid: int | str = "self") -> dict[int, str]:
    """Every thread of a process (Python's and C's): native id -> its name."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
        except OSError:  # it ended meanwhile
            continue
    return out


@pytest.mark.parametrize("marker", MARKERS)
def test_a_thread_started_from_a_realtime_thread_inherits_it_unless_it_leaves(marker):
    """The emulation is real (a plain thread inherits the policy), and start_thread leaves it."""
    seen: dict[str, int] = {}

    def record(name: str) -> None:
        seen[name] = _policy_of(threading.get_native_id())

    def control() -> None:
        prio = 1 if marker == os.SCHED_FIFO else 0
        os.sched_setscheduler(0, marker, os.sched_param(prio))  # what libfranka does (FIFO)
        plain = threading.Thread(target=record, args=("plain",))
        plain.start()
        plain.join()
        start_thread(record, name="mine", args=("mine",)).join()
        seen["control"] = _policy_of(0)

    t = threading.Thread(target=control)
    t.start()
    t.join()
    assert seen == {"plain": marker, "mine": os.SCHED_OTHER, "control": marker}
    assert demote_current_thread() is False  # this thread is on SCHED_OTHER: nothing to do


def test_the_marker_is_fifo_where_allowed_and_batch_otherwise(monkeypatch):
    """The fakes' stand-in: without privilege (or forced) SCHED_BATCH, so no test skips."""
    monkeypatch.delenv("CSP_FAKE_RT_POLICY", raising=False)
    assert marker_policy() == (os.SCHED_FIFO if can_be_realtime() else os.SCHED_BATCH)
    monkeypatch.setenv("CSP_FAKE_RT_POLICY", "batch")
    assert marker_policy() == os.SCHED_BATCH


def camera_spec():
    base = arm_spec()
    fields = (*base.observation, *(ObservationField(k, s, "uint8") for k, s in CAMERAS.items()))
    return dataclasses.replace(base, observation=fields)


def _video(path: Path) -> Path:
    cv2 = pytest.importorskip("cv2")
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    assert out.isOpened()
    for i in range(30):
        out.write(np.full((48, 64, 3), i * 8, dtype=np.uint8))
    out.release()
    return path


def still_policy(obs, tick, instruction=""):
    out = np.zeros((16, 7))
    out[:, 6] = -1.0
    return out


@pytest.mark.slow
@pytest.mark.parametrize("marker", MARKERS)
@pytest.mark.parametrize("kind", ["franky", "panda_py"])
def test_in_a_run_only_the_thread_that_created_the_robot_is_realtime(kind, marker, tmp_path, monkeypatch):
    if marker == os.SCHED_BATCH:
        monkeypatch.setenv("CSP_FAKE_RT_POLICY", "batch")
    video = _video(tmp_path / "cam.avi")
    cams = [f"{k}=file:{video}" for k in CAMERAS]
    opts = ClientOptions(robot="panda", server="fake://", panda_backend=kind, panda_host="10.0.0.2",
                         episodes=1, camera=cams, loop=LoopConfig(max_steps=30))  # fmt: skip
    made: list = []
    seen: dict[str, object] = {}

    def on_episode(i, res) -> None:  # the cameras, the gripper worker, the mailbox: all running
        me = threading.get_native_id()
        seen["main"] = _policy_of(me)
        py = {t.native_id: t.name for t in threading.enumerate()}
        tasks = _tasks()
        seen["threads"] = {f"{py.get(t, n)}:{t}": _policy_of(t) for t, n in tasks.items() if t != me}
        grip = made[0]._grip
        if kind == "panda_py":  # its gripper runs in a process of its own
            proc = grip._proc
            seen["gripper process"] = {f"{n}:{tid}": _policy_of(tid) for tid, n in _tasks(proc.pid).items()}
        seen["python names"] = sorted(t.name for t in threading.enumerate())

    with (
        restore_policy(),
        patched(make_backend=fake_backend_factory(made, time_scale=0.0, read_s=0.0, realtime=True)),
    ):
        out = run_client(opts, on_episode=on_episode, **served(still_policy, camera_spec()))
    assert out.results[0].steps == 30 and out.results[0].error is None
    assert seen["main"] == marker  # the fake did what libfranka does (or its stand-in)
    names = seen["python names"]
    assert any(n.startswith("camera-") for n in names) and "franka-gripper" in " ".join(names)
    marked = {k: v for k, v in seen["threads"].items() if v != CLIENT_POLICY}
    assert marked == {}, marked
    if kind == "panda_py":
        child = seen["gripper process"]
        assert child and all(v == CLIENT_POLICY for v in child.values()), child
