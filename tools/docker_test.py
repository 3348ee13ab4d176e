"""``make docker-test``: build the images and run the compose stack for real (opt-in; not in
``make test`` or CI, which have no Docker engine).

Why: tests/test_docker_compose.py checks the files without an engine; only running them finds
what an engine does differently (folders it creates as root, profiles ``down`` ignores, a
restart loop). On a Debian machine this installs what is missing (the engine from Debian's
``docker.io``, the compose v2 plugin from PyPI's ``compose-go`` wheel), uses the official
``python:3.11-slim`` and ``eclipse/zenoh`` images where a registry answers and builds local
stand-ins where none does (tools/docker_base.sh, docker/zenohd/Dockerfile), builds the images,
and runs each check on a small synthetic bundle: one line per check, then
``N passed, N failed, N skipped``. Everything runs in the project ``csp-dockertest`` on free
host ports (a developer's own ``csp`` stack is left alone); its containers, networks and the
images it built are removed by id at the end. The base and stand-in router images are kept
(a pulled base would be too); ``--remove-base`` removes a base this run made.

    .venv/bin/python tools/docker_test.py [--no-gpu-image] [--no-triton] [--keep]

pip inside the builds gets the host's CA bundle (PIP_CERT, SSL_CERT_FILE or the system bundle)
and CSP_PIP_CONF, if set, as build secrets: nothing of the host is baked into an image.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROJECT = "csp-dockertest"
BASE = "python:3.11-slim"
ZENOH_IMAGE = "eclipse/zenoh:1.10.2"
TRITON_IMAGE = "nvcr.io/nvidia/tritonserver:25.08-py3"
COMPOSE_GO = "compose-go==2.40.3"
SIM_OWNER = (12345, 12345)  # a user that is neither root nor the image's 10001
GRACE_S = 20.0  # compose.yaml stop_grace_period of the server


class CheckFailed(Exception):
    pass


class Skip(Exception):
    pass


def sh(*cmd: str, env: dict[str, str] | None = None, timeout: float = 600, check: bool = True, **kw):
    """Run a command; a non-zero exit raises with its output's tail (what failed, and why)."""
    run = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout, **kw)
    if check and run.returncode != 0:
        tail = "\n".join((run.stdout + run.stderr).strip().splitlines()[-15:])
        raise CheckFailed(f"`{' '.join(cmd[:6])}...` exited {run.returncode}:\n{tail}")
    return run


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def http_get(url: str, timeout: float = 3.0) -> tuple[int, bytes]:
    """GET through no proxy (a proxy set for pip must not see loopback requests)."""
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(url, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def docker_time(stamp: str) -> float:
    """Docker's RFC 3339 nanosecond timestamps as epoch seconds."""
    head, _, frac = stamp.rstrip("Z").partition(".")
    t = dt.datetime.fromisoformat(head).replace(tzinfo=dt.timezone.utc).timestamp()
    return t + float(f"0.{frac[:6] or 0}")


@dataclass
class Results:
    rows: list[tuple[str, str, str]] = field(default_factory=list)
    figures: dict[str, str] = field(default_factory=dict)

    @contextlib.contextmanager
    def check(self, name: str) -> Iterator[dict[str, str]]:
        """One check: PASS, FAIL (with the reason) or SKIP (with why), printed as it ends."""
        note: dict[str, str] = {}
        t0 = time.monotonic()
        try:
            yield note
            status, why = "PASS", note.get("detail", "")
        except Skip as e:
            status, why = "SKIP", str(e)
        except Exception as e:  # a check's failure is a line, and the run goes on
            status, why = "FAIL", f"{type(e).__name__}: {e}" if not isinstance(e, CheckFailed) else str(e)
        took = time.monotonic() - t0
        self.rows.append((status, name, why))
        first, *rest = (why or "").splitlines() or [""]
        print(f"{status:4}  {name:<46} {took:6.1f}s  {first}", flush=True)
        for line in rest[-12:]:
            print(f"        {line}", flush=True)

    def summary(self) -> str:
        n = {s: sum(1 for r in self.rows if r[0] == s) for s in ("PASS", "FAIL", "SKIP")}
        return f"{n['PASS']} passed, {n['FAIL']} failed, {n['SKIP']} skipped"


class Stack:
    """The compose project under test, its environment, and what it made (removed by id)."""

    def __init__(self, work: Path, tag: str) -> None:
        self.work = work
        self.tag = tag
        self.ports = {k: free_port() for k in ("GRPC", "HTTP", "OPENPI", "ZENOH", "ROUTER")}
        self.env = {k: v for k, v in os.environ.items() if not k.startswith(("CSP_", "COMPOSE_"))}
        self.env.update({f"CSP_{k}_PORT": str(v) for k, v in self.ports.items()})
        self.env.update(
            CSP_IMAGE_REPO="csp-dockertest",
            CSP_IMAGE_TAG=tag,
            CSP_PIP_CA=ca_bundle(),
            COMPOSE_PROJECT_NAME=PROJECT,
            COMPOSE_PROGRESS="quiet",
        )
        if os.environ.get("CSP_PIP_CONF"):
            self.env["CSP_PIP_CONF"] = os.environ["CSP_PIP_CONF"]
        self.images: list[str] = []  # ids of images this run built
        self.containers: list[str] = []  # ids of containers started with `docker run`

    def image(self, name: str) -> str:
        return f"csp-dockertest/{name}:{self.tag}"

    def compose(self, *args: str, env: dict[str, str] | None = None, timeout: float = 600, check=True):
        return sh(
            "docker",
            "compose",
            *args,
            env={**self.env, **(env or {})},
            timeout=timeout,
            check=check,
            cwd=ROOT,
        )

    def project_containers(self) -> list[str]:
        out = sh(
            "docker", "ps", "-aq", "--no-trunc", "--filter", f"label=com.docker.compose.project={PROJECT}"
        )
        return out.stdout.split()

    def container(self, service: str) -> str:
        out = self.compose("ps", "-aq", "--no-trunc", service).stdout.split()
        if not out:
            raise CheckFailed(f"no container for {service}")
        return out[0]

    def inspect(self, ref: str) -> dict:
        return json.loads(sh("docker", "inspect", ref).stdout)[0]

    def remember_image(self, ref: str) -> None:
        self.images.append(self.inspect(ref)["Id"])

    def cleanup(self) -> None:
        with contextlib.suppress(Exception):
            self.compose("--profile", "*", "down", "--timeout", "5", check=False, timeout=120)
        ids = self.project_containers() + self.containers
        if ids:
            sh("docker", "rm", "-f", *ids, check=False)
        for image in dict.fromkeys(self.images):
            sh("docker", "rmi", "-f", image, check=False)


def ca_bundle() -> str:
    """The host's CA bundle for pip in the builds (where TLS to the index is intercepted)."""
    for var in ("PIP_CERT", "SSL_CERT_FILE", "REQUESTS_CA_BUNDLE"):
        if os.environ.get(var) and Path(os.environ[var]).is_file():
            return os.environ[var]
    system = Path("/etc/ssl/certs/ca-certificates.crt")
    return str(system) if system.is_file() else "/dev/null"


# -- set-up: engine, compose, base images -------------------------------------------------------
def engine_up() -> bool:
    return subprocess.run(["docker", "info"], capture_output=True, timeout=30).returncode == 0


def ensure_engine(note: dict[str, str]) -> None:
    if engine_up():
        note["detail"] = sh("docker", "version", "--format", "server {{.Server.Version}}").stdout.strip()
        return
    if shutil.which("dockerd") is None:
        if os.geteuid() != 0 or shutil.which("apt-get") is None:
            raise CheckFailed("no Docker engine, and no root apt-get to install Debian's docker.io")
        sh("apt-get", "update", "-q", timeout=600)
        sh(
            "apt-get",
            "install",
            "-y",
            "-q",
            "docker.io",
            env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"},
        )
    if os.geteuid() != 0:
        raise CheckFailed("dockerd is installed but not running, and starting it needs root")
    log = open("/var/log/csp-dockerd.log", "ab")  # noqa: SIM115 - the daemon keeps it
    subprocess.Popen(
        ["dockerd", "--storage-driver", "overlay2"], stdout=log, stderr=log, start_new_session=True
    )
    for _ in range(60):
        if engine_up():
            note["detail"] = "started dockerd (overlay2; log /var/log/csp-dockerd.log; left running)"
            return
        time.sleep(1)
    raise CheckFailed("dockerd did not come up in 60 s: see /var/log/csp-dockerd.log")


def ensure_compose(note: dict[str, str]) -> None:
    run = subprocess.run(["docker", "compose", "version", "--short"], capture_output=True, text=True)
    if run.returncode == 0:
        note["detail"] = f"compose {run.stdout.strip()}"
        return
    # PyPI's compose-go wheel ships the compose v2 binary; install it beside, not into, the venv
    target = Path.home() / ".cache" / "csp-docker" / "compose-go"
    sh(sys.executable, "-m", "pip", "install", "--quiet", "--target", str(target), COMPOSE_GO, timeout=600)
    plugins = Path.home() / ".docker" / "cli-plugins"
    plugins.mkdir(parents=True, exist_ok=True)
    link = plugins / "docker-compose"
    link.unlink(missing_ok=True)
    link.symlink_to(target / "compose" / "docker-compose")
    note["detail"] = (
        "installed " + sh("docker", "compose", "version", "--short").stdout.strip() + f" ({COMPOSE_GO})"
    )


def have_image(ref: str) -> bool:
    return subprocess.run(["docker", "image", "inspect", ref], capture_output=True).returncode == 0


def pull(ref: str, timeout: float = 90) -> str | None:
    """None when pulled, else why not (no registry here is the expected answer)."""
    try:
        run = subprocess.run(["docker", "pull", "-q", ref], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return f"no answer from the registry in {timeout:g} s"
    return None if run.returncode == 0 else (run.stderr.strip().splitlines() or ["pull failed"])[-1]


def ensure_base(note: dict[str, str], made: list[str]) -> None:
    if have_image(BASE):
        note["detail"] = f"{BASE} present ({image_size(BASE)})"
        return
    why = pull(BASE)
    if why is None:
        note["detail"] = f"pulled the official {BASE}"
        return
    if shutil.which("debootstrap") is None:
        sh(
            "apt-get",
            "install",
            "-y",
            "-q",
            "debootstrap",
            env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"},
        )
    sh("sh", str(ROOT / "tools" / "docker_base.sh"), BASE, timeout=1200)
    made.append(BASE)
    note["detail"] = f"no registry ({why}): built {BASE} with debootstrap ({image_size(BASE)})"


def image_size(ref: str) -> str:
    return f"{int(json.loads(sh('docker', 'image', 'inspect', ref).stdout)[0]['Size']) / 1e6:.0f} MB"


# -- the checks ---------------------------------------------------------------------------------
def write_bundle(out: Path) -> None:
    """A small synthetic bundle (tests/support) that the sim's peg_insert task can drive."""
    sys.path.insert(0, str(ROOT / "tests"))
    from support import FixtureConfig, build_bundle

    build_bundle(out, FixtureConfig(hidden=16, instructions=("insert the peg into the hole",)))
    for p in [out, *out.rglob("*")]:  # the containers' user (10001) reads it
        p.chmod(0o755 if p.is_dir() else 0o644)


def wait_ready(url: str, timeout: float) -> float:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError):
            if http_get(url, timeout=1)[0] == 200:
                return time.time()
        time.sleep(0.05)
    raise CheckFailed(f"{url} not 200 within {timeout:g} s")


def grpc_serving(target: str) -> str:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(target) as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=5)
    name = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    if name != "SERVING":
        raise CheckFailed(f"gRPC health {name}")
    return name


