"""Assemble a run from options: link (+ fault injection) in a mailbox, robot, loop, recorder.

The CLI (:mod:`csp_client.cli`), the demo (:mod:`csp_client.demo`) and the benchmark all go
through :func:`run_client`, so there is one place that decides how a ``--server`` URL, a
``--robot`` and the safety/merge flags become a running control loop.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .faults import FaultyLink
from .link import Link, LinkError, chain
from .loop import ControlLoop
from .mailbox import Mailbox
from .messages import PolicySpec
from .options import ClientOptions, default_session_id
from .recorder import EpisodeRecorder, RolloutWriter
from .results import EpisodeResult, RunSummary, summarize
from .robots.base import Robot
from .safety import SafetyConfig
from .transports.factory import open_link
from .transports.urls import parse_server_url

__all__ = ["ClientOptions", "RunOutcome", "build_robot", "default_session_id", "run_client"]

ACTION_NAMES = ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"]


@dataclass
class RunOutcome:
    summary: RunSummary
    results: list[EpisodeResult]
    spec: PolicySpec
    record: Path | None = None
    videos: list[Path] = field(default_factory=list)


_SIM_CAMERA_FOR_KEY = {"agentview_image": "agentview", "robot0_eye_in_hand_image": "eye_in_hand"}


def build_robot(opts: ClientOptions, spec: PolicySpec, *, expose_state: bool = False) -> Robot:
    """The robot the options name, configured for the policy's rate and observations."""
    if opts.robot == "mock":
        from .robots.mock import MockRobot

        return MockRobot(
            spec.control_hz,
            max_steps=opts.loop.max_steps or 400,
            observation=spec.observation,  # exactly what the served policy observes
            instruction=None if spec.instructions else "reach the goal",  # the policy's own, when it has some
        )
    if opts.robot == "sim":
        if not opts.task:
            raise ValueError("--robot sim needs --task (see csp-sim tasks)")
        from .robots.sim import SimRobot

        if opts.cameras is not None:
            cameras = opts.cameras
        else:
            cameras = tuple(_SIM_CAMERA_FOR_KEY[k] for k in spec.image_keys if k in _SIM_CAMERA_FOR_KEY)
        size = opts.image_size
        if size is None:
            shapes = [f.shape for f in spec.observation if f.is_image]
            size = int(shapes[0][0]) if shapes else 96
        return SimRobot(
            opts.task,
            opts.variant,
            control_hz=spec.control_hz,
            cameras=cameras,
            image_size=size,
            video=opts.video,
            video_size=opts.video_size,
            expose_state=expose_state,
            max_steps=opts.loop.max_steps,
        )
    if opts.robot == "panda":
        from .robots.panda import PandaRobot, make_backend

        backend = make_backend(opts.panda_backend, opts.panda_host, dynamics_factor=opts.dynamics_factor)
        return PandaRobot(
            backend,
            spec.control_hz,
            max_steps=opts.loop.max_steps or 600,
            home_q=opts.home_q,
            instruction=opts.instruction,
            max_stop_distance=opts.max_stop_distance,
        )
    raise ValueError(f"unknown robot {opts.robot!r} (sim, panda, mock)")


def _fake_policy(opts: ClientOptions) -> Callable[[], tuple[Callable, PolicySpec]]:
    """What ``fake://`` serves: the sim expert for the sim, a reach controller otherwise."""

    def make() -> tuple[Callable, PolicySpec]:
        from .policies import GoalPolicy, SimExpertPolicy, fake_spec

        hz = 20.0
        if opts.robot == "sim":
            from csp_sim.env import PandaEnv

            probe = PandaEnv(opts.task or "reach", opts.variant, control_hz=hz)
            obj = int(probe.reset(0)["object"].shape[0])
            spec = fake_spec(16, hz, object_dim=obj, instructions=(probe.instruction,))
            probe.close()
            return SimExpertPolicy(opts.task or "reach", opts.variant, spec), spec
        spec = fake_spec(16, hz)
        return GoalPolicy(spec), spec

    return make


def _one_link(opts: ClientOptions, url: str) -> Link:
    return open_link(
        url,
        session_id=opts.session_id,
        token=opts.token,
        image_encoding=opts.image_encoding,
        zenoh_mode=opts.zenoh_mode,
        zenoh_config=opts.zenoh_config,
        zenoh_prefix=opts.zenoh_prefix,
        link_timeout_s=opts.loop.link_timeout_s,
        fake_policy=_fake_policy(opts),
        fake_compute_s=opts.fake_compute_s,
    )


def _link(opts: ClientOptions) -> Link:
    """The link ``--server`` names (a failover over several), wrapped in fault injection when asked."""
    urls = opts.servers
    if len(urls) == 1:
        link = _one_link(opts, urls[0])
    else:
        from .failover import FailoverLink

        link = FailoverLink(
            [_one_link(opts, u) for u in urls],
            open_timeout_s=max(opts.loop.link_timeout_s, 0.25),
            names=urls,
        )
    f = opts.faults
    if f.any:
        link = FaultyLink(link, latency_s=f.latency_s, jitter_s=f.jitter_s, loss=f.loss, seed=opts.seed)
    return link


