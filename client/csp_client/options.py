"""What a client run is configured by: nested dataclasses, the one source of its flags.

:class:`ClientOptions` (with its sections :class:`~csp_client.loop.LoopConfig`,
:class:`SafetyLimits` and :class:`FaultOptions`) declares every ``csp-client`` setting once,
with its default and help; :mod:`csp_core.settings` builds the flags from it and the options
back from the parsed flags, so nothing is copied field by field. Flags stay flat (``--max-lin-speed``
fills ``options.safety.max_lin_speed``) and keep the units people type (``--watchdog-ms``
fills ``watchdog_s``). Library users (the demo, the benchmarks, the tests) construct the
same dataclasses directly.

The parse hooks here raise ValueError; on the command line that is a usage error (exit 2)
naming the flag.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from csp_core.camera_names import camera_key, parse_camera_names
from csp_core.settings import option, option_meta, section_title

from .loop import LoopConfig
from .safety import SafetyConfig, parse_workspace
from .transports.urls import parse_server_url

__all__ = [
    "GROUPS",
    "ROBOTS",
    "ClientOptions",
    "FaultOptions",
    "SafetyLimits",
    "default_session_id",
    "parse_servers",
]

ROBOTS = ("sim", "panda", "mock")
#: Help groups, in the order ``csp-client --help`` shows them.
GROUPS = (
    "run",
    "cameras",
    "chunks",
    "safety",
    "network",
    "fault injection (tests, benchmarks)",
    "panda (real Franka)",
)
RECORD_FORMATS = ("hdf5", "lerobot")


def default_session_id() -> str:
    host = os.uname().nodename.split(".")[0] if hasattr(os, "uname") else "robot"
    safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in host) or "robot"
    return f"{safe}-{os.getpid()}"


def parse_servers(text: str) -> str:
    """``--server``: one URL, or a comma-separated list of them to fail over between."""
    urls = [u.strip() for u in text.split(",") if u.strip()]
    if not urls:
        raise ValueError("needs a server URL")
    for u in urls:
        parse_server_url(u)  # ValueError naming the URL and the accepted forms
    if len(urls) > 1 and any(parse_server_url(u).scheme == "fake" for u in urls):
        raise ValueError("fake:// cannot be part of a list of servers")
    return ",".join(urls)


def parse_workspace_flag(text: str) -> tuple[tuple[float, ...], ...]:
    """``--workspace x0,y0,z0,x1,y1,z1`` -> (low, high); ``none`` -> () (no box at all)."""
    if text.strip().lower() == "none":
        return ()
    low, high = parse_workspace(text)
    SafetyConfig(workspace_low=low, workspace_high=high)  # low < high, three numbers each
    return tuple(low), tuple(high)


def read_token(path: str) -> str | None:
    """``--token-file F``: the file's content, stripped; an empty file is no token."""
    try:
        return Path(path).read_text().strip() or None
    except OSError as exc:
        raise ValueError(str(exc)) from None


def parse_home(text: str) -> tuple[float, ...]:
    """``--home q1,...,q7``: 7 finite joint angles in radians inside every Franka arm's limits
    (a ValueError naming the joint, suggesting radians when the values look like degrees)."""
    from .robots.panda.joints import check_home

    try:
        q = tuple(float(v) for v in text.split(","))
    except ValueError:
        q = ()
    if len(q) != 7:
        raise ValueError("must be 7 comma-separated joint angles (radians)")
    return check_home(q)


def record_path(text: str) -> str:
    if not Path(text).resolve().parent.exists():
        raise ValueError(f"directory {Path(text).parent} does not exist")
    return text


def camera_arg(text: str) -> str:
    """``--camera KEY=SOURCE``: checked here (a usage error naming the value), kept as text;
    a camera name for KEY (``agentview=uvc:0``) becomes its policy key (``agentview_image``,
    csp_core.camera_names), so both spellings name the same camera."""
    from .cameras.spec import parse_camera_arg

    parse_camera_arg(text)
    key, _, source = text.partition("=")
    return f"{camera_key(key.strip())}={source}"


