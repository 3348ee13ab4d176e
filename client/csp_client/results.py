"""What an episode and a run produced: per-episode results and the run's summary.

:class:`EpisodeResult` is filled by the control loop (steps, outcome, timing arrays) and by
its counting subscriber (:class:`csp_client.subscribers.EpisodeCounters`);
:func:`summarize` aggregates episodes into what ``csp-client --json`` prints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .messages import PolicySpec
from .recorder import EpisodeRecord

__all__ = ["EpisodeResult", "RunSummary", "summarize"]


@dataclass
class EpisodeResult:
    seed: int
    steps: int = 0
    success: bool = False
    failure: bool = False
    interrupted: bool = False
    starvation_ticks: int = 0
    watchdog_trips: int = 0
    link_downs: int = 0
    period_error_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    work_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    latencies_ms: list[float] = field(default_factory=list)
    coarse_latencies_ms: list[float] = field(default_factory=list)
    chunks_accepted: int = 0
    chunks_rejected: int = 0
    requests: int = 0
    retries: int = 0
    precision_error: float = math.nan
    #: Ticks with every camera frame stale (decelerating), with a camera in error (stopped),
    #: and requests that were due but held back because a frame was not fresh.
    stale_ticks: int = 0
    camera_error_ticks: int = 0
    requests_held: int = 0
    #: Why the episode ended early without an outcome (the server did not answer, an arm
    #: fault), else None.
    error: str | None = None
    #: The arm's sticky fault that ended the episode (``contact``, ``user_stop``,
    #: ``recoveries``, ``unknown``, ...), else None; and the automatic recoveries of
    #: non-contact errors during it.
    fault: str | None = None
    recoveries: int = 0
    record: EpisodeRecord | None = None

    def as_dict(self) -> dict[str, Any]:
        pe = np.abs(self.period_error_ms)
        return {
            "seed": self.seed,
            "steps": self.steps,
            "success": self.success,
            "failure": self.failure,
            "interrupted": self.interrupted,
            "starvation_ticks": self.starvation_ticks,
            "watchdog_trips": self.watchdog_trips,
            "link_downs": self.link_downs,
            "chunks_accepted": self.chunks_accepted,
            "chunks_rejected": self.chunks_rejected,
            "requests": self.requests,
            "retries": self.retries,
            "loop_jitter_p99_ms": float(np.percentile(pe, 99)) if pe.size else None,
            "stale_ticks": self.stale_ticks,
            "camera_error_ticks": self.camera_error_ticks,
            "requests_held": self.requests_held,
            "precision_error": self.precision_error if math.isfinite(self.precision_error) else None,
            "error": self.error,
            "fault": self.fault,
            "recoveries": self.recoveries,
        }


@dataclass
class RunSummary:
    """What ``csp-client --json`` prints (docs/interfaces.md §2 keys first)."""

    episodes: int
    success_rate: float
    control_hz: float
    starvation_ticks: int
    loop_jitter_p99_ms: float | None
    chunk_latency_ms_p50: float | None
    chunk_latency_ms_p99: float | None
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = {
            "episodes": self.episodes,
            "success_rate": self.success_rate,
            "control_hz": self.control_hz,
            "starvation_ticks": self.starvation_ticks,
            "loop_jitter_p99_ms": self.loop_jitter_p99_ms,
            "chunk_latency_ms_p50": self.chunk_latency_ms_p50,
            "chunk_latency_ms_p99": self.chunk_latency_ms_p99,
        }
        d.update(self.extra)
        return d


def _pct(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if values.size else None


def summarize(results: list[EpisodeResult], spec: PolicySpec, **extra: Any) -> RunSummary:
    """Aggregate episodes: jitter = |period - 1/hz| over all ticks, latency over all FINAL chunks."""
    pe = np.abs(np.concatenate([r.period_error_ms for r in results])) if results else np.zeros(0)
    lat = np.asarray([x for r in results for x in r.latencies_ms], dtype=np.float64)
    work = np.concatenate([r.work_ms for r in results]) if results else np.zeros(0)
    done = [r for r in results if not r.interrupted or r.steps]
    n = len(done)
    return RunSummary(
        episodes=n,
        success_rate=(sum(r.success for r in done) / n) if n else 0.0,
        control_hz=spec.control_hz,
        starvation_ticks=int(sum(r.starvation_ticks for r in results)),
        loop_jitter_p99_ms=_pct(pe, 99),
        chunk_latency_ms_p50=_pct(lat, 50),
        chunk_latency_ms_p99=_pct(lat, 99),
        extra={
            "loop_jitter_p50_ms": _pct(pe, 50),
            "loop_work_ms_p99": _pct(work, 99),
            "chunks": int(sum(r.chunks_accepted for r in results)),
            "chunks_rejected": int(sum(r.chunks_rejected for r in results)),
            "requests": int(sum(r.requests for r in results)),
            "retries": int(sum(r.retries for r in results)),
            "watchdog_trips": int(sum(r.watchdog_trips for r in results)),
            "link_downs": int(sum(r.link_downs for r in results)),
            "steps": int(sum(r.steps for r in results)),
            "interrupted": any(r.interrupted for r in results),
            "episode_errors": sum(r.error is not None for r in results),
            "arm_faults": sum(r.fault is not None for r in results),
            "fault": next((r.error for r in results if r.fault is not None), None),
            "arm_recoveries": int(sum(r.recoveries for r in results)),
            "stale_ticks": int(sum(r.stale_ticks for r in results)),
            "camera_error_ticks": int(sum(r.camera_error_ticks for r in results)),
            "requests_held": int(sum(r.requests_held for r in results)),
            **extra,
        },
    )
