"""HTTP transport: liveness, readiness (only after load + warm-up), metrics, spec, token."""

import asyncio
import threading

import grpc
import httpx
import pytest
from support import FixtureConfig, ServerThread, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import make_observation
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server.app import ServerApp
from csp_server.config import ServerConfig
from csp_server.engine import InferRequest


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=16))
    return d


def config(bundle, **kw):
    base = dict(bundle=str(bundle), grpc="127.0.0.1:0", http="127.0.0.1:0", openpi="off", no_zenoh=True)
    return ServerConfig.of(**{**base, "warmup_iters": 1, "global_threadpool": False, **kw})


def test_probes_metrics_and_spec(bundle):
    with ServerThread(config(bundle)) as srv:
        base = srv.endpoints["http"]
        with httpx.Client(base_url=base, timeout=5) as http:
            assert http.get("/livez").json() == {"status": "alive"}
            ready = http.get("/readyz")
            assert ready.status_code == 200 and ready.json() == {"status": "ready"}  # no model details
            health = http.get("/healthz")
            assert health.status_code == 200 and health.json()["model_version"] == "fixture-1"
            spec = http.get("/v1/spec").json()
            assert spec["chunk"] == 16 and spec["observation"][0]["key"] == "robot0_eef_pos"
            state, _ = sample_inputs(read_manifest(bundle))
            with grpc.insecure_channel(srv.endpoints["grpc"].removeprefix("grpc://")) as ch:
                pb_grpc.PolicyServiceStub(ch).Infer(
                    make_observation(state, instruction="press the C key"), timeout=5
                )
            text = http.get("/metrics").text
            for name in (
                'csp_request_latency_seconds_bucket{le="0.005",stage="FINAL",transport="grpc"}',
                "csp_batch_size_count",
                "csp_queue_depth",
                "csp_active_sessions",
                "csp_ready 1.0",
                'csp_inference_seconds_count{graph="fused"}',
            ):
                assert name in text, name
            assert http.get("/nope").status_code == 404


def test_readyz_is_503_until_the_model_is_warm_and_after_shutdown_starts(bundle):
    async def main():
        app = ServerApp(config(bundle, grpc="off"))
        original = app.engine.load
        loaded = asyncio.Event()
        release = asyncio.Event()
        loop = asyncio.get_running_loop()

        def slow_load():
            loop.call_soon_threadsafe(loaded.set)
            asyncio.run_coroutine_threadsafe(release.wait(), loop).result(10)
            original()

        app.engine.load = slow_load
        start = asyncio.create_task(app.start())
        await asyncio.wait_for(loaded.wait(), 10)
        async with httpx.AsyncClient(base_url=app.endpoints["http"], timeout=5) as http:
            assert (await http.get("/livez")).status_code == 200
            assert (await http.get("/readyz")).status_code == 503  # bound, but still loading
            release.set()
            await start
            assert (await http.get("/readyz")).status_code == 200
            # the real stop(), held open by one request in flight: HTTP stops last, so the
            # probe can see readiness go false while the engine drains
            gate = threading.Event()
            run_batch = app.engine._run_batch
            app.engine._run_batch = lambda batch: (gate.wait(10), run_batch(batch))
            state, _ = sample_inputs(app.engine.manifest)
            req = app.engine.submit(InferRequest(state, app.engine.language.embed("press the C key")))
            await asyncio.sleep(0.1)
            stopping = asyncio.create_task(app.stop())
            await asyncio.sleep(0.1)
            assert not stopping.done()
            assert (await http.get("/readyz")).status_code == 503
            assert (await http.get("/livez")).status_code == 200  # alive while draining
            gate.set()
            await req.final
            await stopping

    asyncio.run(main())


def test_token_protects_everything_but_livez_and_readyz(bundle, tmp_path):
    (tmp_path / "t").write_text("tok")
    with (
        ServerThread(config(bundle, token_file=str(tmp_path / "t"))) as srv,
        httpx.Client(base_url=srv.endpoints["http"], timeout=5) as http,
    ):
        assert http.get("/livez").status_code == 200
        ready = http.get("/readyz")
        assert ready.status_code == 200 and ready.json() == {"status": "ready"}
        assert str(bundle) not in ready.text and "fixture-1" not in ready.text  # nothing leaks
        for path in ("/healthz", "/metrics", "/v1/spec"):
            assert http.get(path).status_code == 401, path
            assert http.get(path, headers={"Authorization": "Bearer nope"}).status_code == 401, path
            assert http.get(path, headers={"Authorization": "Bearer tok"}).status_code == 200, path


def test_keep_alive_requests_are_not_held_back_by_delayed_acks(bundle):
    """The listening socket sets TCP_NODELAY: keep-alive requests took ~44 ms each without it."""
    import http.client
    import socket
    import statistics
    import time

    with ServerThread(config(bundle, grpc="off")) as srv:
        host, port = srv.endpoints["http"].removeprefix("http://").rsplit(":", 1)
        conn = http.client.HTTPConnection(host, int(port), timeout=5)
        times = []
        for _ in range(15):
            t0 = time.perf_counter()
            conn.request("GET", "/v1/spec")
            resp = conn.getresponse()
            resp.read()
            times.append(time.perf_counter() - t0)
            assert resp.status == 200 and not resp.will_close  # one connection throughout
        conn.close()
        listening = srv.app.http.server.servers[0].sockets[0]
        assert listening.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
    median = statistics.median(times[1:])
    assert median < 0.02, f"keep-alive median {median * 1e3:.1f} ms"


def test_evicted_sessions_are_counted_on_metrics(bundle):
    cfg = config(bundle)
    cfg.engine.max_sessions = 2
    state, _ = sample_inputs(read_manifest(bundle))
    with ServerThread(cfg) as srv, httpx.Client(base_url=srv.endpoints["http"], timeout=5) as http:
        with grpc.insecure_channel(srv.endpoints["grpc"].removeprefix("grpc://")) as ch:
            stub = pb_grpc.PolicyServiceStub(ch)
            for sid in ("a", "b", "c", "d", "a"):  # c evicts a, d evicts b, a evicts c
                stub.Infer(make_observation(state, instruction="press the C key", session_id=sid), timeout=5)
        assert "csp_sessions_evicted_total 3.0" in http.get("/metrics").text
