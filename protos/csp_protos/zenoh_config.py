"""Zenoh session configuration for the server and the robot client, built in one place.

Two ways, never mixed: the project's flags (mode, listen/connect endpoints, multicast
scouting, off unless asked) for the common case; or ``--zenoh-config FILE``, Zenoh's own
JSON5 configuration used as it is, for what the flags do not cover (TLS and mutual TLS
endpoints, access control, routers, shared memory). Imports zenoh.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import zenoh

__all__ = ["build_config"]


def build_config(
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    scout: bool = False,
    mode: str = "peer",
    config_file: str | None = None,
) -> zenoh.Config:
    """A ``zenoh.Config`` from a JSON5 file, or with exactly these endpoints and settings."""
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise ValueError(f"--zenoh-config {config_file}: no such file")
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise ValueError(f"--zenoh-config {config_file}: not a valid Zenoh config ({exc})") from None
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(scout)))
    return cfg
