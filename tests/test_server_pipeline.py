"""The one request pipeline (issue 27): readiness before any work, what a backend states once,
the runtime's stage sequence, and the codec's replies from plain values."""

import asyncio
import contextlib
import queue
import time

import grpc
import numpy as np
import pytest
from support import FixtureConfig, ServerThread, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_core.contract import Stage
from csp_core.onnx_backend import OnnxRuntimeBackend
from csp_core.runtime import BackendHealth, BackendInfo, BundleRuntime, ComputeBackend
from csp_protos.codec import Timings, decode_chunk, encode_chunk, encode_error, make_observation, pb
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server.config import ServerConfig
from csp_server.engine import EngineConfig, InferRequest, PolicyEngine
from csp_server.errors import ServeError


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=16))
    return d


def obs_msg(bundle, **kw):
    state, images = sample_inputs(read_manifest(bundle))
    return make_observation(state, images, instruction="press the C key", **kw)


# -- readiness: refused before any work -----------------------------------------------------------
def test_an_observation_on_an_open_stream_is_refused_unavailable_before_its_session_is_stored(bundle):
    """A stream opened while ready stays open when the model becomes unavailable: each
    observation then gets UNAVAILABLE from the pipeline's readiness step, before the session
    is stored or anything decoded, and the stream serves again once ready."""
    cfg = ServerConfig.of(
        bundle=str(bundle), grpc="127.0.0.1:0", http="off", openpi="off", no_zenoh=True, warmup_iters=1
    )
    with ServerThread(cfg) as srv:
        engine = srv.app.engine
        with grpc.insecure_channel(srv.endpoints["grpc"].removeprefix("grpc://")) as ch:
            outbox: queue.Queue = queue.Queue()

            def requests():
                while (item := outbox.get()) is not None:
                    yield item

            replies = pb_grpc.PolicyServiceStub(ch).StreamInfer(requests(), timeout=30)
            outbox.put(obs_msg(bundle, session_id="early", request_id=1))
            first = next(replies)
            assert first.WhichOneof("body") == "chunk" and first.chunk.request_id == 1
            engine.ready = False
            engine.not_ready_reason = "reloading (test)"
            try:
                outbox.put(obs_msg(bundle, session_id="late", request_id=2))
                refused = next(replies)
            finally:
                engine.ready = True
            assert refused.WhichOneof("body") == "error", refused
            assert refused.error.code == "UNAVAILABLE" and refused.error.request_id == 2
            assert "reloading (test)" in refused.error.message
            assert engine.sessions.get("late") is None  # refused before prepare touched it
            outbox.put(obs_msg(bundle, session_id="late", request_id=3))
            again = next(replies)
            assert again.WhichOneof("body") == "chunk" and again.chunk.session_id == "late"
            outbox.put(obs_msg(bundle, request_id=4, tick=-1))  # refused (tick), no session_id
            bad = next(replies)
            outbox.put(obs_msg(bundle, request_id=5))  # served, no session_id
            plain = next(replies)
            outbox.put(None)
            assert list(replies) == []
    # a stream's errors name its own session when the observation names none; chunks echo
    # only what the observation sent (as before issue 27)
    assert bad.error.code == "INVALID_ARGUMENT" and bad.error.request_id == 4
    assert bad.error.session_id.endswith("#1"), bad.error
    assert plain.WhichOneof("body") == "chunk" and plain.chunk.session_id == ""


def test_a_unary_call_gets_the_final_chunk_even_when_it_asks_for_coarse_first(bundle):
    """Infer answers once: a coarse_first observation gets its FINAL chunk, never the COARSE one."""
    cfg = ServerConfig.of(
        bundle=str(bundle), grpc="127.0.0.1:0", http="off", openpi="off", no_zenoh=True, warmup_iters=1
    )
    with ServerThread(cfg) as srv:
        assert srv.app.engine.has_stages  # the bundle could send a coarse chunk
        with grpc.insecure_channel(srv.endpoints["grpc"].removeprefix("grpc://")) as ch:
            stub = pb_grpc.PolicyServiceStub(ch)
            asked = stub.Infer(obs_msg(bundle, coarse_first=True), timeout=30)
            plain = stub.Infer(obs_msg(bundle), timeout=30)
    assert asked.stage == pb.FINAL
    np.testing.assert_allclose(
        decode_chunk(asked).actions, decode_chunk(plain).actions, atol=1e-4
    )  # the staged FINAL chunk is the fused one


