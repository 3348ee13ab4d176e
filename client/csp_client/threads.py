"""Threads the client starts, each off real-time priority: only the arm's control thread is real-time.

libfranka (0.21.2 ``robot_impl.cpp``; franky's ``Robot`` and panda-py's control loop) gives
the thread that creates the robot, or runs its control loop, the highest ``SCHED_FIFO``
priority, and Linux threads inherit their creator's policy. Every thread the client starts
after that (camera capture, frame encoding, the gripper worker and its process, the
mailbox's sender, fault-injection delay lines) would run at the control thread's
priority and compete with it for the CPU, which is how a busy workstation gets
``communication_constraints_violation``.

:func:`start_thread` is how the client starts a thread: the thread's first act is
:func:`demote_current_thread` (``SCHED_OTHER``, nice unchanged). Lowering one's own policy
needs no privilege. :func:`scheduling_policy` reads a thread's policy by its native id (for
tests and ``csp-client``'s own check). On systems without ``os.sched_setscheduler`` (not
Linux) there is no real-time policy to inherit and both are no-ops.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable
from typing import Any

__all__ = ["REALTIME_POLICIES", "demote_current_thread", "is_realtime", "scheduling_policy", "start_thread"]

_LINUX = sys.platform.startswith("linux")
#: The real-time policies (FIFO, round robin); empty where the OS has none.
REALTIME_POLICIES: frozenset[int] = frozenset({os.SCHED_FIFO, os.SCHED_RR}) if _LINUX else frozenset()


def scheduling_policy(native_id: int = 0) -> int:
    """The scheduling policy of the thread with this native id (0: the calling thread)."""
    if not _LINUX:
        return 0
    return os.sched_getscheduler(native_id)


def is_realtime(native_id: int = 0) -> bool:
    return scheduling_policy(native_id) in REALTIME_POLICIES


def demote_current_thread() -> bool:
    """Put the calling thread on ``SCHED_OTHER`` if it inherited a real-time policy.

    Returns True when it was real-time. Linux applies ``sched_setscheduler(0, ...)`` to the
    calling thread only, not to the whole process.
    """
    if not _LINUX or os.sched_getscheduler(0) not in REALTIME_POLICIES:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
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
