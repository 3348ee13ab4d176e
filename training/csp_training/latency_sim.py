"""Chunked execution under inference latency, on sim time: the latency study's in-process core.

Latency is counted in control ticks of *sim* time, so a result does not depend on how busy the
machine is: a request made with the observation of tick ``t`` is computed at once (the policy
sees the state of tick ``t``) and its chunk is handed to the client at tick ``t + d``, while the sim
goes on stepping in between.  ``d = 0`` means the chunk is usable for the action of tick ``t`` itself.

What runs between the "server" and the robot is the client's own code: every chunk goes through
:class:`csp_client.scheduler.ChunkScheduler` (its request threshold, latency tracking from the
sim-time round trips, retries of lost requests, dropping of the ticks already executed) and the
merge it was built with (:mod:`csp_client.merges`).  Per tick the harness does what
:class:`csp_client.loop.ControlLoop` does: deliver the replies that have arrived, expire lost
requests, ask for a chunk when the scheduler says so (a chunk with ``d = 0`` is delivered right
away), then execute the plan's action, or hold still when the plan has none.

Modes (:data:`MODES`; :func:`register_mode` adds more, e.g. the committed-prefix modes):

``sync``      the robot holds still until each chunk arrives, executes its first ``horizon``
              actions from the arrival tick, then asks again (LeRobot's sync loop, openpi's default).
``naive``     asynchronous; a new chunk replaces the plan from its *first* action at the tick it
              arrives, as if no time had passed (no latency compensation).
``<merge>``   asynchronous through the scheduler with that merge (``replace``, ``crossfade``,
              ``ensemble``, ``spectral``): the chunk is placed at its request tick, the ticks
              already executed are dropped, the rest is merged into the plan.

Holding still: zero twist, the gripper command kept (before any action: the command the
controller was reset with), as the client's safety filter does on starvation, but at once.

Delays (:class:`DelayProfile`): constant, or jittered: each request draws a lognormal delay whose
mean and standard deviation are ``latency_ms`` and ``jitter_ms``, plus ``spike_ms`` with
probability ``spike_prob``, and is lost (never answered) with probability ``loss_prob``; rounded to
ticks.  The stream is seeded per episode and does not depend on the mode, so every mode meets
the same delays request by request.

Boundary jerk (per episode; :func:`boundary_metrics`).  Let ``a_t`` be the linear velocity
(m/s, action dims 0-2) commanded at tick ``t`` and ``src_t`` the number of chunks merged into the
plan so far when ``a_t`` came from the plan, or ``-1`` when the robot held still.  The switch ticks
are ``B = {t >= 2 : src_t != src_{t-1}}`` (a new chunk took over, or holding began or ended).
Then

    jerk     = mean over b in B of || a_b - 2 a_{b-1} + a_{b-2} || * hz^2     (m/s^3)
    vel_jump = mean over b in B of || a_b - a_{b-1} ||                          (m/s)

``jerk`` is the discrete third derivative of the commanded position at the switches: a velocity
step of size ``x`` there gives ``x hz^2``, a kink in the velocity (an acceleration step ``j``)
gives ``j hz``; it is NaN for an episode without a switch.

Policies (:class:`ChunkPolicy`): :class:`OraclePolicy`, the sim's scripted expert chunked (it
rolls the expert forward ``K`` ticks from a copy of the current state and returns those actions,
so the study needs no training), and :class:`BundlePolicy`, any exported bundle through
:class:`csp_core.runtime.BundleRuntime` in process.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from csp_client.merges import MERGES, make_merge
from csp_client.messages import Chunk, PolicySpec, Ticket
from csp_client.scheduler import ChunkScheduler, Verdict

__all__ = [
    "MODES",
    "BundlePolicy",
    "ChunkPolicy",
    "DelayProfile",
    "EpisodeOutcome",
    "Mode",
    "OraclePolicy",
    "boundary_metrics",
    "get_mode",
    "register_mode",
    "run_episode",
]

GRIPPER = 6  # the sim's gripper dim
LINEAR = slice(0, 3)


# ======================================================================= modes
@dataclass(frozen=True)
class Mode:
    """How chunks reach the robot.

    merge: the client merge that combines a chunk with the plan.
    aligned: True: a chunk starts at its request tick (the scheduler drops the ticks already
        executed); False: it starts at the tick it arrives (naive and sync).
    hold: sync: one request at a time, only when the plan is used up; the robot holds still
        while waiting and executes ``horizon`` actions of each chunk.
    sends_committed: the policy is given the actions the plan has committed for the ticks the
        answer cannot arrive in time for (for the committed-prefix modes to come).
    """

    name: str
    merge: str = "replace"
    aligned: bool = True
    hold: bool = False
    sends_committed: bool = False


MODES: dict[str, Mode] = {
    "sync": Mode("sync", "replace", aligned=False, hold=True),
    "naive": Mode("naive", "replace", aligned=False),
    **{m: Mode(m, m) for m in MERGES},
}


def register_mode(mode: Mode) -> None:
    """Add a mode (refused if the name is taken: two meanings of one name would mix results)."""
    if mode.name in MODES:
        raise ValueError(f"mode {mode.name!r} already exists")
    MODES[mode.name] = mode


def get_mode(name: str) -> Mode:
    try:
        return MODES[name]
    except KeyError:
        raise ValueError(f"unknown mode {name!r}; valid: {', '.join(MODES)}") from None


# ====================================================================== delays
@dataclass(frozen=True)
class DelayProfile:
    """Per-request delays (module doc); ``jitter_ms = 0`` is a constant delay, no spikes, no loss."""

    latency_ms: float
    jitter_ms: float = 0.0
    spike_prob: float = 0.05
    spike_ms: float = 150.0
    loss_prob: float = 0.02

    def __post_init__(self) -> None:
        for name in ("latency_ms", "jitter_ms", "spike_ms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
        for name in ("spike_prob", "loss_prob"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {v}")

    @property
    def jittered(self) -> bool:
        return self.jitter_ms > 0 and self.latency_ms > 0

    def ticks(self, ms: float, control_hz: float) -> int:
        return round(ms * control_hz / 1000.0)

    def draw(self, rng: np.random.Generator, control_hz: float) -> int | None:
        """One request's delay in ticks, or None when it is lost."""
        if not self.jittered:
            return self.ticks(self.latency_ms, control_hz)
        m, s = self.latency_ms, self.jitter_ms
        sigma2 = math.log1p((s / m) ** 2)
        ms = float(rng.lognormal(math.log(m) - 0.5 * sigma2, math.sqrt(sigma2)))
        spike = rng.random() < self.spike_prob
        lost = rng.random() < self.loss_prob
        if lost:
            return None
        return self.ticks(ms + (self.spike_ms if spike else 0.0), control_hz)