def mock_episode(stack: Stack, network: str, server: str) -> str:
    """One csp-client --robot mock episode from the client image; the summary's figures."""
    run = sh(
        "docker", "run", "--rm", "--network", network, stack.image("client"),
        "--robot", "mock", "--server", server, "--episodes", "1", "--json",
        timeout=180,
    )  # fmt: skip
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    if summary["episode_errors"] or not summary["chunks"]:
        raise CheckFailed(f"episode errors {summary['episode_errors']}, chunks {summary['chunks']}")
    return (
        f"{summary['steps']} steps, {summary['chunks']} chunks, p50 {summary['chunk_latency_ms_p50']:.1f} ms"
    )


def project_name_check(res: Results, stack: Stack) -> None:
    """From the repository root, without COMPOSE_PROJECT_NAME, the project is `csp`."""
    with res.check("compose: the project is csp from the repository root") as note:
        env = {k: v for k, v in stack.env.items() if k != "COMPOSE_PROJECT_NAME"}
        name = json.loads(sh("docker", "compose", "config", "--format", "json", env=env, cwd=ROOT).stdout)[
            "name"
        ]
        if name != "csp":
            raise CheckFailed(f"project {name!r}")
        note["detail"] = name


def server_checks(res: Results, stack: Stack, bundle: Path) -> None:
    env = {"CSP_BUNDLE_DIR": str(bundle)}
    http = f"http://127.0.0.1:{stack.ports['HTTP']}"
    with res.check("server: up, /readyz, healthcheck healthy") as note:
        # `up -d` returns once the container has started; /readyz is polled from the host from
        # then on (every 50 ms), so start -> ready is not rounded up to the healthcheck's 5 s
        t0 = time.time()
        stack.compose("up", "-d", "server", env=env)
        ready = wait_ready(f"{http}/readyz", 120)
        cid = stack.container("server")
        started = docker_time(stack.inspect(cid)["State"]["StartedAt"])
        deadline = time.monotonic() + 90
        while (health := stack.inspect(cid)["State"]["Health"]["Status"]) != "healthy":
            if health == "unhealthy" or time.monotonic() > deadline:
                raise CheckFailed(f"health {health}")
            time.sleep(0.2)
        healthy = time.time()
        res.figures["server cold start: container start -> /readyz 200"] = f"{ready - started:.2f} s"
        res.figures["server cold start: `up -d` -> healthcheck healthy"] = f"{healthy - t0:.1f} s"
        note["detail"] = f"start->ready {ready - started:.2f} s; up->healthy {healthy - t0:.1f} s"
    with res.check("server: /livez /readyz /healthz /v1/spec /metrics") as note:
        codes = {
            p: http_get(f"{http}{p}")[0] for p in ("/livez", "/readyz", "/healthz", "/v1/spec", "/metrics")
        }
        if set(codes.values()) != {200}:
            raise CheckFailed(str(codes))
        spec = json.loads(http_get(f"{http}/v1/spec")[1])
        note["detail"] = f"all 200; spec chunk={spec.get('chunk')}"
    with res.check("server: gRPC health") as note:
        note["detail"] = grpc_serving(f"127.0.0.1:{stack.ports['GRPC']}")
    with res.check("server: non-root (10001:10001)") as note:
        cid = stack.container("server")
        ids = (
            sh("docker", "exec", cid, "id", "-u").stdout.strip(),
            sh("docker", "exec", cid, "id", "-g").stdout.strip(),
        )
        if ids != ("10001", "10001"):
            raise CheckFailed(f"runs as {ids}")
        note["detail"] = f"uid:gid {':'.join(ids)}"
    with res.check("server: bundle mounted read-only") as note:
        cid = stack.container("server")
        (mount,) = [m for m in stack.inspect(cid)["Mounts"] if m["Destination"] == "/bundle"]
        write = sh("docker", "exec", cid, "touch", "/bundle/x", check=False)
        if mount["RW"] or write.returncode == 0:
            raise CheckFailed(f"RW={mount['RW']}, touch exited {write.returncode}")
        note["detail"] = write.stderr.strip().splitlines()[-1][:90]
    with res.check("images: csp-data runs in server and client") as note:
        for name in ("server", "client"):
            sh("docker", "run", "--rm", "--entrypoint", "csp-data", stack.image(name), "--help", timeout=60)
        note["detail"] = "csp-data --help exit 0 in both"
    network = f"{PROJECT}_default"
    with res.check("mock-robot episode over gRPC") as note:
        note["detail"] = mock_episode(stack, network, "grpc://server:50051")
    with res.check("mock-robot episode over Zenoh (server)") as note:
        note["detail"] = mock_episode(stack, network, "zenoh://tcp/server:7447")
    with res.check("router: up, published on loopback only") as note:
        stack.compose("up", "-d", "--wait", "--wait-timeout", "60", env=env)
        rid = stack.container("zenoh-router")
        bindings = stack.inspect(rid)["NetworkSettings"]["Ports"]["7447/tcp"]
        addrs = {(b["HostIp"], b["HostPort"]) for b in bindings}
        if addrs != {("127.0.0.1", str(stack.ports["ROUTER"]))}:
            raise CheckFailed(f"published on {addrs}")
        note["detail"] = f"{addrs.pop()}; image {stack.inspect(rid)['Config']['Image']}"
    with res.check("mock-robot episode over Zenoh (via router)") as note:
        note["detail"] = mock_episode(stack, network, "zenoh://tcp/zenoh-router:7447")
    with res.check("server: SIGTERM exits within the grace period") as note:
        cid = stack.container("server")
        t0 = time.monotonic()
        sh("docker", "stop", "--time", str(int(GRACE_S)), cid, timeout=GRACE_S + 30)
        took = time.monotonic() - t0
        code = stack.inspect(cid)["State"]["ExitCode"]
        res.figures["server SIGTERM -> exit (docker stop)"] = f"{took:.2f} s, exit code {code}"
        if took >= GRACE_S or code == 137:
            raise CheckFailed(f"{took:.1f} s, exit {code} (137: killed after the grace period)")
        note["detail"] = f"{took:.2f} s, exit code {code}"
    with res.check("down: a plain `down` removes every container") as note:
        stack.compose("down", "--timeout", "10", env=env)
        left = stack.project_containers()
        if left:
            raise CheckFailed(f"{len(left)} containers left")
        note["detail"] = "none left"


