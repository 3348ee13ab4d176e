"""The gateway's Triton backend against fake Triton clients: routing, retry, breaker, versions.

Fast and deterministic: each fake host computes with the bundle's real graphs in onnxruntime
(so the runtime's I/O checks and decoding run for real) and can be told to fail. The same
behaviour against real ``tritonserver`` processes is in ``test_triton_gateway.py``.
"""

import logging
import time
from types import SimpleNamespace
from typing import ClassVar

import numpy as np
import pytest
from support import FixtureConfig, build_bundle, sample_inputs

grpcclient = pytest.importorskip(
    "tritonclient.grpc",
    reason="needs tritonclient (pip install --no-deps -c constraints/dev.txt tritonclient)",
)

from csp_core.bundle import load_language_table, read_manifest  # noqa: E402
from csp_core.cli import UsageError  # noqa: E402
from csp_core.onnx_backend import OnnxRuntimeBackend  # noqa: E402
from csp_core.runtime import BackendInfo, BundleRuntime  # noqa: E402
from csp_server.errors import ServeError  # noqa: E402
from csp_server.triton.backend import CLOSED, HALF_OPEN, OPEN, parse_engine_url  # noqa: E402
from csp_server.triton.backend import triton_backend_factory as factory  # noqa: E402
from csp_server.triton.repository import decode_fingerprint  # noqa: E402

ROLES = {"csp_low": "low", "csp_high": "high", "csp_fused": "fused"}


class FakeHost:
    """What one Triton server would answer; ``fail`` holds gRPC codes for the next infer calls."""

    def __init__(self, bundle, fingerprint, version="1", model_version="fixture-1"):
        m = read_manifest(bundle)
        self.ort = OnnxRuntimeBackend(bundle, m, ["low", "high", "fused"], intra_op_threads=1)
        self.fingerprint = fingerprint
        self.version = version
        self.model_version = model_version
        self.up = True
        self.hung = False  # a stopped process: calls get no answer until their deadline
        self.fail: list[str | tuple[str, str]] = []  # a code, or (code, message)
        self.probes = 0  # is_server_live calls: the health thread's probes
        self.calls: list[tuple[str, str]] = []  # (model, requested version)


def _err(code, msg):
    return grpcclient.InferenceServerException(msg, status=f"StatusCode.{code}")


class FakeClient:
    hosts: ClassVar[dict] = {}

    def __init__(self, url, channel_args=None):
        self.h = self.hosts[url]

    def close(self):
        pass

    def _reach(self):
        if not self.h.up:
            raise _err("UNAVAILABLE", "failed to connect to all addresses")

    def is_server_live(self, client_timeout=None):
        self.h.probes += 1
        self._reach()
        return True

    def get_model_repository_index(self, as_json=False, client_timeout=None):
        self._reach()
        return {"models": [{"name": n, "version": self.h.version, "state": "READY"} for n in ROLES]}

    def get_model_config(self, model, model_version="", as_json=False, client_timeout=None):
        self._reach()
        params = {"csp_fingerprint": self.h.fingerprint, "csp_model_version": self.h.model_version}
        return {
            "config": {
                "max_batch_size": 16,
                "instance_group": [{"kind": "KIND_CPU", "count": 1}],
                "parameters": {k: {"string_value": v} for k, v in params.items()},
            }
        }

    def get_model_metadata(self, model, model_version="", as_json=False, client_timeout=None):
        self._reach()
        ins, outs = self.h.ort.io(ROLES[model])
        return {"inputs": [{"name": n} for n in ins], "outputs": [{"name": n} for n in outs]}

    def infer(self, model, inputs, model_version="", outputs=None, client_timeout=None, timeout=None, **kw):
        self._reach()
        self.h.calls.append((model, model_version))
        if self.h.hung:
            time.sleep(client_timeout)
            raise _err("DEADLINE_EXCEEDED", "Deadline Exceeded")
        if self.h.fail:
            injected = self.h.fail.pop(0)
            raise _err(*injected) if isinstance(injected, tuple) else _err(injected, "injected")
        if model_version and model_version != self.h.version:
            raise _err(
                "UNAVAILABLE", f"Request for unknown model: '{model}' version {model_version} is not found"
            )
        from tritonclient.utils import triton_to_np_dtype

        feeds = {
            i.name(): np.frombuffer(i._get_content(), dtype=triton_to_np_dtype(i.datatype())).reshape(
                i.shape()
            )
            for i in inputs
        }
        names = [o.name() for o in outputs]
        arrays = dict(zip(names, self.h.ort.run(ROLES[model], names, feeds), strict=True))
        response = SimpleNamespace(model_version=self.h.version)
        return SimpleNamespace(as_numpy=arrays.__getitem__, get_response=lambda: response)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=32))
    return d


