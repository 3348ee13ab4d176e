"""The inference core: stage/fused parity, coarse-first, batching, deadlines, instructions."""

import asyncio
import time

import numpy as np
import pytest
from support import FixtureConfig, build_bundle

from csp_core.bundle import read_manifest
from csp_core.contract import InstructionError, InstructionTable, Stage
from csp_core.onnx_backend import resolve_providers
from csp_core.onnx_sessions import open_session
from csp_core.runtime import ChunkDecoder
from csp_server.engine import EngineConfig, InferRequest, PolicyEngine
from csp_server.errors import ServeError


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(images={"cam": (32, 32)}, hidden=32))
    return d


def observation(rng, manifest):
    return {
        o.key: (
            rng.integers(0, 255, size=o.shape, dtype=np.uint8)
            if o.dtype == "uint8"
            else rng.normal(size=o.shape).astype(np.float32)
        )
        for o in manifest.observation
    }


def run_engine(bundle, body, **cfg):
    async def main():
        eng = PolicyEngine(bundle, EngineConfig(warmup_iters=1, **cfg))
        await eng.start()
        await eng.load_async()
        try:
            return await body(eng)
        finally:
            await eng.close(5)

    return asyncio.run(main())


def test_staged_coarse_and_final_match_the_fused_graph_and_decode(bundle):
    m = read_manifest(bundle)
    rng = np.random.default_rng(1)
    obs = observation(rng, m)
    lang = InstructionTable(m.instructions, np.load(bundle / "language.npy")).embed("press the G key")

    async def body(eng):
        fused = await eng.infer(InferRequest(obs, lang))
        req = eng.submit(InferRequest(obs, lang, want_coarse=True))
        coarse = await req.coarse
        final = await req.final
        return fused, coarse, final

    fused, coarse, final = run_engine(bundle, body)
    assert fused.stage is final.stage is Stage.FINAL and coarse.stage is Stage.COARSE
    np.testing.assert_allclose(final.actions, fused.actions, atol=1e-5)
    # the coarse chunk is exactly the decoder's (coeff_low, None, gripper) of the low stage
    feeds = {f"obs.{k}": v[None] for k, v in obs.items()} | {"lang": lang[None]}
    low = open_session(bundle / "low.onnx", shared_pool=False)
    coeff_low, gripper = low.run(None, feeds)
    np.testing.assert_allclose(coarse.actions, ChunkDecoder(m).decode(coeff_low, None, gripper)[0], atol=1e-5)
    assert not np.allclose(coarse.actions, final.actions)
    assert coarse.total_ms <= final.total_ms


def test_concurrent_requests_share_batches_and_results_stay_per_request(bundle):
    m = read_manifest(bundle)
    rng = np.random.default_rng(2)
    table = np.load(bundle / "language.npy")
    observations = [observation(rng, m) for _ in range(12)]

    async def body(eng):
        for i in range(12):  # twelve sessions are active, so the batcher waits for company
            eng.sessions.touch(f"s{i}", m.instructions[0], 0)
        single = [await eng.infer(InferRequest(o, table[0])) for o in observations]
        together = await asyncio.gather(*(eng.infer(InferRequest(o, table[0])) for o in observations))
        return single, together

    single, together = run_engine(bundle, body, max_batch=8, max_wait_ms=20)
    assert max(r.batch_size for r in together) > 1
    for a, b in zip(single, together, strict=True):
        np.testing.assert_allclose(a.actions, b.actions, atol=1e-5)


def test_expired_and_cancelled_requests_are_dropped_not_computed(bundle):
    m = read_manifest(bundle)
    rng = np.random.default_rng(3)
    table = np.load(bundle / "language.npy")

    async def body(eng):
        expired = InferRequest(observation(rng, m), table[0], deadline=time.monotonic() - 1)
        with pytest.raises(ServeError, match="deadline") as info:
            await eng.infer(expired)
        assert info.value.code == "DEADLINE_EXCEEDED"
        # a cancelled wait (client gone) drops the request too; the engine keeps serving
        task = asyncio.ensure_future(eng.infer(InferRequest(observation(rng, m), table[0])))
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        ok = await eng.infer(InferRequest(observation(rng, m), table[1]))
        return ok, eng.metrics.render().decode()

    ok, metrics = run_engine(bundle, body)
    assert ok.actions.shape == (16, 7)
    assert 'csp_dropped_total{reason="deadline"} 1.0' in metrics


