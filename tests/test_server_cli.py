"""csp-server: flags/env/file settings, exit codes, startup line, graceful SIGTERM."""

import json
import os
import signal
import subprocess
import sys
import threading

import grpc
import httpx
import pytest
from support import FixtureConfig, build_bundle, free_port, sample_inputs

from csp_core.bundle import read_manifest
from csp_core.cli import UsageError
from csp_protos.codec import make_observation, pb
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server.config import ServerConfig, load_config, parse_hostport


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=16))
    return d


def cli(*args, timeout=60):
    return subprocess.run(
        [sys.executable, "-m", "csp_server.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def test_help_and_usage_errors(tmp_path):
    out = cli("--help")
    assert out.returncode == 0 and "--zenoh-listen" in out.stdout and "--token-file" in out.stdout
    out = cli()
    assert out.returncode == 2 and out.stderr.strip().splitlines()[-1].startswith(
        "error: --bundle is required"
    )
    out = cli("--bundle", str(tmp_path), "--grpc", "nonsense")
    assert out.returncode == 2 and "error: --grpc must be HOST:PORT" in out.stderr
    out = cli("--bundle", str(tmp_path / "missing"))
    assert (
        out.returncode == 1 and out.stderr.strip() == f"error: {tmp_path / 'missing'}: not a bundle directory"
    )
    assert "Traceback" not in out.stderr


def test_settings_precedence_flags_env_file(tmp_path):
    f = tmp_path / "server.json"
    f.write_text(
        json.dumps({"bundle": "/from/file", "max_batch": 4, "max-wait-ms": 3, "zenoh_listen": ["tcp/a:1"]})
    )
    env = {
        "CSP_SERVER_MAX_BATCH": "8",
        "CSP_SERVER_NO_ZENOH": "true",
        "CSP_SERVER_ZENOH_CONNECT": "tcp/r:1,tcp/s:2",
    }
    cfg = load_config({"max_batch": None, "grpc": "0.0.0.0:1"}, env, str(f))
    assert (cfg.bundle, cfg.engine.max_batch, cfg.engine.max_wait_ms, cfg.transports.grpc) == (
        "/from/file",
        8,
        3.0,
        "0.0.0.0:1",
    )
    assert cfg.transports.no_zenoh and cfg.zenoh.connect == ["tcp/r:1", "tcp/s:2"]
    assert cfg.zenoh.listen == ["tcp/a:1"]
    assert load_config({"max_batch": 2}, env, str(f)).engine.max_batch == 2
    defaults = ServerConfig().transports
    assert (defaults.grpc, defaults.http, defaults.openpi) == (
        "127.0.0.1:50051",
        "127.0.0.1:8000",
        "127.0.0.1:8001",
    )
    assert ServerConfig().zenoh.listen == ["tcp/127.0.0.1:7447"] and not ServerConfig().zenoh.scout
    with pytest.raises(UsageError, match="unknown setting 'bogus'"):
        f.write_text(json.dumps({"bogus": 1}))
        load_config({}, {}, str(f))
    with pytest.raises(UsageError, match="CSP_SERVER_MAX_BATCH: invalid value"):
        load_config({"bundle": "b"}, {"CSP_SERVER_MAX_BATCH": "many"})
    assert parse_hostport("[::1]:50051") == ("::1", 50051)


@pytest.mark.slow
def test_serves_then_stops_gracefully_on_sigterm(bundle):
    zport = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "csp_server.cli", "--bundle", str(bundle), "--json", "--grpc", "127.0.0.1:0",
         "--http", "127.0.0.1:0", "--openpi", "127.0.0.1:0", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
         "--warmup-iters", "1", "--grace-s", "10"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "CSP_SERVER_MAX_BATCH": "4"},
    )  # fmt: skip
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready["event"] == "ready" and ready["zenoh"]["listen"] == [f"tcp/127.0.0.1:{zport}"]
        with httpx.Client(base_url=ready["http"], timeout=5) as http:
            assert http.get("/readyz").status_code == 200
        state, _ = sample_inputs(read_manifest(bundle))
        release = threading.Event()

        def observations():
            yield make_observation(state, instruction="press the C key", request_id=1)
            release.wait(10)  # SIGTERM arrives while this stream is still open
            for i in (2, 3):
                yield make_observation(state, request_id=i)

        with grpc.insecure_channel(ready["grpc"].removeprefix("grpc://")) as ch:
            stub = pb_grpc.PolicyServiceStub(ch)
            stream = stub.StreamInfer(observations(), timeout=20, metadata=[("x", "1")])
            first = next(stream)
            assert first.chunk.request_id == 1
            proc.send_signal(signal.SIGTERM)
            release.set()
            rest = [r.chunk.request_id for r in stream]  # in-flight work finishes
            assert rest == [2, 3]
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "csp-server ready: bundle" in err and "zenoh tcp/127.0.0.1" in err and "(scouting off" in err
        stopped = json.loads(out.strip().splitlines()[-1])
        assert stopped["event"] == "stopped" and stopped["requests"]["grpc_stream"] == 3
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_new_calls_are_refused_while_shutting_down(bundle):
    """In-process, through the real stop(): while it drains an in-flight request, health is
    NOT_SERVING, new calls are refused with UNAVAILABLE, and the in-flight one still finishes."""
    import asyncio

    from grpc_health.v1 import health_pb2

    from csp_server.app import ServerApp

    async def main():
        cfg = ServerConfig.of(bundle=str(bundle), grpc="127.0.0.1:0", http="off", openpi="off", no_zenoh=True,
                              warmup_iters=1, global_threadpool=False, grace_s=10)  # fmt: skip
        app = ServerApp(cfg)
        await app.start()
        ch = grpc.aio.insecure_channel(app.endpoints["grpc"].removeprefix("grpc://"))
        stub = pb_grpc.PolicyServiceStub(ch)
        state, _ = sample_inputs(read_manifest(bundle))
        msg = make_observation(state, instruction="press the C key")
        assert (await stub.Infer(msg, timeout=5)).stage == pb.FINAL
        gate = threading.Event()
        original = app.engine._run_batch
        app.engine._run_batch = lambda batch: (gate.wait(10), original(batch))
        inflight = asyncio.ensure_future(stub.Infer(msg, timeout=20))
        await asyncio.sleep(0.2)
        stopping = asyncio.create_task(app.stop())
        await asyncio.sleep(0.2)
        assert not stopping.done()  # draining
        with pytest.raises(grpc.aio.AioRpcError) as info:
            await stub.Infer(msg, timeout=5)
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE
        status = await app.grpc.health.Check(health_pb2.HealthCheckRequest(service=""), None)
        assert status.status == health_pb2.HealthCheckResponse.NOT_SERVING
        gate.set()
        assert (await inflight).stage == pb.FINAL
        await stopping
        assert app.engine.closing  # set by stop(), not by the test
        await ch.close()

    asyncio.run(main())


