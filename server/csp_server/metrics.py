"""Prometheus metrics of one server (its own registry, so tests can run several servers).

Latency is labelled by transport and stage (COARSE/FINAL) because the point of coarse-first
is the gap between the two; batch size and queue depth show whether batching is doing work;
queue time (receive to compute start) tells waiting apart from computing. What Prometheus
users expect of any process is there too: ``process_*`` (CPU, memory, descriptors, start
time), ``python_info`` and ``python_gc_*``, and ``csp_build_info`` (bundle, its manifest's
hash, model and package version, providers). Warm-up runs are not in ``csp_inference_seconds``
(they ran before any robot and would skew its low buckets). Under ``--record``, the
recorder's counts are read at scrape time (``csp_recorder_*``; nothing on the request path).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    Info,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.gc_collector import GCCollector
from prometheus_client.platform_collector import PlatformCollector
from prometheus_client.process_collector import ProcessCollector
from prometheus_client.registry import Collector

__all__ = ["Metrics", "RecorderStats"]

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
        self.queue_time = Histogram(
            "csp_queue_seconds",
            "Time from receiving an observation to the start of its batch's compute",
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.build = Info(
            "csp_build", "The bundle served and the server that serves it (set once loaded)", registry=r
        )
        ProcessCollector(registry=r)
        PlatformCollector(registry=r)
        GCCollector(registry=r)

    def set_build(self, **labels: str) -> None:
        """``csp_build_info{bundle, bundle_hash, model_version, version, providers} 1``."""
        self.build.info({k: str(v) for k, v in labels.items()})

    def track_recorder(self, stats: Callable[[], RecorderStats]) -> None:
        """``csp_recorder_*`` from ``stats()``, read at each scrape."""
        self.registry.register(_RecorderCollector(stats))

    def track_sessions(self, count: Callable[[], float]) -> None:
        self.active_sessions.set_function(count)

    def render(self) -> bytes:
        return generate_latest(self.registry)


@dataclass(frozen=True)
class RecorderStats:
    """What ``csp-server --record`` has done so far (:meth:`csp_server.recorder.Recorder.stats`)."""

    records: int  # offered
    written: int
    dropped: int
    write_failed: int
    recording: bool  # False once stopped (a full disk) or closed
    queued: int
    files_deleted: int
    free_bytes: float  # where the recordings go (-1: unknown)


class _RecorderCollector(Collector):
    def __init__(self, stats: Callable[[], RecorderStats]) -> None:
        self._stats = stats

    def describe(self) -> list[Metric]:
        return []  # collected only when scraped (the registry must not call stats() at register)

    def collect(self) -> Iterator[Metric]:
        s = self._stats()
        records = CounterMetricFamily(
            "csp_recorder_records",
            "Records offered to the recorder, by what became of them (written, dropped, write_failed)",
            labels=["outcome"],
        )
        records.add_metric(["written"], s.written)
        records.add_metric(["dropped"], s.dropped)
        records.add_metric(["write_failed"], s.write_failed)
        yield records
        yield CounterMetricFamily(
            "csp_recorder_write_failures", "Records lost to write errors (a full disk)", value=s.write_failed
        )
        yield GaugeMetricFamily(
            "csp_recorder_recording",
            "1 while recording; 0 once it stopped (a full disk)",
            value=int(s.recording),
        )
        yield GaugeMetricFamily("csp_recorder_queue_depth", "Records waiting for the writer", value=s.queued)
        yield CounterMetricFamily(
            "csp_recorder_files_deleted", "Recordings deleted to keep the disk budget", value=s.files_deleted
        )
        yield GaugeMetricFamily(
            "csp_recorder_free_bytes", "Free space where the recordings go (-1: unknown)", value=s.free_bytes
        )