def test_fused_only_bundle_serves_final_chunks_even_when_coarse_is_asked(tmp_path):
    build_bundle(tmp_path, FixtureConfig(graphs=("fused",), hidden=16))
    m = read_manifest(tmp_path)
    table = np.load(tmp_path / "language.npy")

    async def body(eng):
        assert not eng.has_stages
        req = eng.submit(InferRequest(observation(np.random.default_rng(0), m), table[0], want_coarse=True))
        assert req.coarse is None
        return await req.final

    assert run_engine(tmp_path, body).stage is Stage.FINAL


def test_language_table_and_sessions(bundle):
    m = read_manifest(bundle)
    table = np.load(bundle / "language.npy")
    lt = InstructionTable(m.instructions, table)
    np.testing.assert_array_equal(lt.embed("  Press the G   key. "), table[1])
    with pytest.raises(InstructionError, match=r"unknown instruction 'fly'") as info:
        lt.embed("fly")
    assert info.value.field == "instruction"

    async def body(eng):
        _, first = eng.sessions.touch("robot", "press the G key", 1)
        _, again = eng.sessions.touch("robot", "", 2)  # empty: the session's last instruction
        np.testing.assert_array_equal(first, again)
        with pytest.raises(ServeError, match="instruction: required"):
            eng.sessions.touch("newcomer", "", 0)  # two instructions known: cannot guess
        return eng.sessions.active()

    assert run_engine(bundle, body) == 1  # the refused newcomer does not count as active


def test_not_ready_and_closing_are_unavailable(bundle):
    async def main():
        eng = PolicyEngine(bundle, EngineConfig(warmup_iters=1))
        await eng.start()
        obs = {k: np.zeros(1) for k in eng.obs_keys}
        with pytest.raises(ServeError, match="not loaded") as info:
            eng.submit(InferRequest(obs, eng.language.table[0]))
        assert info.value.code == "UNAVAILABLE"
        await eng.load_async()
        await eng.close(1)
        with pytest.raises(ServeError, match="shutting down"):
            eng.submit(InferRequest(obs, eng.language.table[0]))

    asyncio.run(main())


def test_provider_resolution():
    assert resolve_providers("auto", ["CPUExecutionProvider"]) == ["CPUExecutionProvider"]
    gpu = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert resolve_providers("auto", gpu) == gpu
    assert resolve_providers("cuda", gpu) == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    with pytest.raises(ValueError, match="not available"):
        resolve_providers("cuda", ["CPUExecutionProvider"])
    with pytest.raises(ValueError, match="unknown execution provider"):
        resolve_providers("tpu", gpu)


