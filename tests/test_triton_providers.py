"""Real execution providers (issue 11's deployment fixes): the engine reports what the sessions
loaded (``session.get_providers()``), not what was asked for, in the log, ``/v1/spec`` and
``/metrics``; ``--require-gpu`` keeps the server not ready when no GPU provider loaded.

The silent fallback of a GPU image without CUDA is reproduced without a GPU: a backend that
*requested* CUDA but whose sessions run on CPU, exactly what onnxruntime leaves behind when
the CUDA provider fails to load.
"""

import logging

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from support import FixtureConfig, ServerThread, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_core.onnx_backend import OnnxRuntimeBackend
from csp_protos.codec import make_observation
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server.config import ServerConfig
from csp_server.engine import EngineConfig, PolicyEngine


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=32))
    return d


def config(bundle, **kw):
    base = dict(
        bundle=str(bundle),
        grpc="127.0.0.1:0",
        http="127.0.0.1:0",
        openpi="off",
        no_zenoh=True,
        warmup_iters=1,
        grace_s=5,
        providers="cpu",
        intra_threads=1,
    )
    return ServerConfig.of(**{**base, **kw})


def test_spec_and_metrics_report_the_loaded_providers(bundle):
    with ServerThread(config(bundle)) as server:
        http = server.endpoints["http"]
        assert httpx.get(f"{http}/readyz", timeout=5).status_code == 200
        assert httpx.get(f"{http}/v1/spec", timeout=5).json()["providers"] == ["CPUExecutionProvider"]
        metrics = httpx.get(f"{http}/metrics", timeout=5).text
        assert 'csp_execution_provider{provider="CPUExecutionProvider"} 1.0' in metrics
        assert httpx.get(f"{http}/healthz", timeout=5).json()["providers"] == ["CPUExecutionProvider"]
        assert "providers ['CPUExecutionProvider']" in server.app.startup_line()


def cuda_requested_cpu_loaded(root, manifest, roles):
    backend = OnnxRuntimeBackend(root, manifest, roles, intra_op_threads=1)
    backend.providers = ["CUDAExecutionProvider", "CPUExecutionProvider"]  # what was asked for
    return backend


def test_a_failed_cuda_load_is_reported_as_cpu_and_require_gpu_stays_not_ready(bundle, caplog):
    engine = PolicyEngine(
        bundle, EngineConfig(require_gpu=True, warmup_iters=1), backend=cuda_requested_cpu_loaded
    )
    with caplog.at_level(logging.INFO, logger="csp_server.engine"):
        engine.load()
    assert engine.providers == ["CPUExecutionProvider"]  # the sessions', not the request
    assert not engine.gpu_loaded() and not engine.ready and not engine.healthy()
    assert "--require-gpu" in engine.not_ready_reason
    assert any("stays not ready" in r.message for r in caplog.records)
    without = PolicyEngine(bundle, EngineConfig(warmup_iters=1), backend=cuda_requested_cpu_loaded)
    without.load()
    assert without.ready and without.providers == ["CPUExecutionProvider"]


def test_require_gpu_server_is_up_but_not_ready_and_says_why(bundle):
    with ServerThread(config(bundle, require_gpu=True)) as server:
        http = server.endpoints["http"]
        assert httpx.get(f"{http}/livez", timeout=5).status_code == 200
        assert httpx.get(f"{http}/readyz", timeout=5).status_code == 503
        assert "--require-gpu" in httpx.get(f"{http}/healthz", timeout=5).json()["reason"]
        channel = grpc.insecure_channel(server.endpoints["grpc"].removeprefix("grpc://"))
        health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=5)
        assert health.status == health_pb2.HealthCheckResponse.NOT_SERVING
        state, _ = sample_inputs(read_manifest(bundle))
        with pytest.raises(grpc.RpcError) as err:
            pb_grpc.PolicyServiceStub(channel).Infer(
                make_observation(state, instruction="press the C key"), timeout=5
            )
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE  # the reason: /healthz and the log
        channel.close()
        assert "NOT READY" in server.app.startup_line()


def test_engine_flag_is_validated():
    from csp_core.cli import UsageError
    from csp_server.config import load_config

    with pytest.raises(UsageError, match="--engine"):
        load_config({"bundle": "b", "engine": "http://x:1"}, {})
    cfg = load_config(
        {"bundle": "b"},
        {"CSP_SERVER_ENGINE": "triton://a:8001,triton://b:8001", "CSP_SERVER_REQUIRE_GPU": "1"},
    )
    assert cfg.engine_url.startswith("triton://") and cfg.engine.require_gpu
