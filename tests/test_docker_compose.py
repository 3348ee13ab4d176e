"""Docker and Kubernetes files, checked without a Docker engine or a cluster: structure, ports,
profiles, healthchecks (run for real against a server), settings names, commands the CLIs accept,
and the defects a real engine found (issue 26), each by construction: a sim client that cannot
write its output, a missing bundle that crash-loops, a ``down`` that stops nothing, the
project's name, hard-coded host ports, the ``# syntax`` line, the build context filter.

The images and containers themselves run in ``make docker-test`` (tools/docker_test.py), which
needs an engine and is not part of ``make test``.
"""

import importlib.util
import os
import re
import shutil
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
FILES = ("compose.yaml", "compose.gpu.yaml", "compose.fleet.yaml")
DOCKERFILES = ("Dockerfile", "Dockerfile.gpu", "Dockerfile.client", "zenohd/Dockerfile")
DEFAULT = re.compile(r"\$\{([A-Z_]+):-([^}]*)\}")


def load(name):
    return yaml.safe_load((DOCKER / name).read_text())


def merge(base, override):
    """Compose's `extends` merge for what these files use: mappings merged, the rest replaced."""
    out = dict(base)
    for k, v in override.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def services(name="compose.yaml"):
    """A file's services with `extends` resolved (the file it names, relative to docker/)."""
    raw = load(name)["services"]
    out = {}
    for n, s in raw.items():
        if "extends" in s:
            ext = s["extends"]
            base = services(ext["file"])[ext["service"]] if "file" in ext else raw[ext["service"]]
            s = merge(base, {k: v for k, v in s.items() if k != "extends"})
        out[n] = s
    return out


def compose():
    return load("compose.yaml")


def k8s(name):
    return list(yaml.safe_load_all((K8S / name).read_text()))


def resolved(text):
    return DEFAULT.sub(r"\2", text)


def host_ports(service):
    """Host (address, port) pairs a service publishes, ${VAR:-default} resolved to the default."""
    out = []
    for p in service.get("ports", []):
        *addr, host, _container = resolved(p).split(":")
        out.append((addr[0] if addr else "0.0.0.0", host))
    return out


def bundle_mounts(service):
    return [v for v in service.get("volumes", []) if isinstance(v, dict) and v["target"] == "/bundle"]


# -- the project, its files and profiles ------------------------------------------------------------
def test_the_project_is_csp_from_the_repository_root():
    """An included file's `name:` is not the project's: the root file must name it."""
    root = yaml.safe_load((ROOT / "compose.yaml").read_text())
    assert root["name"] == "csp" and root["include"] == ["docker/compose.yaml"]
    names = [load(f)["name"] for f in FILES]
    assert names[0] == "csp" and len(set(names)) == len(names), "one project per file: no shared orphans"


@pytest.mark.parametrize("name", FILES)
def test_down_stops_everything_by_construction(name):
    """A plain `down` acts on the services no profile hides: every service that keeps running
    has none. Only one-shot jobs (restart "no", nothing waits for them to be healthy) may."""
    svcs = services(name)
    waited_healthy = {
        dep
        for s in svcs.values()
        for dep, c in s.get("depends_on", {}).items()
        if c["condition"] == "service_healthy"
    }
    for n, s in svcs.items():
        if s.get("profiles"):
            assert s.get("restart") == "no" and n not in waited_healthy and "healthcheck" not in s, n


def test_make_docker_down_also_removes_the_one_shot_jobs():
    text = (ROOT / "Makefile").read_text()
    down = re.search(r"^docker-down:.*\n((?:\t.*\n)+)", text, re.M).group(1)
    assert "docker compose --profile '*' down" in down
    up = re.search(r"^docker-up:.*\n((?:\t.*\n)+)", text, re.M).group(1)
    assert "manifest.json" in up and "make demo" in up  # a missing bundle is said before compose runs
    test = re.search(r"^test:(.*)$", text, re.M).group(1)
    assert "docker" not in test, "make docker-test is opt-in, never part of make test"
    assert re.search(r"^docker-test:.*\n\t.*tools/docker_test.py", text, re.M)


