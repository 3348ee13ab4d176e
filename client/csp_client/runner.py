"""Assemble a run from options: link (+ fault injection) in a mailbox, robot, cameras, loop,
recorder, Rerun.

The CLI (:mod:`csp_client.cli`), the demo (:mod:`csp_client.demo`) and the benchmark all go
through :func:`run_client`, so there is one place that decides how a ``--server`` URL, a
``--robot``, the ``--camera`` list and the safety/merge flags become a running control loop.

Who supplies what: the robot the proprioception, a :class:`~csp_client.cameras.CameraRig`
the policy's image keys (:func:`build_cameras`). On ``--robot panda`` every image key needs
a ``--camera`` (exactly those keys: a usage error names the missing and the extra ones); on
the sim each key is its renderer's camera unless a ``--camera`` replaces it, and on the mock
its constant frame, so neither needs flags.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from csp_core.cli import UsageError

from .faults import FaultyLink
from .link import Link, LinkError, chain
from .loop import ControlLoop
from .mailbox import Mailbox
from .messages import PolicySpec
from .options import ClientOptions, default_session_id
from .recorder import EpisodeRecorder, RolloutWriter
from .results import EpisodeResult, RunSummary, summarize
from .robots.base import Robot, RobotVideos
from .safety import SafetyConfig
from .transports.factory import open_link
from .transports.urls import parse_server_url

__all__ = ["ClientOptions", "RunOutcome", "build_cameras", "build_robot", "default_session_id", "run_client"]

ACTION_NAMES = ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"]


@dataclass
class RunOutcome:
    summary: RunSummary
    results: list[EpisodeResult]
    spec: PolicySpec
    record: Path | None = None
    videos: list[Path] = field(default_factory=list)


_SIM_CAMERA_FOR_KEY = {"agentview_image": "agentview", "robot0_eye_in_hand_image": "eye_in_hand"}


def image_shapes(spec: PolicySpec) -> dict[str, tuple[int, ...]]:
    """``{key: (H, W, 3)}`` of the policy's image inputs (the sizes frames are sent at)."""
    return {f.key: tuple(int(v) for v in f.shape) for f in spec.observation if f.is_image}


def _camera_flags(opts: ClientOptions, spec: PolicySpec) -> dict[str, Any]:
    """The ``--camera`` specs by key; a key that is not an image input is a usage error, and on
    the real arm so is an image input without one (all of them named)."""
    from .cameras.spec import parse_camera_args

    shapes = image_shapes(spec)
    given = parse_camera_args(opts.camera)
    extra = [k for k in given if k not in shapes]
    missing = [k for k in shapes if k not in given] if opts.robot == "panda" else []
    problems = []
    if missing:
        problems.append(
            f"the policy needs camera images {missing}: add "
            + " ".join(f"--camera {k}=SOURCE" for k in missing)
            + " (SOURCE: uvc:INDEX, uvc:/dev/videoN, realsense:SERIAL or file:PATH)"
        )
    if extra:
        problems.append(
            f"--camera {', '.join(given[k].arg for k in extra)}: not an image input of the policy "
            f"(its image inputs: {sorted(shapes) or 'none'})"
        )
    if problems:
        raise UsageError("; ".join(problems))
    return given


def build_robot(
    opts: ClientOptions,
    spec: PolicySpec,
    *,
    expose_state: bool = False,
    stop: threading.Event | None = None,
) -> Robot:
    """The robot the options name, configured for the policy's rate and observations.

    ``stop`` is the run's stop event: the real arm's homing polls it (one Ctrl-C stops it)."""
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

        given = _camera_flags(opts, spec)
        rendered = [k for k in spec.image_keys if k not in given]  # keys the sim's renderer feeds
        if opts.cameras is not None:
            cameras = opts.cameras
        else:
            unknown = [k for k in rendered if k not in _SIM_CAMERA_FOR_KEY]
            if unknown:
                raise UsageError(
                    f"the sim has no camera for the policy's image inputs {unknown} (it renders "
                    f"{sorted(_SIM_CAMERA_FOR_KEY)}); give each one a --camera KEY=SOURCE"
                )
            cameras = tuple(_SIM_CAMERA_FOR_KEY[k] for k in rendered)
        size = opts.image_size
        if size is None:  # the largest the policy wants; smaller inputs are resized from it
            shapes = image_shapes(spec)
            size = max((max(shapes[k][:2]) for k in rendered), default=96)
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
        from .robots.panda.common import CollisionThresholds
        from .robots.panda.contact_guard import ContactGuardConfig

        backend = make_backend(
            opts.panda_backend,
            opts.panda_host,
            dynamics_factor=opts.dynamics_factor,
            collision=CollisionThresholds(torque=opts.collision_torque, force=opts.collision_force),
            allow_no_realtime=opts.allow_no_realtime,
        )
        try:
            return PandaRobot(
                backend,
                spec.control_hz,
                max_steps=opts.loop.max_steps or 600,
                home_q=opts.home_q,
                instruction=opts.instruction,
                max_stop_distance=opts.max_stop_distance,
                stop=stop,
                contact_guard=ContactGuardConfig(
                    lag_m=opts.contact_guard_lag,
                    force_n=opts.contact_guard_force,
                    ticks=opts.contact_guard_ticks,
                ),
            )
        except BaseException:
            backend.close()
            raise
    raise ValueError(f"unknown robot {opts.robot!r} (sim, panda, mock)")


