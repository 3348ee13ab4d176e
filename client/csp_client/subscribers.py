"""Subscribers: what watches an episode while the control loop runs it.

As in openpi's runtime (``Subscriber.on_episode_start / on_step / on_episode_end``), the
loop does not keep counters or recordings itself: it tells each subscriber what happened,
and each keeps what it needs. :class:`EpisodeCounters` (always attached) makes the
per-episode counts of :class:`~csp_client.results.EpisodeResult`; :class:`Recording` feeds
an :class:`~csp_client.recorder.EpisodeRecorder`; :class:`OnTick` wraps a function.

Subscribers run on the control thread: they must be quick and never block. The loop reuses
one :class:`Tick` object for every tick, so a subscriber copies what it keeps from it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from .messages import Chunk, Reply, Stage, Ticket
from .recorder import EpisodeRecorder
from .results import EpisodeResult
from .robots.base import StepResult
from .scheduler import Verdict

__all__ = ["EpisodeCounters", "EpisodeStart", "OnTick", "Recording", "Subscriber", "Tick"]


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
    #: The safety filter's state after this tick: no valid action / watchdog engaged.
    starved: bool = False
    watchdog: bool = False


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
            {**attrs, "starvation_ticks": result.starvation_ticks, "merge": self.merge}
        )


class OnTick(Subscriber):
    """Call ``fn(tick)`` after every command (tests, benchmarks, a live plot)."""

    def __init__(self, fn: Callable[[Tick], None]) -> None:
        self.fn = fn

    def on_tick(self, tick: Tick) -> None:
        self.fn(tick)