@pytest.mark.parametrize("name", FILES)
def test_each_project_runs_one_server_and_no_host_port_twice(name):
    svcs = services(name)
    assert len(set(svcs) & set(SERVERS)) == 1, sorted(svcs)
    seen = [hp for n in sorted(svcs) for hp in host_ports(svcs[n])]
    ports = [p for _, p in seen]
    assert len(ports) == len(set(ports)), f"{name} publishes a host port twice: {seen}"
    for n, s in svcs.items():  # every dependency is in the file, and as visible as its dependant
        for dep in s.get("depends_on", {}):
            assert dep in svcs, (n, dep)
            assert set(svcs[dep].get("profiles", [])) <= set(s.get("profiles", [])), (n, dep)


@pytest.mark.parametrize("name", FILES)
def test_every_host_port_comes_from_an_environment_variable(name):
    """A second stack on the host needs only other values, never an override file."""
    spec = re.compile(
        r"^(?:127\.0\.0\.1|\$\{CSP_[A-Z_]+_ADDR:-127\.0\.0\.1\}):\$\{(CSP_[A-Z_]+_PORT):-(\d+)\}:(\d+)$"
    )
    variables = {}
    for n, s in services(name).items():
        for p in s.get("ports", []):
            m = spec.match(p)
            assert m, f"{name} {n}: {p!r} is not 127.0.0.1:${{CSP_..._PORT:-N}}:N"
            var, default, _container = m.groups()
            assert variables.setdefault(var, default) == default, f"{var} has two defaults"
    defaults = list(variables.values())
    assert len(defaults) == len(set(defaults))


def test_routers_are_published_on_loopback_unless_asked():
    """Both routers sit in front of a server that may have no token: loopback by default."""
    for name, router in (("compose.yaml", "zenoh-router"), ("compose.fleet.yaml", "fleet-router")):
        svc = services(name)[router]
        assert host_ports(svc) == [("127.0.0.1", "7448")], (name, svc["ports"])
        assert svc["ports"][0].startswith("${CSP_ROUTER_ADDR:-127.0.0.1}:")
        assert "--no-multicast-scouting" in svc["command"]
        assert svc["image"] == "${CSP_ZENOH_IMAGE:-eclipse/zenoh:1.10.2}"
    assert "tcp/server:7447" in services()["zenoh-router"]["command"]
    assert "tcp/gateway:7447" in services("compose.fleet.yaml")["fleet-router"]["command"]


def test_server_service_ports_healthcheck_and_bundle():
    svcs = services()
    assert set(svcs) == {"bundle-check", "server", "zenoh-router", "sim-client"}
    server = svcs["server"]
    assert server["build"]["context"] == ".." and server["build"]["dockerfile"] == "docker/Dockerfile"
    published = {p.split(":")[-1]: p for p in server["ports"]}
    for port in ("50051", "8000", "8001", "7447"):  # gRPC, HTTP, openpi, Zenoh
        assert resolved(published[port]) == f"127.0.0.1:{port}:{port}", "publish on the host's loopback only"
    check = " ".join(server["healthcheck"]["test"])
    assert "/readyz" in check and server["healthcheck"]["test"][0] == "CMD"
    compile(server["healthcheck"]["test"][-1], "healthcheck", "exec")
    (volume,) = server["volumes"]
    assert volume["target"] == "/bundle" and volume["read_only"]
    assert server["stop_signal"] == "SIGTERM"
    assert "profiles" not in server  # `docker compose up` and `down` need no --profile


