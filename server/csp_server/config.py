"""Server settings: nested dataclasses, the one source of ``csp-server``'s flags, environment and file.

:class:`ServerConfig` declares every setting once, with its default and help, in sections
that are the parts' own option types: ``transports`` (the listen addresses), ``zenoh``
(:class:`~csp_server.zenoh_transport.ZenohOptions`), ``tls``
(:class:`~csp_server.grpc_transport.GrpcOptions`), ``engine``
(:class:`~csp_server.engine.EngineConfig`), ``limits`` (codec and message sizes) and ``record``.
:mod:`csp_core.settings` builds the flags from it (``csp_server.cli``) and the config back
from flags > environment > file > defaults (:func:`load_config`), so nothing is copied
field by field.

Why three sources: flags for people, environment for containers (compose sets
``CSP_SERVER_GRPC=0.0.0.0:50051``), a file for deployments with many knobs. Flags stay flat and
every setting has one name everywhere: ``engine.max_batch`` is ``--max-batch``,
``CSP_SERVER_MAX_BATCH`` and ``"max_batch"`` in the file (JSON, or TOML on Python >= 3.11;
keys flat, or nested by section: ``{"engine": {"max_batch": 4}}``). Tests and benchmarks
build one from the same flat names with :meth:`ServerConfig.of`.
"""

from __future__ import annotations

import ipaddress
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from csp_core import settings
from csp_core.cli import UsageError
from csp_core.hostport import parse_hostport as _parse_hostport
from csp_core.settings import option, section_title
from csp_protos.codec import Limits
from csp_server.engine import EngineConfig
from csp_server.grpc_transport import GrpcOptions
from csp_server.zenoh_transport import ZenohOptions

__all__ = [
    "ENV_PREFIX",
    "GROUPS",
    "MessageLimits",
    "RecordOptions",
    "ServerConfig",
    "Transports",
    "is_loopback",
    "load_config",
    "parse_hostport",
]

ENV_PREFIX = "CSP_SERVER_"
OFF = ("", "off", "none", "no", "false", "0")
#: Help groups, in the order ``csp-server --help`` shows them.
GROUPS = ("model", "transports", "zenoh", "auth and TLS", "engine", "limits", "recording", "process")
_MB = 1 << 20


def parse_hostport(text: str, name: str = "address") -> tuple[str, int]:
    """A listen address: ``HOST:PORT`` with port 0 meaning any free port; a UsageError naming
    the flag otherwise (the one parser is :func:`csp_core.hostport.parse_hostport`)."""
    try:
        return _parse_hostport(text, name, allow_port_zero=True)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclass
class Transports:
    """Where each transport listens; ``off`` (``none``, ``no``, ``false``, ``0``, empty) turns it off."""

    grpc: str = option("127.0.0.1:50051", metavar="HOST:PORT", help="gRPC address")
    http: str = option("127.0.0.1:8000", metavar="HOST:PORT", help="HTTP health/metrics/spec address")
    openpi: str = option("127.0.0.1:8001", metavar="HOST:PORT", help="openpi-compatible WebSocket address")
    openpi_aliases: str | None = option(
        None,
        metavar="FILE",
        help='JSON {"client key": "bundle key"} for openpi clients that send their own keys'
        " (LIBERO/DROID: observation/image, observation/state, ...); checked against the bundle at start",
    )
    metrics: str = option(
        "off",
        metavar="HOST:PORT",
        help="also serve /metrics, and only /metrics, here without the token (for Prometheus);"
        " /metrics on --http stays behind the token",
    )
    no_zenoh: bool = option(False, help="do not start the Zenoh transport", group="zenoh")

    def enabled(self, transport: str) -> bool:
        if transport == "zenoh":
            return not self.no_zenoh
        return str(getattr(self, transport)).strip().lower() not in OFF

    def address(self, transport: str) -> tuple[str, int]:
        """``(host, port)`` of ``grpc``, ``http``, ``openpi`` or ``metrics``; a UsageError naming the flag."""
        return parse_hostport(getattr(self, transport), f"--{transport}")


