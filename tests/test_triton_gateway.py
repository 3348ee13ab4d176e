"""The gateway with the real parts: ``tritonserver`` processes from the nvidia-pytriton wheel on
free loopback ports, serving the ``python`` repository of a small synthetic bundle, behind a
whole ``csp-server --engine triton://...`` driven over gRPC and HTTP like a robot would.

* actions through gateway and Triton match the local engine on the same observations (1e-5);
* bad input is answered INVALID_ARGUMENT by the gateway and never reaches Triton;
* a new model version on Triton (hot reload) shows in the chunks' model version;
* one of two Triton processes SIGKILLed mid-run: requests go on, one failover is counted;
* every Triton process down: the gateway is not ready, requests fail with a clear
  UNAVAILABLE, and it recovers when one comes back.

Skipped only where the wheel cannot run (not Linux x86-64, glibc < 2.35, no system libpython
for the stub). The stub's virtualenv (onnxruntime, numpy<2) is built once into
``~/.cache/csp-triton`` (or ``$CSP_TRITON_STUB_ENV``) from the package index.
"""

import os
import shutil
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from support import FixtureConfig, ServerThread, build_bundle, free_port, sample_inputs

grpcclient = pytest.importorskip(
    "tritonclient.grpc",
    reason="needs tritonclient (pip install --no-deps -c constraints/dev.txt tritonclient)",
)

from csp_core.runtime import BundleRuntime  # noqa: E402
from csp_protos.codec import decode_chunk, make_observation  # noqa: E402
from csp_protos.v1 import policy_pb2_grpc as pb_grpc  # noqa: E402
from csp_server.config import ServerConfig  # noqa: E402
from csp_server.engine import InferRequest  # noqa: E402
from csp_server.triton.launcher import TritonProcess, find_install, make_stub_env  # noqa: E402
from csp_server.triton.repository import RepoOptions, write_repository  # noqa: E402

INSTALL, WHY = find_install()
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(INSTALL is None, reason=f"the nvidia-pytriton tritonserver cannot run here: {WHY}"),
]
MODELS = ["csp_low", "csp_high", "csp_fused", "csp_stages"]
INSTRUCTION = "press the C key"


def stub_env_path() -> Path:
    if os.environ.get("CSP_TRITON_STUB_ENV"):
        return Path(os.environ["CSP_TRITON_STUB_ENV"])
    from importlib.metadata import version

    py = f"{os.sys.version_info.major}.{os.sys.version_info.minor}"
    return Path.home() / ".cache" / "csp-triton" / f"stub-env-py{py}-ort{version('onnxruntime')}"


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=32))
    return d


@pytest.fixture(scope="module")
def repo(bundle, tmp_path_factory):
    env = make_stub_env(stub_env_path())
    out = tmp_path_factory.mktemp("repo")
    opts = RepoOptions(kind="python", gpus=[], threads=1, execution_env=str(env), max_queue_delay_us=0)
    write_repository(bundle, out, opts)
    return out


def start(repo, port=None, poll=None, log_dir=None):
    port = port or free_port()
    log = Path(log_dir) / f"triton-{port}.log" if log_dir else None
    return TritonProcess(repo, grpc_port=port, poll_secs=poll, log_path=log, install=INSTALL).start()


@pytest.fixture(scope="module")
def fleet(repo, tmp_path_factory):
    """Two Triton processes (repository polled every second, for the version test)."""
    logs = tmp_path_factory.mktemp("logs")
    procs = [start(repo, poll=1, log_dir=logs), start(repo, poll=1, log_dir=logs)]
    try:
        for p in procs:
            p.wait_ready(MODELS, timeout=120)
        yield procs
    finally:
        for p in procs:
            p.stop()


def gateway_config(bundle, procs, **options):
    query = "&".join(
        f"{k}={v}" for k, v in {"probe_interval_s": 0.2, "breaker_open_s": 0.3, **options}.items()
    )
    engine = ",".join(f"triton://{p.url}" for p in procs) + f"?{query}"
    return ServerConfig.of(
        bundle=str(bundle),
        grpc="127.0.0.1:0",
        http="127.0.0.1:0",
        openpi="off",
        no_zenoh=True,
        warmup_iters=1,
        grace_s=5,
        engine=engine,
        max_wait_ms=0.5,
    )