# -- a missing bundle -----------------------------------------------------------------------------
@pytest.mark.parametrize("name", FILES)
def test_a_missing_bundle_is_never_created_and_the_server_waits_for_the_check(name):
    svcs = services(name)
    for n, s in svcs.items():
        for m in bundle_mounts(s):  # the daemon would create an empty root-owned folder
            assert m["bind"]["create_host_path"] is False and m["read_only"], n
    (server,) = set(svcs) & set(SERVERS)
    assert svcs[server]["depends_on"]["bundle-check"]["condition"] == "service_completed_successfully"
    assert bundle_mounts(svcs["bundle-check"]) == bundle_mounts(svcs[server])
    assert svcs["bundle-check"]["image"] == svcs[server]["image"]
    for s in svcs.values():  # no bind mount that the daemon would create as root
        for v in s.get("volumes", []):
            assert isinstance(v, dict) and v["bind"]["create_host_path"] is False, v


def test_the_servers_restarts_are_bounded():
    """`unless-stopped` restarted a server that cannot load its bundle every few seconds, forever."""
    restart = resolved(services()["server"]["restart"])
    kind, _, count = restart.partition(":")
    assert kind == "on-failure" and 1 <= int(count) <= 10
    for name in FILES[1:]:
        assert (
            services(name)[{"compose.gpu.yaml": "server-gpu", "compose.fleet.yaml": "gateway"}[name]][
                "restart"
            ]
            == services()["server"]["restart"]
        )


def run_bundle_check(folder: Path) -> subprocess.CompletedProcess:
    code = services()["bundle-check"]["entrypoint"]
    assert code[:2] == ["python", "-c"]
    return subprocess.run(
        [sys.executable, "-c", code[2].replace("'/bundle/", f"'{folder}/")], capture_output=True, text=True
    )


def test_bundle_check_refuses_an_empty_folder_with_how_to_make_a_bundle(tmp_path):
    from support import FixtureConfig, build_bundle

    run = run_bundle_check(tmp_path)
    assert run.returncode == 1 and "make demo" in run.stderr and "CSP_BUNDLE_DIR" in run.stderr
    (tmp_path / "manifest.json").mkdir()  # a folder by that name is no manifest either
    assert run_bundle_check(tmp_path).returncode == 1
    bundle = tmp_path / "b"
    build_bundle(bundle, FixtureConfig(hidden=8))
    assert run_bundle_check(bundle).returncode == 0


# -- the sim client writes as the checkout's owner ---------------------------------------------
def test_sim_client_runs_as_the_owner_of_its_output_folder():
    sim = services()["sim-client"]
    assert sim["profiles"] == ["sim"] and sim["restart"] == "no"
    assert sim["user"] == "0:0" and sim["cap_drop"] == ["ALL"] and set(sim["cap_add"]) == {"SETUID", "SETGID"}
    assert "no-new-privileges:true" in sim["security_opt"]
    assert sim["entrypoint"][0] == "csp-run-as-owner" and sim["entrypoint"][-1] == "csp-client"
    (out,) = sim["volumes"]
    assert out["target"] == sim["entrypoint"][1] and resolved(out["source"]) == ".."
    assert resolved(sim["entrypoint"][2]) == "demo_out/compose"
    assert "/" not in sim["command"][sim["command"].index("--video") + 1]  # relative: in the output folder
    client = (DOCKER / "Dockerfile.client").read_text()
    assert "COPY docker/run-as-owner.sh /usr/local/bin/csp-run-as-owner" in client
    assert os.access(DOCKER / "run-as-owner.sh", os.X_OK)
    assert sim["depends_on"]["server"]["condition"] == "service_healthy"


def test_sim_client_command_is_accepted_by_csp_client():
    """The compose command parses: csp-client --robot sim refuses to start without --task."""
    from csp_client.cli import build_parser

    command = [resolved(c) for c in compose()["services"]["sim-client"]["command"]]
    args = build_parser().parse_args(command)
    assert args.robot == "sim" and args.task == "peg_insert" and args.server == "grpc://server:50051"
    from csp_sim.tasks import get_task_class

    assert get_task_class(args.task)