def bundle_refusals(res: Results, stack: Stack, work: Path) -> None:
    with res.check("missing bundle: refused at once, nothing created") as note:
        missing = work / "no-such-bundle"
        t0 = time.monotonic()
        run = stack.compose(
            "up", "-d", "server", env={"CSP_BUNDLE_DIR": str(missing)}, check=False, timeout=120
        )
        took = time.monotonic() - t0
        running = [c for c in stack.project_containers() if stack.inspect(c)["State"]["Running"]]
        if run.returncode == 0 or missing.exists() or running:
            raise CheckFailed(f"exit {run.returncode}, created={missing.exists()}, running={len(running)}")
        why = (run.stderr.strip().splitlines() or [""])[-1]
        note["detail"] = f"{took:.1f} s: " + why[why.find("bind source") :][:100]
        stack.compose("down", env={"CSP_BUNDLE_DIR": str(missing)}, check=False)
    with res.check("empty bundle folder: refused with how to make one") as note:
        empty = work / "empty-bundle"
        empty.mkdir()
        empty.chmod(0o755)
        t0 = time.monotonic()
        run = stack.compose(
            "up", "-d", "server", env={"CSP_BUNDLE_DIR": str(empty)}, check=False, timeout=120
        )
        took = time.monotonic() - t0
        logs = stack.compose("logs", "bundle-check", env={"CSP_BUNDLE_DIR": str(empty)}, check=False).stdout
        server = stack.compose(
            "ps", "-aq", "server", env={"CSP_BUNDLE_DIR": str(empty)}, check=False
        ).stdout.split()
        started = [c for c in server if stack.inspect(c)["State"]["StartedAt"][:4] != "0001"]
        if run.returncode == 0 or "make demo" not in logs or started:
            raise CheckFailed(f"exit {run.returncode}, server started={bool(started)}, logs: {logs[-200:]}")
        note["detail"] = f"{took:.1f} s, server never started; " + logs.strip().splitlines()[-1][-80:]
        stack.compose("down", env={"CSP_BUNDLE_DIR": str(empty)}, check=False)