# ==================================================================== policies
class ChunkPolicy(Protocol):
    """What the harness asks for a chunk: ``(K, 7)`` sim actions from the env's current state."""

    chunk: int
    split: int
    cameras: tuple[str, ...]  # the sim cameras whose images the policy reads
    image_size: int

    def __call__(
        self, env: Any, obs: Mapping[str, np.ndarray], committed: np.ndarray | None
    ) -> np.ndarray: ...


class OraclePolicy:
    """The scripted expert chunked: the actions it would take over the next ``chunk`` ticks if they
    were executed, found by rolling it forward from a copy of the state (restored bit for bit)."""

    split = 0
    cameras: tuple[str, ...] = ()
    image_size = 96

    def __init__(self, chunk: int = 16) -> None:
        if chunk < 1:
            raise ValueError("chunk must be >= 1")
        self.chunk = int(chunk)

    def __call__(self, env: Any, obs: Mapping[str, np.ndarray], committed: np.ndarray | None) -> np.ndarray:
        start = env.get_state()
        out = np.empty((self.chunk, env.action_dim))
        done = False
        for i in range(self.chunk):
            if not done:
                act = env.expert_action().action
                _, _, done, _ = env.step(act)
            out[i] = act  # past the episode's end: the last action repeated
        env.set_state(start)
        return out