class Robot:
    """A blocking gRPC client, as csp-client would be."""

    def __init__(self, server):
        self.channel = grpc.insecure_channel(server.endpoints["grpc"].removeprefix("grpc://"))
        self.stub = pb_grpc.PolicyServiceStub(self.channel)
        self.health = health_pb2_grpc.HealthStub(self.channel)
        self.http = server.endpoints["http"]

    def obs(self, seed=0, **kw):
        state, _ = sample_inputs(self.manifest, seed)
        return make_observation(state, {}, instruction=INSTRUCTION, **kw)

    def infer(self, msg, timeout=5.0):
        return decode_chunk(self.stub.Infer(msg, timeout=timeout))

    def ready(self) -> int:
        return httpx.get(f"{self.http}/readyz", timeout=5).status_code

    def serving(self) -> bool:
        res = self.health.Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
        return res.status == health_pb2.HealthCheckResponse.SERVING

    def metric(self, name: str, **labels) -> float:
        total = 0.0
        for line in httpx.get(f"{self.http}/metrics", timeout=5).text.splitlines():
            named = line.startswith(name + "{") or line.startswith(name + " ")
            if named and all(f'{k}="{v}"' in line for k, v in labels.items()):
                total += float(line.rsplit(" ", 1)[1])
        return total

    def close(self):
        self.channel.close()