def test_default_ports_do_not_collide_with_csp_triton_serve():
    from csp_server.triton.cli import build_parser as triton_parser

    serve = triton_parser().parse_args(["serve", "--repo", "r"])
    d = ServerConfig().transports
    ours = {parse_hostport(a)[1] for a in (d.grpc, d.http, d.openpi)}
    assert parse_hostport(serve.grpc)[1] not in ours


def test_a_record_folder_short_of_space_refuses_to_start(bundle, tmp_path):
    r = cli("--bundle", str(bundle), "--grpc", "127.0.0.1:0", "--http", "off", "--openpi", "off",
            "--no-zenoh", "--record", str(tmp_path), "--record-min-free-mb", "1e12")  # fmt: skip
    assert r.returncode == 1
    (line,) = [x for x in r.stderr.splitlines() if x.startswith("error:")]
    assert (
        f"--record {tmp_path}: cannot start recording: " in line and "less than --record-min-free-mb" in line
    )
    assert not list(tmp_path.iterdir())


def test_a_busy_port_names_the_flag_and_the_address(bundle):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = cli("--bundle", str(bundle), "--grpc", f"127.0.0.1:{port}", "--http", "off", "--openpi", "off",
                "--no-zenoh", "--warmup-iters", "1")  # fmt: skip
    assert r.returncode == 1
    (line,) = [x for x in r.stderr.splitlines() if x.startswith("error:")]
    assert line.startswith(f"error: --grpc 127.0.0.1:{port}: cannot listen (")