class BundlePolicy:
    """An exported bundle in process (onnxruntime); its actions mapped onto the sim's 7 dims."""

    def __init__(self, bundle: str, instruction: str | None = None, threads: int = 1) -> None:
        from csp_core.runtime import BundleRuntime

        self.runtime = BundleRuntime(bundle, graph="fused", threads=threads)
        m = self.runtime.manifest
        self.chunk = m.chunk
        self.split = int(self.runtime.spec().split)
        self.keys = [o.key for o in m.observation]
        images = [o for o in m.observation if o.is_image]
        self.image_size = int(images[0].shape[0]) if images else 96
        self.cameras = tuple(_camera_for(o.key) for o in images)
        self.index = list(
            m.extra.get("env_action_index") or (range(7) if m.action_dim == 7 else [0, 1, 2, 6])
        )
        if len(self.index) != m.action_dim:
            raise ValueError(f"bundle maps {len(self.index)} action dims to the sim, but has {m.action_dim}")
        self.instruction = instruction

    def __call__(self, env: Any, obs: Mapping[str, np.ndarray], committed: np.ndarray | None) -> np.ndarray:
        chunk = self.runtime({k: obs[k] for k in self.keys}, self.instruction or env.instruction)
        out = np.zeros((chunk.shape[0], env.action_dim))
        out[:, self.index] = chunk
        return out


def _camera_for(key: str) -> str:
    """Observation key -> sim camera name (``agentview_image`` -> ``agentview``)."""
    from csp_sim.cameras import OBS_KEYS

    for cam, k in OBS_KEYS.items():
        if k == key:
            return cam
    raise ValueError(f"the sim has no camera for the bundle's image key {key!r}")


# ==================================================================== episodes
@dataclass
class EpisodeOutcome:
    seed: int
    success: bool
    steps: int
    jerk: float
    vel_jump: float
    switches: int
    held_ticks: int  # ticks the robot held still (waiting in sync, starved otherwise)
    requests: int
    lost: int
    delays: list[int] = field(default_factory=list)  # the delay (ticks) of each answered request
    actions: np.ndarray | None = None  # (T, 7) executed, when asked for

    def to_json(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "success": self.success,
            "steps": self.steps,
            "jerk": None if math.isnan(self.jerk) else self.jerk,
            "vel_jump": None if math.isnan(self.vel_jump) else self.vel_jump,
            "switches": self.switches,
            "held_ticks": self.held_ticks,
            "requests": self.requests,
            "lost": self.lost,
        }


def boundary_metrics(actions: np.ndarray, sources: np.ndarray, control_hz: float) -> tuple[float, float, int]:
    """``(jerk, vel_jump, switches)`` of one episode (module doc for the definitions)."""
    src = np.asarray(sources)
    b = np.flatnonzero(src[2:] != src[1:-1]) + 2
    if b.size == 0:
        return math.nan, math.nan, 0
    v = np.asarray(actions, dtype=np.float64)[:, LINEAR]
    d2 = v[b] - 2.0 * v[b - 1] + v[b - 2]
    d1 = v[b] - v[b - 1]
    jerk = float(np.mean(np.linalg.norm(d2, axis=1))) * control_hz**2
    return jerk, float(np.mean(np.linalg.norm(d1, axis=1))), int(b.size)


def policy_spec(policy: ChunkPolicy, control_hz: float, action_dim: int = 7) -> PolicySpec:
    return PolicySpec(
        chunk=policy.chunk,
        control_hz=control_hz,
        action_dim=action_dim,
        split=policy.split,
        gripper_dims=(GRIPPER,),
    )


def _hold_gripper(env: Any) -> float:
    """The gripper command that keeps the controller's current finger target (inverse of
    :func:`csp_sim.controller.gripper_opening` on its linear range)."""
    from csp_sim.robot import FINGER_MAX_OPENING

    return 0.5 - float(env.controller.finger_target) / FINGER_MAX_OPENING


