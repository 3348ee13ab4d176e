"""The compose Zenoh router's default config (docker/zenoh-router.json5) is valid Zenoh JSON5."""

import json
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")

CONF = Path(__file__).resolve().parents[1] / "docker" / "zenoh-router.json5"


def test_router_config_loads_as_a_router_without_multicast_scouting():
    cfg = zenoh.Config.from_file(str(CONF))
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert "tls/0.0.0.0:7447" in CONF.read_text()  # the TLS recipe it documents
