"""The gateway's compute backend: a bundle's graphs on one or more Triton servers.

``csp-server --bundle DIR --engine triton://HOST:PORT[,triton://HOST:PORT...]`` runs the one
bundle runtime (:class:`csp_core.runtime.BundleRuntime`: manifest, instructions, feeds,
decoding) and the server's engine (batching, coarse-first, deadlines) as always; only
``ComputeBackend.run`` goes to Triton. The models are those ``csp-triton repo`` wrote
(``NAME_low``, ``NAME_high``, ``NAME_fused``).

Why a synchronous ``tritonclient.grpc`` client, not ``tritonclient.grpc.aio``: the engine's
batches run on threads and call ``backend.run`` synchronously (coarse-first delivers the low
stage's chunk before the high stage starts). An aio client would need an event loop of its own
and a cross-thread hand-off per stage, for nothing: a blocking gRPC call releases the GIL
while it waits. Concurrency comes from the engine instead: this backend says
``max_inflight`` (``inflight`` per host, default 2), so the engine keeps that many batches in
flight and two hosts compute at the same time. The channel is thread-safe; one client per
host.

Per call:

* **Deadlines.** The engine opens :meth:`batch_context` with the batch's earliest and latest
  request deadlines. The first attempt may take until the earliest one (every live request is
  worth serving until then); that remaining time is both the gRPC deadline and Triton's own
  request ``timeout`` (honoured when the repository has a queue policy, ``csp-triton repo
  --queue-timeouts``: then Triton rejects work still queued past it). Without deadlines,
  ``timeout_s``. While another host could take the retry, the first attempt is also capped at
  ``hedge_factor`` times the host's typical call time (never below ``attempt_floor_s``): a
  hung host (a stopped process, a dead network path, no RST) costs that cap, not the whole
  deadline, before the retry elsewhere.
* **Routing.** Least outstanding requests over the hosts that are up, compatible and whose
  breaker lets traffic through (ties rotate).
* **Retry once.** On UNAVAILABLE or DEADLINE_EXCEEDED the call goes to another host, once,
  if the latest deadline of the batch leaves time; ``csp_triton_failovers_total{host}``
  counts it against the host that failed.
* **Circuit breaker per host.** A connection failure opens it at once, repeated deadline
  failures after ``breaker_failures``; open, the host gets no traffic for ``breaker_open_s``
  (doubling up to ``breaker_max_open_s`` while it keeps failing); then the health thread
  probes it (``is_server_live`` and the repository index) and, when ready, lets one real
  request through (half-open); its success closes the breaker.
* **One version per chunk.** The high stage runs on the model version the low stage answered
  with (same host when it can; another host only with that version), never "latest", so a
  hot reload between the stages cannot mix two models in one chunk. Replies carry
  ``<csp_model_version>@<triton version>``. Each new (host, model, version) is checked once
  against the gateway's bundle (``csp_fingerprint`` in the model's parameters, see
  :func:`csp_server.triton.repository.decode_fingerprint`); a mismatch takes the host out
  with a logged reason, since the gateway decodes with its own bundle.

Health: a thread probes every host every ``probe_interval_s`` (live, and every model READY in
the repository index); :meth:`healthy` is true while
at least one host is routable, and the server's ``/readyz`` follows it.

Metrics (the server's registry, so they appear on its ``/metrics``): ``csp_triton_up``,
``csp_triton_breaker_state`` (0 closed, 1 half-open, 2 open), ``csp_triton_in_flight``,
``csp_triton_request_seconds`` (histogram by host and model), ``csp_triton_failovers_total``,
``csp_triton_errors_total`` (by host and code), ``csp_triton_model_version``.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import threading
import time
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlsplit

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from csp_core.bundle import Manifest, load_language_table
from csp_core.cli import UsageError
from csp_core.runtime import BackendHealth, BackendInfo
from csp_server.errors import ServeError
from csp_server.triton import DEFAULT_NAME, model_name

__all__ = ["TritonBackend", "TritonOptions", "parse_engine_url", "triton_backend_factory"]

log = logging.getLogger("csp_server.triton")

CLOSED, HALF_OPEN, OPEN = 0, 1, 2
_STATE_NAMES = {CLOSED: "closed", HALF_OPEN: "half-open", OPEN: "open"}
_BUCKETS = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0, 5.0)
_NUMPY_TO_TRITON = {
    np.dtype(np.float32): "FP32",
    np.dtype(np.float16): "FP16",
    np.dtype(np.float64): "FP64",
    np.dtype(np.uint8): "UINT8",
    np.dtype(np.int8): "INT8",
    np.dtype(np.int32): "INT32",
    np.dtype(np.int64): "INT64",
    np.dtype(np.bool_): "BOOL",
}


@dataclass
class TritonOptions:
    """Where Triton is and how to treat it; ``parse_engine_url`` fills it from ``--engine``."""

    hosts: list[str]
    name: str = DEFAULT_NAME  # model name prefix, as csp-triton repo --name
    timeout_s: float = 5.0  # an attempt's limit when no request in the batch has a deadline
    connect_timeout_s: float = 120.0  # how long open() waits for a first ready host
    probe_interval_s: float = 0.5
    probe_timeout_s: float = 1.0
    breaker_failures: int = 3  # consecutive deadline failures that open a breaker
    breaker_open_s: float = 1.0
    breaker_max_open_s: float = 30.0
    inflight: int = 2  # batches in flight per host (the engine runs hosts x inflight at once)
    reconnect_ms: int = 500  # gRPC reconnect backoff cap: a returning host is seen within this
    hedge_factor: float = 8.0  # first attempt <= this x the host's typical call time (0: off)
    attempt_floor_s: float = 0.05  # ... and never below this


_QUERY = {
    "timeout_s": float,
    "connect_timeout_s": float,
    "probe_interval_s": float,
    "probe_timeout_s": float,
    "breaker_failures": int,
    "breaker_open_s": float,
    "breaker_max_open_s": float,
    "inflight": int,
    "reconnect_ms": int,
    "hedge_factor": float,
    "attempt_floor_s": float,
}


def parse_engine_url(text: str) -> TritonOptions:
    """``triton://a:8001,triton://b:8001[/NAME][?timeout_s=2&inflight=4]`` -> options.

    Each part names one host (gRPC port); a path sets the model name prefix and a query sets
    the other fields of :class:`TritonOptions` (on any part; they apply to all hosts).
    """
    hosts: list[str] = []
    names: set[str] = set()
    extra: dict[str, Any] = {}
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        u = urlsplit(part)
        if u.scheme != "triton" or not u.hostname:
            raise UsageError(f"--engine: expected triton://HOST:PORT[,triton://HOST:PORT...], got {part!r}")
        try:
            port = u.port
        except ValueError:
            raise UsageError(f"--engine: bad port in {part!r}") from None
        if port is None:
            raise UsageError(f"--engine: {part!r} needs a port (Triton's gRPC port, usually 8001)")
        host = f"[{u.hostname}]" if ":" in u.hostname else u.hostname
        hosts.append(f"{host}:{port}")
        if u.path.strip("/"):
            names.add(u.path.strip("/"))
        for k, v in parse_qsl(u.query, keep_blank_values=True):
            if k not in _QUERY:
                raise UsageError(f"--engine: unknown option {k!r} (known: {', '.join(sorted(_QUERY))})")
            try:
                extra[k] = _QUERY[k](v)
            except ValueError:
                raise UsageError(f"--engine: {k}={v!r} is not a number") from None
    if not hosts:
        raise UsageError("--engine: no Triton host given")
    if len(set(hosts)) != len(hosts):
        raise UsageError("--engine: a Triton host is listed twice")
    if len(names) > 1:
        raise UsageError(f"--engine: the hosts name different models ({sorted(names)})")
    opts = TritonOptions(hosts=hosts, name=names.pop() if names else DEFAULT_NAME, **extra)
    if opts.inflight < 1 or opts.timeout_s <= 0 or opts.probe_interval_s <= 0:
        raise UsageError("--engine: inflight must be >= 1, timeout_s and probe_interval_s > 0")
    return opts


class CallError(Exception):
    """A failed Triton call: ``code`` is the gRPC status name."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    @property
    def retryable(self) -> bool:
        return self.code in ("UNAVAILABLE", "DEADLINE_EXCEEDED", "CANCELLED", "RESOURCE_EXHAUSTED")

    @property
    def model_level(self) -> bool:
        """The host answered, but this model/version is not there (or not ready) on it."""
        m = self.message.lower()
        return self.code == "UNAVAILABLE" and ("unknown model" in m or "not found" in m or "not ready" in m)