@pytest.fixture
def fleet(bundle, monkeypatch):
    """Two fake hosts a and b built from the bundle; returns (hosts, make_runtime)."""
    m = read_manifest(bundle)
    fp = decode_fingerprint(m, load_language_table(bundle, m))
    hosts = {"a:8001": FakeHost(bundle, fp), "b:8001": FakeHost(bundle, fp)}
    monkeypatch.setattr(FakeClient, "hosts", hosts)
    monkeypatch.setattr(grpcclient, "InferenceServerClient", FakeClient)
    made = []

    def runtime(url="triton://a:8001,triton://b:8001?probe_interval_s=0.05&breaker_open_s=0.2", graph=None):
        rt = BundleRuntime(bundle, graph=graph, backend=factory(url))
        made.append(rt)
        return rt

    yield hosts, runtime
    for rt in made:
        rt.close()


def feeds_of(rt, seed=0):
    state, _ = sample_inputs(rt.manifest, seed)
    return rt.feeds(state, "press the C key")[0]


def test_engine_url_parsing():
    o = parse_engine_url("triton://gpu-a:8001,triton://10.0.0.2:8001/peg?timeout_s=2&inflight=4")
    assert o.hosts == ["gpu-a:8001", "10.0.0.2:8001"] and o.name == "peg"
    assert o.timeout_s == 2.0 and o.inflight == 4
    assert parse_engine_url("triton://[::1]:8001").hosts == ["[::1]:8001"]
    for bad in ("http://a:8001", "triton://a", "triton://a:8001,triton://a:8001", "triton://a:1?nope=1", ""):
        with pytest.raises(UsageError):
            parse_engine_url(bad)
    with pytest.raises(UsageError, match="different models"):
        parse_engine_url("triton://a:1/x,triton://b:1/y")


def test_results_match_local_onnxruntime_and_carry_the_triton_version(bundle, fleet):
    _, runtime = fleet
    rt = runtime()
    local = BundleRuntime(bundle, threads=1)
    feeds = feeds_of(rt)
    for path in ("fused", "stages"):
        np.testing.assert_allclose(
            rt.infer(*sample_inputs(rt.manifest)[:1], "press the C key", graph=path).actions,
            local.infer(*sample_inputs(rt.manifest)[:1], "press the C key", graph=path).actions,
            atol=1e-6,
        )
    with rt.backend.batch_context() as chunk:
        rt.run_fused(feeds)
    assert chunk.model_version == "fixture-1@1"
    assert rt.backend.loaded_providers() == ["Triton KIND_CPU"] and not rt.backend.gpu_loaded()
    assert rt.backend.max_inflight == 4 and rt.backend.max_batch == 16
    # what the engine reads, stated once (issue 27): the same figures as one value
    assert rt.backend.info() == BackendInfo({"remote": ("Triton KIND_CPU",)}, False, 16, 4)
    assert rt.backend.health().ok and rt.backend.health().hosts


