"""Prometheus metrics of one server (its own registry, so tests can run several servers).

Latency is labelled by transport and stage (COARSE/FINAL) because the point of coarse-first
is the gap between the two; batch size and queue depth show whether batching is doing work.
"""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

__all__ = ["Metrics"]

_LATENCY_BUCKETS = (0.0002, 0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0, 5.0)


class Metrics:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry(auto_describe=True)
        r = self.registry
        self.latency = Histogram(
            "csp_request_latency_seconds",
            "Server-side time from arrival to a chunk being ready, by transport and stage",
            ["transport", "stage"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.inference = Histogram(
            "csp_inference_seconds",
            "onnxruntime time per batch, by graph (low, high, fused)",
            ["graph"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "csp_batch_size",
            "Observations per inference batch",
            buckets=(1, 2, 4, 8, 16, 32, 64, 128),
            registry=r,
        )
        self.queue_depth = Gauge("csp_queue_depth", "Observations waiting for a batch", registry=r)
        self.active_sessions = Gauge(
            "csp_active_sessions", "Sessions seen in the activity window", registry=r
        )
        self.requests = Counter(
            "csp_requests_total", "Observations received, by transport", ["transport"], registry=r
        )
        self.errors = Counter(
            "csp_errors_total",
            "Requests answered with an error, by transport and code",
            ["transport", "code"],
            registry=r,
        )
        self.dropped = Counter(
            "csp_dropped_total", "Work dropped before compute, by reason", ["reason"], registry=r
        )
        self.nonfinite = Counter(
            "csp_nonfinite_chunks_total",
            "Chunks withheld because the policy produced NaN or inf actions",
            registry=r,
        )
        self.sessions_evicted = Counter(
            "csp_sessions_evicted_total", "Sessions evicted to keep the session table bounded", registry=r
        )
        self.ready = Gauge("csp_ready", "1 once the model is loaded and warmed up", registry=r)

    def track_sessions(self, count: Callable[[], float]) -> None:
        self.active_sessions.set_function(count)

    def render(self) -> bytes:
        return generate_latest(self.registry)
