"""What passes between the event loop and the batching thread: a request and its result.

An :class:`InferRequest` carries one validated observation and its language embedding; the
loop awaits its futures (``coarse`` first when asked, then ``final``), which the batching
thread resolves with :class:`ChunkResult` or a :class:`csp_server.errors.ServeError` through
``call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from csp_core.contract import Stage

__all__ = ["ChunkResult", "InferRequest", "set_exception", "set_result"]


@dataclass
class ChunkResult:
    """One delivered chunk: ``actions`` (K, A); coefficients (normalized) when present."""

    stage: Stage  # COARSE or FINAL
    actions: np.ndarray
    coeff_low: np.ndarray | None
    coeff_high: np.ndarray | None
    queue_ms: float
    infer_ms: float
    total_ms: float
    batch_size: int
    model_version: str | None = None  # the computing model's version when it is not the bundle's (Triton)


@dataclass(eq=False)
class InferRequest:
    """One observation on its way through the batcher."""

    obs: dict[str, np.ndarray]
    lang: np.ndarray
    want_coarse: bool = False
    deadline: float | None = None  # time.monotonic() seconds
    arrival: float = field(default_factory=time.perf_counter)
    final: asyncio.Future[ChunkResult] | None = None
    coarse: asyncio.Future[ChunkResult] | None = None
    expect: int = 1  # active sessions when submitted: how big a batch is worth waiting for

    def dead(self, now_mono: float) -> str | None:
        if self.final is not None and self.final.done():
            return "cancelled"
        if self.deadline is not None and now_mono > self.deadline:
            return "deadline"
        return None


def set_result(fut: asyncio.Future[ChunkResult] | None, value: ChunkResult) -> None:
    if fut is not None and not fut.done():
        fut.set_result(value)


def set_exception(fut: asyncio.Future[Any] | None, exc: BaseException) -> None:
    if fut is not None and not fut.done():
        fut.set_exception(exc)
        fut.exception()  # mark retrieved: a coarse future nobody awaits must not log an error