@dataclass
class MessageLimits:
    """Sizes the server accepts: gRPC messages, tensors and WebSocket frames; encoded images."""

    max_message_mb: float = option(32.0, above=0, metavar="MB", help="largest request/tensor")
    max_image_mb: float = option(8.0, above=0, metavar="MB", help="largest encoded image")
    stream_window: int = option(
        8,
        minimum=1,
        metavar="N",
        help="observations one gRPC stream or Zenoh robot may have in flight; past it a gRPC stream"
        " is not read (flow control holds the client back) and a Zenoh sample is refused",
    )
    grpc_max_streams: int = option(
        100,
        minimum=1,
        metavar="N",
        help="calls one gRPC connection may have open at once (HTTP/2 MAX_CONCURRENT_STREAMS);"
        " the client holds further calls back or has them refused (UNAVAILABLE), so one"
        " connection's flood of calls cannot delay the robots on other connections",
    )

    max_connections: int = option(
        0,
        minimum=0,
        metavar="N",
        help="connections each TCP transport (gRPC, HTTP, openpi) holds at once; 0: a share of the"
        " file-descriptor limit (raised to the hard limit at start) that leaves 128 for the rest",
    )
    idle_timeout_s: float = option(
        10.0,
        above=0,
        metavar="S",
        help="an HTTP keep-alive or gRPC connection with no call open is closed after this",
    )
    header_timeout_s: float = option(
        10.0,
        above=0,
        metavar="S",
        help="a connection must send a whole HTTP request head this soon after connecting (or after"
        " its previous response); else it is closed",
    )
    grpc_handshake_timeout_s: float = option(
        3.0,
        above=0,
        metavar="S",
        help="a gRPC connection must finish its handshake (TLS, the HTTP/2 preface) this soon after"
        " connecting; else it is closed (short: a silent socket holds one of --max-connections)",
    )
    max_inflight_mb: float = option(
        128.0,
        above=0,
        metavar="MB",
        help="bytes of large (>= 1 MiB) messages the server handles at once, all transports together;"
        " past it a large message is refused RESOURCE_EXHAUSTED before it is parsed (one is always"
        " admitted)",
    )

    @property
    def max_message_bytes(self) -> int:
        return int(self.max_message_mb * _MB)

    def codec(self) -> Limits:
        """The codec's :class:`~csp_protos.codec.Limits` (its other limits at their defaults)."""
        return Limits(max_tensor_bytes=self.max_message_bytes, max_image_bytes=int(self.max_image_mb * _MB))


@dataclass
class RecordOptions:
    """``--record DIR``: MCAP recordings of every observation and reply (:mod:`csp_server.recorder`)."""

    directory: str | None = option(
        None,
        flag="--record",
        metavar="DIR",
        help="record every observation and reply as MCAP (csp.v1 protobuf; Foxglove, Rerun and"
        " csp-data replay read it) into rotating files in DIR, off the request path",
    )
    max_file_mb: float = option(
        256.0, flag="--record-max-file-mb", metavar="MB", help="size of one recording file"
    )
    max_total_mb: float = option(
        4096.0,
        flag="--record-max-total-mb",
        metavar="MB",
        help="disk budget of the recordings; the oldest files go",
    )
    max_file_s: float = option(
        0.0,
        minimum=0,
        flag="--record-max-file-s",
        metavar="S",
        help="also start a new file after this many seconds (0: by size only)",
    )
    min_free_mb: float = option(
        100.0,
        minimum=0,
        flag="--record-min-free-mb",
        metavar="MB",
        help="free disk space to keep: the server refuses to start recording below it, and stops"
        " recording (with the file finished, and an error in the log) when it falls below it",
    )


