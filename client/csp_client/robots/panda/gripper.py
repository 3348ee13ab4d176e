"""The Franka Hand off the control thread: latest-wins commands, a cached width, no polling.

libfranka's gripper calls block: ``move`` and ``grasp`` for the whole finger motion (up to
~2 s), a state read for about 0.1 s while it waits for the next gripper packet. So:

* the control thread never calls the gripper. It posts a command (the latest one wins; an
  older one still waiting is dropped) and reads a cached :class:`~.common.GripperStatus`;
* the width is read only when it can have changed: once at start and once after each
  finished move or grasp. Reading it on a timer, as this module once did, stalled the
  control loop for ~0.1 s every 0.1 s on panda_py (below);
* franky (>= 1.1) releases Python's global interpreter lock (GIL) inside every gripper call,
  so a thread is enough (:class:`ThreadGripperWorker`). panda-python's
  ``libfranka.Gripper.read_once`` keeps the GIL for the whole wait, so any Python thread of
  the process, the control thread included, stops for ~0.1 s per read. Its gripper
  therefore lives in a child process with a GIL of its own (:class:`ProcessGripperWorker`,
  started with ``spawn``: forking a process that holds libfranka connections and threads is
  unsafe).

Both run the same :func:`serve` loop; the child exits when the parent closes the command
pipe, which also happens when the parent dies.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ...threads import demote_current_thread, start_thread
from ..base import RobotError
from .common import GripperConfig, GripperStatus

__all__ = [
    "GripperCommand",
    "GripperReport",
    "GripperWorker",
    "ProcessGripperWorker",
    "ThreadGripperWorker",
    "franky_width",
    "libfranka_width",
    "serve",
]

log = logging.getLogger(__name__)

ReadWidth = Callable[[Any], float]


def franky_width(gripper: Any) -> float:
    """Width (m) from a ``franky.Gripper`` (a blocking read; franky releases the GIL)."""
    return float(gripper.width)


def libfranka_width(gripper: Any) -> float:
    """Width (m) from panda-python's ``libfranka.Gripper`` (a blocking read holding the GIL)."""
    return float(gripper.read_once().width)


@dataclass(frozen=True)
class GripperCommand:
    seq: int
    width: float  # m
    grasp: bool


@dataclass(frozen=True)
class GripperReport:
    """The outcome of one gripper call, sent back by the worker (picklable for the pipe)."""

    seq: int  # the command's; 0 for the reading taken at start
    op: str  # "read", "move", "grasp", "open"
    ok: bool
    width: float  # measured after the call; nan when the read failed
    error: str | None = None


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def execute(gripper: Any, read_width: ReadWidth, cmd: GripperCommand, cfg: GripperConfig) -> GripperReport:
    """Run one command, then read the width once (the only read a command causes)."""
    op = "grasp" if cmd.grasp else "move"
    try:
        if cmd.grasp:
            ok = bool(
                gripper.grasp(
                    cmd.width,
                    cfg.speed,
                    cfg.force,
                    epsilon_inner=cfg.epsilon_inner,
                    epsilon_outer=cfg.epsilon_outer,
                )
            )
        else:
            ok = bool(gripper.move(cmd.width, cfg.speed))
        width = float(read_width(gripper))
    except Exception as exc:  # a libfranka CommandException / NetworkException
        return GripperReport(cmd.seq, op, False, math.nan, _describe(exc))
    if cmd.grasp and ok and width - cmd.width < cfg.min_object_width:
        ok = False  # the fingers reached the commanded width: nothing between them
    return GripperReport(cmd.seq, op, ok, width)


def _first_reading(gripper: Any, read_width: ReadWidth) -> GripperReport:
    try:
        return GripperReport(0, "read", True, float(read_width(gripper)))
    except Exception as exc:
        return GripperReport(0, "read", False, math.nan, _describe(exc))