@dataclass
class SafetyLimits:
    """The safety flags, in their units; :meth:`to_config` makes the filter's :class:`SafetyConfig`."""

    max_lin_speed: float = option(0.25, above=0, help="m/s per axis")
    max_ang_speed: float = option(1.0, above=0, help="rad/s per axis")
    max_lin_accel: float = option(2.5, above=0, help="m/s^2 per axis")
    max_ang_accel: float = option(10.0, above=0, help="rad/s^2 per axis")
    #: None: the robot's own box; (): no box; else (low, high) corners in metres.
    workspace: tuple[tuple[float, ...], ...] | None = option(
        None,
        parse=parse_workspace_flag,
        metavar="x0,y0,z0,x1,y1,z1|none",
        default_text="the robot's",
        help="workspace box in metres, or 'none'",
    )
    watchdog_s: float = option(
        0.25, flag="--watchdog-ms", scale=1e-3, minimum=0, help="zero twist after this long without action"
    )

    def to_config(
        self, robot_workspace: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    ) -> SafetyConfig:
        """The filter's limits; the box is ``workspace``, else ``robot_workspace`` (the robot's)."""
        lin, ang, la, aa = self.max_lin_speed, self.max_ang_speed, self.max_lin_accel, self.max_ang_accel
        box = robot_workspace if self.workspace is None else (self.workspace or None)
        return SafetyConfig(
            max_twist=(lin,) * 3 + (ang,) * 3,
            max_accel=(la,) * 3 + (aa,) * 3,
            starvation_decel=(la / 2,) * 3 + (aa / 2,) * 3,
            workspace_low=None if box is None else tuple(box[0]),
            workspace_high=None if box is None else tuple(box[1]),
            watchdog_s=self.watchdog_s if self.watchdog_s > 0 else 1e-3,
        )


@dataclass
class FaultOptions:
    """Fault injection between the mailbox and the link (:class:`csp_client.faults.FaultyLink`)."""

    latency_s: float = option(
        0.0, flag="--inject-latency-ms", scale=1e-3, minimum=0, help="extra round-trip latency"
    )
    jitter_s: float = option(
        0.0, flag="--inject-jitter-ms", scale=1e-3, minimum=0, help="uniform jitter per direction"
    )
    loss: float = option(0.0, flag="--inject-loss", minimum=0, maximum=1, help="fraction of round trips lost")

    @property
    def any(self) -> bool:
        return self.latency_s > 0 or self.jitter_s > 0 or self.loss > 0