def run_episode(
    env: Any,
    policy: ChunkPolicy,
    mode: Mode,
    profile: DelayProfile,
    seed: int,
    delay_rng: np.random.Generator,
    *,
    horizon: int = 8,
    keep_actions: bool = False,
) -> EpisodeOutcome:
    """One episode of ``env`` reset with ``seed`` under ``mode`` and ``profile`` (module doc)."""
    hz = float(env.control_hz)
    dt = 1.0 / hz
    spec = policy_spec(policy, hz, env.action_dim)
    h = min(max(1, int(horizon)), spec.chunk)
    merge = make_merge(mode.merge, dims=spec.dct_dims, split=spec.split, chunk=spec.chunk)
    sched = ChunkScheduler(spec, merge, threshold=0 if mode.hold else None)
    obs = env.reset(seed)
    pending: list[tuple[int, int, Chunk]] = []  # (arrival tick, request id, chunk)
    actions = np.zeros((env.max_steps, env.action_dim))
    sources = np.full(env.max_steps, -1, dtype=np.int64)
    hold = np.zeros(env.action_dim)
    hold[GRIPPER] = _hold_gripper(env)
    merged = 0
    rid = 0
    lost = 0
    delays: list[int] = []
    info: dict[str, Any] = {"success": False, "failure": False}

    def deliver(tick: int) -> None:
        nonlocal merged
        while pending and pending[0][0] <= tick:
            _, _, chunk = heapq.heappop(pending)
            chunk.received_at = tick * dt
            if not mode.aligned:
                # placed where it arrives, as if no time had passed (sync: only `horizon` of it)
                chunk.start_tick = tick
                if mode.hold:
                    chunk.actions = chunk.actions[:h]
            if sched.on_reply(chunk, tick, tick * dt) is Verdict.MERGED:
                merged += 1

    t = 0
    for t in range(env.max_steps):
        now = t * dt
        deliver(t)
        sched.expire(now)
        if sched.should_request(t, now):
            rid += 1
            ticket = Ticket(rid, t, now)
            sched.on_request(ticket)
            committed = _committed(sched, t) if mode.sends_committed else None
            acts = np.asarray(policy(env, obs, committed), dtype=np.float64)
            d = profile.draw(delay_rng, hz)
            if d is None:
                lost += 1
            else:
                delays.append(d)
                heapq.heappush(pending, (t + d, rid, Chunk(t, acts, request_id=rid, ticket=ticket)))
                deliver(t)
        planned = sched.action(t)
        if planned is None:
            cmd = hold
        else:
            cmd = np.array(planned)
            sources[t] = merged
        sched.record_executed(t, cmd)
        actions[t] = cmd
        hold[GRIPPER] = cmd[GRIPPER]
        obs, _, done, info = env.step(cmd)
        if done:
            break
    steps = t + 1
    jerk, jump, switches = boundary_metrics(actions[:steps], sources[:steps], hz)
    return EpisodeOutcome(
        seed=int(seed),
        success=bool(info["success"]) and not bool(info["failure"]),
        steps=steps,
        jerk=jerk,
        vel_jump=jump,
        switches=switches,
        held_ticks=int(np.sum(sources[:steps] < 0)),
        requests=rid,
        lost=lost,
        delays=delays,
        actions=actions[:steps].copy() if keep_actions else None,
    )


def _committed(sched: ChunkScheduler, tick: int) -> np.ndarray:
    """The plan's actions from ``tick`` for as many ticks as the measured latency covers."""
    n = max(0, sched.threshold - 1 - sched.margin_ticks)
    rows = []
    for i in range(n):
        a = sched.action(tick + i)
        if a is None:
            break
        rows.append(np.array(a))
    return np.asarray(rows).reshape(len(rows), sched.spec.action_dim)


def episode_seeds(eval_seed: int, seed: int, episodes: int) -> Sequence[int]:
    """The sim seeds of one seed's episodes; the same for every mode and latency (paired)."""
    return [eval_seed + 1000 * seed + i for i in range(episodes)]


def delay_stream(seed: int, episode: int, latency_ms: float, jitter_ms: float) -> np.random.Generator:
    """The delay stream of one episode: independent of the mode (every mode meets the same delays)."""
    return np.random.default_rng(
        [int(seed), int(episode), round(1000 * latency_ms), round(1000 * jitter_ms), 0xDE1A]
    )