needs_root = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("setpriv") is None, reason="changing user needs root and setpriv"
)


def run_as_owner(root, sub, *cmd, env=None):
    return subprocess.run(
        ["sh", str(DOCKER / "run-as-owner.sh"), str(root), sub, *cmd],
        capture_output=True,
        text=True,
        env={"PATH": os.environ["PATH"], **(env or {})},
        timeout=30,
    )


@needs_root
def test_run_as_owner_makes_the_folder_and_runs_as_the_roots_owner(tmp_path):
    root = tmp_path / "checkout"
    root.mkdir()
    os.chown(root, 12345, 23456)
    run = run_as_owner(root, "demo_out/compose", "sh", "-c", 'id -u; id -g; id -G; pwd; touch "video.mp4"')
    assert run.returncode == 0, run.stderr
    uid, gid, groups, cwd, *_ = run.stdout.split("\n")
    assert (uid, gid, groups) == ("12345", "23456", "23456")  # no root group left
    assert cwd == str(root / "demo_out" / "compose")
    for p in (root / "demo_out", root / "demo_out" / "compose", root / "demo_out" / "compose" / "video.mp4"):
        assert (p.stat().st_uid, p.stat().st_gid) == (12345, 23456), p
    root.chmod(0o777)  # CSP_UID/CSP_GID win over the owner (a folder that user can write)
    run = run_as_owner(root, "x", "id", "-u", env={"CSP_UID": "4242", "CSP_GID": "4243"})
    assert run.returncode == 0 and run.stdout.strip() == "4242", run.stderr
    assert ((root / "x").stat().st_uid, (root / "x").stat().st_gid) == (4242, 4243)


@needs_root
@pytest.mark.parametrize(
    "sub,env",
    [("../escaped", {}), ("a/../../escaped", {}), ("ok", {"CSP_UID": "0;id"}), ("ok", {"CSP_GID": "x"})],
)
def test_run_as_owner_refuses_escapes_and_odd_ids(tmp_path, sub, env):
    root = tmp_path / "checkout"
    root.mkdir()
    os.chown(root, 12345, 12345)
    run = run_as_owner(root, sub, "true", env=env)
    assert run.returncode == 2 and "error:" in run.stderr
    assert not (tmp_path / "escaped").exists() and not (root / "ok").exists()


@needs_root
def test_run_as_owner_needs_an_existing_root(tmp_path):
    run = run_as_owner(tmp_path / "missing", "out", "true")
    assert run.returncode == 2 and not (tmp_path / "missing").exists()