def serve(
    gripper: Any,
    read_width: ReadWidth,
    cfg: GripperConfig,
    take: Callable[[], GripperCommand | None],
    publish: Callable[[GripperReport], None],
) -> None:
    """The worker loop: one reading at start, then execute commands until ``take`` gives None."""
    publish(_first_reading(gripper, read_width))
    while (cmd := take()) is not None:
        publish(execute(gripper, read_width, cmd, cfg))


class _LatestSlot:
    """A one-item mailbox: ``put`` replaces what is waiting, ``take`` blocks for the next item."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._item: GripperCommand | None = None
        self._closed = False

    def put(self, item: GripperCommand) -> None:
        with self._cv:
            self._item = item
            self._cv.notify()

    def take(self) -> GripperCommand | None:
        with self._cv:
            while self._item is None and not self._closed:
                self._cv.wait()
            if self._closed:
                return None
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()


class _Tracker:
    """The parent's view of the gripper: updated by reports, read by the control thread."""

    def __init__(self, cfg: GripperConfig, clock: Callable[[], float]) -> None:
        self._cfg = cfg
        self._clock = clock
        self._lock = threading.Lock()
        self._seq = 0
        self._done_seq = 0
        self._width = math.nan
        self._from = math.nan
        self._target: float | None = None
        self._t_sent = 0.0
        self._grasped: bool | None = None
        self._failed = 0
        self._errors = 0
        self._last_error: str | None = None
        self.ready = threading.Event()
        self.first: GripperReport | None = None

    def post(self, width: float, grasp: bool) -> GripperCommand:
        with self._lock:
            now = self._clock()
            self._from = self._estimate(now)
            self._seq += 1
            self._target = float(width)
            self._t_sent = now
            return GripperCommand(self._seq, float(width), bool(grasp))

    def report(self, rep: GripperReport) -> None:
        with self._lock:
            if math.isfinite(rep.width):
                self._width = rep.width
            if rep.error is not None:
                self._errors += 1
                self._last_error = rep.error
            elif rep.op == "grasp":
                self._grasped = rep.ok
                self._failed += not rep.ok
            if rep.seq >= self._done_seq:
                self._done_seq = rep.seq
            if rep.seq == self._seq:
                self._from = self._width
        if rep.error is not None:
            log.warning("gripper %s failed: %s", rep.op, rep.error)
        elif rep.op == "grasp" and not rep.ok:
            log.warning("gripper: the grasp held nothing (fingers at %.4f m)", rep.width)
        if rep.seq == 0 and not self.ready.is_set():
            self.first = rep
            self.ready.set()

    def _estimate(self, now: float) -> float:
        if self._done_seq >= self._seq or self._target is None or not math.isfinite(self._from):
            return self._width
        d = self._target - self._from
        step = self._cfg.speed * max(0.0, now - self._t_sent)
        return self._from + math.copysign(min(abs(d), step), d)

    def status(self) -> GripperStatus:
        with self._lock:
            busy = self._done_seq < self._seq
            return GripperStatus(
                width=self._estimate(self._clock()),
                measured=not busy,
                target=self._target,
                busy=busy,
                grasped=self._grasped,
                failed_grasps=self._failed,
                errors=self._errors,
                last_error=self._last_error,
            )


class GripperWorker:
    """Common front of the two workers: :meth:`command` and :meth:`status` never block."""

    _tracker: _Tracker

    def command(self, width: float, grasp: bool) -> None:
        raise NotImplementedError

    def status(self) -> GripperStatus:
        return self._tracker.status()

    def close(self) -> None:
        raise NotImplementedError

    def _wait_ready(self, timeout_s: float) -> None:
        if not self._tracker.ready.wait(timeout_s):
            self.close()
            raise RobotError(f"the gripper gave no reading within {timeout_s:.0f} s")
        first = self._tracker.first
        if first is not None and first.op == "open":
            self.close()
            raise RobotError(f"cannot connect to the gripper: {first.error}")