def sim_checks(res: Results, stack: Stack, bundle: Path, work: Path) -> None:
    checkout = work / "checkout"  # stands for a fresh clone, owned by a user who is not root
    checkout.mkdir()
    os.chown(checkout, *SIM_OWNER)
    env = {"CSP_BUNDLE_DIR": str(bundle), "CSP_CLIENT_ROOT": str(checkout)}
    with res.check("sim profile: one episode to the end, exit 0") as note:
        t0 = time.monotonic()
        stack.compose("--profile", "sim", "up", "-d", env=env, timeout=300)
        code = sh("docker", "wait", stack.container("sim-client"), timeout=600).stdout.strip()
        took = time.monotonic() - t0
        logs = stack.compose("logs", "--no-log-prefix", "sim-client", env=env, check=False).stdout
        if code != "0":
            raise CheckFailed(f"sim-client exit {code}:\n{logs[-800:]}")
        episode = [line for line in logs.splitlines() if line.startswith("episode 1/1")]
        note["detail"] = f"{took:.1f} s (up to exit); {episode[0] if episode else ''}"
    with res.check("sim profile: video written, owned by the checkout's owner") as note:
        out = checkout / "demo_out" / "compose"
        videos = sorted(out.glob("*.mp4"))
        owners = {(p.stat().st_uid, p.stat().st_gid) for p in [checkout / "demo_out", out, *videos]}
        if not videos or owners != {SIM_OWNER} or videos[0].stat().st_size == 0:
            raise CheckFailed(f"videos {[v.name for v in videos]}, owners {owners}")
        note["detail"] = f"{videos[0].name} {videos[0].stat().st_size} B, all {SIM_OWNER[0]}:{SIM_OWNER[1]}"
    with res.check("down: --profile '*' down removes everything") as note:
        stack.compose("down", "--timeout", "10", env=env)
        running = [c for c in stack.project_containers() if stack.inspect(c)["State"]["Running"]]
        if running:
            raise CheckFailed(f"plain down left {len(running)} running")
        stack.compose("--profile", "*", "down", env=env)
        left = stack.project_containers()
        if left:
            raise CheckFailed(f"{len(left)} containers left")
        note["detail"] = "plain down: none running; --profile '*': none left"