@dataclass
class _Host:
    addr: str
    client: Any
    up: bool = False
    compatible: bool = True
    state: int = CLOSED
    failures: int = 0
    open_until: float = 0.0
    open_s: float = 1.0
    in_flight: int = 0
    typical_s: float = 0.0  # smoothed time of a successful call (0: none yet)
    reason: str = "not probed yet"
    versions: dict[str, str] = field(default_factory=dict)  # model -> newest READY version
    ready: dict[str, set[str]] = field(default_factory=dict)  # model -> every READY version
    # (model, version) -> None when built from this bundle, else the reason it was not
    verdicts: dict[tuple[str, str], str | None] = field(default_factory=dict)
    # (model, version) -> the csp_model_version parameter of that model
    model_versions: dict[tuple[str, str], str] = field(default_factory=dict)

    def routable(self) -> bool:
        if not (self.up and self.compatible):
            return False
        return self.state == CLOSED or (self.state == HALF_OPEN and self.in_flight == 0)


@dataclass
class _Chunk:
    """One batch's call state: its deadlines, and the host/version its first stage used."""

    first: float | None = None  # time.monotonic() deadlines
    last: float | None = None
    host: _Host | None = None
    version: str = ""
    model_version: str | None = None
    failovers: int = 0

    def budget(self, attempt: int, default: float) -> float:
        d = self.first if attempt == 0 else self.last
        return default if d is None else d - time.monotonic()


