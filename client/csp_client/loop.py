"""The control loop: one thread, one tick per control period, no network I/O.

Each tick (period ``1 / spec.control_hz``, deadline-scheduled on the monotonic clock):

1. take every reply the mailbox has received (non-blocking ``poll``) and merge it;
2. check the link (the mailbox says it is down, or a request went unanswered too long);
3. if the plan is running low, hand the current observation to the mailbox (non-blocking
   ``request``; encoding and sending happen on the mailbox's sender thread);
4. look up the plan's action for this tick (``None`` = starvation), pass it through the
   safety filter (limits, workspace, watchdog, smooth deceleration when starving), send the
   command to the robot, tell the subscribers, take the next observation;
5. sleep until the next deadline.

When the link goes down the plan is dropped: executing a stale open-loop plan while blind
is what the watchdog is there to prevent, so the robot decelerates to zero twist at once.

An episode starts only after the first chunk has arrived (the warm-up request at tick 0
is allowed ``first_chunk_timeout_s``; it is asked again at once whenever the link comes
back), so server start-up never counts as starvation. A server that stays silent longer
than that, at the start or with the plan run dry mid-episode, ends the episode failed with
the reason in :attr:`EpisodeResult.error`; the robot is stopped and the caller goes on with
the next episode. When the link comes back mid-episode, the requests lost with it are
forgotten and the current observation is sent at the next tick.

**Cameras.** With a :class:`~csp_client.cameras.CameraRig` the robot supplies the
proprioception and the rig the image keys: right after each ``observe`` the loop takes the
rig's snapshot (never blocking) and puts each key's newest frame under that key. A request
goes out only when every frame is fresh (not older than ``--max-frame-age-ms``); otherwise
it is held back (``requests_held``) and asked again the next tick, while the plan runs on.
Every frame stale: the tick gets no plan action, so the robot decelerates as on starvation
(``stale_ticks``). A camera in error (unplugged, a failed read; its source reconnects by
itself): the plan is dropped, chunks for earlier requests are refused, the robot ramps to
zero twist and stays there (``camera_error_ticks``) until the camera is back, and a
camera still in error after ``first_chunk_timeout_s`` ends the episode failed, naming it.
Frames are encoded when the request is made (:class:`~csp_client.cameras.FrameEncoder`: on
this thread, 0.24 ms p50 for two 96 px JPEGs measured in the loop, or on the sender
thread above 1 ms), and the link sends the encoded messages as they are.

**Arm faults.** A :class:`~csp_client.robots.base.RobotFault` from the robot (a reflex, a
user stop: the arm stopped by itself and stays stopped until an explicit reset) ends the
episode at once with ``EpisodeResult.fault`` set; the loop sends nothing more (the robot's
``stop`` sends no motion while faulted) and the runner runs no further episode. A tick on
which the robot recovered from a non-contact error (``StepResult.recovered``) drops the
plan like a camera error does: chunks asked for before it are refused, and the next chunk
is one asked for from the recovered arm's pose. A real arm (``Robot.checks_start_pose``)
whose start pose lies outside the workspace box is refused before the first request.

The loop counts and records nothing itself: it reports requests, replies (with the
scheduler's :class:`~csp_client.scheduler.Verdict`), lost requests, link drops and ticks to
its subscribers (:mod:`csp_client.subscribers`); :class:`EpisodeCounters` makes the
episode's counts, :class:`Recording` the recording. The hot path allocates nothing per tick
beyond what the robot's ``observe`` returns (and, with cameras, the snapshot and one
observation dict): one :class:`Tick` object is reused and timings go into preallocated arrays.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from csp_core.contract import InstructionTable
from csp_core.ratelimit import RateLimitedLog
from csp_core.settings import option

from .mailbox import Mailbox
from .merges import MERGES, Merge, make_merge
from .messages import PolicySpec, Ticket
from .recorder import EpisodeRecorder
from .results import EpisodeResult
from .robots.base import Robot, RobotFault, StepResult
from .safety import SafetyConfig, SafetyFilter
from .scheduler import ChunkScheduler
from .subscribers import EpisodeCounters, EpisodeStart, Recording, Subscriber, Tick

if TYPE_CHECKING:
    from .cameras import CameraRig, CameraSnapshot, FrameEncoder

__all__ = ["ControlLoop", "LoopConfig", "LoopError", "parse_threshold"]

log = logging.getLogger("csp_client.loop")


class LoopError(RuntimeError):
    """The episode could not run (no first chunk, a robot error)."""


def parse_threshold(text: str) -> int | None:
    """``--threshold``: ``auto`` (None: follow the measured latency) or ticks >= 0."""
    if text.strip().lower() == "auto":
        return None
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"must be an integer or 'auto', got {text!r}") from None
    if value < 0:
        raise ValueError(f"must be >= 0, got {value}")
    return value


@dataclass
class LoopConfig:
    """Knobs of the loop; defaults are what ``csp-client`` uses (its flags are built from these)."""

    merge: str = option("spectral", choices=MERGES, help="overlap merge", group="chunks")
    threshold: int | None = option(
        None,
        parse=parse_threshold,
        metavar="N|auto",
        default_text="auto",
        help="ask for the next chunk when this many ticks are left",
        group="chunks",
    )
    margin_ticks: int = option(1, minimum=0, help="extra ticks in the automatic threshold", group="chunks")
    coarse_first: bool = option(False, help="start on the coarse chunk before the final one", group="chunks")
    #: How long the server may stay silent: for the first chunk of an episode, and while the
    #: plan is empty mid-episode; then the episode ends failed and the run goes on.
    first_chunk_timeout_s: float = option(
        15.0,
        flag="--first-chunk-timeout",
        metavar="S",
        above=0,
        help="seconds to wait for the first chunk, or for the server to come back mid-episode",
        group="network",
    )
    link_timeout_s: float = option(
        1.0,
        flag="--link-timeout-ms",
        scale=1e-3,
        minimum=0,
        help="unanswered requests or a silent server -> link down",
        group="safety",
    )
    max_steps: int | None = option(
        None, minimum=1, help="episode length limit in ticks (default: the task's)", group="run"
    )
    instruction: str = ""  # csp-client sets it from --instruction
    #: Sleep until this long before each deadline, then spin (0 = plain sleep).
    spin_s: float = 0.0
    crossfade_width: int | None = option(
        None, minimum=1, help="crossfade ramp length in ticks (default: the overlap)", group="chunks"
    )
    ensemble_m: float = option(0.01, help="ACT ensemble decay m", group="chunks")
    spectral_high_gain: float = option(0.0, help="spectral merge high-band weight of new", group="chunks")
    initial_latency_s: float = 0.05


@dataclass
class _Episode:
    """The state of the episode being run (one per :meth:`ControlLoop.run_episode`)."""

    instruction: str
    max_steps: int
    obs: Mapping[str, np.ndarray]
    result: EpisodeResult
    period_err: np.ndarray
    work: np.ndarray
    tick: int = 0
    t0: float = 0.0
    last_start: float = 0.0
    next_deadline: float = 0.0
    link_up: bool = True
    #: The first request since the last reply (its ticket's send time dates the silence).
    unanswered: Ticket | None = None
    step: StepResult | None = None
    #: The cameras when ``obs`` was taken (None without a camera rig).
    snap: CameraSnapshot | None = None
    #: Since when a camera has been in error (None: none is), and whether the loop is blind
    #: this tick (every frame stale, or a camera in error): no plan action, no request.
    camera_error_since: float | None = None
    blind: bool = False
    requests_held: int = 0
    ever_requested: bool = False


class ControlLoop:
    """Drive ``robot`` from ``mailbox`` (see module doc). Reusable across episodes.

    Args:
        robot: the robot.
        mailbox: a connected mailbox.
        spec: the spec ``mailbox.connect`` returned.
        config: loop settings.
        safety: safety limits (defaults: :class:`SafetyConfig`, workspace from the robot).
        recorder: records each episode when given (through a :class:`Recording` subscriber).
        stop: set it (e.g. from a signal handler) to end the episode at the next tick.
        subscribers: more subscribers; they are called after the counters and the recording.
        cameras: the camera rig that supplies the policy's image keys (started; the robot
            supplies the rest), or None: images, if any, come from the robot's observation.
        encoder: how the rig's frames are encoded for requests (default: a
            :class:`~csp_client.cameras.FrameEncoder` at the spec's sizes, JPEG quality 90).
    """

    def __init__(
        self,
        robot: Robot,
        mailbox: Mailbox,
        spec: PolicySpec,
        config: LoopConfig | None = None,
        *,
        safety: SafetyConfig | None = None,
        recorder: EpisodeRecorder | None = None,
        stop: threading.Event | None = None,
        subscribers: Iterable[Subscriber] = (),
        cameras: CameraRig | None = None,
        encoder: FrameEncoder | None = None,
    ) -> None:
        self.robot = robot
        self.mailbox = mailbox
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
        self._coarse = self.config.coarse_first and spec.coarse_available
        self.scheduler = ChunkScheduler(
            spec,
            self.merge,
            threshold=self.config.threshold,
            margin_ticks=self.config.margin_ticks,
            initial_latency_s=self.config.initial_latency_s,
            use_coarse=self._coarse,
        )
        self.stop = stop or threading.Event()
        self.counters = EpisodeCounters()
        self.subscribers: list[Subscriber] = [self.counters]
        if recorder is not None:
            self.subscribers.append(Recording(recorder, self.merge.describe()))
        self.subscribers.extend(subscribers)
        self._tick = Tick()
        self._wants_state = False
        self.cameras = cameras if cameras is not None and len(cameras) else None
        if self.cameras is not None and encoder is None:
            from .cameras import FrameEncoder

            encoder = FrameEncoder({f.key: f.shape for f in spec.observation if f.is_image})
        self.encoder = encoder
        self._camera_log = RateLimitedLog(log, 5.0)

    # ------------------------------------------------------------------ checks
    def instruction_for(self, instruction: str | None = None) -> str:
        """The episode's instruction: given, configured, the robot's task, or the policy's first."""
        spec = self.spec
        return (
            instruction
            or self.config.instruction
            or self.robot.instruction
            or (spec.instructions[0] if spec.instructions else "")
        )

    def check_instruction(self, instruction: str) -> None:
        """Refuse, before anything moves, an instruction the policy does not know.

        A policy whose spec says ``free_text`` embeds any text, so nothing is refused here.
        """
        known = self.spec.instructions
        if not known or not instruction or self.spec.free_text:
            return
        norm = InstructionTable.normalize  # the server's rule
        if norm(instruction) not in {norm(k) for k in known}:
            raise LoopError(
                f"the policy does not know the instruction {instruction!r}; it knows "
                f"{', '.join(map(repr, known))} (pass one with --instruction)"
            )

    def check_observation(self, obs: Mapping[str, np.ndarray]) -> None:
        rig = self.cameras
        missing = [k for k in self.spec.obs_keys if k not in obs and (rig is None or k not in rig)]
        if missing:
            raise LoopError(
                f"the robot provides no observation {', '.join(map(repr, missing))} that the policy needs "
                f"(it has: {', '.join(sorted(k for k in obs if not k.startswith('_')))})"
            )

    # ----------------------------------------------------------------- episode
    def run_episode(self, seed: int, instruction: str | None = None) -> EpisodeResult:
        """Run one episode; a server that does not answer fails it (``result.error``), not the run.

        An arm fault ends it too (``result.fault``), before the start (while homing) or at any
        tick; what to do next is the caller's (the runner stops the run)."""
        try:
            ep = self._begin(seed, instruction)
        except RobotFault as fault:
            return self._faulted_at_start(seed, fault)
        try:
            if self.stop.is_set():  # stopped while homing: nothing is asked for
                ep.result.interrupted = True
            else:
                ep.result.error = self._check_start_pose(ep) or self._wait_first_chunk(ep)
            if ep.result.error is None and not ep.result.interrupted:
                self._start_clock(ep)
            while ep.result.error is None and not ep.result.interrupted and ep.tick < ep.max_steps:
                if self.stop.is_set():
                    ep.result.interrupted = True
                    break
                try:
                    self._step(ep)
                except RobotFault as fault:
                    self._on_fault(ep, fault)
                    break
                if ep.step is not None and ep.step.done:
                    break
                ep.result.error = self._server_gone(ep)
                if ep.result.error is None:
                    self._sleep_to_next_tick(ep)
        finally:
            self._halt(ep)
        return self._finish(ep)

    # ----------------------------------------------------------------- faults
    def _on_fault(self, ep: _Episode, fault: RobotFault) -> None:
        ep.result.fault = fault.kind
        ep.result.error = f"arm fault ({fault.kind}): {fault}"
        ep.tick += 1  # the tick that faulted counts
        log.error("episode %d: %s; the run stops (the arm needs an explicit reset)", ep.result.seed, fault)

    def _faulted_at_start(self, seed: int, fault: RobotFault) -> EpisodeResult:
        """The robot faulted in ``reset`` (homing): a failed episode of no steps, nothing recorded."""
        log.error("episode %d: %s; the run stops (the arm needs an explicit reset)", seed, fault)
        return EpisodeResult(seed, failure=True, fault=fault.kind, error=f"arm fault ({fault.kind}): {fault}")

    def _check_start_pose(self, ep: _Episode) -> str | None:
        """Why a real arm may not start here: its hand is outside the workspace box."""
        if not self.robot.checks_start_pose:
            return None
        pos = self.robot.eef_pos(ep.obs)
        box = self.safety.box
        if pos is None or box is None:
            return None
        lo, hi = box
        p = np.asarray(pos, dtype=np.float64)
        if bool(np.all(p >= lo) and np.all(p <= hi)):
            return None
        return (
            f"the start pose {np.round(p, 3).tolist()} m is outside the workspace box "
            f"{lo.tolist()}..{hi.tolist()} m: move the arm (or --home) inside it, or widen --workspace"
        )

    def _begin(self, seed: int, instruction: str | None) -> _Episode:
        """Pick and check the instruction, reset the robot, check its observation."""
        robot = self.robot
        instr = self.instruction_for(instruction)
        self.check_instruction(instr)
        obs = robot.reset(seed)
        self.check_observation(obs)
        self.scheduler.reset()
        max_steps = self.config.max_steps or robot.max_steps or 10 * self.spec.chunk
        self._wants_state = any(s.wants_state for s in self.subscribers)
        start = EpisodeStart(seed, instr)
        for s in self.subscribers:
            s.on_episode_start(start)
        ep = _Episode(instr, max_steps, obs, EpisodeResult(seed), np.zeros(max_steps), np.zeros(max_steps))
        self._with_cameras(ep, obs)
        return ep

    # ----------------------------------------------------------------- cameras
    def _observe(self, ep: _Episode) -> None:
        """The robot's observation, with the cameras' frames under their keys."""
        self._with_cameras(ep, self.robot.observe())

    def _with_cameras(self, ep: _Episode, obs: Mapping[str, np.ndarray]) -> None:
        rig = self.cameras
        if rig is None:
            ep.obs = obs
            return
        snap = rig.snapshot()
        ep.snap = snap
        # The rig's keys carry the rig's frames only (each checked to be its own key's): a
        # value the robot put under such a key is never sent in its place.
        merged = {k: v for k, v in obs.items() if k not in rig.sources}
        for key, frame in snap.frames.items():
            merged[key] = frame.image
        ep.obs = merged

    def _watch_cameras(self, ep: _Episode, now: float) -> None:
        """A camera in error: drop the plan and stop (``blind``) until it is back; every frame
        stale: decelerate as on starvation (the plan is kept). Requests wait for fresh frames."""
        snap = ep.snap
        if snap is None:
            return
        if snap.errors:
            if ep.camera_error_since is None:
                ep.camera_error_since = now
                self._camera_log.warning(
                    "camera-error", "cameras: %s: stopping, reconnecting", snap.describe_problems()
                )
            self.scheduler.restart()  # what was asked before must not run after the stop
            ep.blind = True
            return
        if ep.camera_error_since is not None:
            log.warning("cameras: frames again after %.2f s", now - ep.camera_error_since)
            ep.camera_error_since = None
        ep.blind = snap.all_stale

    def _camera_problems(self, ep: _Episode) -> str:
        snap = ep.snap
        return "" if snap is None or snap.ok else snap.describe_problems()

    def _wait_first_chunk(self, ep: _Episode) -> str | None:
        """Ask for tick 0 until it is answered, or the timeout passes (returns why, then).

        Asked again with backoff (0.5 s, doubling to 4 s) in case a request was lost, and at
        once whenever the link comes back up (what was asked during the outage is dropped
        as stale by the mailbox). With cameras, tick 0 is asked for with fresh frames only:
        until every camera has one, the observation is taken again every 10 ms.
        """
        now = time.monotonic()
        requested = self._request(ep)
        deadline = now + self.config.first_chunk_timeout_s
        retry_every = 0.5
        retry_at = now + retry_every
        poll_at = now + 0.01
        was_up = self.mailbox.connected
        while self.scheduler.action(0) is None:
            if self.stop.is_set():
                return None
            now = time.monotonic()
            if now > deadline:
                if not ep.ever_requested:
                    return (
                        f"no observation to send within {self.config.first_chunk_timeout_s:g} s: "
                        f"cameras: {self._camera_problems(ep) or 'no fresh frames'}"
                    )
                return self._silence_reason(
                    f"no action chunk from the server within {self.config.first_chunk_timeout_s:g} s", ep
                )
            up = self.mailbox.connected
            if up and not was_up:  # back: ask now, with a fresh observation
                self.scheduler.forget_requests()
                self._observe(ep)
                requested = self._request(ep)
                retry_every = 0.5
                retry_at = now + retry_every
            elif not requested:  # the frames were not fresh: look again every 10 ms
                if now >= poll_at:
                    self._observe(ep)
                    requested = self._request(ep)
                    poll_at = now + 0.01
                    retry_at = now + retry_every
            elif now > retry_at:  # the request may have been lost (or sent before the link was up)
                if self.cameras is not None:
                    self._observe(ep)
                requested = self._request(ep)
                retry_every = min(2 * retry_every, 4.0)
                retry_at = now + retry_every
            was_up = up
            self._drain(ep, now)
            time.sleep(0.001)
        return None

    def _silence_reason(self, what: str, ep: _Episode) -> str:
        last = self.scheduler.stats.last_error
        cams = self._camera_problems(ep)
        if ep.camera_error_since is not None:
            return f"camera error for {time.monotonic() - ep.camera_error_since:.1f} s: {cams}"
        return (
            what
            + ("" if self.mailbox.connected else "; the link is down")
            + (f"; cameras: {cams}" if cams else "")
            + (f"; it last answered {last}" if last else "")
        )

    def _server_gone(self, ep: _Episode) -> str | None:
        """Why to end the episode: the plan ran dry, no chunk came for the first-chunk timeout,
        and the ramp down has reached zero twist (so the episode never ends mid-ramp)."""
        timeout = self.config.first_chunk_timeout_s
        now = time.monotonic()
        if self.scheduler.remaining(ep.tick) > 0 or now - max(ep.t0, self.scheduler.last_chunk_at) <= timeout:
            return None
        if self.safety.cmd[:6].any():
            return None
        return self._silence_reason(f"no action chunk from the server for {timeout:g} s", ep)

    def _start_clock(self, ep: _Episode) -> None:
        """Tick 0 starts now, from rest (holding the first chunk's gripper command)."""
        first = self.scheduler.action(0)
        ep.t0 = ep.last_start = ep.next_deadline = time.monotonic()
        self.safety.reset(ep.t0, gripper=None if first is None else float(first[6]))

    def _step(self, ep: _Episode) -> None:
        """One control tick (steps 1 to 4 of the module doc)."""
        now = time.monotonic()
        if ep.tick:
            ep.period_err[ep.tick - 1] = 1000.0 * (now - ep.last_start - self.spec.dt)
        ep.last_start = now
        self._drain(ep, now)
        self._watch_link(ep, now)
        self._watch_cameras(ep, now)
        for ticket in self.scheduler.expire(now):
            for s in self.subscribers:
                s.on_lost(ticket)
        if self.scheduler.should_request(ep.tick, now):
            self._request(ep)
        self._act(ep, now)
        ep.work[ep.tick] = 1000.0 * (time.monotonic() - now)
        ep.tick += 1

    def _drain(self, ep: _Episode, now: float) -> None:
        while (reply := self.mailbox.poll()) is not None:
            ep.unanswered = None  # any reply proves the link alive
            verdict = self.scheduler.on_reply(reply, ep.tick, now)
            for s in self.subscribers:
                s.on_reply(reply, ep.tick, verdict)

    def _watch_link(self, ep: _Episode, now: float) -> None:
        """A dead link means the plan is stale: stop executing it."""
        waited = 0.0 if ep.unanswered is None else now - ep.unanswered.sent_at
        healthy = self.mailbox.connected and waited < max(
            self.config.link_timeout_s, 2.5 * self.scheduler.retry_after
        )
        if not healthy and ep.link_up:
            self.scheduler.clear()
            ep.unanswered = None
            for s in self.subscribers:
                s.on_link_down(ep.tick)
        elif healthy and not ep.link_up:
            self.scheduler.forget_requests()  # lost with the link: ask again this tick
        ep.link_up = healthy

    def _request(self, ep: _Episode) -> bool:
        """Hand the observation to the mailbox; with cameras only when every frame is fresh
        (else the request is held back, counted, and asked for again next tick)."""
        images = None
        if self.cameras is not None:
            snap = ep.snap
            if snap is None or not snap.ok:
                ep.requests_held += 1
                return False
            assert self.encoder is not None
            images = self.encoder.for_request({k: f.image for k, f in snap.frames.items()})
        ticket = self.mailbox.request(
            ep.obs, ep.tick, instruction=ep.instruction, coarse_first=self._coarse, images=images
        )
        ep.ever_requested = True
        self.scheduler.on_request(ticket)
        if ep.unanswered is None:
            ep.unanswered = ticket
        for s in self.subscribers:
            s.on_request(ticket)
        return True

    def _act(self, ep: _Episode, now: float) -> None:
        """Plan -> safety filter -> robot; tell the subscribers; observe for the next tick."""
        robot, safety = self.robot, self.safety
        planned = None if ep.blind else self.scheduler.action(ep.tick)
        state = robot.state() if self._wants_state else None
        cmd = safety.step(planned, robot.eef_pos(ep.obs), now)
        self.scheduler.record_executed(ep.tick, cmd)
        ep.step = robot.apply(cmd)
        if ep.step.recovered:  # the arm restarted from rest: the plan is from before the error
            self.scheduler.restart()
        t = self._tick
        t.index, t.now, t.t_rel, t.obs, t.state = ep.tick, now, now - ep.t0, ep.obs, state
        t.planned, t.cmd, t.step = planned, cmd, ep.step
        t.starved, t.watchdog, t.clamped = safety.starving, safety.watchdog_active, safety.clamped
        t.camera_error = ep.camera_error_since is not None
        t.cameras_stale = ep.blind and not t.camera_error
        for s in self.subscribers:
            s.on_tick(t)
        self._observe(ep)

    def _sleep_to_next_tick(self, ep: _Episode) -> None:
        dt = self.spec.dt
        ep.next_deadline += dt
        now = time.monotonic()
        if now - ep.next_deadline > dt:  # more than a period late: re-anchor, do not burst
            ep.next_deadline = now
        spin = self.config.spin_s
        while True:
            left = ep.next_deadline - time.monotonic()
            if left <= 0:
                return
            if left > spin:
                if self.stop.wait(left - spin) and self.stop.is_set():
                    return
            elif spin > 0:
                while time.monotonic() < ep.next_deadline:
                    pass
                return

    def _halt(self, ep: _Episode) -> None:
        """Zero twist and stop the robot, whatever happened."""
        try:
            self.safety.zero()
            self.robot.stop()
        finally:
            self.robot.end_episode(ep.step)

    def _finish(self, ep: _Episode) -> EpisodeResult:
        r, step = ep.result, ep.step
        r.steps = ep.tick
        if step is not None:
            r.success = bool(step.success)
            r.failure = bool(step.failure)
            r.precision_error = float(step.info.get("precision_error", r.precision_error))
        fault = self.robot.fault
        if fault is not None and r.fault is None:  # it came with the stop at the end
            r.fault, r.error = fault.kind, f"arm fault ({fault.kind}): {fault}"
        if r.error is not None:
            r.success, r.failure = False, True
        r.requests_held = ep.requests_held
        r.period_error_ms = ep.period_err[: max(0, ep.tick - 1)].copy()
        r.work_ms = ep.work[: ep.tick].copy()
        for s in self.subscribers:
            s.on_episode_end(r)
        return r
