"""Metrics as Prometheus users expect them: process/platform collectors, csp_build_info, queue
time, warm-up outside csp_inference_seconds, csp_recorder_*, and the --metrics listener that
serves /metrics (only /metrics) without the token."""

from __future__ import annotations

import contextlib
import socket

import grpc
import httpx
import pytest
from support import FixtureConfig, ServerThread, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import make_observation
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server.config import ServerConfig
from csp_server.metrics import Metrics
from csp_server.metrics_listener import MAX_HEAD_BYTES, MetricsListener


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=16))
    return d


@pytest.fixture(scope="module")
def server(bundle, tmp_path_factory):
    token = tmp_path_factory.mktemp("tok") / "token"
    token.write_text("s3cret")
    cfg = ServerConfig.of(
        bundle=str(bundle), grpc="127.0.0.1:0", http="127.0.0.1:0", openpi="off", no_zenoh=True,
        metrics="127.0.0.1:0", token_file=str(token), warmup_iters=2, global_threadpool=False,
    )  # fmt: skip
    with ServerThread(cfg) as srv:
        yield srv


def sample(text: str, name: str, **labels: str) -> float | None:
    for line in text.splitlines():
        if line.startswith("#") or not line.startswith(name):
            continue
        head, _, value = line.rpartition(" ")
        metric, _, lab = head.partition("{")
        if metric != name:
            continue
        if all(f'{k}="{v}"' in lab for k, v in labels.items()):
            return float(value)
    return None


def scrape(server) -> str:
    r = httpx.get(server.endpoints["metrics"], timeout=5)
    assert r.status_code == 200
    return r.text


def infer(server, n: int) -> None:
    state, _ = sample_inputs(read_manifest(server.cfg.bundle))
    with grpc.insecure_channel(server.endpoints["grpc"].removeprefix("grpc://")) as ch:
        stub = pb_grpc.PolicyServiceStub(ch)
        for i in range(n):
            stub.Infer(
                make_observation(state, instruction="press the C key", request_id=i),
                timeout=5,
                metadata=[("authorization", "Bearer s3cret")],
            )


def test_the_metrics_listener_needs_no_token_while_http_metrics_still_does(server):
    text = scrape(server)
    assert "csp_ready 1.0" in text
    main = server.endpoints["http"]
    assert httpx.get(f"{main}/metrics", timeout=5).status_code == 401
    ok = httpx.get(f"{main}/metrics", headers={"Authorization": "Bearer s3cret"}, timeout=5)
    assert ok.status_code == 200


def test_process_platform_and_build_info_are_exported(server, bundle):
    text = scrape(server)
    assert sample(text, "process_resident_memory_bytes") > 1e6
    assert sample(text, "process_open_fds") > 0
    assert sample(text, "process_start_time_seconds") > 1.6e9
    assert sample(text, "python_info") == 1.0
    assert sample(text, "python_gc_collections_total", generation="0") is not None
    m = read_manifest(bundle)
    info = sample(
        text,
        "csp_build_info",
        bundle=bundle.name,
        model_version=m.model_version,
        providers="CPUExecutionProvider",
    )
    assert info == 1.0
    line = next(x for x in text.splitlines() if x.startswith("csp_build_info{"))
    assert 'bundle_hash="' in line and 'bundle_hash="unknown"' not in line and 'version="' in line


def test_warm_up_is_not_counted_and_queue_time_is(server):
    text = scrape(server)
    # warm-up ran (2 iterations x graphs x batch sizes) but no robot has asked yet
    before_inf = sum(
        sample(text, "csp_inference_seconds_count", graph=g) or 0 for g in ("low", "high", "fused")
    )
    before_q = sample(text, "csp_queue_seconds_count") or 0
    assert before_inf == 0 and before_q == 0
    infer(server, 5)
    text = scrape(server)
    after_inf = sum(
        sample(text, "csp_inference_seconds_count", graph=g) or 0 for g in ("low", "high", "fused")
    )
    assert sample(text, "csp_queue_seconds_count") == 5
    assert 5 <= after_inf <= 10  # one or two graphs per batch of one, none from warm-up
    assert sample(text, "csp_queue_seconds_sum") >= 0


def raw(addr: str, data: bytes, read: bool = True) -> bytes:
    host, port = addr.removeprefix("http://").split("/")[0].rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=5) as s:
        s.sendall(data)
        if not read:
            return b""
        out = b""
        while chunk := s.recv(65536):
            out += chunk
        return out