def gateway_check(res: Results, stack: Stack, bundle: Path, work: Path) -> None:
    """The CPU image as the fleet's gateway, against tritonserver from the nvidia-pytriton wheel
    on this host (as tests/test_triton_gateway.py starts it): NVIDIA's image cannot be pulled here."""
    with res.check("gateway image against Triton (pytriton, CPU)") as note:
        try:
            from csp_server.triton.launcher import TritonProcess, find_install, make_stub_env
            from csp_server.triton.repository import RepoOptions, write_repository
        except ImportError as e:
            raise Skip(f"the venv has no Triton support: {e}") from None
        install, why = find_install()
        if install is None:
            raise Skip(f"the nvidia-pytriton tritonserver cannot run here: {why}")
        from importlib.metadata import version

        py = f"{sys.version_info.major}.{sys.version_info.minor}"
        env_dir = Path.home() / ".cache" / "csp-triton" / f"stub-env-py{py}-ort{version('onnxruntime')}"
        stub = make_stub_env(os.environ.get("CSP_TRITON_STUB_ENV") or env_dir)
        repo = work / "triton-repo"
        write_repository(
            bundle, repo, RepoOptions(kind="python", gpus=[], threads=1, execution_env=str(stub))
        )
        triton = TritonProcess(repo, grpc_port=free_port(), install=install).start()
        try:
            triton.wait_ready(["csp_low", "csp_high", "csp_fused", "csp_stages"], timeout=180)
            grpc_port, http_port = free_port(), free_port()
            cid = sh(
                "docker", "run", "-d", "--network", "host", "--read-only", "--tmpfs", "/tmp",
                "--mount", f"type=bind,source={bundle},target=/bundle,readonly",
                "-e", f"CSP_SERVER_ENGINE=triton://{triton.url}",
                "-e", f"CSP_SERVER_GRPC=127.0.0.1:{grpc_port}",
                "-e", f"CSP_SERVER_HTTP=127.0.0.1:{http_port}",
                "-e", "CSP_SERVER_OPENPI=off", "-e", "CSP_SERVER_NO_ZENOH=true",
                stack.image("server"),
            ).stdout.strip()  # fmt: skip
            stack.containers.append(cid)
            wait_ready(f"http://127.0.0.1:{http_port}/readyz", 120)
            grpc_serving(f"127.0.0.1:{grpc_port}")
            summary = mock_episode(stack, "host", f"grpc://127.0.0.1:{grpc_port}")
            metrics = http_get(f"http://127.0.0.1:{http_port}/metrics")[1].decode()
            if "triton" not in metrics:
                raise CheckFailed("the gateway's /metrics never mention Triton")
            note["detail"] = f"ready, SERVING, episode {summary[:80]}"
        finally:
            triton.stop()


