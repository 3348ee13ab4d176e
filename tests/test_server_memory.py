"""Memory that large messages cost comes back, and is bounded while held (issue 23, finding 4)."""

import gc
import threading

import grpc
import numpy as np
import pytest
import websockets.sync.client
from support import FixtureConfig, ServerThread, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import make_observation
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server import memory
from csp_server.cli import tune_memory
from csp_server.config import ServerConfig, load_config
from csp_server.errors import ServeError
from csp_server.memory import LARGE_BYTES, InflightBudget, Trimmer
from csp_server.openpi_transport import pack

BIG = 24 << 20
TOKEN = "s3cret-token-abcdef"


class FakeTrim:
    """glibc's malloc_trim(0) as the trimmer calls it: no argument left to pass, returns 0/1."""

    def __init__(self) -> None:
        self.calls = 0
        self.called = threading.Event()

    def __call__(self) -> int:
        self.calls += 1
        self.called.set()
        return 1


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=16))
    return d


@pytest.fixture
def trim(monkeypatch):
    """The process-wide MEMORY's trimmer replaced by one whose trim is a fake (fast settle)."""
    fake = FakeTrim()
    trimmer = Trimmer(trim=fake, settle_s=0.01, interval_s=0.05, poll_s=60.0)
    monkeypatch.setattr(memory.MEMORY, "trimmer", trimmer)
    yield fake, trimmer
    trimmer.stop()