def failovers(link: Link) -> int:
    """How many times a :class:`~csp_client.failover.FailoverLink` in the chain moved to another server."""
    return sum(int(getattr(x, "failovers", 0)) for x in chain(link))


def _connect(opts: ClientOptions, mailbox: Mailbox) -> PolicySpec:
    try:
        return mailbox.connect(opts.connect_timeout_s)
    except LinkError:
        raise
    except Exception as exc:
        raise LinkError(f"cannot connect to {opts.server}: {exc}") from exc


def _safety(opts: ClientOptions, robot: Robot) -> SafetyConfig:
    """The options' limits, with the robot's own workspace box unless ``--workspace`` says."""
    return opts.safety.to_config(robot.workspace)


def _writer(opts: ClientOptions, spec: PolicySpec, loop: ControlLoop) -> RolloutWriter | None:
    """The ``--record`` file's writer, with what the run is in its ``env_args``."""
    if not opts.record:
        return None
    return RolloutWriter(
        opts.record,
        env_args={
            "env_name": opts.task or opts.robot,
            "type": "csp-client-rollout",
            "robot": opts.robot,
            "variant": opts.variant,
            "control_hz": spec.control_hz,
            "action_layout": list(spec.action_names) or ACTION_NAMES[: spec.action_dim],
            "policy": {
                "method": spec.method,
                "model_version": spec.model_version,
                "chunk": spec.chunk,
                "split": spec.split,
            },
            "merge": loop.merge.describe(),
            "server": opts.server,
        },
        instruction=loop.instruction_for(),
    )


def _run_episodes(
    opts: ClientOptions,
    loop: ControlLoop,
    writer: RolloutWriter | None,
    stop: threading.Event,
    on_episode: Callable[[int, EpisodeResult], None] | None,
) -> tuple[list[EpisodeResult], Path | None]:
    """Run the episodes; the recording is published only when something was recorded."""
    results: list[EpisodeResult] = []
    record_path = None
    try:
        for i in range(opts.episodes):
            if stop.is_set():
                break
            res = loop.run_episode(opts.seed + i)
            results.append(res)
            if writer is not None and res.record is not None:
                writer.add_rollout(res.record)
                res.record = None
            if on_episode is not None:
                on_episode(i, res)
            if res.interrupted:
                break
        if writer is not None and writer.count:
            record_path = writer.commit()
    finally:
        if writer is not None and record_path is None:
            writer.abort()  # nothing recorded, or an error: publish no file
    return results, record_path


def _outcome(
    opts: ClientOptions,
    spec: PolicySpec,
    loop: ControlLoop,
    mailbox: Mailbox,
    results: list[EpisodeResult],
    record: Path | None,
    videos: list[Path],
) -> RunOutcome:
    fixed = loop.scheduler.fixed_threshold
    stats = mailbox.stats
    summary = summarize(
        results,
        spec,
        merge=loop.merge.describe(),
        threshold=fixed if fixed is not None else "auto",
        robot=opts.robot,
        server=opts.server,
        model_version=spec.model_version,
        record=str(record) if record else None,
        videos=[str(v) for v in videos],
        unverified_replies=stats.unverified,
        unmatched_replies=stats.unmatched,
        failovers=failovers(mailbox.link),
        per_episode=[r.as_dict() for r in results],
    )
    return RunOutcome(summary, results, spec, record, videos)


def run_client(
    opts: ClientOptions,
    *,
    stop: threading.Event | None = None,
    on_episode: Callable[[int, EpisodeResult], None] | None = None,
    link: Link | None = None,
) -> RunOutcome:
    """Connect, run ``opts.episodes`` episodes, write the recording; returns the outcome."""
    stop = stop or threading.Event()
    with Mailbox(link or _link(opts)) as mailbox:
        spec = _connect(opts, mailbox)
        fake = link is None and parse_server_url(opts.servers[0]).scheme == "fake"
        robot = build_robot(opts, spec, expose_state=fake and opts.robot == "sim")
        recorder = EpisodeRecorder(spec.action_dim, spec.chunk) if opts.record else None
        with robot:
            if opts.instruction:
                opts.loop.instruction = opts.instruction
            loop = ControlLoop(
                robot, mailbox, spec, opts.loop, safety=_safety(opts, robot), recorder=recorder, stop=stop
            )
            results, record = _run_episodes(opts, loop, _writer(opts, spec, loop), stop, on_episode)
            videos = list(getattr(robot, "video_paths", []))
        # after the robot is closed: its videos are written then
        return _outcome(opts, spec, loop, mailbox, results, record, [v for v in videos if v.exists()])