# -- what a backend states once -------------------------------------------------------------------
class StatedBackend(ComputeBackend):
    """The real local backend, saying other things about itself: what a remote backend says."""

    def __init__(self, inner, info, version="remote-7"):
        self.inner = inner
        self._info = info
        self.version = version
        self.up = True
        self.scopes = []

    def roles(self):
        return self.inner.roles()

    def io(self, role):
        return self.inner.io(role)

    def run(self, role, outputs, feeds):
        return self.inner.run(role, outputs, feeds)

    def close(self):
        self.inner.close()

    def info(self):
        return self._info

    def health(self):
        return BackendHealth(self.up, "" if self.up else "every host is down (test)")

    @contextlib.contextmanager
    def batch_context(self, first=None, last=None):
        scope = type("Scope", (), {"model_version": None})()
        self.scopes.append((first, last))
        yield scope
        scope.model_version = self.version


def run_stated(bundle, info, body, **cfg):
    made = []

    def factory(root, manifest, roles):
        made.append(StatedBackend(OnnxRuntimeBackend(root, manifest, roles), info))
        return made[-1]

    async def main():
        eng = PolicyEngine(bundle, EngineConfig(warmup_iters=1, **cfg), backend=factory)
        await eng.start()
        await eng.load_async()
        try:
            return await body(eng, made[0])
        finally:
            await eng.close(5)

    return asyncio.run(main())


def one_request(eng, **kw):
    state, images = sample_inputs(eng.manifest)
    return InferRequest({**state, **images}, eng.language.embed("press the C key"), **kw)


def test_the_engine_serves_what_the_backend_states_once(bundle):
    info = BackendInfo({"remote": ("Triton KIND_GPU", "X")}, gpu=True, max_batch=3, max_inflight=2)

    async def body(eng, backend):
        deadline = time.monotonic() + 30
        res = await eng.infer(one_request(eng, deadline=deadline))
        return eng, backend, res, eng.ready

    eng, backend, res, ready = run_stated(bundle, info, body, max_batch=16, require_gpu=True)
    assert eng.providers == ["Triton KIND_GPU", "X"] and eng.gpu_loaded()
    assert ready  # --require-gpu: the backend said every graph runs on a GPU
    assert eng.config.max_batch == 3  # the backend's models take no more
    assert eng._slots is not None  # max_inflight 2: batches handed to workers
    assert backend.scopes[-1][0] is not None  # the batch's deadline reached the backend
    assert res.model_version == "remote-7"  # the version the batch's scope reported


def test_a_backend_on_cpu_keeps_require_gpu_not_ready_naming_its_providers(bundle):
    info = BackendInfo({"fused": ("CPUExecutionProvider",)}, gpu=False)

    async def body(eng, backend):
        with pytest.raises(ServeError) as err:
            eng.submit(one_request(eng))
        return eng.ready, err.value

    ready, err = run_stated(bundle, info, body, require_gpu=True)
    assert not ready and err.code == "UNAVAILABLE"
    assert "CPUExecutionProvider" in str(err) and "--require-gpu" in str(err)


def test_a_backend_that_says_it_is_down_is_refused_with_its_reason(bundle):
    async def body(eng, backend):
        backend.up = False
        with pytest.raises(ServeError) as down:
            eng.submit(one_request(eng))
        healthy_down = eng.healthy()
        backend.up = True
        res = await eng.infer(one_request(eng))
        return down.value, healthy_down, res

    down, healthy_down, res = run_stated(bundle, BackendInfo(), body)
    assert down.code == "UNAVAILABLE" and "every host is down (test)" in str(down)
    assert not healthy_down and res.stage is Stage.FINAL


def test_the_local_backend_states_the_providers_its_sessions_loaded(bundle):
    m = read_manifest(bundle)
    backend = OnnxRuntimeBackend(bundle, m, ["fused", "low"])
    info = backend.info()
    assert set(info.providers) == {"fused", "low"}
    assert all(p[-1] == "CPUExecutionProvider" for p in info.providers.values())
    assert not info.gpu and info.max_batch is None and info.max_inflight == 1
    assert backend.health().ok