class _Metrics:
    def __init__(self, registry: CollectorRegistry | None) -> None:
        r = registry or CollectorRegistry()
        self.up = Gauge(
            "csp_triton_up", "1 while the Triton host is ready and takes traffic", ["host"], registry=r
        )
        self.breaker = Gauge(
            "csp_triton_breaker_state",
            "Circuit breaker per host: 0 closed, 1 half-open, 2 open",
            ["host"],
            registry=r,
        )
        self.in_flight = Gauge("csp_triton_in_flight", "Calls in flight to the host", ["host"], registry=r)
        self.latency = Histogram(
            "csp_triton_request_seconds",
            "Gateway -> Triton call time, by host and model",
            ["host", "model"],
            buckets=_BUCKETS,
            registry=r,
        )
        self.failovers = Counter(
            "csp_triton_failovers_total",
            "Calls retried on another host after failing on this one",
            ["host"],
            registry=r,
        )
        self.errors = Counter(
            "csp_triton_errors_total",
            "Failed Triton calls, by host and gRPC code",
            ["host", "code"],
            registry=r,
        )
        self.version = Gauge(
            "csp_triton_model_version", "Triton model version the host serves", ["host", "model"], registry=r
        )


class TritonBackend:
    """:class:`csp_core.runtime.ComputeBackend` over Triton hosts (see the module doc)."""

    def __init__(
        self,
        root: Path,
        manifest: Manifest,
        roles: Sequence[str],
        options: TritonOptions,
        registry: CollectorRegistry | None = None,
    ) -> None:
        try:
            import tritonclient.grpc as grpcclient
        except (ImportError, RuntimeError) as exc:
            raise RuntimeError(
                f"--engine triton:// needs tritonclient (pip install '.[triton]'): {exc}"
            ) from None
        from csp_server.triton.repository import decode_fingerprint

        self._grpcclient = grpcclient
        self.options = options
        self.manifest = manifest
        self.fingerprint = decode_fingerprint(manifest, load_language_table(root, manifest))
        self._wanted = list(roles)
        self.models = {r: model_name(options.name, r) for r in roles}
        self.metrics = _Metrics(registry)
        self._lock = threading.Lock()
        self._rr = itertools.count()
        self._tls = threading.local()
        channel_args = [
            ("grpc.max_reconnect_backoff_ms", options.reconnect_ms),
            ("grpc.initial_reconnect_backoff_ms", min(100, options.reconnect_ms)),
            ("grpc.min_reconnect_backoff_ms", min(100, options.reconnect_ms)),
            ("grpc.keepalive_time_ms", 10_000),
            ("grpc.keepalive_timeout_ms", 5_000),
            ("grpc.max_send_message_length", 64 << 20),
            ("grpc.max_receive_message_length", 64 << 20),
        ]
        self.hosts = [
            _Host(
                addr,
                grpcclient.InferenceServerClient(addr, channel_args=channel_args),
                open_s=options.breaker_open_s,
            )
            for addr in options.hosts
        ]
        for h in self.hosts:
            self._publish(h)
        self._io: dict[str, tuple[list[str], list[str]]] = {}
        self._kinds: set[str] = set()
        self.max_batch: int | None = None
        self._stop = threading.Event()
        self._wait_first_host()
        self._thread = threading.Thread(target=self._probe_loop, name="csp-triton-health", daemon=True)
        self._thread.start()

    # -- ComputeBackend -----------------------------------------------------------------------
    def roles(self) -> Collection[str]:
        return self._io.keys()

    def io(self, role: str) -> tuple[list[str], list[str]]:
        return self._io[role]

    @property
    def max_inflight(self) -> int:
        """Batches the engine may run at once: ``inflight`` per host."""
        return self.options.inflight * len(self.hosts)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)
        for h in self.hosts:
            with contextlib.suppress(Exception):
                h.client.close()

    def run(self, role: str, outputs: Sequence[str], feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        chunk = getattr(self._tls, "chunk", None)
        if chunk is None:  # outside batch_context (warm-up, library use): low starts a chunk, high ends it
            if role == "low" or getattr(self._tls, "implicit", None) is None:
                self._tls.implicit = _Chunk()
            chunk = self._tls.implicit
            if role != "low":
                self._tls.implicit = None
        model = self.models[role]
        pinned = role == "high" and chunk.host is not None
        version = chunk.version if pinned else ""
        prefer = chunk.host if pinned else None
        # The low stage of a chunk goes to a version its high stage has too: while a host
        # reloads, its models switch versions one by one (low may still be at 1, high at 2).
        pair = (model, self.models["high"]) if role == "low" and "high" in self.models else None
        accept = (lambda h: _common_version(h, pair) is not None) if pair else None
        names = self._io[role][0]
        arrays = [np.ascontiguousarray(feeds[n]) for n in names]
        tried: list[_Host] = []
        errors: list[str] = []
        for attempt in (0, 1):
            budget = chunk.budget(attempt, self.options.timeout_s)
            if budget <= 0:
                errors.append("deadline passed")
                break
            host = self._acquire(exclude=tried, prefer=prefer, accept=accept)
            if host is None:
                break
            ask = (_common_version(host, pair) or "") if pair else version
            if attempt == 0:
                budget = self._hedged(host, budget, exclude=[host], accept=accept)
            if tried:
                self.metrics.failovers.labels(tried[-1].addr).inc()
                chunk.failovers += 1
                log.warning("triton: %s failed, %s retried on %s", tried[-1].addr, model, host.addr)
            try:
                outs, got = self._call(host, model, names, arrays, outputs, ask, budget)
            except CallError as exc:
                self._failed(host, exc, pinned=bool(ask))
                tried.append(host)
                errors.append(f"{host.addr}: {exc}")
                if not exc.retryable:
                    raise ServeError("INTERNAL", f"Triton {host.addr} refused {model}: {exc}") from None
                continue
            finally:
                self._release(host)
            verdict = self._verdict(host, model, got)
            if verdict is not None:
                tried.append(host)
                errors.append(f"{host.addr}: {verdict}")
                continue
            self._succeeded(host)
            chunk.host, chunk.version = host, got
            chunk.model_version = (
                f"{host.model_versions.get((model, got), self.manifest.model_version)}@{got}"
            )
            return outs
        detail = "; ".join(errors) or self.unhealthy_reason()
        code = (
            "DEADLINE_EXCEEDED"
            if errors and all("DEADLINE" in e or "deadline" in e for e in errors)
            else "UNAVAILABLE"
        )
        if pinned and version:
            detail = f"version {version} (the low stage's): {detail}"
        raise ServeError(code, f"no Triton host could run {model}: {detail}")

    # -- what the engine and the server ask -------------------------------------------------------
    def info(self) -> BackendInfo:
        """What it runs on and takes, from the first ready host's model configs (read at open)."""
        return BackendInfo(
            {"remote": tuple(self.loaded_providers())}, self.gpu_loaded(), self.max_batch, self.max_inflight
        )

    def health(self) -> BackendHealth:
        """Up while one host can take traffic; else why not, host by host."""
        ok = self.healthy()
        return BackendHealth(ok, "" if ok else self.unhealthy_reason(), tuple(self.status()))

    @contextlib.contextmanager
    def batch_context(self, first: float | None = None, last: float | None = None) -> Iterator[_Chunk]:
        """One batch's stages on this thread: deadlines, and one host/version for low -> high."""
        chunk = _Chunk(first, last)
        self._tls.chunk = chunk
        try:
            yield chunk
        finally:
            self._tls.chunk = None

    def healthy(self) -> bool:
        """True while at least one host can take traffic (``/readyz`` follows this)."""
        with self._lock:
            return any(h.up and h.compatible and h.state != OPEN for h in self.hosts)

    def unhealthy_reason(self) -> str:
        with self._lock:
            parts = [f"{h.addr}: {self._describe(h)}" for h in self.hosts]
        return "Triton hosts: " + "; ".join(parts)

    def loaded_providers(self) -> list[str]:
        """What Triton runs the models on, from the loaded configs' instance groups."""
        return sorted(self._kinds) or ["Triton"]

    def gpu_loaded(self) -> bool:
        return bool(self._kinds) and all(k == "Triton KIND_GPU" for k in self._kinds)

    def status(self) -> list[dict[str, Any]]:
        with self._lock:
            return [
                {
                    "host": h.addr,
                    "up": h.up,
                    "compatible": h.compatible,
                    "breaker": _STATE_NAMES[h.state],
                    "in_flight": h.in_flight,
                    "versions": dict(h.versions),
                    "reason": h.reason,
                }
                for h in self.hosts
            ]

    # -- routing and the breaker -------------------------------------------------------------------
    def _acquire(
        self, exclude: Sequence[_Host], prefer: _Host | None, accept: Callable[[_Host], bool] | None = None
    ) -> _Host | None:
        with self._lock:
            cands = [
                h for h in self.hosts if h not in exclude and h.routable() and (accept is None or accept(h))
            ]
            if not cands:
                return None
            if prefer is not None and prefer in cands:
                host = prefer
            else:
                turn = next(self._rr)
                host = min(cands, key=lambda h: (h.in_flight, (self.hosts.index(h) - turn) % len(self.hosts)))
            host.in_flight += 1
        self.metrics.in_flight.labels(host.addr).set(host.in_flight)
        return host

    def _hedged(
        self, host: _Host, budget: float, exclude: Sequence[_Host], accept: Callable[[_Host], bool] | None
    ) -> float:
        """The first attempt's limit: capped while another host could take the retry."""
        o = self.options
        if o.hedge_factor <= 0 or host.typical_s == 0.0:
            return budget
        with self._lock:
            spare = any(
                h not in exclude and h.routable() and (accept is None or accept(h)) for h in self.hosts
            )
        if not spare:
            return budget
        return min(budget, max(o.attempt_floor_s, o.hedge_factor * host.typical_s))

    def _release(self, host: _Host) -> None:
        with self._lock:
            host.in_flight -= 1
        self.metrics.in_flight.labels(host.addr).set(host.in_flight)

    def _succeeded(self, host: _Host) -> None:
        with self._lock:
            host.failures = 0
            if host.state != CLOSED:
                log.info("triton: %s breaker closed (trial request succeeded)", host.addr)
                host.state = CLOSED
                host.open_s = self.options.breaker_open_s
        self._publish(host)

    def _failed(self, host: _Host, exc: CallError, pinned: bool = False) -> None:
        self.metrics.errors.labels(host.addr, exc.code).inc()
        if exc.model_level and pinned:
            return  # the host is fine; it no longer (or not yet) has the chunk's pinned version
        with self._lock:
            host.reason = str(exc)[:300]
            if exc.model_level:
                host.up = False  # the probe brings it back once the model is ready again
            elif exc.code == "UNAVAILABLE" or host.state == HALF_OPEN:
                self._open(host)
            elif exc.retryable:
                host.failures += 1
                if host.failures >= self.options.breaker_failures:
                    self._open(host)
        self._publish(host)

    def _open(self, host: _Host) -> None:
        """Open the breaker (lock held): no traffic for open_s, doubling while it keeps failing."""
        if host.state == OPEN:
            return
        if host.state == HALF_OPEN:
            host.open_s = min(2 * host.open_s, self.options.breaker_max_open_s)
        host.state = OPEN
        host.up = False
        host.open_until = time.monotonic() + host.open_s
        log.warning("triton: %s breaker open for %.1f s (%s)", host.addr, host.open_s, host.reason)

    def _publish(self, host: _Host) -> None:
        self.metrics.up.labels(host.addr).set(1 if host.up and host.compatible and host.state != OPEN else 0)
        self.metrics.breaker.labels(host.addr).set(host.state)
        self.metrics.in_flight.labels(host.addr).set(host.in_flight)

    @staticmethod
    def _describe(h: _Host) -> str:
        if h.state == OPEN:
            return f"breaker open ({h.reason})"
        if not h.compatible:
            return f"incompatible ({h.reason})"
        if not h.up:
            return f"not ready ({h.reason})"
        return "ready" if h.state == CLOSED else "half-open (trial request pending)"

    # -- calls --------------------------------------------------------------------------------------
    def _call(
        self,
        host: _Host,
        model: str,
        names: Sequence[str],
        arrays: Sequence[np.ndarray],
        outputs: Sequence[str],
        version: str,
        budget: float,
    ) -> tuple[list[np.ndarray], str]:
        g = self._grpcclient
        inputs = []
        for n, a in zip(names, arrays, strict=True):
            t = g.InferInput(n, list(a.shape), _NUMPY_TO_TRITON[a.dtype])
            t.set_data_from_numpy(a)
            inputs.append(t)
        wanted = [g.InferRequestedOutput(o) for o in outputs]
        t0 = time.perf_counter()
        try:
            res = host.client.infer(
                model,
                inputs,
                model_version=version,
                outputs=wanted,
                client_timeout=budget,
                timeout=max(1, int(budget * 1e6)),  # Triton's own request timeout, microseconds
            )
        except g.InferenceServerException as exc:
            status = str(exc.status() or "StatusCode.UNKNOWN").rsplit(".", 1)[-1]
            raise CallError(status, exc.message() or str(exc)) from None
        dt = time.perf_counter() - t0
        self.metrics.latency.labels(host.addr, model).observe(dt)
        host.typical_s = dt if host.typical_s == 0.0 else host.typical_s + 0.05 * (dt - host.typical_s)
        return [res.as_numpy(o) for o in outputs], res.get_response().model_version

    def _verdict(self, host: _Host, model: str, version: str) -> str | None:
        """None when (host, model, version) was built from this gateway's bundle; else why not."""
        key = (model, version)
        if key in host.verdicts:
            return host.verdicts[key]
        verdict: str | None
        try:
            cfg = host.client.get_model_config(
                model, version, as_json=True, client_timeout=self.options.probe_timeout_s
            )["config"]
            params = {k: v.get("string_value", "") for k, v in cfg.get("parameters", {}).items()}
            fp = params.get("csp_fingerprint")
            if fp != self.fingerprint:
                verdict = (
                    f"{model} v{version} was not written from this bundle (fingerprint {fp or 'missing'},"
                    f" the gateway's {self.fingerprint}): csp-triton repo --bundle <this bundle>"
                )
            else:
                verdict = None
                host.model_versions[key] = params.get("csp_model_version") or self.manifest.model_version
        except Exception as exc:  # cannot tell: not cached, asked again next time
            return f"cannot read the config of {model} v{version} ({type(exc).__name__})"
        host.verdicts[key] = verdict
        if verdict is not None:
            with self._lock:
                host.compatible = False
                host.reason = verdict
            self._publish(host)
            log.error("triton: %s taken out: %s", host.addr, verdict)
        return verdict

    # -- health -------------------------------------------------------------------------------------
    def _probe(self, host: _Host) -> None:
        """Live server and every model this gateway uses ready (the repository index: one call
        for all models and versions); each newly served version checked against the bundle.

        Not ``is_server_ready``: with Triton's default strict readiness a server reloading a
        model (a new version, or any other model in its repository) is "not ready" while our
        models are still READY and serving; that must not take the host out.
        """
        timeout = self.options.probe_timeout_s
        try:
            ready = host.client.is_server_live(client_timeout=timeout)
            index = host.client.get_model_repository_index(as_json=True, client_timeout=timeout)
        except Exception as exc:
            ok, why = False, _short(exc)
        else:
            loaded: dict[str, str] = {}
            ready_sets: dict[str, set[str]] = {}
            for m in index.get("models", []):
                if m.get("state") == "READY":
                    v = m.get("version", "")
                    ready_sets.setdefault(m["name"], set()).add(v)
                    if m["name"] not in loaded or int(v or 0) > int(loaded[m["name"]] or 0):
                        loaded[m["name"]] = v
            missing = [m for m in self.models.values() if m not in loaded]
            ok = bool(ready) and not missing
            why = (
                "server not live"
                if not ready
                else f"models not ready: {', '.join(missing)}"
                if missing
                else ""
            )
            if ok:
                for m in self.models.values():
                    verdict = self._verdict(host, m, loaded[m])
                    if verdict is not None:
                        ok, why = False, verdict
                        break
                    self.metrics.version.labels(host.addr, m).set(int(loaded[m] or 0))
                host.versions = loaded
                host.ready = ready_sets
        with self._lock:
            was = (host.up, host.state)
            if ok:
                host.up = True
                host.compatible = True  # every served model's version passed _verdict above
                host.reason = ""
                if host.state == OPEN:
                    host.state = HALF_OPEN  # one trial request decides
            else:
                host.up = False
                host.reason = why
                if host.state == HALF_OPEN:
                    self._open(host)
                elif host.state == OPEN:
                    host.open_s = min(2 * host.open_s, self.options.breaker_max_open_s)
                    host.open_until = time.monotonic() + host.open_s
            now = (host.up, host.state)
        if was != now:
            log.info("triton: %s %s", host.addr, self._describe(host))
        self._publish(host)

    def _probe_loop(self) -> None:
        while not self._stop.wait(self.options.probe_interval_s):
            for h in self.hosts:
                if h.state == OPEN and time.monotonic() < h.open_until:
                    continue
                try:
                    self._probe(h)
                except Exception:  # the health thread must never die
                    log.exception("triton: probing %s failed", h.addr)

    def _wait_first_host(self) -> None:
        """Block until one host is ready with every model (then read the graphs' I/O there)."""
        deadline = time.monotonic() + self.options.connect_timeout_s
        while True:
            for h in self.hosts:
                self._probe(h)
            ready = [h for h in self.hosts if h.up and h.compatible]
            if ready:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"no Triton host became ready within {self.options.connect_timeout_s:g} s"
                    f" (models {', '.join(self.models.values())}): {self.unhealthy_reason()}"
                )
            time.sleep(min(1.0, self.options.probe_interval_s))
        host = ready[0]
        caps = []
        for role, model in self.models.items():
            t = self.options.probe_timeout_s
            meta = host.client.get_model_metadata(model, as_json=True, client_timeout=t)
            self._io[role] = ([i["name"] for i in meta["inputs"]], [o["name"] for o in meta["outputs"]])
            cfg = host.client.get_model_config(model, as_json=True, client_timeout=t)["config"]
            caps.append(int(cfg.get("max_batch_size", 0) or 0))
            for g in cfg.get("instance_group", []):
                self._kinds.add(f"Triton {g.get('kind', 'KIND_AUTO')}")
        self.max_batch = min(caps) if caps and min(caps) > 0 else None
        log.info(
            "triton: %d host(s), ready: %s; models %s", len(self.hosts), [h.addr for h in ready], self.models
        )


def _common_version(host: _Host, models: tuple[str, str]) -> str | None:
    """The newest version READY for both models on the host (as of its last probe)."""
    a, b = (host.ready.get(m, set()) for m in models)
    common = a & b
    return max(common, key=lambda v: int(v or 0)) if common else None


def _short(exc: BaseException) -> str:
    text = exc.message() if hasattr(exc, "message") and callable(exc.message) else str(exc)
    text = (text or type(exc).__name__).splitlines()[0]
    return text[:200]


def triton_backend_factory(url: str | TritonOptions, registry: CollectorRegistry | None = None) -> Any:
    """A ``BackendFactory`` for :class:`csp_core.runtime.BundleRuntime` / ``PolicyEngine``."""
    options = parse_engine_url(url) if isinstance(url, str) else url

    def make(root: Path, manifest: Manifest, roles: Sequence[str]) -> TritonBackend:
        return TritonBackend(root, manifest, roles, options, registry)

    return make
