"""The small thread pool that decodes images and embeds new instructions, shared fairly.

Why not a bare ``ThreadPoolExecutor``: its queue is first-come first-served, so one robot
sending four expensive frames holds every worker and queues every other camera robot behind
them (four inflate bombs once blocked every camera robot for 25 s). Here each robot (the key
the caller gives: its session or connection) has a share:

* at most ``per_robot`` of its jobs are queued or running at once; past that its new ones are
  refused ``RESOURCE_EXHAUSTED`` at once, and other robots are not affected;
* at most ``per_robot_running`` of its jobs run at once (default: all workers but one), so a
  worker is always left for the others;
* free workers take the waiting robots in turn (round robin: a robot joins the ring at its
  end and goes back there each time one of its jobs starts), not the oldest job first, so a
  genuine frame waits for the jobs already running and at most one more of each robot;
* at most ``max_pending`` jobs are held in all (``RESOURCE_EXHAUSTED`` past it).

A job counts against its robot until its thread has finished with it, even when the caller
has gone (a cancelled request cannot free a worker that is still busy). All bookkeeping runs
on the event loop: no locks.
"""

from __future__ import annotations

import asyncio
from collections import OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from csp_server.errors import ServeError

__all__ = ["DecodePool"]


@dataclass
class _Job:
    fn: Callable[..., Any]
    args: tuple[Any, ...]
    done: asyncio.Future[Any]


@dataclass
class _Robot:
    queued: deque[_Job] = field(default_factory=deque)
    running: int = 0

    @property
    def held(self) -> int:
        return len(self.queued) + self.running


class DecodePool:
    """Fair, bounded offloading of CPU work from the event loop (module doc)."""

    def __init__(
        self,
        workers: int,
        *,
        max_pending: int = 256,
        per_robot: int = 8,
        per_robot_running: int = 0,
    ) -> None:
        if workers < 1 or per_robot < 1:
            raise ValueError("workers and per_robot must be >= 1")
        self.workers = workers
        self.max_pending = max_pending
        self.per_robot = per_robot
        self.per_robot_running = per_robot_running or max(1, workers - 1)
        self._robots: OrderedDict[str, _Robot] = OrderedDict()  # robots holding jobs, in turn order
        self._running = 0
        self._held = 0
        self._executor: ThreadPoolExecutor | None = None

    @property
    def held(self) -> int:
        """Jobs queued or running now, over all robots."""
        return self._held

    def held_by(self, robot: str) -> int:
        r = self._robots.get(robot)
        return 0 if r is None else r.held

    async def run(self, robot: str, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` on a worker, in ``robot``'s share; its result or exception."""
        if self._held >= self.max_pending:
            raise ServeError(
                "RESOURCE_EXHAUSTED",
                f"{self._held} requests are waiting to be decoded or embedded; retry later",
            )
        r = self._robots.get(robot)
        if r is None:
            r = self._robots[robot] = _Robot()
        if r.held >= self.per_robot:
            raise ServeError(
                "RESOURCE_EXHAUSTED",
                f"this robot already has {r.held} frames waiting to be decoded (at most {self.per_robot}); "
                "retry later",
            )
        job = _Job(fn, args, asyncio.get_running_loop().create_future())
        r.queued.append(job)
        self._held += 1
        self._dispatch()
        try:
            return await job.done
        finally:
            if job in r.queued:  # its caller has gone before a worker took it: never run it
                r.queued.remove(job)
                self._release(robot, r)
            # an exception's traceback holds this frame: without this, frame -> job -> its future
            # -> the exception -> frame was a cycle that kept a refused request's message alive
            del job

    def _release(self, robot: str, r: _Robot) -> None:
        self._held -= 1
        if r.held == 0:
            del self._robots[robot]

    def _dispatch(self) -> None:
        """Hand waiting jobs to free workers, robots in turn."""
        while self._running < self.workers:
            pick = next(
                (
                    (name, r)
                    for name, r in self._robots.items()
                    if r.queued and r.running < self.per_robot_running
                ),
                None,
            )
            if pick is None:
                return
            name, r = pick
            self._robots.move_to_end(name)  # next time, the others first
            job = r.queued.popleft()
            r.running += 1
            self._running += 1
            if self._executor is None:
                self._executor = ThreadPoolExecutor(self.workers, thread_name_prefix="csp-decode")
            fut = asyncio.get_running_loop().run_in_executor(self._executor, job.fn, *job.args)
            fut.add_done_callback(lambda f, name=name, r=r, job=job: self._finished(name, r, job, f))

    def _finished(self, name: str, r: _Robot, job: _Job, fut: asyncio.Future[Any]) -> None:
        r.running -= 1
        self._running -= 1
        self._release(name, r)
        if not job.done.done():
            if fut.cancelled():
                job.done.cancel()
            elif (exc := fut.exception()) is not None:
                job.done.set_exception(exc)
            else:
                job.done.set_result(fut.result())
        self._dispatch()

    def close(self) -> None:
        """Stop the threads without waiting (their current job ends first)."""
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None