@pytest.mark.parametrize(
    ("request_bytes", "status"),
    [
        (b"GET / HTTP/1.1\r\nHost: x\r\n\r\n", b"404"),
        (b"GET /spec HTTP/1.1\r\nHost: x\r\n\r\n", b"404"),
        (b"GET /v1/infer HTTP/1.1\r\nHost: x\r\n\r\n", b"404"),
        (b"GET /metrics/../spec HTTP/1.1\r\nHost: x\r\n\r\n", b"404"),
        (b"GET /metricsX HTTP/1.1\r\nHost: x\r\n\r\n", b"404"),
        (b"POST /metrics HTTP/1.1\r\nHost: x\r\nContent-Length: 3\r\n\r\nabc", b"405"),
        (b"GET /metrics\r\n\r\n", b"400"),
        (b"GET /metrics HTTP/1.1\r\nX: " + b"a" * (MAX_HEAD_BYTES + 10) + b"\r\n\r\n", b"431"),
        (b"GET /metrics?x=1 HTTP/1.1\r\nHost: x\r\n\r\n", b"200"),
    ],
)
def test_the_metrics_listener_serves_only_metrics(server, request_bytes, status):
    reply = raw(server.endpoints["metrics"], request_bytes)
    assert reply.split(b"\r\n", 1)[0].split(b" ")[1] == status
    if status != b"200":
        assert b"csp_" not in reply  # nothing but the status and a line of text


def test_head_gets_no_body(server):
    reply = raw(server.endpoints["metrics"], b"HEAD /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
    head, _, body = reply.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 200") and body == b""


def test_the_metrics_listener_drops_silent_connections_and_caps_them():
    async def main():
        import asyncio

        listener = MetricsListener(lambda: b"x 1\n", "127.0.0.1", 0, max_connections=2, head_timeout_s=0.3)
        port = await listener.start()
        try:
            silent = [await asyncio.open_connection("127.0.0.1", port) for _ in range(2)]
            await asyncio.sleep(0.05)
            r, w = await asyncio.open_connection("127.0.0.1", port)  # over the cap: closed at once
            w.write(b"GET /metrics HTTP/1.1\r\n\r\n")
            with contextlib.suppress(ConnectionResetError):  # closed with the request unread: a reset
                assert await asyncio.wait_for(r.read(), 2) == b""
            for sr, _ in silent:  # dropped after the head timeout, no answer
                assert await asyncio.wait_for(sr.read(), 2) == b""
            r, w = await asyncio.open_connection("127.0.0.1", port)  # room again
            w.write(b"GET /metrics HTTP/1.1\r\n\r\n")
            assert (await asyncio.wait_for(r.read(), 2)).endswith(b"x 1\n")
        finally:
            await listener.stop()

    import asyncio

    asyncio.run(main())


def test_recorder_counts_are_metrics(tmp_path):
    from csp_protos.codec import pb
    from csp_server.recorder import Recorder

    class Req:
        pass

    m = Metrics()
    rec = Recorder(tmp_path, flush_s=0.0, queue_size=3)
    m.track_recorder(rec.stats)
    for i in range(10):
        rec.observed(Req(), pb.Observation(request_id=i), "grpc")  # the queue of 3 overflows
    rec.close()
    text = m.render().decode()
    s = rec.summary()
    assert sample(text, "csp_recorder_records_total", outcome="written") == s["messages"]
    assert sample(text, "csp_recorder_records_total", outcome="dropped") == s["dropped"] > 0
    assert sample(text, "csp_recorder_records_total", outcome="write_failed") == 0
    assert sample(text, "csp_recorder_recording") == 0  # closed
    assert sample(text, "csp_recorder_free_bytes") > 0


def test_busy_ports_name_their_flag(bundle):
    from csp_core.cli import CliError

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        for flag, key in (
            ("--http", "http"),
            ("--grpc", "grpc"),
            ("--metrics", "metrics"),
            ("--openpi", "openpi"),
        ):
            kw = dict(bundle=str(bundle), grpc="127.0.0.1:0", http="off", openpi="off", no_zenoh=True)
            cfg = ServerConfig.of(**{**kw, key: f"127.0.0.1:{port}", "warmup_iters": 1})
            with (
                pytest.raises(
                    CliError, match=rf"^{flag} 127\.0\.0\.1:{port}: cannot listen \(.*\); .* {flag} off"
                ),
                ServerThread(cfg),
            ):
                pass
        cfg = ServerConfig.of(
            bundle=str(bundle), grpc="off", http="off", openpi="off", zenoh_listen=[f"tcp/127.0.0.1:{port}"],
            warmup_iters=1,
        )  # fmt: skip
        with (
            pytest.raises(
                CliError, match=rf"^--zenoh-listen tcp/127\.0\.0\.1:{port}: cannot start Zenoh \(.*in use"
            ),
            ServerThread(cfg),
        ):
            pass
