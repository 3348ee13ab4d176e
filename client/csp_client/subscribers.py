"""Subscribers: what watches an episode while the control loop runs it.

As in openpi's runtime (``Subscriber.on_episode_start / on_step / on_episode_end``), the
loop does not keep counters or recordings itself: it tells each subscriber what happened,
and each keeps what it needs. :class:`EpisodeCounters` (always attached) makes the
per-episode counts of :class:`~csp_client.results.EpisodeResult`; :class:`Recording` feeds
an :class:`~csp_client.recorder.EpisodeRecorder`; :class:`RerunLogging` feeds Rerun
(``--rerun``); :class:`OnTick` wraps a function.

Subscribers run on the control thread: they must be quick and never block. The loop reuses
one :class:`Tick` object for every tick, so a subscriber copies what it keeps from it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .messages import Chunk, Reply, Stage, Ticket
from .recorder import EpisodeRecorder
from .results import EpisodeResult
from .robots.base import StepResult
from .scheduler import Verdict

__all__ = ["EpisodeCounters", "EpisodeStart", "OnTick", "Recording", "RerunLogging", "Subscriber", "Tick"]


@dataclass(frozen=True)
class EpisodeStart:
    seed: int
    instruction: str


@dataclass
class Tick:
    """One executed tick, as the loop saw it (one object, overwritten every tick)."""

    index: int = 0
    #: Tick start on the client's monotonic clock, and the same from the episode's first tick.
    now: float = 0.0
    t_rel: float = 0.0
    #: The observation the command was decided on.
    obs: Mapping[str, np.ndarray] = field(default_factory=dict)
    #: ``robot.state()`` before the command, when a subscriber ``wants_state``.
    state: np.ndarray | None = None
    #: The plan's action (None: starvation) and the command sent after the safety filter.
    planned: np.ndarray | None = None
    cmd: np.ndarray = field(default_factory=lambda: np.zeros(0))
    step: StepResult = field(default_factory=StepResult)
    #: The safety filter's state after this tick: no valid action / watchdog engaged / a
    #: limit changed the planned action.
    starved: bool = False
    watchdog: bool = False
    clamped: bool = False
    #: The cameras at this tick: every frame stale (the loop decelerates as on starvation),
    #: or a camera in error (the plan was dropped: a safe stop until it is back).
    cameras_stale: bool = False
    camera_error: bool = False


class Subscriber:
    """Override what you need; every hook is optional (see module doc)."""

    #: Whether the loop should read ``robot.state()`` each tick for :attr:`Tick.state`.
    wants_state = False

    def on_episode_start(self, start: EpisodeStart) -> None:
        """The robot has been reset; nothing has been requested yet."""

    def on_request(self, ticket: Ticket) -> None:
        """An observation went to the mailbox."""

    def on_reply(self, reply: Reply, tick: int, verdict: Verdict) -> None:
        """A reply was taken from the mailbox when ``tick`` was next; what the scheduler did."""

    def on_lost(self, ticket: Ticket) -> None:
        """A request went unanswered too long and is presumed lost (it will be retried)."""

    def on_link_down(self, tick: int) -> None:
        """The link went down (or silent): the plan was dropped."""

    def on_tick(self, tick: Tick) -> None:
        """A command was sent to the robot."""

    def on_episode_end(self, result: EpisodeResult) -> None:
        """The robot is stopped; ``result`` has its steps and outcome; add to it."""


class EpisodeCounters(Subscriber):
    """The per-episode counts of :class:`EpisodeResult`, counted as they happen."""

    def on_episode_start(self, start: EpisodeStart) -> None:
        self.starvation_ticks = 0
        self.watchdog_trips = 0
        self.link_downs = 0
        self.chunks_accepted = 0
        self.chunks_rejected = 0
        self.requests = 0
        self.retries = 0
        self.latencies_ms: list[float] = []
        self.coarse_latencies_ms: list[float] = []
        self.stale_ticks = 0
        self.camera_error_ticks = 0
        self.recoveries = 0
        self._watchdog = False

    def on_request(self, ticket: Ticket) -> None:
        self.requests += 1

    def on_reply(self, reply: Reply, tick: int, verdict: Verdict) -> None:
        if not isinstance(reply, Chunk):
            return
        if verdict is Verdict.MERGED:
            self.chunks_accepted += 1
        elif verdict.rejected:
            self.chunks_rejected += 1
        if verdict is Verdict.FOREIGN:
            return  # an answer to another episode: its latency is not this episode's
        lat = reply.latency_s
        if math.isfinite(lat):
            into = self.coarse_latencies_ms if reply.stage == Stage.COARSE else self.latencies_ms
            into.append(1000.0 * lat)

    def on_lost(self, ticket: Ticket) -> None:
        self.retries += 1

    def on_link_down(self, tick: int) -> None:
        self.link_downs += 1

    def on_tick(self, tick: Tick) -> None:
        self.starvation_ticks += tick.starved
        self.watchdog_trips += tick.watchdog and not self._watchdog
        self._watchdog = tick.watchdog
        self.stale_ticks += tick.cameras_stale
        self.camera_error_ticks += tick.camera_error
        self.recoveries += tick.step.recovered

    def on_episode_end(self, result: EpisodeResult) -> None:
        result.starvation_ticks = self.starvation_ticks
        result.watchdog_trips = self.watchdog_trips
        result.link_downs = self.link_downs
        result.chunks_accepted = self.chunks_accepted
        result.chunks_rejected = self.chunks_rejected
        result.requests = self.requests
        result.retries = self.retries
        result.latencies_ms = self.latencies_ms
        result.coarse_latencies_ms = self.coarse_latencies_ms
        result.stale_ticks = self.stale_ticks
        result.camera_error_ticks = self.camera_error_ticks
        result.recoveries = self.recoveries


class Recording(Subscriber):
    """Feed an :class:`EpisodeRecorder`; the finished record goes into ``result.record``."""

    wants_state = True

    def __init__(self, recorder: EpisodeRecorder, merge: str = "") -> None:
        self.recorder = recorder
        self.merge = merge

    def on_episode_start(self, start: EpisodeStart) -> None:
        self.recorder.begin({"seed": start.seed, "instruction": start.instruction})

    def on_reply(self, reply: Reply, tick: int, verdict: Verdict) -> None:
        if isinstance(reply, Chunk):
            self.recorder.chunk(reply, tick, bool(verdict))

    def on_tick(self, tick: Tick) -> None:
        step = tick.step
        self.recorder.tick(tick.obs, tick.state, tick.planned, tick.cmd, step.reward, step.done, tick.t_rel)

    def on_episode_end(self, result: EpisodeResult) -> None:
        attrs = {"success": result.success, "steps": result.steps, "interrupted": result.interrupted}
        result.record = self.recorder.end(
            {
                **attrs,
                "starvation_ticks": result.starvation_ticks,
                "merge": self.merge,
                # the arm's sticky fault ("" when none) and why, and its automatic recoveries
                "fault": result.fault or "",
                "error": result.error or "",
                "recoveries": result.recoveries,
            }
        )


class RerunLogging(Subscriber):
    """Log the run to Rerun (``csp-client --rerun``) through a
    :class:`csp_core.formats.rerun_log.RerunLog`: every tick (commanded and planned actions,
    camera frames, starvation, safety clamps, the end effector), every chunk (its actions over
    the ticks it covers, stage, latency, request id) and every merge seam.

    Each call only appends to the log's queue (its own thread encodes and sends), so the
    control loop never waits on logging. What the queue keeps is copied here when the loop
    reuses it (the command and plan buffers); camera frames and received chunks are
    read-only and go as they are. Ticks count on across episodes (one timeline per run).
    """

    def __init__(self, log: Any, image_keys: Sequence[str] = ()) -> None:
        self.log = log
        self.image_keys = tuple(image_keys)
        self._offset = 0
        self._last = -1

    def on_episode_start(self, start: EpisodeStart) -> None:
        self.log.event(self._offset, f"episode (seed {start.seed}): {start.instruction!r}")

    def on_reply(self, reply: Reply, tick: int, verdict: Verdict) -> None:
        t = self._offset + tick
        if isinstance(reply, Chunk):
            lat = reply.latency_s
            self.log.chunk(
                t,
                self._offset + int(reply.start_tick),
                reply.actions,
                stage=Stage(reply.stage).name,
                latency_ms=1000.0 * lat if math.isfinite(lat) else None,
                request_id=int(reply.request_id),
                accepted=bool(verdict),
            )
            if verdict is Verdict.MERGED:
                self.log.seam(t)
        else:
            self.log.event(t, f"error for request {reply.request_id}: {reply.code} {reply.message}", "WARN")

    def on_link_down(self, tick: int) -> None:
        self.log.event(self._offset + tick, "link down: plan dropped", "WARN")

    def on_tick(self, tick: Tick) -> None:
        obs = tick.obs
        ee = obs.get("robot0_eef_pos")
        images = {k: obs[k] for k in self.image_keys if k in obs}
        self._last = tick.index
        self.log.tick(
            self._offset + tick.index,
            t=tick.now,
            commanded=tick.cmd.copy(),
            planned=None if tick.planned is None else np.array(tick.planned, dtype=np.float64),
            images=images or None,
            starved=tick.starved,
            clamped=tick.clamped,
            ee_pos=None if ee is None else np.array(ee, dtype=np.float64),
        )
        if tick.camera_error:
            self.log.event(self._offset + tick.index, "camera error: safe stop", "WARN")

    def on_episode_end(self, result: EpisodeResult) -> None:
        end = self._offset + max(self._last, 0)
        outcome = (
            "success" if result.success else ("error: " + result.error if result.error else "no success")
        )
        self.log.event(end, f"episode end (seed {result.seed}): {outcome}, {result.steps} steps")
        self._offset = end + 1
        self._last = -1

    def close(self) -> None:
        self.log.close()


class OnTick(Subscriber):
    """Call ``fn(tick)`` after every command (tests, benchmarks, a live plot)."""

    def __init__(self, fn: Callable[[Tick], None]) -> None:
        self.fn = fn

    def on_tick(self, tick: Tick) -> None:
        self.fn(tick)