def test_least_outstanding_routing_alternates_and_avoids_the_busy_host(fleet):
    hosts, runtime = fleet
    rt = runtime()
    feeds = feeds_of(rt)
    for _ in range(4):
        rt.run_fused(feeds)
    assert len(hosts["a:8001"].calls) == 2 and len(hosts["b:8001"].calls) == 2  # ties rotate
    busy = rt.backend._acquire(exclude=[], prefer=None)  # one call outstanding on some host
    other = next(h for h in rt.backend.hosts if h is not busy)
    before = len(hosts[other.addr].calls)
    rt.run_fused(feeds)
    assert len(hosts[other.addr].calls) == before + 1
    rt.backend._release(busy)


def test_unavailable_host_fails_over_once_and_its_breaker_opens(fleet):
    hosts, runtime = fleet
    rt = runtime()
    feeds = feeds_of(rt)
    b = rt.backend
    first = next(h for h in b.hosts if h.addr == "a:8001")
    hosts["a:8001"].fail = ["UNAVAILABLE"]
    rt.run_fused(feeds)  # ties rotate: one of these two calls lands on a first, and fails over
    out = rt.run_fused(feeds)
    assert np.isfinite(out.actions).all()
    assert b.metrics.failovers.labels(first.addr)._value.get() == 1
    assert first.state == OPEN and b.healthy()
    calls = len(hosts[first.addr].calls)
    for _ in range(5):  # open: no traffic, no more failovers
        rt.run_fused(feeds)
    assert len(hosts[first.addr].calls) == calls
    assert sum(b.metrics.failovers.labels(h.addr)._value.get() for h in b.hosts) == 1
    # the host comes back: the health thread half-opens it, one trial request closes it
    deadline = time.monotonic() + 5
    while first.state == OPEN and time.monotonic() < deadline:
        time.sleep(0.02)
    assert first.state == HALF_OPEN
    for _ in range(3):
        rt.run_fused(feeds)
    assert first.state == CLOSED and len(hosts[first.addr].calls) > calls


def test_every_host_down_is_a_clear_unavailable_and_not_healthy(fleet):
    hosts, runtime = fleet
    rt = runtime()
    feeds = feeds_of(rt)
    for h in hosts.values():
        h.up = False
    with pytest.raises(ServeError) as err:
        rt.run_fused(feeds)
    assert err.value.code == "UNAVAILABLE"
    assert "a:8001" in str(err.value) and "b:8001" in str(err.value)
    assert not rt.backend.healthy()
    assert "breaker open" in rt.backend.unhealthy_reason()
    for h in hosts.values():
        h.up = True
    deadline = time.monotonic() + 5
    while not rt.backend.healthy() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert rt.backend.healthy()
    assert np.isfinite(rt.run_fused(feeds).actions).all()


def test_high_stage_stays_on_the_low_stage_version(fleet):
    hosts, runtime = fleet
    rt = runtime(graph="stages")
    feeds = feeds_of(rt)
    with rt.backend.batch_context() as chunk:
        coeff_low, _ = rt.run_low(feeds)
        low_host = chunk.host
        # between the stages: the low stage's host dies, the other one hot-reloaded to version 2
        hosts[low_host.addr].fail = ["UNAVAILABLE"]
        other = next(h for h in rt.backend.hosts if h is not low_host)
        hosts[other.addr].version = "2"
        with pytest.raises(ServeError, match="version 1"):
            rt.run_high(dict(feeds), coeff_low)
    assert hosts[other.addr].calls[-1] == ("csp_high", "1")  # asked for version 1, never latest
    hosts[other.addr].version = "1"
    with rt.backend.batch_context() as chunk:
        coeff_low, _ = rt.run_low(feeds)
        rt.run_high(dict(feeds), coeff_low)
    assert chunk.model_version == "fixture-1@1"


def test_a_host_serving_another_bundle_is_taken_out(bundle, fleet):
    hosts, runtime = fleet
    hosts["b:8001"].fingerprint = "0123456789abcdef"  # written from a different bundle
    rt = runtime()
    b = rt.backend
    host_b = next(h for h in b.hosts if h.addr == "b:8001")
    assert not host_b.compatible and "not written from this bundle" in host_b.reason
    feeds = feeds_of(rt)
    for _ in range(4):
        rt.run_fused(feeds)
    assert not hosts["b:8001"].calls and len(hosts["a:8001"].calls) == 4