@pytest.fixture
def robot_for(bundle):
    from csp_core.bundle import read_manifest

    made = []

    def make(server):
        r = Robot(server)
        r.manifest = read_manifest(bundle)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def wait_until(cond, timeout=15.0, step=0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return cond()


def test_gateway_through_triton_matches_the_local_engine(bundle, fleet, robot_for):
    local = BundleRuntime(bundle, threads=1)
    with ServerThread(gateway_config(bundle, fleet)) as server:
        robot = robot_for(server)
        assert robot.ready() == 200 and robot.serving()
        for seed in range(4):
            state, _ = sample_inputs(robot.manifest, seed)
            want = local.infer(state, INSTRUCTION)
            got = robot.infer(robot.obs(seed, return_coefficients=True))
            np.testing.assert_allclose(got.actions, want.actions, atol=1e-5)
            # coarse-first: the low stage answers first, then the high one (both through Triton)
            replies = list(robot.stub.StreamInfer(iter([robot.obs(seed, coarse_first=True)]), timeout=5))
            coarse, final = (decode_chunk(r.chunk) for r in replies)
            assert (coarse.stage.name, final.stage.name) == ("COARSE", "FINAL")
            np.testing.assert_allclose(coarse.actions, local.coarse(state, INSTRUCTION), atol=1e-5)
            np.testing.assert_allclose(
                final.actions, local.infer(state, INSTRUCTION, "stages").actions, atol=1e-5
            )
        spec = httpx.get(f"{robot.http}/v1/spec", timeout=5).json()
        assert spec["providers"] == ["Triton KIND_CPU"]
        hosts = httpx.get(f"{robot.http}/healthz", timeout=5).json()["triton"]
        assert {h["host"] for h in hosts} == {p.url for p in fleet} and all(h["up"] for h in hosts)
        for p in fleet:  # both hosts computed, and their metrics are on the gateway's /metrics
            assert robot.metric("csp_triton_request_seconds_count", host=p.url) > 0
            assert robot.metric("csp_triton_up", host=p.url) == 1
            assert robot.metric("csp_triton_breaker_state", host=p.url) == 0
        assert robot.metric("csp_execution_provider", provider="Triton KIND_CPU") == 1


def triton_successes(procs, model="csp_fused"):
    total = 0
    for p in procs:
        c = grpcclient.InferenceServerClient(p.url)
        stats = c.get_inference_statistics(model, as_json=True)
        c.close()
        total += sum(
            int(s["inference_stats"].get("success", {}).get("count", 0)) for s in stats["model_stats"]
        )
    return total


def test_nothing_writes_into_the_repository_triton_polls(fleet):
    """The cause of this file's flake (issue 24): the python backend's stub wrote __pycache__/
    into each version directory after Triton's first look at the repository, so its first poll
    found every model modified and reloaded them all, resetting their statistics (the bad-input
    test below read 0 successes where 11 were expected) and failing calls meanwhile (breakers
    opened, half-open trials counted). write_repository now writes that bytecode itself: two
    poll periods on, each model has been loaded once."""
    time.sleep(2.5)  # the fleet polls every second
    for p in fleet:
        log = Path(p.log_path).read_text()
        assert [log.count(f'"loading: {m}:1"') for m in MODELS] == [1] * len(MODELS), p.log_path


def test_bad_input_is_refused_by_the_gateway_and_never_forwarded(bundle, fleet, robot_for):
    with ServerThread(gateway_config(bundle, fleet)) as server:
        robot = robot_for(server)
        robot.infer(robot.obs())
        before = triton_successes(fleet), robot.metric("csp_triton_request_seconds_count")
        state, _ = sample_inputs(robot.manifest)
        bad = make_observation({**state, "robot0_eef_pos": np.zeros(4, np.float32)}, instruction=INSTRUCTION)
        unknown = robot.obs()
        unknown.instruction = "dance"
        for msg in (bad, unknown):
            with pytest.raises(grpc.RpcError) as err:
                robot.infer(msg)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert (triton_successes(fleet), robot.metric("csp_triton_request_seconds_count")) == before


def test_a_new_model_version_on_triton_shows_in_the_chunks(bundle, repo, fleet, robot_for, tmp_path):
    v2 = tmp_path / "bundle-v2"
    build_bundle(v2, FixtureConfig(hidden=32, model_version="fixture-2"))  # same weights, new version
    with ServerThread(gateway_config(bundle, fleet)) as server:
        robot = robot_for(server)
        engine = server.app.engine
        state, _ = sample_inputs(robot.manifest)

        failed = []

        def chunk_version():
            req = InferRequest({k: np.asarray(v) for k, v in state.items()}, engine.language.table[0])
            try:
                return server.call(engine.infer(req)).model_version
            except Exception as exc:
                failed.append(str(exc))
                return None

        assert chunk_version() == "fixture-1@1"
        opts = RepoOptions(
            kind="python", gpus=[], threads=1, execution_env=str(make_stub_env(stub_env_path()))
        )
        assert write_repository(v2, repo, opts)["version"] == 2
        assert wait_until(lambda: chunk_version() == "fixture-2@2", timeout=60, step=0.1)
        assert not failed, failed  # Triton loads the new version before it unloads the old one
        for model in ("csp_low", "csp_high", "csp_fused"):  # both hosts, every model reloaded
            v = lambda m=model: robot.metric("csp_triton_model_version", model=m)  # noqa: E731
            assert wait_until(lambda v=v: v() == 2 * len(fleet))
        after = robot.infer(robot.obs())  # requests went on across the reload
        assert after.actions.shape == (16, 7) and after.model_version == "fixture-2@2"  # on the wire too


def test_one_of_two_tritons_killed_mid_run_requests_go_on_one_failover(bundle, fleet, robot_for):
    # a slow health probe, so the failover is found by a request (as with a host dying
    # between two probes), not by the probe
    with ServerThread(gateway_config(bundle, fleet, probe_interval_s=5)) as server:
        robot = robot_for(server)
        victim = fleet[0]
        gaps = []
        t_kill = None
        for i in range(40):
            msg = robot.obs(i % 4, timeout_ms=2000, tick=i)
            chunk = robot.infer(msg)
            assert chunk.actions.shape == (16, 7)
            if t_kill is not None and not gaps:
                gaps.append(time.perf_counter() - t_kill)
            if i == 15:
                victim.kill()
                t_kill = time.perf_counter()
        assert robot.metric("csp_triton_failovers_total") == 1
        assert robot.metric("csp_triton_failovers_total", host=victim.url) == 1
        assert robot.metric("csp_triton_breaker_state", host=victim.url) == 2
        assert robot.ready() == 200  # the other host still serves
        print(f"failover: kill -> next chunk {gaps[0] * 1000:.1f} ms")
        assert gaps[0] < 0.1  # under two control ticks at 20 Hz


def test_every_triton_down_not_ready_clear_errors_then_recovers(bundle, repo, fleet, robot_for):
    with ServerThread(gateway_config(bundle, fleet)) as server:
        robot = robot_for(server)
        alive = [p for p in fleet if p.alive]
        assert alive, "the previous test leaves one Triton running"
        robot.infer(robot.obs())
        for p in alive:
            p.kill()
        assert wait_until(lambda: robot.ready() == 503, timeout=5)
        assert wait_until(lambda: not robot.serving(), timeout=5)
        with pytest.raises(grpc.RpcError) as err:
            robot.infer(robot.obs())
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
        detail = err.value.details()
        assert "Triton hosts" in detail and all(p.url in detail for p in fleet)
        # one comes back on its port: ready again, and it serves
        port = fleet[0].grpc_port
        fleet[0].stop()
        back = start(repo, port=port)
        fleet[0] = back  # the fleet fixture stops it at the end
        back.wait_ready(MODELS, timeout=120)
        assert wait_until(lambda: robot.ready() == 200, timeout=15)
        assert robot.serving() or wait_until(robot.serving, timeout=5)
        assert robot.infer(robot.obs()).actions.shape == (16, 7)


def test_the_gateway_refuses_to_start_without_any_triton(bundle):
    from csp_core.cli import CliError

    cfg = ServerConfig.of(bundle=str(bundle), grpc="127.0.0.1:0", http="off", openpi="off", no_zenoh=True,
                          engine=f"triton://127.0.0.1:{free_port()}?connect_timeout_s=1")  # fmt: skip
    with pytest.raises(CliError, match="no Triton host became ready"), ServerThread(cfg):
        pass


def test_stub_env_is_reused(tmp_path):
    path = stub_env_path()
    assert (path / ".csp-stub-env").is_file()
    t0 = time.monotonic()
    assert make_stub_env(path) == path and time.monotonic() - t0 < 1.0
    assert shutil.which("python", path=str(path / "bin"))


def test_sim_client_episode_through_gateway_and_triton_survives_a_killed_triton(
    bundle, repo, fleet, robot_for
):
    """csp-client drives the sim Panda through the gateway; one of two Tritons dies mid-episode."""
    import json
    import subprocess
    import sys

    pytest.importorskip("csp_sim.env", reason="the sim (csp_sim + mujoco) is not available")
    for i, p in enumerate(fleet):  # the tests above leave Tritons dead: bring both back
        if not p.alive:
            port = p.grpc_port
            p.stop()
            fleet[i] = start(repo, port=port)
    for p in fleet:
        p.wait_ready(MODELS, timeout=120)
    with ServerThread(gateway_config(bundle, fleet, probe_interval_s=5)) as server:
        robot = robot_for(server)
        cmd = [sys.executable, "-m", "csp_client.cli", "--robot", "sim", "--task", "reach"]
        cmd += ["--server", server.endpoints["grpc"], "--instruction", INSTRUCTION]
        cmd += ["--episodes", "1", "--max-steps", "100", "--json"]
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
        client = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        started = wait_until(
            lambda: client.poll() is not None or robot.metric("csp_requests_total") >= 3,
            timeout=60,
            step=0.05,
        )
        assert started and client.poll() is None, client.communicate()[1][-2000:]
        fleet[0].kill()  # mid-episode
        out, err = client.communicate(timeout=120)
        assert client.returncode == 0, err[-2000:]
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["episodes"] == 1 and summary["per_episode"][0]["steps"] >= 100 - 1
        assert summary["starvation_ticks"] <= 2
        assert robot.metric("csp_triton_failovers_total") == 1
        assert robot.metric("csp_requests_total") > 5  # the episode went on after the kill