def build_cameras(opts: ClientOptions, spec: PolicySpec, robot: Robot) -> Any:
    """The :class:`~csp_client.cameras.CameraRig` for the policy's image keys (not started),
    or None when it has none. ``--camera`` sources resize on their capture threads; the
    robot's own frames (sim renderer, mock) are read inline, resized when their size differs."""
    shapes = image_shapes(spec)
    given = _camera_flags(opts, spec)
    if not shapes:
        return None
    from .cameras import CameraRig, RobotCameraSource, SimCameraSource

    rig = CameraRig.from_args(
        [given[k].arg for k in given], sizes=shapes, max_frame_age_ms=opts.max_frame_age_ms
    )
    own = []
    for key, shape in shapes.items():
        if key in given:
            continue
        cls = SimCameraSource if opts.robot == "sim" else RobotCameraSource
        own.append(cls(key, robot, size=tuple(shape[:2])))
    rig = CameraRig([*rig.sources.values(), *own])
    rig.check_keys(shapes)
    return rig


def camera_summary(rig: Any) -> dict[str, Any]:
    """Per key: the source as given, its counters, its state and its last error."""
    return {k: {"source": rig[k].describe, **v} for k, v in rig.stats().items()}


def _encoder(opts: ClientOptions, spec: PolicySpec) -> Any:
    from .cameras import FrameEncoder

    return FrameEncoder(image_shapes(spec), encoding=opts.image_encoding, jpeg_quality=opts.jpeg_quality)


def _rerun(opts: ClientOptions, spec: PolicySpec) -> Any:
    """``--rerun``: the subscriber that logs the run, or None."""
    if opts.rerun is None:
        return None
    from csp_core.formats.rerun_log import open_rerun

    from .subscribers import RerunLogging

    names = list(spec.action_names) or ACTION_NAMES[: spec.action_dim]
    title = f"csp-client {opts.robot}{'/' + opts.task if opts.task else ''}"
    log = open_rerun(opts.rerun, app_id="csp-client", recording_name=title, action_names=names)
    return RerunLogging(log, spec.image_keys)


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
        jpeg_quality=opts.jpeg_quality,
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
        format=opts.record_format,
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
            if res.interrupted or res.fault is not None:  # a fault: nothing moves until a reset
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
    filmed: RobotVideos,
    rerun: Any = None,
    camera_stats: dict[str, Any] | None = None,
) -> RunOutcome:
    fixed = loop.scheduler.fixed_threshold
    stats = mailbox.stats
    cams: dict[str, Any] = {}
    if loop.cameras is not None:
        cams["cameras"] = camera_stats
        cams["images"] = loop.encoder.summary() if loop.encoder is not None else None
    if rerun is not None:
        cams["rerun"] = rerun.log.summary()
    if filmed.stats is not None:
        cams["video"] = filmed.stats  # frames encoded and dropped, files, failures
    videos = [v for v in filmed.paths if v.exists()]  # an aborted file is not reported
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
        expired_requests=stats.expired,
        evicted_requests=stats.evicted,
        failovers=failovers(mailbox.link),
        **cams,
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
        _camera_flags(opts, spec)  # before anything moves or opens
        # Rerun's thread (not the client's own: it cannot leave real-time priority itself) is
        # started before the robot, whose creation makes this thread real-time (libfranka).
        rerun = _rerun(opts, spec)
        try:
            robot = build_robot(opts, spec, expose_state=fake and opts.robot == "sim", stop=stop)
        except BaseException:
            if rerun is not None:
                rerun.close()
            raise
        recorder = EpisodeRecorder(spec.action_dim, spec.chunk) if opts.record else None
        rig = None
        try:
            with robot:
                rig = build_cameras(opts, spec, robot)
                if rig is not None:
                    rig.start(wait_s=5.0)  # CameraError naming each camera without a first frame
                if opts.instruction:
                    opts.loop.instruction = opts.instruction
                loop = ControlLoop(
                    robot,
                    mailbox,
                    spec,
                    opts.loop,
                    safety=_safety(opts, robot),
                    recorder=recorder,
                    stop=stop,
                    subscribers=[rerun] if rerun is not None else (),
                    cameras=rig,
                    encoder=_encoder(opts, spec) if rig is not None else None,
                )
                results, record = _run_episodes(opts, loop, _writer(opts, spec, loop), stop, on_episode)
                cam_stats = None if rig is None else camera_summary(rig)  # as the run left them
        finally:
            if rig is not None:
                rig.close()
            if rerun is not None:
                rerun.close()
        # after the robot is closed: its videos are finished then
        return _outcome(opts, spec, loop, mailbox, results, record, robot.videos(), rerun, cam_stats)