class ThreadGripperWorker(GripperWorker):
    """Runs :func:`serve` on a daemon thread (for libraries that release the GIL: franky)."""

    def __init__(
        self,
        gripper: Any,
        read_width: ReadWidth,
        cfg: GripperConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        start_timeout_s: float = 10.0,
        name: str = "franka-gripper",
    ) -> None:
        self._tracker = _Tracker(cfg, clock)
        self._slot = _LatestSlot()
        self._thread = start_thread(  # daemon: a finger move must not keep a finished client alive
            serve, args=(gripper, read_width, cfg, self._slot.take, self._tracker.report), name=name
        )
        self._wait_ready(start_timeout_s)

    def command(self, width: float, grasp: bool) -> None:
        self._slot.put(self._tracker.post(width, grasp))

    def close(self) -> None:
        self._slot.close()
        self._thread.join(timeout=5.0)


def _child_main(
    cmd_r: Any,
    rep_w: Any,
    gripper_factory: Callable[[str], Any],
    host: str,
    read_width: ReadWidth,
    cfg: GripperConfig,
) -> None:
    """Entry point of the gripper process: a command pump thread and the serve loop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's; it closes us
    demote_current_thread()  # spawned by a real-time thread, the process inherited its policy
    slot = _LatestSlot()

    def pump() -> None:
        while True:
            try:
                msg = cmd_r.recv()
            except (EOFError, OSError):  # the parent closed the pipe or died
                break
            if msg is None:
                break
            slot.put(msg)
        slot.close()

    start_thread(pump, name="franka-gripper-commands")
    try:
        gripper = gripper_factory(host)
    except Exception as exc:
        rep_w.send(GripperReport(0, "open", False, math.nan, _describe(exc)))
        return
    serve(gripper, read_width, cfg, slot.take, rep_w.send)


class ProcessGripperWorker(GripperWorker):
    """Runs :func:`serve` in a spawned child process (for libraries that hold the GIL).

    ``gripper_factory(host)`` is called in the child, so it must be picklable (a class or a
    module-level function, or a ``functools.partial`` of one).
    """

    def __init__(
        self,
        gripper_factory: Callable[[str], Any],
        host: str,
        read_width: ReadWidth,
        cfg: GripperConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        start_timeout_s: float = 30.0,
        name: str = "franka-gripper",
    ) -> None:
        self._tracker = _Tracker(cfg, clock)
        self._send_lock = threading.Lock()
        self._closed = False
        ctx = multiprocessing.get_context("spawn")
        cmd_r, self._cmd_w = ctx.Pipe(duplex=False)
        self._rep_r, rep_w = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=_child_main,
            args=(cmd_r, rep_w, gripper_factory, host, read_width, cfg),
            name=name,
            daemon=True,  # ended with the client
        )
        self._proc.start()
        cmd_r.close()
        rep_w.close()
        self._reader = start_thread(self._read_reports, name=f"{name}-reports")
        self._wait_ready(start_timeout_s)

    def _read_reports(self) -> None:
        while True:
            try:
                rep = self._rep_r.recv()
            except (EOFError, OSError):  # the child exited
                return
            self._tracker.report(rep)

    def command(self, width: float, grasp: bool) -> None:
        cmd = self._tracker.post(width, grasp)
        with self._send_lock:
            if self._closed:
                return
            try:
                self._cmd_w.send(cmd)  # a few hundred bytes; the child drains the pipe at once
            except OSError as exc:
                op = "grasp" if grasp else "move"
                self._tracker.report(GripperReport(cmd.seq, op, False, math.nan, str(exc)))

    def close(self) -> None:
        with self._send_lock:
            if self._closed:
                return
            self._closed = True
            with contextlib.suppress(OSError):
                self._cmd_w.send(None)
            self._cmd_w.close()
        self._proc.join(timeout=5.0)  # a running finger move finishes first
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=2.0)
        self._reader.join(timeout=2.0)
        self._rep_r.close()