def test_deadlines_bound_the_attempts_and_invalid_argument_is_not_retried(fleet):
    hosts, runtime = fleet
    rt = runtime()
    feeds = feeds_of(rt)
    with (
        rt.backend.batch_context(time.monotonic() - 0.01, time.monotonic() - 0.01),
        pytest.raises(ServeError) as err,
    ):
        rt.run_fused(feeds)
    assert err.value.code == "DEADLINE_EXCEEDED"
    assert not any(h.calls for h in hosts.values())
    for h in hosts.values():
        h.fail = ["INVALID_ARGUMENT"]
    with pytest.raises(ServeError) as err:
        rt.run_fused(feeds)
    assert err.value.code == "INTERNAL"
    assert sum(len(h.calls) for h in hosts.values()) == 1  # not retried on the other host


def test_deadline_failures_open_the_breaker_after_the_threshold(fleet):
    hosts, runtime = fleet
    rt = runtime("triton://a:8001?breaker_failures=2&probe_interval_s=10")
    feeds = feeds_of(rt)
    host = rt.backend.hosts[0]
    hosts["a:8001"].fail = ["DEADLINE_EXCEEDED"]
    with pytest.raises(ServeError) as err:
        rt.run_fused(feeds)
    assert err.value.code == "DEADLINE_EXCEEDED" and host.state == CLOSED and host.failures == 1
    hosts["a:8001"].fail = ["DEADLINE_EXCEEDED"]
    with pytest.raises(ServeError):
        rt.run_fused(feeds)
    assert host.state == OPEN and not rt.backend.healthy()


def test_a_success_between_failures_resets_the_count_and_a_failed_trial_reopens_for_longer(fleet):
    """Issue 24: the breaker test never put a success between failures. Failures must be
    consecutive to open it; half-open lets one trial through at a time; a failed trial opens it
    again for twice as long, a successful one closes it and resets that time."""
    hosts, runtime = fleet
    rt = runtime("triton://a:8001?breaker_failures=2&probe_interval_s=100&breaker_open_s=0.2")
    feeds = feeds_of(rt)
    host = rt.backend.hosts[0]
    for _ in range(3):  # fail, succeed, fail, succeed...: never two failures in a row
        hosts["a:8001"].fail = ["DEADLINE_EXCEEDED"]
        with pytest.raises(ServeError):
            rt.run_fused(feeds)
        assert host.state == CLOSED and host.failures == 1
        rt.run_fused(feeds)
        assert host.failures == 0
    hosts["a:8001"].fail = ["DEADLINE_EXCEEDED"] * 2
    for _ in range(2):
        with pytest.raises(ServeError):
            rt.run_fused(feeds)
    assert host.state == OPEN and host.open_s == 0.2 and not host.routable()
    rt.backend._probe(host)  # what the health thread does once open_s has passed
    assert host.state == HALF_OPEN and host.routable()
    host.in_flight += 1  # a trial is in flight: nothing else goes to this host
    assert not host.routable()
    host.in_flight -= 1
    hosts["a:8001"].fail = ["DEADLINE_EXCEEDED"]
    with pytest.raises(ServeError):
        rt.run_fused(feeds)
    assert host.state == OPEN and host.open_s == 0.4  # the failed trial: open again, longer
    rt.backend._probe(host)
    calls = len(hosts["a:8001"].calls)
    rt.run_fused(feeds)
    assert len(hosts["a:8001"].calls) == calls + 1  # exactly one trial call, counted once
    assert host.state == CLOSED and host.open_s == 0.2 and host.failures == 0