def test_sessions_validate_before_they_store_and_stay_bounded(bundle):
    """A flood of distinct or oversized session ids costs bounded memory (issue: 130 -> 266 MB)."""
    import tracemalloc

    from csp_server.sessions import MAX_INSTRUCTION_BYTES, MAX_SESSION_ID_BYTES, Sessions

    m = read_manifest(bundle)
    sessions = Sessions(InstructionTable(m.instructions, np.load(bundle / "language.npy")), max_sessions=1000)
    for bad_id, bad_text, field in [
        ("x" * (MAX_SESSION_ID_BYTES + 1), m.instructions[0], "session_id"),
        ("é" * (MAX_SESSION_ID_BYTES // 2 + 1), m.instructions[0], "session_id"),  # bytes, not characters
        ("ok", "a" * (MAX_INSTRUCTION_BYTES + 1), "instruction"),
        ("ok", "fly", "instruction"),
    ]:
        with pytest.raises(ServeError) as info:
            sessions.touch(bad_id, bad_text, 0)
        assert info.value.code == "INVALID_ARGUMENT" and info.value.field == field
        assert len(info.value.detail) < 300  # the bad value is not echoed in full
    for tick in (-1, -(2**63)):  # int64 on the wire: a chunk never starts before tick 0
        with pytest.raises(ServeError) as info:
            sessions.touch("ok", m.instructions[0], tick)
        assert info.value.code == "INVALID_ARGUMENT" and info.value.field == "tick"
        assert len(info.value.detail) < 300  # the bad value is not echoed in full
    assert len(sessions) == 0  # refused requests created nothing

    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for i in range(10_000):
        sessions.touch(f"robot-{i}", m.instructions[i % 2], i)
    for _ in range(100):
        with pytest.raises(ServeError):
            sessions.touch("z" * (1 << 20), m.instructions[0], 0)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert len(sessions) == 1000 and sessions.evicted == 9000
    assert grown < 2 << 20, f"{grown / 1e6:.1f} MB kept by 1000 sessions"
    # least recently used goes first: an active robot survives a flood of newcomers
    sessions.touch("robot-9000", "", 1)
    for i in range(999):
        sessions.touch(f"new-{i}", m.instructions[0], 0)
    assert sessions.get("robot-9000") is not None and sessions.get("robot-9001") is None


def test_one_non_finite_element_refuses_that_request_only(bundle):
    """Issue 24: a guard that looks at one element (the first, or one axis) passes a chunk with
    a single NaN or inf at its far end; and a batch's other requests must still be served."""
    m = read_manifest(bundle)
    rng = np.random.default_rng(5)
    table = np.load(bundle / "language.npy")
    observations = [observation(rng, m) for _ in range(6)]

    async def body(eng):
        original = eng.runtime.run_fused
        poison = [np.nan]

        def poisoned(feeds, role="fused"):
            out = original(feeds, role)
            out.actions[0, -1, -1] = poison[0]  # the batch's first request, its last element
            return out

        eng.runtime.run_fused = poisoned
        alone = []
        for value in (np.nan, np.inf, -np.inf):  # one request per batch: each one refused
            poison[0] = value
            with pytest.raises(ServeError, match="not finite") as info:
                await eng.infer(InferRequest(observations[0], table[0]))
            alone.append(info.value.code)
        for i in range(6):  # six sessions active: the batcher waits for company
            eng.sessions.touch(f"s{i}", m.instructions[0], 0)
        poison[0] = np.nan
        together = await asyncio.gather(
            *(eng.infer(InferRequest(o, table[0])) for o in observations), return_exceptions=True
        )
        return alone, together, eng.metrics.render().decode()

    alone, together, metrics = run_engine(bundle, body, max_batch=8, max_wait_ms=50)
    assert alone == ["OUT_OF_RANGE"] * 3
    refused = [r for r in together if isinstance(r, ServeError)]
    served = [r for r in together if not isinstance(r, BaseException)]
    assert len(refused) + len(served) == 6 and all(r.code == "OUT_OF_RANGE" for r in refused)
    assert served and min(r.batch_size for r in served) > 1  # each batch's healthy requests answered
    # one refusal per batch: a batch of b requests serves b - 1 of them
    assert len(refused) >= round(sum(1 / (r.batch_size - 1) for r in served))
    assert all(np.isfinite(r.actions).all() for r in served)
    assert f"csp_nonfinite_chunks_total {3.0 + len(refused)}" in metrics


def _graph_outputs(path, feeds):
    """Every output of one bundle graph, by name, run on its own (not through the engine)."""
    session = open_session(path, shared_pool=False)
    return dict(zip((o.name for o in session.get_outputs()), session.run(None, feeds), strict=True))


def test_chunks_carry_their_own_coefficients_and_timings(bundle):
    """Issue 24: what a chunk says besides its actions. Its coefficients (sent to a client that
    asks for them, and recorded) are the graphs' own for this observation, on the fused and the
    staged path; its times count from the request's arrival (a transport sets it when the bytes
    came in, before decoding): a request that arrived an hour ago reports an hour of queueing,
    not a few milliseconds, and queue <= queue + compute <= total <= what the caller waited."""
    m = read_manifest(bundle)
    obs = observation(np.random.default_rng(6), m)
    lang = np.load(bundle / "language.npy")[0]
    feeds = {f"obs.{k}": v[None] for k, v in obs.items()} | {"lang": lang[None]}
    fused = _graph_outputs(bundle / "policy.onnx", feeds)
    low = _graph_outputs(bundle / "low.onnx", feeds)
    high = _graph_outputs(bundle / "high.onnx", feeds | {"coeff_low": low["coeff_low"]})
    ago_ms = 3600e3

    async def body(eng):
        t0 = time.perf_counter()
        plain = await eng.infer(InferRequest(obs, lang, arrival=t0 - ago_ms / 1000.0))
        waited = [(time.perf_counter() - t0) * 1000.0]
        t0 = time.perf_counter()
        req = eng.submit(InferRequest(obs, lang, want_coarse=True, arrival=t0 - ago_ms / 1000.0))
        coarse = await req.coarse
        final = await req.final
        waited.append((time.perf_counter() - t0) * 1000.0)
        return plain, coarse, final, waited

    plain, coarse, final, waited = run_engine(bundle, body)
    np.testing.assert_allclose(plain.coeff_low, fused["coeff_low"][0], atol=1e-5)
    np.testing.assert_allclose(plain.coeff_high, fused["coeff_high"][0], atol=1e-5)
    np.testing.assert_allclose(coarse.coeff_low, low["coeff_low"][0], atol=1e-5)
    assert coarse.coeff_high is None  # the coarse chunk has no high band yet
    np.testing.assert_allclose(final.coeff_low, low["coeff_low"][0], atol=1e-5)
    np.testing.assert_allclose(final.coeff_high, high["coeff_high"][0], atol=1e-5)
    for chunk, wait_ms in ((plain, waited[0]), (coarse, waited[1]), (final, waited[1])):
        assert ago_ms <= chunk.queue_ms <= chunk.total_ms <= ago_ms + wait_ms, chunk
        assert 0.0 < chunk.infer_ms <= chunk.total_ms - chunk.queue_ms + 1e-6, chunk
        assert chunk.batch_size == 1 and chunk.model_version is None  # a local backend has no version
    assert coarse.queue_ms == final.queue_ms  # one batch, one start
    assert coarse.infer_ms < final.infer_ms  # the low stage alone, then both stages


def test_a_non_finite_chunk_is_refused_on_the_actions_field_and_counted_once(bundle):
    """The refusal a client gets names the field that went wrong (``actions``, not the request's
    observation), and the counter counts refused chunks: a request that did not ask for the
    coarse chunk is counted for its final chunk only, even when its coarse stage was poisoned
    too and another request of the batch took the coarse chunk."""
    m = read_manifest(bundle)
    rng = np.random.default_rng(8)
    table = np.load(bundle / "language.npy")
    observations = [observation(rng, m) for _ in range(2)]

    async def body(eng):
        original = eng.runtime.run_low
        poisoned_requests = []

        def poisoned(feeds):
            coeff_low, gripper = original(feeds)
            coeff_low[0, -1, -1] = np.nan  # the batch's first request: coarse and final chunks
            poisoned_requests.append(len(coeff_low))
            return coeff_low, gripper

        eng.runtime.run_low = poisoned
        for i in range(2):  # two sessions active: the batcher waits for the second request
            eng.sessions.touch(f"s{i}", m.instructions[0], 0)
        quiet = eng.submit(InferRequest(observations[0], table[0]))  # no coarse chunk wanted
        eager = eng.submit(InferRequest(observations[1], table[0], want_coarse=True))
        with pytest.raises(ServeError, match="not finite") as info:
            await quiet.final
        return info.value, await eager.coarse, await eager.final, poisoned_requests, eng.metrics.render()

    err, coarse, final, batches, metrics = run_engine(bundle, body, max_batch=8, max_wait_ms=2000)
    assert batches == [2]  # one staged batch of both requests
    assert (err.code, err.field) == ("OUT_OF_RANGE", "actions")
    assert np.isfinite(coarse.actions).all() and np.isfinite(final.actions).all()
    assert coarse.batch_size == final.batch_size == 2
    assert "csp_nonfinite_chunks_total 1.0" in metrics.decode()


def test_a_policy_without_coefficients_is_served_with_chunks_that_carry_none(tmp_path):
    """A baseline that is not spectral exports a fused graph with ``actions`` only (csp-train's
    export): its chunks are served, with no coefficients, rather than failing on the missing
    ones (a client that asks for coefficients gets none, as documented)."""
    import onnx

    build_bundle(tmp_path, FixtureConfig(graphs=("fused",), hidden=16))
    model = onnx.load(tmp_path / "policy.onnx")
    actions_only = [o for o in model.graph.output if o.name == "actions"]
    del model.graph.output[:]
    model.graph.output.extend(actions_only)
    onnx.save(model, tmp_path / "policy.onnx")
    m = read_manifest(tmp_path)
    obs = observation(np.random.default_rng(9), m)
    lang = np.load(tmp_path / "language.npy")[0]
    feeds = {f"obs.{k}": v[None] for k, v in obs.items()} | {"lang": lang[None]}
    (expected,) = open_session(tmp_path / "policy.onnx", shared_pool=False).run(None, feeds)

    async def body(eng):
        return await eng.infer(InferRequest(obs, lang))

    chunk = run_engine(tmp_path, body)
    assert chunk.coeff_low is None and chunk.coeff_high is None
    np.testing.assert_allclose(chunk.actions, expected[0], atol=1e-6)