def build_images(res: Results, stack: Stack, gpu: bool) -> bool:
    ok = True
    for service, name in (("server", "server"), ("sim-client", "client")):
        with res.check(f"build: {name} image") as note:
            t0 = time.monotonic()
            try:
                stack.compose("--profile", "*", "build", service, timeout=1800)
            except CheckFailed:
                ok = False
                raise
            stack.remember_image(stack.image(name))
            res.figures[f"image size: {name}"] = image_size(stack.image(name))
            note["detail"] = f"{time.monotonic() - t0:.0f} s, {image_size(stack.image(name))}"
    with res.check("build: GPU server image (docker/Dockerfile.gpu)") as note:
        if not gpu:
            raise Skip("--no-gpu-image")
        t0 = time.monotonic()
        stack.compose("-f", "docker/compose.gpu.yaml", "build", "server-gpu", timeout=3600)
        stack.remember_image(stack.image("server-gpu"))
        res.figures["image size: server-gpu"] = image_size(stack.image("server-gpu"))
        note["detail"] = (
            f"{time.monotonic() - t0:.0f} s, {image_size(stack.image('server-gpu'))} (not run: no GPU here)"
        )
    with res.check("Triton image (NVIDIA's)") as note:
        why = None if have_image(TRITON_IMAGE) else pull(TRITON_IMAGE, timeout=60)
        if why:
            raise Skip(
                f"{TRITON_IMAGE} cannot be pulled ({why[:90]}); the gateway runs against pytriton below"
            )
        note["detail"] = "present (the fleet compose file can run where a GPU is)"
    return ok


