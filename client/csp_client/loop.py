"""The control loop: one thread, one tick per control period, no network I/O.

Each tick (period ``1 / spec.control_hz``, deadline-scheduled on the monotonic clock):

1. take every reply the transport has received (non-blocking ``poll``) and merge it;
2. if the plan is running low, hand the current observation to the transport
   (non-blocking ``request``; encoding and sending happen on the transport's thread);
3. look up the plan's action for this tick (``None`` = starvation), pass it through the
   safety filter (limits, workspace, watchdog, smooth deceleration when starving);
4. send the command to the robot, record the tick, sleep until the next deadline.

When the link goes down (the transport says so, or a request stays unanswered for
``link_timeout_s``) the plan is dropped: executing a stale open-loop plan while blind is
what the watchdog is there to prevent, so the robot decelerates to zero twist at once.

An episode starts only after the first chunk has arrived (the warm-up request at tick 0
is allowed ``first_chunk_timeout_s``), so server start-up never counts as starvation.
The loop allocates nothing per tick on its hot path beyond what the robot's ``observe``
returns; timing and counts go into preallocated arrays.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .merges import Merge, make_merge
from .messages import Chunk, PolicySpec
from .recorder import EpisodeRecord, EpisodeRecorder
from .robots.base import Robot, StepResult
from .safety import SafetyConfig, SafetyFilter
from .scheduler import ChunkScheduler
from .transport import PolicyTransport

__all__ = ["ControlLoop", "EpisodeResult", "LoopConfig", "LoopError", "RunSummary", "summarize"]


class LoopError(RuntimeError):
    """The episode could not run (no first chunk, a robot error)."""


@dataclass
class LoopConfig:
    """Knobs of the loop; defaults are what ``csp-client`` uses."""

    merge: str = "spectral"
    threshold: int | None = None  # ticks; None = from measured latency
    margin_ticks: int = 1
    coarse_first: bool = False
    first_chunk_timeout_s: float = 15.0
    link_timeout_s: float = 1.0
    max_steps: int | None = None
    instruction: str = ""
    #: Sleep until this long before each deadline, then spin (0 = plain sleep).
    spin_s: float = 0.0
    crossfade_width: int | None = None
    ensemble_m: float = 0.01
    spectral_high_gain: float = 0.0
    initial_latency_s: float = 0.05


@dataclass
class EpisodeResult:
    seed: int
    steps: int = 0
    success: bool = False
    failure: bool = False
    interrupted: bool = False
    starvation_ticks: int = 0
    watchdog_trips: int = 0
    link_downs: int = 0
    period_error_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    work_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    latencies_ms: list[float] = field(default_factory=list)
    coarse_latencies_ms: list[float] = field(default_factory=list)
    chunks_accepted: int = 0
    chunks_rejected: int = 0
    requests: int = 0
    retries: int = 0
    precision_error: float = math.nan
    record: EpisodeRecord | None = None

    def as_dict(self) -> dict[str, Any]:
        pe = np.abs(self.period_error_ms)
        return {
            "seed": self.seed,
            "steps": self.steps,
            "success": self.success,
            "failure": self.failure,
            "interrupted": self.interrupted,
            "starvation_ticks": self.starvation_ticks,
            "watchdog_trips": self.watchdog_trips,
            "link_downs": self.link_downs,
            "chunks_accepted": self.chunks_accepted,
            "chunks_rejected": self.chunks_rejected,
            "requests": self.requests,
            "retries": self.retries,
            "loop_jitter_p99_ms": float(np.percentile(pe, 99)) if pe.size else None,
            "precision_error": self.precision_error if math.isfinite(self.precision_error) else None,
        }


TickHook = Callable[[int, float, np.ndarray], None]


class ControlLoop:
    """Drive ``robot`` from ``transport`` (see module doc). Reusable across episodes.

    Args:
        robot: the robot.
        transport: a connected transport.
        spec: the spec ``transport.connect`` returned.
        config: loop settings.
        safety: safety limits (defaults: :class:`SafetyConfig`, workspace from the robot).
        recorder: records each episode when given.
        stop: set it (e.g. from a signal handler) to end the episode at the next tick.
        tick_hook: called after each command is sent, ``hook(tick, t_monotonic, cmd)``.
    """

    def __init__(
        self,
        robot: Robot,
        transport: PolicyTransport,
        spec: PolicySpec,
        config: LoopConfig | None = None,
        *,
        safety: SafetyConfig | None = None,
        recorder: EpisodeRecorder | None = None,
        stop: threading.Event | None = None,
        tick_hook: TickHook | None = None,
    ) -> None:
        self.robot = robot
        self.transport = transport
        self.spec = spec
        self.config = config or LoopConfig()
        if robot.action_dim != spec.action_dim:
            raise LoopError(f"robot takes {robot.action_dim}-D actions, the policy gives {spec.action_dim}-D")
        if safety is None:
            ws = robot.workspace
            safety = SafetyConfig(
                workspace_low=None if ws is None else ws[0], workspace_high=None if ws is None else ws[1]
            )
        self.safety = SafetyFilter(safety, spec.dt, spec.action_dim)
        self.merge: Merge = make_merge(
            self.config.merge,
            dims=spec.dct_dims,
            split=spec.split,
            chunk=spec.chunk,
            crossfade_width=self.config.crossfade_width,
            ensemble_m=self.config.ensemble_m,
            high_gain=self.config.spectral_high_gain,
        )
        self.scheduler = ChunkScheduler(
            spec,
            self.merge,
            threshold=self.config.threshold,
            margin_ticks=self.config.margin_ticks,
            initial_latency_s=self.config.initial_latency_s,
            use_coarse=self.config.coarse_first and spec.coarse_available,
        )
        self.recorder = recorder
        self.stop = stop or threading.Event()
        self.tick_hook = tick_hook
        self._coarse = self.config.coarse_first and spec.coarse_available

    # ------------------------------------------------------------------ helpers
    def _policy_obs(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The observation entries the policy asked for (plus private ``_`` keys)."""
        keys = self.spec.obs_keys
        if not keys:
            return dict(obs)
        out = {k: obs[k] for k in keys if k in obs}
        for k, v in obs.items():
            if k.startswith("_"):
                out[k] = v
        return out

    def check_instruction(self, instruction: str) -> None:
        """Refuse, before anything moves, an instruction the policy does not know."""
        known = self.spec.instructions
        if not known or not instruction:
            return

        def norm(t: str) -> str:
            return " ".join(t.strip().rstrip(".").lower().split())

        if norm(instruction) not in {norm(k) for k in known}:
            raise LoopError(
                f"the policy does not know the instruction {instruction!r}; it knows "
                f"{', '.join(map(repr, known))} (pass one with --instruction)"
            )

    def check_observation(self, obs: Mapping[str, np.ndarray]) -> None:
        missing = [k for k in self.spec.obs_keys if k not in obs]
        if missing:
            raise LoopError(
                f"the robot provides no observation {', '.join(map(repr, missing))} that the policy needs "
                f"(it has: {', '.join(sorted(k for k in obs if not k.startswith('_')))})"
            )

    def _drain(self, tick: int, now: float) -> None:
        sched, rec = self.scheduler, self.recorder
        while True:
            reply = self.transport.poll()
            if reply is None:
                return
            self._unanswered_since = None  # any reply proves the link alive
            accepted = sched.on_reply(reply, tick, now)
            if rec is not None and isinstance(reply, Chunk):
                rec.chunk(reply, tick, accepted)

    def _request(self, obs: Mapping[str, np.ndarray], tick: int, instruction: str, now: float) -> None:
        rid = self.transport.request(
            self._policy_obs(obs), tick, instruction=instruction, coarse_first=self._coarse
        )
        self.scheduler.on_request(rid, tick, now)
        self._requests += 1
        if self._unanswered_since is None:
            self._unanswered_since = now

    def _wait_first_chunk(self, obs: Mapping[str, np.ndarray], instruction: str) -> None:
        now = time.monotonic()
        self._request(obs, 0, instruction, now)
        deadline = now + self.config.first_chunk_timeout_s
        retry_every = 0.5
        retry_at = now + retry_every
        while self.scheduler.action(0) is None:
            if self.stop.is_set():
                return
            now = time.monotonic()
            if now > deadline:
                last = self.scheduler.stats.last_error
                raise LoopError(
                    f"no action chunk from the server within {self.config.first_chunk_timeout_s:g} s"
                    + (f"; it answered {last}" if last else "")
                )
            if now > retry_at:  # the first request may have been lost (or sent before the link was up)
                self._request(obs, 0, instruction, now)
                retry_every = min(2 * retry_every, 4.0)
                retry_at = now + retry_every
            self._drain(0, now)
            time.sleep(0.001)

    # ----------------------------------------------------------------- episode
    def run_episode(self, seed: int, instruction: str | None = None) -> EpisodeResult:
        cfg, spec = self.config, self.spec
        robot, sched, safety = self.robot, self.scheduler, self.safety
        instr = (
            instruction
            or cfg.instruction
            or robot.instruction
            or (spec.instructions[0] if spec.instructions else "")
        )
        max_steps = cfg.max_steps or robot.max_steps or 10 * spec.chunk
        result = EpisodeResult(seed=seed)
        period_err = np.zeros(max_steps)
        work = np.zeros(max_steps)
        dt = spec.dt
        self.check_instruction(instr)
        obs = robot.reset(seed)
        self.check_observation(obs)
        sched.reset()
        self._requests = 0
        self._unanswered_since: float | None = None
        retries0 = sched.stats.retries
        accepted0 = sched.stats.accepted
        rejected0 = sched.stats.stale + sched.stats.out_of_order + sched.stats.invalid
        lat0, clat0 = len(sched.stats.latencies_ms), len(sched.stats.coarse_latencies_ms)
        starved0, trips0 = safety.stats.starved, safety.stats.watchdog_trips
        rec = self.recorder
        if rec is not None:
            rec.begin({"seed": seed, "instruction": instr})
        step: StepResult | None = None
        link_up = True
        tick = 0
        try:
            self._wait_first_chunk(obs, instr)
            gripper0 = sched.action(0)
            t0 = time.monotonic()
            safety.reset(t0, gripper=None if gripper0 is None else float(gripper0[6]))
            next_deadline = t0
            last_start = t0
            while tick < max_steps:
                if self.stop.is_set():
                    result.interrupted = True
                    break
                now = time.monotonic()
                if tick:
                    period_err[tick - 1] = 1000.0 * (now - last_start - dt)
                last_start = now
                self._drain(tick, now)
                # link health: a dead link means the plan is stale, stop executing it
                waited = 0.0 if self._unanswered_since is None else now - self._unanswered_since
                healthy = self.transport.connected and waited < max(
                    cfg.link_timeout_s, 2.5 * sched.retry_after
                )
                if not healthy and link_up:
                    result.link_downs += 1
                    sched.clear()
                    self._unanswered_since = None
                link_up = healthy
                if sched.should_request(tick, now):
                    self._request(obs, tick, instr, now)
                planned = sched.action(tick)
                state = robot.state() if rec is not None else None
                cmd = safety.step(planned, robot.eef_pos(obs), now)
                sched.record_executed(tick, cmd)
                step = robot.apply(cmd)
                if self.tick_hook is not None:
                    self.tick_hook(tick, now, cmd)
                if rec is not None:
                    rec.tick(obs, state, planned, cmd, step.reward, step.done, now - t0)
                obs = robot.observe()
                work[tick] = 1000.0 * (time.monotonic() - now)
                tick += 1
                if step.done:
                    break
                next_deadline += dt
                now = time.monotonic()
                if now - next_deadline > dt:  # more than a period late: re-anchor, do not burst
                    next_deadline = now
                self._sleep_until(next_deadline)
        finally:
            try:
                safety.zero()
                robot.stop()
            finally:
                robot.end_episode(step)
        result.steps = tick
        if step is not None:
            result.success = bool(step.success)
            result.failure = bool(step.failure)
            result.precision_error = float(step.info.get("precision_error", math.nan))
        result.period_error_ms = period_err[: max(0, tick - 1)].copy()
        result.work_ms = work[:tick].copy()
        result.starvation_ticks = safety.stats.starved - starved0
        result.watchdog_trips = safety.stats.watchdog_trips - trips0
        result.latencies_ms = sched.stats.latencies_ms[lat0:]
        result.coarse_latencies_ms = sched.stats.coarse_latencies_ms[clat0:]
        result.chunks_accepted = sched.stats.accepted - accepted0
        result.chunks_rejected = (
            sched.stats.stale + sched.stats.out_of_order + sched.stats.invalid - rejected0
        )
        result.requests = self._requests
        result.retries = sched.stats.retries - retries0
        if rec is not None:
            result.record = rec.end(
                {
                    "success": result.success,
                    "steps": result.steps,
                    "starvation_ticks": result.starvation_ticks,
                    "merge": self.merge.describe(),
                    "interrupted": result.interrupted,
                }
            )
        return result

    def _sleep_until(self, deadline: float) -> None:
        spin = self.config.spin_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            if left > spin:
                if self.stop.wait(left - spin) and self.stop.is_set():
                    return
            elif spin > 0:
                while time.monotonic() < deadline:
                    pass
                return