def test_gpu_means_every_graph_on_a_gpu_provider():
    gpu, cpu = ("CUDAExecutionProvider", "CPUExecutionProvider"), ("CPUExecutionProvider",)
    assert BackendInfo.of_sessions({"low": gpu, "high": gpu}).gpu
    assert not BackendInfo.of_sessions({"low": gpu, "high": cpu}).gpu  # one graph on CPU
    assert not BackendInfo.of_sessions({}).gpu
    info = BackendInfo.of_sessions({"low": gpu, "high": cpu})
    assert info.provider_list == ["CUDAExecutionProvider", "CPUExecutionProvider"]


# -- the runtime runs the stages ------------------------------------------------------------------
class Counting(ComputeBackend):
    def __init__(self, inner):
        self.inner, self.calls = inner, []

    def roles(self):
        return self.inner.roles()

    def io(self, role):
        return self.inner.io(role)

    def run(self, role, outputs, feeds):
        self.calls.append(role)
        return self.inner.run(role, outputs, feeds)

    def close(self):
        self.inner.close()


def counting_runtime(bundle):
    made = []

    def factory(root, manifest, roles):
        made.append(Counting(OnnxRuntimeBackend(root, manifest, roles)))
        return made[-1]

    return BundleRuntime(bundle, backend=factory), made


def test_compute_runs_fused_in_one_call_and_stages_with_the_coarse_chunk_between(bundle):
    rt, made = counting_runtime(bundle)
    feeds = rt.example_feeds(2)
    timed = []
    fused = rt.compute(dict(feeds), stages=False, timer=lambda role, s: timed.append(role))
    assert made[0].calls == ["fused"] and timed == ["fused"] and fused.infer_ms > 0
    made[0].calls.clear()
    timed.clear()
    coarse = []

    def on_coarse(actions, coeff_low, ms):
        coarse.append((actions, coeff_low, ms, list(made[0].calls)))
        return True

    staged = rt.compute(dict(feeds), stages=True, on_coarse=on_coarse, timer=lambda r, s: timed.append(r))
    assert made[0].calls == ["low", "high"] and timed == ["low", "high"]
    (actions, coeff_low, ms, calls_then) = coarse[0]
    assert calls_then == ["low"]  # delivered before the high stage ran
    np.testing.assert_array_equal(coeff_low, staged.coeff_low)
    assert actions.shape == staged.actions.shape and 0 < ms <= staged.infer_ms
    np.testing.assert_allclose(staged.actions, fused.actions, atol=1e-4)


def test_compute_skips_the_high_stage_when_the_coarse_callback_says_nobody_wants_it(bundle):
    rt, made = counting_runtime(bundle)
    out = rt.compute(rt.example_feeds(1), stages=True, on_coarse=lambda *a: False)
    assert out is None and made[0].calls == ["low"]


# -- the codec's replies --------------------------------------------------------------------------
def test_encode_chunk_is_decode_chunks_inverse():
    actions = np.arange(12, dtype=np.float32).reshape(4, 3)
    low = np.ones((2, 3), np.float32)
    msg = encode_chunk(
        actions,
        stage=Stage.COARSE,
        timings=Timings(1.5, 2.5, 4.0, 3),
        start_tick=7,
        model_version="v9",
        session_id="s",
        request_id=11,
        coeff_low=low,
    )
    back = decode_chunk(pb.ActionChunk.FromString(msg.SerializeToString()))
    assert back.stage is Stage.COARSE and msg.stage == pb.COARSE
    assert (back.start_tick, back.model_version, back.session_id, back.request_id) == (7, "v9", "s", 11)
    assert back.timings == Timings(1.5, 2.5, 4.0, 3)
    np.testing.assert_array_equal(back.actions, actions)
    np.testing.assert_array_equal(back.coeff_low, low)
    assert back.coeff_high is None and not msg.HasField("coeff_high")
    err = encode_error("OUT_OF_RANGE", "not finite", "actions", 5, "s")
    assert (err.code, err.message, err.field, err.request_id, err.session_id) == (
        "OUT_OF_RANGE",
        "not finite",
        "actions",
        5,
        "s",
    )