@dataclass
class ServerConfig:
    """One ``csp-server`` (see the module doc); the CLI's flags are built from these fields."""

    bundle: str = option(
        "", metavar="DIR", help="bundle directory written by csp-export (required)", group="model"
    )
    # "local" (onnxruntime in this process) or triton://HOST:PORT[,triton://HOST:PORT...]:
    # the server becomes a gateway and Triton computes (csp_server.triton.backend)
    engine_url: str = option(
        "local",
        flag="--engine",
        metavar="URL",
        default_text="",
        help="where the graphs run: local (onnxruntime here, the default) or "
        "triton://HOST:PORT[,triton://HOST:PORT...] (Triton's gRPC ports; the server is then a gateway "
        "with failover across them; models written by csp-triton repo; triton://HOST:PORT/NAME for "
        "csp-triton repo --name NAME)",
        group="model",
    )
    transports: Transports = field(default_factory=Transports, metadata=section_title("transports"))
    zenoh: ZenohOptions = field(default_factory=ZenohOptions, metadata=section_title("zenoh"))
    token_file: str | None = option(
        None,
        metavar="F",
        help="require this token on every transport (gRPC/HTTP Bearer, openpi Api-Key)",
        group="auth and TLS",
    )
    tls: GrpcOptions = field(default_factory=GrpcOptions, metadata=section_title("auth and TLS"))
    engine: EngineConfig = field(default_factory=EngineConfig, metadata=section_title("engine"))
    limits: MessageLimits = field(default_factory=MessageLimits, metadata=section_title("limits"))
    record: RecordOptions = field(default_factory=RecordOptions, metadata=section_title("recording"))
    grace_s: float = option(
        10.0, minimum=0, help="how long in-flight requests get at shutdown", group="process"
    )
    # The interpreter's switch interval in the server process (csp_server.cli); 0 leaves Python's.
    gil_switch_ms: float = option(0.5, minimum=0, cli=False, help="sys.setswitchinterval in ms")
    log_level: str = option(
        "info", choices=("debug", "info", "warning", "error"), help="log level", group="process"
    )

    @classmethod
    def of(cls, **flat: Any) -> ServerConfig:
        """A checked config from flat setting names, as a ``--config`` file has them::

            ServerConfig.of(bundle=d, grpc="127.0.0.1:0", http="off", no_zenoh=True, max_batch=4)

        The same names (the flags' without ``--``), conversion and checks as the flags; an
        unknown name or a bad value is a UsageError. Paths may be ``os.PathLike``.
        """
        data = {k: os.fspath(v) if isinstance(v, os.PathLike) else v for k, v in flat.items()}
        cfg = settings.from_args(cls, {}, layers=[settings.file_layer(cls, data, "ServerConfig.of")])
        cfg.validate()
        return cfg

    @property
    def gateway(self) -> bool:
        """True when the graphs run on Triton (``--engine triton://...``)."""
        return self.engine_url.strip().lower() != "local"

    def validate(self) -> None:
        """Checks across fields and of addresses (each leaf's own bounds are checked as it is read)."""
        if not self.bundle:
            raise UsageError("--bundle is required (or CSP_SERVER_BUNDLE, or 'bundle' in --config)")
        for name in ("grpc", "http", "openpi", "metrics"):
            if self.transports.enabled(name):
                self.transports.address(name)
        if self.transports.openpi_aliases and not Path(self.transports.openpi_aliases).is_file():
            raise UsageError(f"--openpi-aliases {self.transports.openpi_aliases}: no such file")
        tls = self.tls
        if bool(tls.tls_cert) != bool(tls.tls_key):
            raise UsageError("--tls-cert and --tls-key go together")
        if tls.tls_client_ca and not tls.tls_cert:
            raise UsageError("--tls-client-ca (mutual TLS) needs --tls-cert and --tls-key")
        rec = self.record
        if rec.directory and not Path(rec.directory).is_dir():
            raise UsageError(f"--record {rec.directory}: no such directory")
        if rec.directory and not 0 < rec.max_file_mb <= rec.max_total_mb:
            raise UsageError("--record-max-file-mb must be > 0 and at most --record-max-total-mb")
        if self.gateway:
            from csp_server.triton.backend import parse_engine_url

            parse_engine_url(self.engine_url)  # raises a UsageError naming --engine


def _read_file(path: str) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"--config {path}: no such file")
    text = p.read_text()
    if p.suffix == ".toml":
        try:
            import tomllib
        except ImportError:  # pragma: no cover - Python 3.10
            raise UsageError("TOML config files need Python >= 3.11; use JSON") from None
        return tomllib.loads(text)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(f"--config {path}: invalid JSON ({exc})") from None


def load_config(
    flags: Mapping[str, Any], env: Mapping[str, str], config_file: str | None = None
) -> ServerConfig:
    """Defaults < file < environment < flags, checked.

    ``flags`` maps setting names to values in the flags' units, only what was given (None:
    not given); what ``csp-server``'s parser returns (names that are not settings are ignored).
    """
    layers = [settings.env_layer(ServerConfig, env, ENV_PREFIX)]
    if config_file:
        layers.append(settings.file_layer(ServerConfig, _read_file(config_file), f"--config {config_file}"))
    given = {k: v for k, v in flags.items() if v is not None}
    cfg = settings.from_args(ServerConfig, given, layers=layers)
    cfg.validate()
    return cfg
