"""Docker and Kubernetes files, checked without a Docker engine or a cluster: structure, ports,
profiles, healthchecks (run for real against a server), settings names, commands the CLIs accept.

What this cannot check (no engine here): that the images build and the containers start.
"""

import itertools
import os
import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
import tomllib

from csp_core import settings
from csp_server.config import ENV_PREFIX, ServerConfig

yaml = pytest.importorskip("yaml", reason="needs PyYAML (dev extra) to parse the compose files")

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
K8S = DOCKER / "k8s"
FIELDS = {leaf.dest for leaf in settings.leaves(ServerConfig)}
SERVERS = ("server", "server-gpu", "gateway")


def compose():
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def k8s(name):
    return list(yaml.safe_load_all((K8S / name).read_text()))


def host_ports(service):
    """Host (address, port) pairs a service publishes, ${VAR:-default} resolved to the default."""
    out = []
    for p in service.get("ports", []):
        text = re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", p)
        *addr, host, _container = text.split(":")
        out.append((addr[0] if addr else "0.0.0.0", host))
    return out


def test_root_compose_includes_the_stack():
    root = yaml.safe_load((ROOT / "compose.yaml").read_text())
    assert root["include"] == ["docker/compose.yaml"]


def test_server_service_ports_healthcheck_and_bundle():
    services = compose()["services"]
    assert {"server", "server-gpu", "zenoh-router", "sim-client", "triton", "gateway", "fleet-router"} <= set(
        services
    )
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
    # `docker compose up server` needs no --profile: a service named on the command line
    # enables its profile (compose spec, "profiles"); `up` without a profile starts nothing
    assert "cpu" in server["profiles"]


def enabled(services, profiles):
    return {
        n for n, s in services.items() if set(s.get("profiles", [])) & set(profiles) or not s.get("profiles")
    }


@pytest.mark.parametrize("profile", ["cpu", "sim", "router", "gpu", "fleet"])
def test_each_profile_runs_one_server_and_no_host_port_twice(profile):
    services = compose()["services"]
    names = enabled(services, [profile])
    assert len(names & set(SERVERS)) == 1, names
    seen = [hp for n in sorted(names) for hp in host_ports(services[n])]
    ports = [p for _, p in seen]
    assert len(ports) == len(set(ports)), f"--profile {profile} up publishes a host port twice: {seen}"
    for n in names:  # every dependency is enabled by the same profile (else compose refuses)
        assert set(services[n].get("depends_on", {})) <= names, n


