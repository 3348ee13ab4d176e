"""Threads the client starts, each off real-time priority: only the arm's control thread is real-time.

libfranka (0.21.2 ``robot_impl.cpp``; franky's ``Robot`` and panda-py's control loop) gives
the thread that creates the robot, or runs its control loop, the highest ``SCHED_FIFO``
priority, and Linux threads inherit their creator's policy. Every thread the client starts
after that (camera capture, frame encoding, the gripper worker and its process, the
mailbox's sender, fault-injection delay lines) would run at the control thread's
priority and compete with it for the CPU, which is how a busy workstation gets
``communication_constraints_violation``.

:func:`start_thread` is how the client starts a thread: the thread's first act is
:func:`demote_current_thread`: whatever policy it inherited other than ``SCHED_OTHER``
(``SCHED_FIFO``/``SCHED_RR`` from libfranka, and ``SCHED_BATCH`` or anything else a
launcher set) becomes ``SCHED_OTHER``, nice unchanged. Leaving a real-time policy, or
``SCHED_BATCH``, needs no privilege; ``SCHED_IDLE`` may (Linux checks ``RLIMIT_NICE``), and a
refusal there is logged and left alone (an idle thread takes no CPU from the control thread).
Treating every policy the same is also what lets the tests check this without privilege:
where a process may not set ``SCHED_FIFO``, the test fakes mark the robot's creating thread
with ``SCHED_BATCH``, which threads inherit the same way.

:func:`scheduling_policy` reads a thread's policy by its native id (for tests and
``csp-client``'s own check). On systems without ``os.sched_setscheduler`` (not
Linux) there is no real-time policy to inherit and both are no-ops.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from collections.abc import Callable
from typing import Any

__all__ = [
    "CLIENT_POLICY",
    "REALTIME_POLICIES",
    "demote_current_thread",
    "is_realtime",
    "make_thread",
    "scheduling_policy",
    "start_thread",
]

log = logging.getLogger(__name__)

_LINUX = sys.platform.startswith("linux")
#: The real-time policies (FIFO, round robin); empty where the OS has none.
REALTIME_POLICIES: frozenset[int] = frozenset({os.SCHED_FIFO, os.SCHED_RR}) if _LINUX else frozenset()
#: The policy every thread the client starts runs on (0 where the OS has none).
CLIENT_POLICY: int = os.SCHED_OTHER if _LINUX else 0


def scheduling_policy(native_id: int = 0) -> int:
    """The scheduling policy of the thread with this native id (0: the calling thread)."""
    if not _LINUX:
        return 0
    return os.sched_getscheduler(native_id)


def is_realtime(native_id: int = 0) -> bool:
    return scheduling_policy(native_id) in REALTIME_POLICIES


def demote_current_thread() -> bool:
    """Put the calling thread on ``SCHED_OTHER`` if it inherited any other policy.

    Returns True when it changed. Linux applies ``sched_setscheduler(0, ...)`` to the calling
    thread only, not to the whole process.
    """
    if not _LINUX:
        return False
    policy = os.sched_getscheduler(0)
    if policy == CLIENT_POLICY:
        return False
    try:
        os.sched_setscheduler(0, CLIENT_POLICY, os.sched_param(0))
    except PermissionError:  # SCHED_IDLE under RLIMIT_NICE: it cannot compete anyway
        log.warning(
            "thread %s stays on scheduling policy %d (not allowed to leave it)",
            threading.current_thread().name,
            policy,
        )
        return False
    return True


def _demoted(target: Callable[..., Any]) -> Callable[..., Any]:
    def run(*args: Any, **kwargs: Any) -> Any:
        demote_current_thread()
        return target(*args, **kwargs)

    return run


def start_thread(
    target: Callable[..., Any], *, name: str, args: tuple[Any, ...] = (), daemon: bool = True
) -> threading.Thread:
    """Start ``target(*args)`` on a new thread that first leaves any real-time policy."""
    thread = threading.Thread(target=_demoted(target), args=args, name=name, daemon=daemon)
    thread.start()
    return thread


def make_thread(
    target: Callable[..., Any], *, name: str, args: tuple[Any, ...] = (), daemon: bool = True
) -> threading.Thread:
    """Like :func:`start_thread`, not started (for classes that start their thread later)."""
    return threading.Thread(target=_demoted(target), args=args, name=name, daemon=daemon)