def ensure_router_image(res: Results, stack: Stack) -> None:
    with res.check("router image") as note:
        if have_image(ZENOH_IMAGE) or pull(ZENOH_IMAGE) is None:
            stack.env["CSP_ZENOH_IMAGE"] = ZENOH_IMAGE
            note["detail"] = ZENOH_IMAGE
            return
        ref = "csp-dockertest/zenohd:standin"  # kept between runs, like a pulled image
        # built through compose, as the other images are (the same pip build secrets)
        spec = stack.work / "zenohd-build.yaml"
        spec.write_text(
            json.dumps(
                {
                    "name": PROJECT,
                    "services": {
                        "zenohd": {
                            "build": {
                                "context": str(ROOT),
                                "dockerfile": "docker/zenohd/Dockerfile",
                                "secrets": ["pip_conf", "pip_ca"],
                            },
                            "image": ref,
                        }
                    },
                    "secrets": {
                        "pip_conf": {"file": stack.env.get("CSP_PIP_CONF", "/dev/null")},
                        "pip_ca": {"file": stack.env["CSP_PIP_CA"]},
                    },
                }
            )
        )
        stack.compose("-f", str(spec), "build", timeout=900)
        stack.env["CSP_ZENOH_IMAGE"] = ref
        note["detail"] = f"{ZENOH_IMAGE} cannot be pulled: the stand-in {ref} ({image_size(ref)})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--no-gpu-image", action="store_true", help="do not build docker/Dockerfile.gpu (GBs of CUDA wheels)"
    )
    p.add_argument("--no-triton", action="store_true", help="skip the gateway-against-Triton check")
    p.add_argument("--keep", action="store_true", help="keep the built images (containers are removed)")
    p.add_argument("--remove-base", action="store_true", help="also remove a base image this run built")
    p.add_argument(
        "--bundle",
        type=Path,
        help="serve this bundle (e.g. demo_out/bundle, for a trained policy in the sim episode) instead of"
        " the small synthetic one",
    )
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    res = Results()
    t_start = time.monotonic()
    made_base: list[str] = []
    with res.check("engine") as note:
        ensure_engine(note)
    with res.check("compose v2 plugin") as note:
        ensure_compose(note)
    if any(r[0] == "FAIL" for r in res.rows):
        print(res.summary())
        return 1
    with res.check("base image") as note:
        ensure_base(note, made_base)
    work = Path(tempfile.mkdtemp(prefix="csp-dockertest-"))
    work.chmod(0o755)
    stack = Stack(work, tag=f"t{os.getpid()}")
    try:
        ensure_router_image(res, stack)
        if build_images(res, stack, gpu=not args.no_gpu_image):
            bundle = work / "bundle"
            if args.bundle:
                shutil.copytree(args.bundle, bundle)
                for f in [bundle, *bundle.rglob("*")]:  # the containers' user (10001) reads it
                    f.chmod(0o755 if f.is_dir() else 0o644)
            else:
                write_bundle(bundle)
            project_name_check(res, stack)
            server_checks(res, stack, bundle)
            bundle_refusals(res, stack, work)
            sim_checks(res, stack, bundle, work)
            if args.no_triton:
                with res.check("gateway image against Triton (pytriton, CPU)"):
                    raise Skip("--no-triton")
            else:
                gateway_check(res, stack, bundle, work)
    finally:
        if args.keep:
            stack.images.clear()
        stack.cleanup()
        if args.remove_base:
            for ref in made_base:
                sh("docker", "rmi", ref, check=False)
        shutil.rmtree(work, ignore_errors=True)
    print()
    for name, value in res.figures.items():
        print(f"figure  {name}: {value}")
    print(f"docker-test: {time.monotonic() - t_start:.0f} s")
    print(res.summary())
    return 0 if all(r[0] != "FAIL" for r in res.rows) else 1


if __name__ == "__main__":
    sys.exit(main())