def test_a_hung_host_costs_the_hedge_cap_not_the_deadline(fleet):
    hosts, runtime = fleet
    rt = runtime("triton://a:8001,triton://b:8001?probe_interval_s=10&attempt_floor_s=0.05")
    feeds = feeds_of(rt)
    for _ in range(4):  # both hosts have a typical call time now
        rt.run_fused(feeds)
    hosts["a:8001"].hung = True
    worst = 0.0
    for _ in range(4):
        with rt.backend.batch_context(time.monotonic() + 2.0, time.monotonic() + 2.0):
            t0 = time.perf_counter()
            assert np.isfinite(rt.run_fused(feeds).actions).all()
            worst = max(worst, time.perf_counter() - t0)
    assert worst < 0.5  # 50 ms on a, then b; never the 2 s deadline
    b = rt.backend
    assert b.metrics.failovers.labels("a:8001")._value.get() >= 1
    # only one other host: no cap, the call may use its whole deadline
    hosts["b:8001"].up = False
    host_b = next(h for h in b.hosts if h.addr == "b:8001")
    with b._lock:
        b._open(host_b)
    host_a = next(h for h in b.hosts if h.addr == "a:8001")
    assert b._hedged(host_a, 2.0, exclude=[host_a], accept=None) == 2.0


def test_the_engine_reports_the_triton_version_on_every_chunk(bundle, fleet):
    """What the gateway tells a robot (issue 24): every chunk it serves, fused or staged, coarse
    or final, names the model version the Triton hosts computed it with (the bundle's model
    version @ Triton's version), so a robot sees a hot reload on the chunk it comes with."""
    import asyncio

    from csp_server.engine import EngineConfig, InferRequest, PolicyEngine

    async def main():
        url = "triton://a:8001,triton://b:8001?probe_interval_s=10"
        eng = PolicyEngine(bundle, EngineConfig(warmup_iters=1), backend=factory(url))
        await eng.start()
        await eng.load_async()
        try:
            state, _ = sample_inputs(eng.manifest)
            lang = eng.language.embed("press the C key")
            plain = await eng.infer(InferRequest(state, lang))
            req = eng.submit(InferRequest(state, lang, want_coarse=True))
            return plain, await req.coarse, await req.final
        finally:
            await eng.close(5)

    chunks = asyncio.run(main())
    assert [c.model_version for c in chunks] == ["fixture-1@1"] * 3
    assert all(np.isfinite(c.actions).all() for c in chunks)


def _host(backend, addr):
    return next(h for h in backend.hosts if h.addr == addr)


def test_a_host_whose_model_is_gone_is_taken_out_until_a_probe_finds_it_again(fleet):
    """Issue 24: a host that answers "unknown model" (it unloaded ours, or is reloading) is up as
    a server but cannot compute: it gets no more calls (not a breaker matter: nothing is wrong
    with the host) until the health thread sees the model ready again, and says why meanwhile."""
    hosts, runtime = fleet
    rt = runtime("triton://a:8001,triton://b:8001?probe_interval_s=100")
    feeds = feeds_of(rt)
    b = rt.backend
    a = _host(b, "a:8001")
    hosts["a:8001"].fail = [("UNAVAILABLE", "Request for unknown model: 'csp_fused' is not found")]
    for _ in range(4):  # ties rotate: within two calls one lands on a and fails over to b
        assert np.isfinite(rt.run_fused(feeds).actions).all()
        if not hosts["a:8001"].fail:
            break
    assert not hosts["a:8001"].fail and a.state == CLOSED and not a.routable()
    (entry,) = [s for s in b.status() if s["host"] == "a:8001"]
    assert entry["up"] is False and "unknown model" in entry["reason"] and entry["breaker"] == "closed"
    assert b.metrics.errors.labels("a:8001", "UNAVAILABLE")._value.get() == 1
    calls = len(hosts["a:8001"].calls)
    for _ in range(4):
        rt.run_fused(feeds)
    assert len(hosts["a:8001"].calls) == calls  # taken out: every call went to b
    b._probe(a)  # what the health thread does: the model is READY there again
    assert a.routable()
    for _ in range(2):
        rt.run_fused(feeds)
    assert len(hosts["a:8001"].calls) == calls + 1  # back in the rotation