def test_gpu_router_and_sim_client_services():
    services = compose()["services"]
    gpu = services["server-gpu"]
    assert gpu["build"]["dockerfile"] == "docker/Dockerfile.gpu" and gpu["profiles"] == ["gpu"]
    assert gpu["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
    router = services["zenoh-router"]
    assert "tcp/server:7447" in router["command"] and "--no-multicast-scouting" in router["command"]
    assert router["depends_on"]["server"]["condition"] == "service_healthy"
    # robots on the network reach the router: published on all interfaces unless CSP_ROUTER_ADDR says
    assert host_ports(router) == [("0.0.0.0", "7448")]
    sim = services["sim-client"]
    assert sim["command"][:4] == ["--robot", "sim", "--server", "grpc://server:50051"]
    assert sim["depends_on"]["server"]["condition"] == "service_healthy"
    assert sim["volumes"][0]["target"] == "/data"


def test_sim_client_command_is_accepted_by_csp_client():
    """The compose command parses: csp-client --robot sim refuses to start without --task."""
    from csp_client.cli import build_parser

    command = [
        re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", c) for c in compose()["services"]["sim-client"]["command"]
    ]
    args = build_parser().parse_args(command)
    assert args.robot == "sim" and args.task == "peg_insert" and args.server == "grpc://server:50051"
    from csp_sim.tasks import get_task_class

    assert get_task_class(args.task)


def test_fleet_profile_triton_gateway_and_router():
    services = compose()["services"]
    triton, gateway, router = services["triton"], services["gateway"], services["fleet-router"]
    assert triton["image"].startswith("nvcr.io/nvidia/tritonserver:")
    assert triton["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
    assert "--model-repository=/models" in triton["command"] and "--grpc-port=8001" in triton["command"]
    assert triton["volumes"][0]["target"] == "/models" and triton["volumes"][0]["read_only"]
    assert "/v2/health/ready" in triton["healthcheck"]["test"][-1]
    compile(triton["healthcheck"]["test"][-1], "healthcheck", "exec")
    env = gateway["environment"]
    assert env["CSP_SERVER_ENGINE"] == "triton://triton:8001" and env["CSP_SERVER_BUNDLE"] == "/bundle"
    assert gateway["depends_on"]["triton"]["condition"] == "service_healthy"
    assert "deploy" not in gateway  # the gateway needs no GPU
    assert "tcp/gateway:7447" in router["command"]
    from csp_server.triton.backend import parse_engine_url

    assert parse_engine_url(env["CSP_SERVER_ENGINE"]).hosts == ["triton:8001"]


def env_names(text):
    return re.findall(rf"\b{ENV_PREFIX}([A-Z_]+)=", text)


def test_every_csp_server_setting_named_in_docker_files_exists():
    c = compose()
    names = set(c["x-server-env"]) | set(c["services"]["gateway"]["environment"])
    for dockerfile in ("Dockerfile", "Dockerfile.gpu"):
        names |= {ENV_PREFIX + n for n in env_names((DOCKER / dockerfile).read_text())}
    names |= {
        e["name"] for d in k8s("gateway.yaml") if d["kind"] == "Deployment" for e in container(d)["env"]
    }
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
    # a numeric user (runAsNonRoot), and a working directory it can write (--record, --video)
    assert re.search(r"^USER 10001:10001$", text, re.M)
    assert re.search(r"^WORKDIR /data$", text, re.M) and "chown 10001:10001 /data" in text


@pytest.mark.parametrize("name", ["Dockerfile", "Dockerfile.gpu", "Dockerfile.client"])
def test_dockerfiles_copy_every_tracked_module(name):
    """A module left out of a COPY is an import error in the container, not at build time."""
    sources = []
    for line in (DOCKER / name).read_text().splitlines():
        if line.startswith("COPY") and "--from" not in line:
            sources += line.split()[1:-1]
    tracked = subprocess.run(
        ["git", "ls-files", "core", "protos/csp_protos", "server", "client", "sim_robot", "training"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    if not tracked:
        pytest.skip("not a git checkout")
    missing = [
        f for f in tracked if f.endswith(".py") and not any(f.startswith(s.rstrip("/")) for s in sources)
    ]
    assert not missing, f"{name} does not COPY {missing}"


def test_the_cpu_image_can_be_a_gateway_and_the_gpu_image_requires_its_gpu():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(d.startswith("tritonclient") for d in extras["triton"])
    assert '".[server,triton]"' in (DOCKER / "Dockerfile").read_text()
    gpu = (DOCKER / "Dockerfile.gpu").read_text()
    assert "CSP_SERVER_REQUIRE_GPU=true" in gpu
    assert "R580" in (DOCKER / "README.md").read_text()  # onnxruntime-gpu 1.32: CUDA 13 libraries


def healthcheck_commands():
    out = {"compose": compose()["x-server"]["healthcheck"]["test"][-1]}
    for name in ("Dockerfile", "Dockerfile.gpu"):
        cmd = re.search(r"HEALTHCHECK .*?CMD (\[.*?\])\n", (DOCKER / name).read_text(), re.S).group(1)
        out[name] = yaml.safe_load(cmd)[-1]
    return out


def test_healthchecks_are_one_command():
    assert len(set(healthcheck_commands().values())) == 1


def test_healthcheck_asks_the_servers_own_port_and_ignores_http_proxy(tmp_path):
    """Run the healthcheck as the container would, against a real server on a port other than 8000."""
    from support import FixtureConfig, ServerThread, build_bundle

    build_bundle(tmp_path / "b", FixtureConfig(hidden=16))
    check = healthcheck_commands()["compose"]
    cfg = ServerConfig.of(
        bundle=str(tmp_path / "b"),
        grpc="off",
        http="127.0.0.1:0",
        openpi="off",
        no_zenoh=True,
        warmup_iters=1,
    )
    with ServerThread(cfg) as server:
        port = server.endpoints["http"].rsplit(":", 1)[1]
        assert port != "8000"
        env = {
            **os.environ,
            "CSP_SERVER_HTTP": f"0.0.0.0:{port}",
            "http_proxy": "http://127.0.0.1:9",  # a proxy that is not there
            "HTTP_PROXY": "http://127.0.0.1:9",
        }
        env.pop("no_proxy", None)
        env.pop("NO_PROXY", None)
        run = subprocess.run([sys.executable, "-c", check], env=env, capture_output=True, timeout=30)
        assert run.returncode == 0, run.stderr.decode()
        assert httpx.get(f"{server.endpoints['http']}/readyz", timeout=5).status_code == 200
        server.app._stopping = True  # readiness goes false first when a server stops
        run = subprocess.run([sys.executable, "-c", check], env=env, capture_output=True, timeout=30)
        assert run.returncode != 0
        server.app._stopping = False


# -- Kubernetes ------------------------------------------------------------------------------------
def container(deployment):
    (c,) = deployment["spec"]["template"]["spec"]["containers"]
    return c


def test_k8s_files_parse_and_kustomize_lists_them():
    kust = k8s("kustomization.yaml")[0]
    assert set(kust["resources"]) == {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    for name in kust["resources"]:
        for doc in k8s(name):
            assert doc["apiVersion"] and doc["kind"] in ("Deployment", "Service") and doc["metadata"]["name"]
            if doc["kind"] == "Deployment":
                labels = doc["spec"]["template"]["metadata"]["labels"]
                assert doc["spec"]["selector"]["matchLabels"].items() <= labels.items()


def test_k8s_triton_deployments_services_and_probes():
    docs = k8s("triton.yaml")
    deployments = [d for d in docs if d["kind"] == "Deployment"]
    services = {d["metadata"]["name"]: d for d in docs if d["kind"] == "Service"}
    assert len(deployments) >= 2, "two Triton hosts, so the gateway has one to fail over to"
    for d in deployments:
        c = container(d)
        assert c["image"].startswith("nvcr.io/nvidia/tritonserver:")
        assert c["resources"]["limits"]["nvidia.com/gpu"] == 1
        ports = {p["name"]: p["containerPort"] for p in c["ports"]}
        assert f"--http-port={ports['http']}" in c["args"] and f"--grpc-port={ports['grpc']}" in c["args"]
        assert c["readinessProbe"]["httpGet"] == {"path": "/v2/health/ready", "port": "http"}
        assert c["livenessProbe"]["httpGet"] == {"path": "/v2/health/live", "port": "http"}
        svc = services[d["metadata"]["name"]]
        assert svc["spec"]["selector"].items() <= d["spec"]["template"]["metadata"]["labels"].items()
        assert {"name": "grpc", "port": 8001, "targetPort": "grpc"} in svc["spec"]["ports"]


def test_k8s_gateway_probes_security_and_engine():
    docs = k8s("gateway.yaml")
    (dep,) = [d for d in docs if d["kind"] == "Deployment"]
    (svc,) = [d for d in docs if d["kind"] == "Service"]
    c = container(dep)
    env = {e["name"]: e["value"] for e in c["env"]}
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert env["CSP_SERVER_HTTP"].endswith(f":{ports['http']}") and env["CSP_SERVER_GRPC"].endswith(
        f":{ports['grpc']}"
    )
    # probes on the server's real endpoints (csp_server.http_transport)
    assert c["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": "http"}
    assert c["livenessProbe"]["httpGet"] == {"path": "/livez", "port": "http"}
    from csp_server.http_transport import create_app

    assert {"/readyz", "/livez"} <= {r.path for r in create_app(None, bool, dict).routes}
    # the engine lists every Triton Service, on its gRPC port
    from csp_server.triton.backend import parse_engine_url

    tritons = {d["metadata"]["name"] for d in k8s("triton.yaml") if d["kind"] == "Service"}
    assert {h.split(":")[0] for h in parse_engine_url(env["CSP_SERVER_ENGINE"]).hosts} == tritons
    assert all(h.endswith(":8001") for h in parse_engine_url(env["CSP_SERVER_ENGINE"]).hosts)
    # non-root with the image's numeric user; the token secret readable through fsGroup
    sc = dep["spec"]["template"]["spec"]["securityContext"]
    user = re.search(r"^USER (\d+):(\d+)$", (DOCKER / "Dockerfile").read_text(), re.M)
    assert sc["runAsNonRoot"] and (sc["runAsUser"], sc["runAsGroup"]) == (int(user[1]), int(user[2]))
    assert sc["fsGroup"] == sc["runAsGroup"]
    volumes = {v["name"]: v for v in dep["spec"]["template"]["spec"]["volumes"]}
    assert volumes["token"]["secret"]["defaultMode"] == 0o440
    mounts = {m["name"]: m["mountPath"] for m in c["volumeMounts"]}
    assert env["CSP_SERVER_TOKEN_FILE"].startswith(mounts["token"] + "/")
    assert mounts["data"] == "/data"  # the image's working directory stays writable (read-only root)
    assert {p["targetPort"] for p in svc["spec"]["ports"]} <= set(ports)


def test_no_two_services_in_any_profile_combination_share_a_container_name():
    services = compose()["services"]
    names = [s.get("container_name") for s in services.values() if s.get("container_name")]
    assert len(names) == len(set(names))
    for a, b in itertools.combinations(SERVERS, 2):
        assert set(services[a]["profiles"]).isdisjoint(services[b]["profiles"]), (a, b)