def wrong_shape_observation(bundle):
    """A 24 MiB state tensor the bundle refuses (INVALID_ARGUMENT: wrong shape)."""
    state, _ = sample_inputs(read_manifest(bundle))
    key = next(iter(state))
    state = {**state, key: np.zeros(BIG // 4, np.float32)}
    return make_observation(state, instruction="press the C key")


def serve(bundle, **kw):
    base = dict(bundle=str(bundle), grpc="127.0.0.1:0", http="off", openpi="127.0.0.1:0", no_zenoh=True)
    return ServerThread(ServerConfig.of(**{**base, "warmup_iters": 1, "global_threadpool": False, **kw}))


def grpc_infer(url, obs, token=None):
    opts = [("grpc.max_send_message_length", 64 << 20)]
    with grpc.insecure_channel(url.removeprefix("grpc://"), options=opts) as ch:
        md = [("authorization", f"Bearer {token}")] if token else None
        with pytest.raises(grpc.RpcError) as err:
            pb_grpc.PolicyServiceStub(ch).Infer(obs, metadata=md, timeout=20)
    return err.value.code()


def openpi_frame(url, frame, token=None):
    headers = {"Authorization": f"Api-Key {token}"} if token else None
    with websockets.sync.client.connect(
        url, compression=None, max_size=64 << 20, additional_headers=headers
    ) as ws:
        ws.recv()  # metadata
        ws.send(frame)
        return ws.recv()


def big_openpi_frame(bundle):
    state, _ = sample_inputs(read_manifest(bundle))
    key = next(iter(state))
    return pack({**state, key: np.zeros(BIG // 4, np.float32)})


# -- the parts --------------------------------------------------------------------------------
def test_the_allocator_is_tuned_where_the_c_library_is_glibc():
    if memory._LIBC is None:
        pytest.skip("not glibc")
    assert memory.tune_allocator() is True


def test_a_large_free_trims_and_a_burst_trims_again_after_the_last():
    fake = FakeTrim()
    t = Trimmer(trim=fake, settle_s=0.01, interval_s=0.3, poll_s=60.0)
    try:
        assert t.freed(LARGE_BYTES - 1, "grpc") is False  # small: nothing, no thread
        assert fake.calls == 0
        assert t.freed(BIG, "grpc") is True
        assert fake.called.wait(5)
        fake.called.clear()
        for _ in range(50):  # a burst within the interval: not one trim each...
            t.freed(BIG, "openpi")
        assert fake.called.wait(5)  # ...but one after it: the last burst's memory goes back too
        assert fake.calls == 2
        assert t.freed_bytes == {"grpc": BIG, "openpi": 50 * BIG}
    finally:
        t.stop()


def test_rss_that_rose_since_the_last_trim_trims_without_any_free():
    fake = FakeTrim()
    rss = iter([100 << 20] + [100 << 20] * 3 + [300 << 20] * 1000)  # grows by 200 MiB
    t = Trimmer(trim=fake, rss=lambda: next(rss), poll_s=0.01, rss_rise_bytes=64 << 20, interval_s=0.01)
    try:
        t.start()
        assert fake.called.wait(5)
    finally:
        t.stop()


def test_rss_below_the_rise_does_not_trim():
    fake = FakeTrim()
    polled = threading.Event()

    def rss():
        polled.set()
        return 100 << 20

    t = Trimmer(trim=fake, rss=rss, poll_s=0.01, rss_rise_bytes=64 << 20)
    try:
        t.start()
        for _ in range(5):
            polled.clear()
            assert polled.wait(5)
        assert fake.calls == 0
    finally:
        t.stop()


def test_the_inflight_budget_refuses_past_it_and_always_admits_one():
    b = InflightBudget(budget_bytes=50 << 20)
    assert b.admit(100 << 20)  # alone: admitted, whatever its size
    assert not b.admit(BIG)
    b.release(100 << 20)
    assert b.admit(BIG) and b.admit(BIG)  # 48 MiB of 50
    assert not b.admit(BIG) and b.refused == 2
    assert b.admit(LARGE_BYTES - 1)  # small ones are not counted
    with pytest.raises(ServeError) as err, b.held(BIG):
        pass
    assert err.value.code == "RESOURCE_EXHAUSTED" and "--max-inflight-mb 50" in str(err.value)
    b.release(BIG)
    with b.held(BIG):
        assert b.held_bytes == 2 * BIG
    assert b.held_bytes == BIG


def test_the_configured_budget_reaches_the_process_memory(monkeypatch, bundle):
    monkeypatch.setattr(memory, "MEMORY", memory.MessageMemory(trimmer=Trimmer(trim=FakeTrim())))
    cfg = load_config({"bundle": str(bundle), "max_inflight_mb": 5}, {})
    tune_memory(cfg)
    try:
        assert memory.MEMORY.budget.budget_bytes == 5 << 20
        assert load_config({"bundle": str(bundle)}, {}).limits.max_inflight_mb == 128
    finally:
        memory.MEMORY.trimmer.stop()


# -- through the transports -------------------------------------------------------------------
def test_a_refused_24_mib_message_trims_on_grpc_and_openpi(bundle, trim):
    fake, trimmer = trim
    with serve(bundle) as srv:
        assert grpc_infer(srv.app.endpoints["grpc"], wrong_shape_observation(bundle)) == (
            grpc.StatusCode.INVALID_ARGUMENT
        )
        assert fake.called.wait(5) and trimmer.freed_bytes.get("grpc", 0) >= BIG
        fake.called.clear()
        reply = openpi_frame(srv.app.endpoints["openpi"], big_openpi_frame(bundle))
        assert isinstance(reply, str) and reply.startswith("error: INVALID_ARGUMENT")
        assert fake.called.wait(5) and trimmer.freed_bytes.get("openpi", 0) >= BIG


def test_an_unauthenticated_24_mib_grpc_message_trims_too(bundle, trim, tmp_path):
    fake, trimmer = trim
    (tmp_path / "token").write_text(TOKEN)
    with serve(bundle, token_file=str(tmp_path / "token"), openpi="off") as srv:
        code = grpc_infer(srv.app.endpoints["grpc"], wrong_shape_observation(bundle), token="wrong")
        assert code == grpc.StatusCode.UNAUTHENTICATED
        assert fake.called.wait(5) and trimmer.freed_bytes.get("grpc", 0) >= BIG


def test_past_the_inflight_budget_large_messages_are_refused_on_grpc_and_openpi(bundle, trim, monkeypatch):
    budget = InflightBudget(budget_bytes=30 << 20)
    monkeypatch.setattr(memory.MEMORY, "budget", budget)
    assert budget.admit(10 << 20)  # another large message is being handled
    with serve(bundle) as srv:
        code = grpc_infer(srv.app.endpoints["grpc"], wrong_shape_observation(bundle))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED
        reply = openpi_frame(srv.app.endpoints["openpi"], big_openpi_frame(bundle))
        assert isinstance(reply, str) and reply.startswith("error: RESOURCE_EXHAUSTED")
        budget.release(10 << 20)  # nothing else held: the same message is handled (and refused for its shape)
        code = grpc_infer(srv.app.endpoints["grpc"], wrong_shape_observation(bundle))
        assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert budget.held_bytes == 0 and budget.refused == 2


@pytest.mark.skipif(memory._LIBC is None, reason="needs glibc (mmapped large blocks)")
def test_refused_large_messages_are_freed_without_the_garbage_collector(bundle, tmp_path):
    """An aborted call's exception, frames and call state made a cycle that held each refused
    24 MiB request until the gc ran (an idle server: never)."""
    memory.tune_allocator()  # 24 MiB blocks mapped on their own: freed means RSS back
    (tmp_path / "token").write_text(TOKEN)
    obs = wrong_shape_observation(bundle)
    frame = big_openpi_frame(bundle)
    with serve(bundle, token_file=str(tmp_path / "token")) as srv:
        url, ws_url = srv.app.endpoints["grpc"], srv.app.endpoints["openpi"]
        grpc_infer(url, obs, token=TOKEN)  # warm both paths up
        openpi_frame(ws_url, frame, token=TOKEN)
        gc.collect()
        gc.disable()
        try:
            before = memory.rss_bytes()
            for _ in range(4):
                assert grpc_infer(url, obs, token=TOKEN) == grpc.StatusCode.INVALID_ARGUMENT
                assert grpc_infer(url, obs, token="wrong") == grpc.StatusCode.UNAUTHENTICATED
                assert openpi_frame(ws_url, frame, token=TOKEN).startswith("error: INVALID_ARGUMENT")
            grown = memory.rss_bytes() - before
        finally:
            gc.enable()
    assert grown < 4 * BIG, f"{grown >> 20} MiB still held after 12 refused 24 MiB messages"