def test_an_open_breaker_says_which_host_and_why_in_its_status_metrics_and_log(fleet, caplog):
    """What an operator reads when a host fails (issue 24): the status (``/healthz``) shows the
    host down with the error that opened its breaker, cut to 300 characters (a host's error
    text is not ours to store whole); the error counter has the host and the gRPC code; the log
    names the host when its breaker opens and when a trial request closes it again."""
    hosts, runtime = fleet
    rt = runtime("triton://a:8001?breaker_failures=1&probe_interval_s=100&breaker_open_s=0.2")
    feeds = feeds_of(rt)
    b = rt.backend
    a = b.hosts[0]
    long = "connection reset by peer " + "x" * 1000
    hosts["a:8001"].fail = [("UNAVAILABLE", long)]
    with caplog.at_level(logging.INFO, logger="csp_server.triton"), pytest.raises(ServeError) as err:
        rt.run_fused(feeds)
    assert err.value.code == "UNAVAILABLE" and a.state == OPEN
    (entry,) = b.status()
    assert entry["up"] is False and entry["breaker"] == "open"
    assert entry["reason"] == f"UNAVAILABLE: {long}"[:300]
    assert "a:8001: breaker open (UNAVAILABLE: connection reset by peer xxx" in b.unhealthy_reason()
    assert b.metrics.errors.labels("a:8001", "UNAVAILABLE")._value.get() == 1
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    opened = [m for m in warned if "breaker open" in m]
    assert len(opened) == 1 and "a:8001 breaker open for 0.2 s (UNAVAILABLE: connection reset" in opened[0]
    caplog.clear()
    b._probe(a)  # the health thread, once open_s has passed: the host answers, half-open
    with caplog.at_level(logging.INFO, logger="csp_server.triton"):
        rt.run_fused(feeds)  # the trial request succeeds
    assert a.state == CLOSED and b.status()[0]["up"] is True
    closed = [r.getMessage() for r in caplog.records if "breaker closed" in r.getMessage()]
    assert len(closed) == 1 and "a:8001 breaker closed" in closed[0]


def test_an_open_breaker_is_not_probed_before_its_time_is_up(fleet):
    """The breaker keeps a failing host out for ``breaker_open_s``: the health thread, probing
    the other hosts every interval, leaves it alone until then (probing it at once would let a
    flapping host back in after every failure)."""
    hosts, runtime = fleet
    rt = runtime("triton://a:8001,triton://b:8001?probe_interval_s=0.01&breaker_open_s=60")
    feeds = feeds_of(rt)
    a = _host(rt.backend, "a:8001")
    hosts["a:8001"].fail = ["UNAVAILABLE"]
    for _ in range(4):
        rt.run_fused(feeds)
        if a.state == OPEN:
            break
    assert a.state == OPEN
    probes_a, probes_b = hosts["a:8001"].probes, hosts["b:8001"].probes
    deadline = time.monotonic() + 10
    while hosts["b:8001"].probes < probes_b + 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert hosts["b:8001"].probes >= probes_b + 3  # the health thread went round at least twice
    assert hosts["a:8001"].probes == probes_a and a.state == OPEN


def test_a_failure_of_the_pinned_high_stage_still_counts_against_its_host(fleet):
    """A high stage is pinned to the low stage's version; when its call fails for the host's
    own sake (not "this version is gone"), that host's breaker opens like any other call's,
    and the stage fails over to a host that has the version."""
    hosts, runtime = fleet
    rt = runtime("triton://a:8001,triton://b:8001?probe_interval_s=100", graph="stages")
    feeds = feeds_of(rt)
    with rt.backend.batch_context() as chunk:
        coeff_low, _ = rt.run_low(feeds)
        low_host = chunk.host
        hosts[low_host.addr].fail = ["UNAVAILABLE"]
        coeff_high = rt.run_high(dict(feeds), coeff_low)
    assert np.isfinite(coeff_high).all() and chunk.failovers == 1
    assert low_host.state == OPEN and not rt.backend.status()[rt.backend.hosts.index(low_host)]["up"]
    assert rt.backend.metrics.errors.labels(low_host.addr, "UNAVAILABLE")._value.get() == 1
