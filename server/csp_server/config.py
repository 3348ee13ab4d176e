"""Server settings from flags, environment (``CSP_SERVER_*``) and a file, in that precedence.

Why three sources: flags for people, environment for containers (compose sets
``CSP_SERVER_GRPC=0.0.0.0:50051``), a file for deployments with many knobs. Every setting has
one name everywhere: field ``max_batch`` is ``--max-batch``, ``CSP_SERVER_MAX_BATCH`` and
``"max_batch"`` in the file (JSON, or TOML on Python >= 3.11).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from csp_core.cli import UsageError
from csp_core.hostport import parse_hostport as _parse_hostport

__all__ = ["ENV_PREFIX", "ServerConfig", "is_loopback", "load_config", "parse_hostport"]

ENV_PREFIX = "CSP_SERVER_"
OFF = ("", "off", "none", "no", "false", "0")


@dataclass
class ServerConfig:
    bundle: str = ""
    grpc: str = "127.0.0.1:50051"  # "off" disables a transport
    http: str = "127.0.0.1:8000"
    openpi: str = "127.0.0.1:8001"
    zenoh_listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    zenoh_connect: list[str] = field(default_factory=list)
    zenoh_scout: bool = False
    no_zenoh: bool = False
    zenoh_mode: str = "peer"
    zenoh_prefix: str = "csp"
    zenoh_config: str | None = None  # Zenoh's own JSON5 config file (TLS, ACL); replaces the flags above
    token_file: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    tls_client_ca: str | None = None
    providers: str = "auto"
    # "local" (onnxruntime in this process) or triton://HOST:PORT[,triton://HOST:PORT...]:
    # the server becomes a gateway and Triton computes (csp_server.triton.backend)
    engine: str = "local"
    require_gpu: bool = False  # not ready unless the graphs run on a GPU provider
    intra_threads: int = 0
    inter_threads: int = 1
    global_threadpool: bool = True  # all sessions share onnxruntime's process-wide pools
    max_batch: int = 16
    max_wait_ms: float = 1.0
    warmup_iters: int = 3
    max_message_mb: float = 32.0
    max_image_mb: float = 8.0
    grace_s: float = 10.0
    gil_switch_ms: float = 0.5
    log_level: str = "info"
    record: str | None = None  # directory for MCAP recordings of every observation and reply
    record_max_file_mb: float = 256.0  # a recording file is closed at this size, the next started
    record_max_total_mb: float = 4096.0  # the oldest recording files go past this total

    def enabled(self, transport: str) -> bool:
        if transport == "zenoh":
            return not self.no_zenoh
        return str(getattr(self, transport)).strip().lower() not in OFF

    def validate(self) -> None:
        if not self.bundle:
            raise UsageError("--bundle is required (or CSP_SERVER_BUNDLE, or 'bundle' in --config)")
        for name in ("grpc", "http", "openpi"):
            if self.enabled(name):
                parse_hostport(getattr(self, name), f"--{name}")
        if self.max_batch < 1:
            raise UsageError("--max-batch must be >= 1")
        if self.max_wait_ms < 0:
            raise UsageError("--max-wait-ms must be >= 0")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise UsageError("--tls-cert and --tls-key go together")
        if self.tls_client_ca and not self.tls_cert:
            raise UsageError("--tls-client-ca (mutual TLS) needs --tls-cert and --tls-key")
        if self.record and not Path(self.record).is_dir():
            raise UsageError(f"--record {self.record}: no such directory")
        if self.record and not 0 < self.record_max_file_mb <= self.record_max_total_mb:
            raise UsageError("--record-max-file-mb must be > 0 and at most --record-max-total-mb")
        if self.zenoh_mode not in ("peer", "client", "router"):
            raise UsageError(f"--zenoh-mode must be peer, client or router, got {self.zenoh_mode!r}")
        if self.engine.strip().lower() != "local":
            from csp_server.triton.backend import parse_engine_url

            parse_engine_url(self.engine)  # raises a UsageError naming --engine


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


def _coerce(f: dataclasses.Field[Any], value: Any, source: str) -> Any:
    kind = str(f.type)
    try:
        if kind.startswith("list"):
            if isinstance(value, str):
                return [v.strip() for v in value.split(",") if v.strip()]
            return [str(v) for v in value]
        if kind == "bool":
            if isinstance(value, str):
                v = value.strip().lower()
                if v in ("1", "true", "yes", "on"):
                    return True
                if v in ("0", "false", "no", "off", ""):
                    return False
                raise ValueError(value)
            return bool(value)
        if kind == "int":
            return int(value)
        if kind == "float":
            return float(value)
        if value is None:
            return None
        return str(value)
    except (TypeError, ValueError):
        raise UsageError(f"{source}: invalid value {value!r} for {f.name}") from None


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
        data = tomllib.loads(text)
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UsageError(f"--config {path}: invalid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise UsageError(f"--config {path}: expected an object of settings")
    return data


def load_config(
    flags: Mapping[str, Any], env: Mapping[str, str], config_file: str | None = None
) -> ServerConfig:
    """Defaults < file < environment < flags (``flags`` holds only what was given)."""
    fields = {f.name: f for f in dataclasses.fields(ServerConfig)}
    values: dict[str, Any] = {}
    if config_file:
        for k, v in _read_file(config_file).items():
            key = k.replace("-", "_")
            if key not in fields:
                raise UsageError(f"--config {config_file}: unknown setting {k!r}")
            values[key] = _coerce(fields[key], v, f"--config {config_file}")
    for k, v in env.items():
        if k.startswith(ENV_PREFIX):
            key = k[len(ENV_PREFIX) :].lower()
            if key in fields:
                values[key] = _coerce(fields[key], v, k)
    for k, v in flags.items():
        if k in fields and v is not None:
            values[k] = _coerce(fields[k], v, f"--{k.replace('_', '-')}")
    cfg = ServerConfig(**values)
    cfg.validate()
    return cfg