@dataclass
class RunSummary:
    """What ``csp-client --json`` prints (CONTRACTS §2 keys first)."""

    episodes: int
    success_rate: float
    control_hz: float
    starvation_ticks: int
    loop_jitter_p99_ms: float | None
    chunk_latency_ms_p50: float | None
    chunk_latency_ms_p99: float | None
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = {
            "episodes": self.episodes,
            "success_rate": self.success_rate,
            "control_hz": self.control_hz,
            "starvation_ticks": self.starvation_ticks,
            "loop_jitter_p99_ms": self.loop_jitter_p99_ms,
            "chunk_latency_ms_p50": self.chunk_latency_ms_p50,
            "chunk_latency_ms_p99": self.chunk_latency_ms_p99,
        }
        d.update(self.extra)
        return d


def _pct(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if values.size else None


def summarize(results: list[EpisodeResult], spec: PolicySpec, **extra: Any) -> RunSummary:
    """Aggregate episodes: jitter = |period - 1/hz| over all ticks, latency over all FINAL chunks."""
    pe = np.abs(np.concatenate([r.period_error_ms for r in results])) if results else np.zeros(0)
    lat = np.asarray([x for r in results for x in r.latencies_ms], dtype=np.float64)
    work = np.concatenate([r.work_ms for r in results]) if results else np.zeros(0)
    done = [r for r in results if not r.interrupted or r.steps]
    n = len(done)
    return RunSummary(
        episodes=n,
        success_rate=(sum(r.success for r in done) / n) if n else 0.0,
        control_hz=spec.control_hz,
        starvation_ticks=int(sum(r.starvation_ticks for r in results)),
        loop_jitter_p99_ms=_pct(pe, 99),
        chunk_latency_ms_p50=_pct(lat, 50),
        chunk_latency_ms_p99=_pct(lat, 99),
        extra={
            "loop_jitter_p50_ms": _pct(pe, 50),
            "loop_work_ms_p99": _pct(work, 99),
            "chunks": int(sum(r.chunks_accepted for r in results)),
            "chunks_rejected": int(sum(r.chunks_rejected for r in results)),
            "requests": int(sum(r.requests for r in results)),
            "retries": int(sum(r.retries for r in results)),
            "watchdog_trips": int(sum(r.watchdog_trips for r in results)),
            "link_downs": int(sum(r.link_downs for r in results)),
            "steps": int(sum(r.steps for r in results)),
            "interrupted": any(r.interrupted for r in results),
            **extra,
        },
    )