@dataclass
class ClientOptions:
    """One ``csp-client`` run (see the module doc); the CLI's flags are built from these fields."""

    #: Required on the command line, from a flag, CSP_CLIENT_ROBOT or --config (csp_client.settings).
    robot: str = option(
        "mock", choices=ROBOTS, default_text="", help="which robot to drive (required)", group="run"
    )
    server: str = option(
        "grpc://127.0.0.1:50051",
        parse=parse_servers,
        metavar="URL[,URL...]",
        default_text="",
        help="grpc://HOST:PORT, zenoh://tcp/HOST:PORT (or fake://); a comma-separated list fails over"
        " to the next server when the link is down (required)",
        group="run",
    )
    task: str | None = option(
        None, help="sim task (csp-sim tasks); names the recording for other robots", group="run"
    )
    variant: str | None = option(None, help="sim task variant", group="run")
    instruction: str | None = option(
        None, help="language instruction (default: the task's, or the policy's only one)", group="run"
    )
    episodes: int = option(1, minimum=1, help="episodes to run", group="run")
    seed: int = option(0, help="seed of the first episode (episode i uses seed + i)", group="run")
    loop: LoopConfig = field(default_factory=LoopConfig)
    record: str | None = option(
        None,
        parse=record_path,
        metavar="OUT",
        help="write the rollouts here: an HDF5 file (dataset layout), or with --format lerobot a new"
        " LeRobotDataset v3.0 directory",
        group="run",
    )
    record_format: str = option(
        "hdf5", flag="--format", choices=RECORD_FORMATS, help="--record's format", group="run"
    )
    #: None: off; "" (the flag alone): spawn a viewer; else an address or a FILE.rrd.
    rerun: str | None = option(
        None,
        metavar="ADDR|FILE.rrd",
        help="log actions, chunks, merge seams, starvation, clamps and camera frames to Rerun: a"
        " viewer (no value), its address, or a .rrd file",
        group="run",
    )
    video: str | None = option(
        None, metavar="MP4", help="sim: episode video; '{episode}' in the name is replaced", group="run"
    )
    video_size: int = option(256, minimum=16, help="sim: video frame side in pixels", group="run")
    #: ``KEY=SOURCE`` values: which camera feeds which image key of the policy.
    camera: list[str] = field(
        default_factory=list,
        metadata=option_meta(
            help="a camera for the policy's image KEY (repeatable); KEY is a camera name (agentview,"
            " eye_in_hand: its NAME_image key) or the policy's image key itself: SOURCE is uvc:INDEX,"
            " uvc:/dev/videoN, realsense:SERIAL or file:PATH (options after commas: size=WxH, fps=N,"
            " fourcc=MJPG); --robot panda needs one per image key, the sim and the mock render theirs",
            parse=camera_arg,
            metavar="KEY=SOURCE",
            group="cameras",
        ),
    )
    max_frame_age_ms: float = option(
        200.0,
        above=0,
        help="a frame older than this is stale: not sent; all stale: the robot decelerates",
        group="cameras",
    )
    jpeg_quality: int = option(
        90, minimum=1, maximum=100, help="JPEG quality of the frames sent (resized to the policy's size)",
        group="cameras",
    )  # fmt: skip
    #: None: the cameras the spec's image keys need.
    cameras: tuple[str, ...] | None = option(
        None,
        parse=parse_camera_names,
        metavar="NAME[,NAME]",
        help="sim: comma-separated camera names to render, agentview, eye_in_hand (default: what the"
        " policy observes)",
        group="cameras",
    )
    image_size: int | None = option(
        None, minimum=1, help="sim: rendered image side (default: the policy's)", group="cameras"
    )
    safety: SafetyLimits = field(default_factory=SafetyLimits, metadata=section_title("safety"))
    session_id: str = option(
        default_factory=default_session_id,
        default_text="host-pid",
        metavar="ID",
        help="robot/session id on the server",
        group="network",
    )
    token: str | None = option(
        None, flag="--token-file", parse=read_token, metavar="F",
        help="file holding the server's bearer token", group="network",
    )  # fmt: skip
    zenoh_mode: str = option(
        "pubsub", choices=("pubsub", "query"), help="zenoh: pub/sub or queries", group="network"
    )
    zenoh_config: str | None = option(
        None,
        metavar="FILE",
        help="zenoh: Zenoh's own JSON5 config (TLS, mutual TLS, access control); the --server"
        " URL's endpoint replaces its connect endpoints",
        group="network",
    )
    zenoh_prefix: str = option(
        "csp", metavar="KEY", help="zenoh: the server's key expression prefix", group="network"
    )
    image_encoding: str = option(
        "jpeg", choices=("jpeg", "png", "raw"), help="camera frames", group="network"
    )
    connect_timeout_s: float = option(
        15.0,
        flag="--connect-timeout",
        above=0,
        metavar="S",
        help="seconds for a server that accepts connections to answer (one still loading its model)",
        group="network",
    )
    wait_for_server_s: float = option(
        1.0,
        flag="--wait-for-server",
        minimum=0,
        metavar="S",
        help="csp-client: seconds for something to accept connections at --server's address before"
        " the run fails naming it (raise it for a server that is still starting; 0: no check)",
        group="network",
    )
    faults: FaultOptions = field(
        default_factory=FaultOptions, metadata=section_title("fault injection (tests, benchmarks)")
    )
    panda_host: str = option("172.16.0.2", help="FCI address of the control box", group="panda (real Franka)")
    panda_backend: str = option(
        "franky", choices=("franky", "panda_py", "fake"), help="arm library", group="panda (real Franka)"
    )
    dynamics_factor: float = option(
        0.1,
        above=0,
        maximum=1,
        help="fraction of the arm's acceleration and jerk limits (and of the homing speed) on both"
        " backends; it does not scale the speed (--max-lin-speed and --max-stop-distance do)",
        group="panda (real Franka)",
    )
    max_stop_distance: float = option(
        0.02,
        above=0,
        metavar="M",
        help="cap the linear speed so the arm stops within this many metres if the client stalls",
        group="panda (real Franka)",
    )
    home_q: tuple[float, ...] | None = option(
        None,
        flag="--home",
        dest="home",
        parse=parse_home,
        metavar="q1,...,q7",
        help="7 joint angles (radians, inside the arm's limits) to move to before each episode;"
        " one Ctrl-C stops the homing",
        group="panda (real Franka)",
    )
    collision_force: float = option(
        30.0,
        above=0,
        metavar="N",
        help="reflex threshold of the Cartesian contact force (libfranka's collision behaviour, lower ="
        " upper, as franky sets it), set on both backends",
        group="panda (real Franka)",
    )
    collision_torque: float = option(
        20.0,
        above=0,
        metavar="NM",
        help="reflex threshold of each joint's external torque, set on both backends",
        group="panda (real Franka)",
    )
    allow_no_realtime: bool = option(
        False,
        help="panda_py: run without a real-time kernel (a loud warning) instead of refusing",
        group="panda (real Franka)",
    )
    contact_guard_lag: float = option(
        0.01,
        above=0,
        metavar="M",
        help="the client's contact guard: a hand this far behind its target while it does not move"
        " toward it counts as held back (below the 2 cm lead the target keeps)",
        group="panda (real Franka)",
    )
    contact_guard_force: float = option(
        10.0,
        above=0,
        metavar="N",
        help="the contact guard: so does a measured external force this large along the commanded"
        " direction (libfranka's O_F_ext_hat_K) while the hand does not move",
        group="panda (real Franka)",
    )
    contact_guard_ticks: int = option(
        5,
        minimum=0,
        metavar="N",
        help="the contact guard: this many held-back ticks in a row end the run with a contact fault,"
        " as a reflex does (panda_py pushes with at most ~12 N, below --collision-force); 0: off",
        group="panda (real Franka)",
    )
    #: Emulated model time of the in-process ``fake://`` policy (tests, benchmarks).
    fake_compute_s: float = 0.0

    @property
    def servers(self) -> list[str]:
        """The ``--server`` URLs, in failover order."""
        return [u.strip() for u in self.server.split(",") if u.strip()]

    def validate(self) -> None:
        """Checks across fields (ValueError), and the video name made per episode when needed."""
        parse_servers(self.server)
        if self.robot == "sim" and not self.task:
            raise ValueError("--robot sim needs --task")
        from .cameras.spec import parse_camera_args

        parse_camera_args(self.camera)  # a key given twice, one device under two keys
        if self.record and self.record_format == "lerobot" and Path(self.record).exists():
            raise ValueError(f"--record {self.record}: already exists (a LeRobot dataset is a new directory)")
        if self.video and self.episodes > 1 and "{episode}" not in self.video:
            stem = Path(self.video)
            self.video = str(stem.with_name(f"{stem.stem}_{{episode}}{stem.suffix or '.mp4'}"))
        self.safety.to_config()  # the limits make a valid filter