# -- GPU and fleet ----------------------------------------------------------------------------------
def test_gpu_project_is_the_cpu_server_on_the_gpu_image():
    gpu = services("compose.gpu.yaml")["server-gpu"]
    cpu = services()["server"]
    assert gpu["build"]["dockerfile"] == "docker/Dockerfile.gpu" and gpu["image"].split("/")[-1].startswith(
        "server-gpu:"
    )
    assert gpu["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
    assert gpu["ports"] == cpu["ports"] and gpu["volumes"] == cpu["volumes"]
    assert (
        gpu["healthcheck"]["test"] == cpu["healthcheck"]["test"]
        and gpu["healthcheck"]["start_period"] == "120s"
    )
    assert services("compose.gpu.yaml")["bundle-check"]["image"] == gpu["image"]


def test_fleet_project_triton_gateway_and_router():
    svcs = services("compose.fleet.yaml")
    triton, gateway, router = svcs["triton"], svcs["gateway"], svcs["fleet-router"]
    assert triton["image"].startswith("nvcr.io/nvidia/tritonserver:")
    assert triton["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
    assert "--model-repository=/models" in triton["command"] and "--grpc-port=8001" in triton["command"]
    assert triton["volumes"][0]["target"] == "/models" and triton["volumes"][0]["read_only"]
    assert "/v2/health/ready" in triton["healthcheck"]["test"][-1]
    compile(triton["healthcheck"]["test"][-1], "healthcheck", "exec")
    env = gateway["environment"]
    assert (
        resolved(env["CSP_SERVER_ENGINE"]) == "triton://triton:8001" and env["CSP_SERVER_BUNDLE"] == "/bundle"
    )
    assert gateway["depends_on"]["triton"]["condition"] == "service_healthy"
    assert "deploy" not in gateway  # the gateway needs no GPU
    assert router["depends_on"] == {"gateway": {"condition": "service_healthy"}}
    from csp_server.triton.backend import parse_engine_url

    assert parse_engine_url(resolved(env["CSP_SERVER_ENGINE"])).hosts == ["triton:8001"]


def test_the_zenohd_stand_in_takes_the_routers_command():
    """Where eclipse/zenoh cannot be pulled, the stand-in runs the same services unchanged."""
    spec = importlib.util.spec_from_file_location("zenohd_standin", DOCKER / "zenohd" / "zenohd.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for name, router in (("compose.yaml", "zenoh-router"), ("compose.fleet.yaml", "fleet-router")):
        args = mod.build_parser().parse_args(services(name)[router]["command"])  # exits on an unknown flag
        assert args.config == "/etc/zenoh/router.json5" and args.no_multicast_scouting
    args = mod.build_parser().parse_args(services()["zenoh-router"]["command"])
    args.config = str(DOCKER / "zenoh-router.json5")  # what the container mounts there
    ns = args
    import json

    cfg = mod.build_config(ns)
    got = {k: json.loads(cfg.get_json(k)) for k in ("mode", "connect/endpoints", "listen/endpoints")}
    assert got == {
        "mode": "router",
        "connect/endpoints": ["tcp/server:7447"],
        "listen/endpoints": ["tcp/0.0.0.0:7447"],
    }
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


# -- images: build context, build secrets, syntax line ---------------------------------------------------
@pytest.mark.parametrize("name", DOCKERFILES)
def test_no_dockerfile_fetches_a_frontend(name):
    """`# syntax=` makes every BuildKit build pull a frontend image: offline builds fail on it."""
    assert not re.search(r"^#\s*syntax\s*=", (DOCKER / name).read_text(), re.M | re.I)


def dockerignore_excludes(patterns, path):
    """Docker's .dockerignore matching (filepath.Match per segment, `**` any depth, a matched
    folder excludes what is inside, `!` re-includes), enough for these patterns."""

    def regex(p):
        out = ""
        for part in re.split(r"(\*\*/|\*\*|\*|\?)", p.strip("/")):
            out += {"**/": "(?:.*/)?", "**": ".*", "*": "[^/]*", "?": "[^/]"}.get(part, re.escape(part))
        return re.compile(out + "(?:/.*)?$")

    excluded = False
    for p in patterns:
        negate = p.startswith("!")
        if regex(p.lstrip("!")).match(path):
            excluded = not negate
    return excluded


def dockerignore():
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    return [x.strip() for x in lines if x.strip() and not x.startswith("#")]


def test_the_root_dockerignore_keeps_a_checkout_out_of_every_build():
    """The classic builder, podman and buildah read only the context's .dockerignore."""
    pats = dockerignore()
    for path in (
        ".venv/lib/python3.11/site-packages/torch/__init__.py",
        "client/.venv/bin/python",
        "demo_out/bundle/manifest.json",
        "demo_vision_out/checkpoint/checkpoint.json",
        "protos/csp_protos/v1/policy_pb2.py",
        "protos/csp_protos/v1/policy_pb2_grpc.py",
        "protos/csp_protos/v1/policy_pb2.pyi",
        "server/csp_server/__pycache__/app.cpython-311.pyc",
        ".git/HEAD",
        "causal_spectral_policy.egg-info/PKG-INFO",
        "artifacts/token",
    ):
        assert dockerignore_excludes(pats, path), path
    # one filter: a Dockerfile-specific one would win over it for BuildKit and drift from it
    assert not list(DOCKER.rglob("*.dockerignore"))


@pytest.mark.parametrize("name", DOCKERFILES)
def test_every_copied_source_passes_the_dockerignore(name):
    pats = dockerignore()
    for line in (DOCKER / name).read_text().splitlines():
        if line.startswith("COPY") and "--from" not in line:
            for src in line.split()[1:-1]:
                assert not dockerignore_excludes(pats, src.rstrip("/")), f"{name}: COPY {src} is ignored"
                if (ROOT / src).is_dir():
                    kept = [
                        f
                        for f in (ROOT / src).rglob("*")
                        if f.is_file() and "_pb2" not in f.name and "__pycache__" not in f.parts
                    ]
                    assert kept and not any(
                        dockerignore_excludes(pats, str(f.relative_to(ROOT))) for f in kept
                    ), src


@pytest.mark.parametrize("name", DOCKERFILES)
def test_pip_index_and_ca_come_from_build_secrets_never_the_image(name):
    text = (DOCKER / name).read_text()
    runs = re.findall(r"^RUN (.*?)(?<!\\)\n", text, re.M | re.S)
    pip_runs = [r for r in runs if "pip install" in r]
    assert pip_runs
    for r in pip_runs:
        assert "--mount=type=secret,id=pip_conf" in r and "--mount=type=secret,id=pip_ca" in r
        assert "PIP_CONFIG_FILE=/run/secrets/pip_conf" in r and "PIP_CERT=/run/secrets/pip_ca" in r
    # nothing that would stay in the image or its history
    assert not re.search(
        r"^(ENV|ARG)\b.*\bPIP_(INDEX_URL|EXTRA_INDEX_URL|CERT|CONFIG_FILE|TRUSTED_HOST)", text, re.M
    )
    assert not re.search(r"^COPY .*(pip\.conf|\.crt|\.pem)", text, re.M)


@pytest.mark.parametrize("name", FILES)
def test_compose_passes_the_build_secrets_and_defaults_to_none(name):
    data = load(name)
    for n, s in services(name).items():
        if "build" in s:
            assert s["build"]["secrets"] == ["pip_conf", "pip_ca"], n
    assert data["secrets"]["pip_conf"]["file"] == "${CSP_PIP_CONF:-/dev/null}"
    assert data["secrets"]["pip_ca"]["file"] == "${CSP_PIP_CA:-/dev/null}"


def test_images_ship_csp_data():
    """`csp-data` is a console script of the one distribution: its package must be in the image."""
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["csp-data"].startswith("csp_data.")
    for name in ("Dockerfile", "Dockerfile.gpu", "Dockerfile.client"):
        text = (DOCKER / name).read_text()
        assert re.search(r"^COPY data/ data/$", text, re.M), name
        assert "csp_data.cli" in text, f"{name}: the import check leaves csp_data out"


def env_names(text):
    return re.findall(rf"\b{ENV_PREFIX}([A-Z_]+)=", text)


def test_every_csp_server_setting_named_in_docker_files_exists():
    c = compose()
    names = set(c["x-server-env"]) | set(services("compose.fleet.yaml")["gateway"]["environment"])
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
        ["git", "ls-files", "core", "protos/csp_protos", "server", "client", "sim_robot", "training", "data"],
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
            assert doc["apiVersion"] and doc["metadata"]["name"]
            assert doc["kind"] in ("Deployment", "Service", "PodDisruptionBudget", "NetworkPolicy")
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


def test_k8s_gateway_image_must_be_built_and_pushed():
    """`causal-spectral-policy/server:latest` could not be pulled as written: the manifests name
    a placeholder that kustomize replaces, and until it is set it names a registry that never
    resolves (an ErrImagePull that says so), never someone else's image."""
    kust = k8s("kustomization.yaml")[0]
    (entry,) = kust["images"]
    (dep,) = [d for d in k8s("gateway.yaml") if d["kind"] == "Deployment"]
    assert container(dep)["image"] == entry["name"] == "csp-server"
    assert entry["newName"].split("/")[0].endswith(".invalid")
    text = (K8S / "kustomization.yaml").read_text()
    assert "docker build -f docker/Dockerfile" in text and "kustomize edit set image csp-server=" in text


def all_k8s():
    return [d for n in k8s("kustomization.yaml")[0]["resources"] for d in k8s(n)]


def test_k8s_disruption_budgets_cover_gateway_and_triton():
    docs = all_k8s()
    pdbs = [d for d in docs if d["kind"] == "PodDisruptionBudget"]
    deployments = [d for d in docs if d["kind"] == "Deployment"]
    for dep in deployments:
        labels = dep["spec"]["template"]["metadata"]["labels"]
        covering = [p for p in pdbs if p["spec"]["selector"]["matchLabels"].items() <= labels.items()]
        assert len(covering) == 1, dep["metadata"]["name"]
        assert covering[0]["spec"]["maxUnavailable"] == 1
    # one budget over both Triton hosts: a drain never takes the gateway's last one
    (triton,) = [p for p in pdbs if p["metadata"]["name"] == "csp-triton"]
    assert (
        sum(
            triton["spec"]["selector"]["matchLabels"].items()
            <= d["spec"]["template"]["metadata"]["labels"].items()
            for d in deployments
        )
        >= 2
    )


def test_k8s_network_policies_let_only_the_gateway_reach_triton():
    docs = all_k8s()
    policies = {d["metadata"]["name"]: d for d in docs if d["kind"] == "NetworkPolicy"}
    triton, gateway = policies["csp-triton"], policies["csp-gateway"]
    assert set(triton["spec"]["policyTypes"]) == {"Ingress", "Egress"} and triton["spec"]["egress"] == []
    grpc_rule = [r for r in triton["spec"]["ingress"] if {"protocol": "TCP", "port": 8001} in r["ports"]]
    assert grpc_rule == [
        {
            "from": [{"podSelector": {"matchLabels": {"app.kubernetes.io/name": "csp-gateway"}}}],
            "ports": [{"protocol": "TCP", "port": 8001}],
        }
    ]
    (gw_dep,) = [d for d in docs if d["kind"] == "Deployment" and d["metadata"]["name"] == "csp-gateway"]
    ports = {p["containerPort"] for p in container(gw_dep)["ports"]}
    allowed = {p["port"] for r in gateway["spec"]["ingress"] for p in r["ports"]}
    assert allowed == ports  # every port the gateway serves, no other
    egress_ports = {p["port"] for r in gateway["spec"]["egress"] for p in r["ports"]}
    assert egress_ports == {8001, 53}
    for pol in policies.values():
        sel = pol["spec"]["podSelector"]["matchLabels"]
        assert any(
            sel.items() <= d["spec"]["template"]["metadata"]["labels"].items()
            for d in docs
            if d["kind"] == "Deployment"
        )


# -- make docker-test's own pieces (tools/docker_test.py), without an engine ----------------------
def docker_test():
    if "docker_test" not in sys.modules:  # dataclasses look their module up in sys.modules
        spec = importlib.util.spec_from_file_location("docker_test", ROOT / "tools" / "docker_test.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules["docker_test"] = mod
        spec.loader.exec_module(mod)
    return sys.modules["docker_test"]


def test_docker_test_reads_dockers_nanosecond_timestamps():
    dt = docker_test()
    assert dt.docker_time("2026-12-23T21:05:01.123456789Z") == pytest.approx(1798059901.123456, abs=1e-6)
    assert dt.docker_time("2026-12-23T21:05:01Z") == 1798059901.0
    assert dt.docker_time("2026-12-23T21:05:01.5Z") - dt.docker_time(
        "2026-12-23T21:05:00.75Z"
    ) == pytest.approx(0.75)


def test_docker_test_prints_one_line_per_check_and_a_closing_count(capsys):
    dt = docker_test()
    res = dt.Results()
    with res.check("passes") as note:
        note["detail"] = "fine"
    with res.check("fails"):
        raise dt.CheckFailed("exited 1:\nthe reason")
    with res.check("crashes"):
        raise KeyError("Health")
    with res.check("skips"):
        raise dt.Skip("no GPU here")
    out = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in out if not line.startswith(" ")] == ["PASS", "FAIL", "FAIL", "SKIP"]
    assert "the reason" in "\n".join(out) and "KeyError" in "\n".join(out) and "no GPU here" in out[-1]
    # the plain closing line CI reads: 'N passed, N failed, N skipped'
    assert res.summary() == "1 passed, 2 failed, 1 skipped"


def test_docker_test_gives_pip_the_hosts_ca_bundle(tmp_path, monkeypatch):
    dt = docker_test()
    pem = tmp_path / "ca.pem"
    pem.write_text("-----BEGIN CERTIFICATE-----\n")
    for var in ("PIP_CERT", "SSL_CERT_FILE", "REQUESTS_CA_BUNDLE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("SSL_CERT_FILE", str(pem))
    assert dt.ca_bundle() == str(pem)
    monkeypatch.setenv("PIP_CERT", str(tmp_path / "missing.pem"))  # a variable naming no file is passed over
    assert dt.ca_bundle() == str(pem)
    stack = dt.Stack(tmp_path, tag="t1")
    assert stack.env["CSP_PIP_CA"] == str(pem) and stack.env["COMPOSE_PROJECT_NAME"] == "csp-dockertest"
    ports = [int(stack.env[f"CSP_{k}_PORT"]) for k in ("GRPC", "HTTP", "OPENPI", "ZENOH", "ROUTER")]
    assert len(set(ports)) == 5 and 50051 not in ports  # never a developer's own stack's ports


def deps_module():
    spec = importlib.util.spec_from_file_location("docker_deps", DOCKER / "deps.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name", ["Dockerfile", "Dockerfile.gpu", "Dockerfile.client"])
def test_the_dependency_layer_installs_what_the_package_install_needs(name):
    """The cached layer's requirements are the extras the image installs, self-references
    followed: nothing left for the package step to fetch, nothing of the package itself."""
    text = (DOCKER / name).read_text()
    layer = re.search(r"python /tmp/deps.py pyproject.toml (\S+)", text).group(1)
    package = re.search(r'pip install (?:--no-deps )?-c constraints/dev.txt (?:"\.\[([^\]]+)\]"|\.)', text)
    assert package, name
    if package.group(1):
        assert layer.split(",") == package.group(1).split(","), name
    # the dependency layer comes before any source is copied
    assert (
        text.index("/tmp/deps.py pyproject.toml")
        < text.index("COPY setup.py")
        < text.index("COPY core/ core/")
    )
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = deps_module().requirements(str(ROOT / "pyproject.toml"), layer.split(","))
    assert not [r for r in reqs if r.startswith(project["name"])]
    for extra in layer.split(","):
        for r in project["optional-dependencies"][extra]:
            assert r in reqs or r.startswith(project["name"]), (extra, r)


def test_deps_follows_self_references_and_refuses_an_unknown_extra(tmp_path):
    (tmp_path / "pyproject.toml").write_text(
        '[project]\nname = "p"\ndependencies = ["numpy"]\n[project.optional-dependencies]\n'
        'a = ["x>=1", "p[b,c]"]\nb = ["y", "p [c]"]\nc = ["z", "x>=1", "p[a]"]\n'  # a cycle ends
    )
    deps = deps_module()
    assert deps.requirements(str(tmp_path / "pyproject.toml"), ["a"]) == ["numpy", "x>=1", "y", "z"]
    with pytest.raises(SystemExit, match="no extra 'd'"):
        deps.requirements(str(tmp_path / "pyproject.toml"), ["d"])
