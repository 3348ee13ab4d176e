"""Docker files, checked without a Docker engine: structure, ports, healthcheck, settings names.

What this cannot check (no engine here): that the images build and the containers start.
"""

import dataclasses
import re
from pathlib import Path

import pytest
import tomllib

from csp_server.config import ENV_PREFIX, ServerConfig

yaml = pytest.importorskip("yaml", reason="needs PyYAML (dev extra) to parse the compose files")

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
FIELDS = {f.name for f in dataclasses.fields(ServerConfig)}


def compose():
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def test_root_compose_includes_the_stack():
    root = yaml.safe_load((ROOT / "compose.yaml").read_text())
    assert root["include"] == ["docker/compose.yaml"]


def test_server_service_ports_healthcheck_and_bundle():
    services = compose()["services"]
    assert {"server", "server-gpu", "zenoh-router", "sim-client"} <= set(services)
    server = services["server"]
    assert server["build"] == {"context": "..", "dockerfile": "docker/Dockerfile"}
    published = {p.split(":")[-1]: p for p in server["ports"]}
    for port in ("50051", "8000", "8001", "7447"):  # gRPC, HTTP, openpi, Zenoh
        assert published[port] == f"127.0.0.1:{port}:{port}", "publish on the host's loopback only"
    check = " ".join(server["healthcheck"]["test"])
    assert "/readyz" in check and server["healthcheck"]["test"][0] == "CMD"
    compile(server["healthcheck"]["test"][-1], "healthcheck", "exec")
    (volume,) = server["volumes"]
    assert volume["target"] == "/bundle" and volume["read_only"]
    assert server["stop_signal"] == "SIGTERM"
    assert "profiles" not in server  # `docker compose up server` needs no profile


def test_gpu_router_and_sim_client_services():
    services = compose()["services"]
    gpu = services["server-gpu"]
    assert gpu["build"]["dockerfile"] == "docker/Dockerfile.gpu" and gpu["profiles"] == ["gpu"]
    assert gpu["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
    router = services["zenoh-router"]
    assert "tcp/server:7447" in router["command"] and "--no-multicast-scouting" in router["command"]
    assert router["depends_on"]["server"]["condition"] == "service_healthy"
    sim = services["sim-client"]
    assert sim["command"] == ["--robot", "sim", "--server", "grpc://server:50051"]
    assert sim["depends_on"]["server"]["condition"] == "service_healthy"


def env_names(text):
    return re.findall(rf"\b{ENV_PREFIX}([A-Z_]+)=", text)


def test_every_csp_server_setting_named_in_docker_files_exists():
    names = set(compose()["x-server"]["environment"])
    for dockerfile in ("Dockerfile", "Dockerfile.gpu"):
        names |= {ENV_PREFIX + n for n in env_names((DOCKER / dockerfile).read_text())}
    assert names
    for name in names:
        assert name.removeprefix(ENV_PREFIX).lower() in FIELDS, name


@pytest.mark.parametrize("name", ["Dockerfile", "Dockerfile.gpu", "Dockerfile.client"])
def test_dockerfiles_copy_existing_sources_and_install_no_torch(name):
    text = (DOCKER / name).read_text()
    for line in text.splitlines():
        if line.startswith("COPY") and "--from" not in line:
            *sources, _dest = line.split()[1:]
            for src in sources:
                assert (ROOT / src).exists(), f"{name}: COPY {src} does not exist"
    installs = " ".join(re.findall(r"pip install ([^&\n]+)", text))
    assert "torch" not in installs and "-c constraints/dev.txt" in installs
    assert not re.search(r"^COPY .*_pb2", text, re.M)  # generated code is built in the image, never copied
    if name != "Dockerfile.client":
        assert '"csp-server"' in text and "0.0.0.0:50051" in text
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    entry = re.search(r'ENTRYPOINT \["([^"]+)"\]', text).group(1)
    assert entry in scripts
