"""Batching and scheduling over the one bundle runtime (:class:`csp_core.runtime.BundleRuntime`).

The runtime owns the bundle: its graphs behind a compute backend (local onnxruntime here),
instruction lookup, feeds and decoding. This module adds only what a server needs on top:


* **One batching thread.** onnxruntime releases the GIL and already parallelises inside
  an op; running several batches at once on a few cores only makes each slower. So one
  thread gathers requests and runs batches one after another (the event loop never blocks
  on the model), and each batch takes whatever arrived while the previous one ran: under
  load, batches form by themselves without adding latency when the server is idle. Results
  go back to the loop with one ``call_soon_threadsafe`` per batch and stage.
* **A short wait only when it pays.** After the first request of a batch the thread waits
  up to ``max_wait_ms`` for more, but only while fewer requests are queued than sessions sent
  one within the last few typical latencies (a lone client never waits, nor does anyone for
  a client that went quiet): :mod:`csp_server.batching`.
* **Coarse first.** With stage graphs, the low stage runs, its chunk is decoded with the
  high band at its mean (``BundleRuntime.decode(coeff_low, None, gripper)``) and delivered
  before the high stage starts. Without a coarse request the fused graph runs (one call).
* **Dropped, not computed.** A request whose future was cancelled (client gone, gRPC
  deadline) or whose deadline passed is removed before its batch runs.
* **One global thread pool.** In the server process all sessions (low, high, fused) share
  onnxruntime's global intra/inter-op pools instead of each creating its own threads.
* **Several batches in flight only for a remote backend.** A backend states what it is once
  (:class:`csp_core.runtime.BackendInfo`, read at load): one that computes elsewhere (Triton,
  :mod:`csp_server.triton.backend`) says ``max_inflight > 1``, and then the batching thread
  hands each batch to one of that many workers and goes on gathering, so network round trips
  overlap and several hosts compute at once. Each batch runs inside the backend's
  ``batch_context(first, last)`` (the batch's earliest and latest deadlines, for its call
  timeouts and to keep one chunk's stages on one model version) and is refused while its
  ``health()`` says it cannot compute.
* **Real providers.** The log line, ``/v1/spec`` and ``csp_execution_provider`` report the
  providers the backend says its sessions actually loaded (``session.get_providers()``),
  never the requested list: an image that cannot load CUDA runs on CPU and says so, and with
  ``require_gpu`` it stays not ready.
* **The runtime runs the stages** (:meth:`csp_core.runtime.BundleRuntime.compute`); this
  module only chooses the path (stages when a request of the batch wants its coarse chunk
  or there is no fused graph) and turns the coarse callback into an early delivery.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from prometheus_client import Gauge

from csp_core.bundle import Manifest
from csp_core.contract import Stage
from csp_core.runtime import BackendInfo, BundleRuntime, ComputeBackend, StageOutputs
from csp_core.settings import option
from csp_server.batching import BatchQueue
from csp_server.errors import ServeError
from csp_server.metrics import Metrics
from csp_server.requests import ChunkResult, InferRequest, set_exception, set_result
from csp_server.sessions import Sessions

__all__ = ["ChunkResult", "EngineConfig", "InferRequest", "PolicyEngine"]

log = logging.getLogger("csp_server.engine")


@dataclass
class EngineConfig:
    """Knobs of the inference core: the ``engine`` section of :class:`csp_server.config.ServerConfig`,
    so each ``option`` here is a ``csp-server`` flag too (and ``CSP_SERVER_<NAME>``)."""

    providers: str = option(
        "auto", metavar="LIST", help="onnxruntime providers: auto or a comma list of cpu,cuda,tensorrt"
    )
    # 0: onnxruntime's default (one per core)
    intra_op_threads: int = option(
        0,
        flag="--intra-threads",
        minimum=0,
        default_text="0: auto",
        help="onnxruntime intra-op threads, shared by all sessions",
    )
    inter_op_threads: int = option(1, flag="--inter-threads", minimum=0, help="onnxruntime inter-op threads")
    # Share onnxruntime's process-wide pools between the sessions. Process-wide for real:
    # afterwards *every* InferenceSession in the process must opt out of per-session threads
    # (csp_core.onnx_sessions handles that), so the server turns it on and so does this default.
    global_thread_pool: bool = option(
        True, dest="global_threadpool", cli=False, help="all sessions share onnxruntime's process-wide pools"
    )
    max_batch: int = option(16, minimum=1, help="largest micro-batch; 1 turns batching off")
    max_wait_ms: float = option(1.0, minimum=0, help="longest wait to fill a batch")
    warmup_iters: int = option(3, minimum=0, help="warm-up runs per graph and batch size")
    session_window_s: float = 2.0  # a session counts as active this long after its last request
    max_sessions: int = 10000
    new_instructions_per_s: float = option(
        20.0,
        minimum=0,
        help="free-text bundles: instructions not embedded yet that are embedded per second (each runs"
        " the sentence encoder, ~10 ms of a CPU core); past it RESOURCE_EXHAUSTED; 0: no limit",
    )
    require_gpu: bool = option(
        False,
        help="stay not ready (/readyz 503, requests UNAVAILABLE) unless the graphs actually run on a GPU"
        " provider (CUDA/TensorRT, or Triton GPU instances)",
    )


def onnxruntime_backend(config: EngineConfig) -> Callable[[Path, Manifest, Sequence[str]], ComputeBackend]:
    """The local backend factory with the engine's providers and thread settings."""

    def make(root: Path, manifest: Manifest, roles: Sequence[str]) -> ComputeBackend:
        from csp_core.onnx_backend import OnnxRuntimeBackend

        return OnnxRuntimeBackend(
            root,
            manifest,
            roles,
            providers=config.providers,
            intra_op_threads=config.intra_op_threads,
            inter_op_threads=config.inter_op_threads,
            shared_pool=config.global_thread_pool,
        )

    return make


class PolicyEngine:
    """Serves batched inference of one bundle to coroutines on one event loop."""

    def __init__(
        self,
        bundle_dir: str | Path,
        config: EngineConfig | None = None,
        metrics: Metrics | None = None,
        backend: Callable[[Path, Manifest, Sequence[str]], ComputeBackend] | None = None,
    ):
        self.bundle_dir = Path(bundle_dir)
        self.config = config or EngineConfig()
        self.metrics = metrics or Metrics()
        # Read and check the bundle now (a bad one fails before any port is bound); the
        # backend opens in load(), while health endpoints already answer.
        self.runtime = BundleRuntime(
            self.bundle_dir, backend=backend or onnxruntime_backend(self.config), lazy=True
        )
        self.manifest: Manifest = self.runtime.manifest
        self.language = self.runtime.instructions
        self.sessions = Sessions(
            self.language,
            self.config.session_window_s,
            self.config.max_sessions,
            new_text_per_s=self.config.new_instructions_per_s,
        )
        self.metrics.track_sessions(self.sessions.active)
        self.has_stages = self.runtime.has_stages
        self.obs_keys = [f.key for f in self.runtime.fields]
        self._queue = BatchQueue()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._inflight = 0
        self._idle: asyncio.Event | None = None
        self._latency_ema = 0.005  # seconds, arrival -> final chunk, smoothed
        self.backend_info = BackendInfo()  # what the backend stated when it opened (load())
        self._slots: threading.Semaphore | None = None  # batches in flight (remote backends)
        self._workers: Any = None
        self.not_ready_reason = "model is not loaded yet"
        self.ready = False
        self.closing = False

    @property
    def providers(self) -> list[str]:
        """Execution providers the backend's sessions actually loaded, in order."""
        return self.backend_info.provider_list

    @property
    def backend(self) -> ComputeBackend:
        backend = self.runtime.backend
        if backend is None:
            raise ServeError("UNAVAILABLE", self.not_ready_reason)
        return backend

    def gpu_loaded(self) -> bool:
        """True when every graph runs on a GPU provider (CUDA or TensorRT; or Triton GPU instances)."""
        return self.backend_info.gpu

    def healthy(self) -> bool:
        """Ready, and the backend can compute now (a remote one: at least one host is up)."""
        return self.ready and self.backend.health().ok

    @property
    def spec(self) -> Any:
        """The :class:`csp_core.contract.PolicySpec` this engine serves."""
        return self.runtime.spec(self.config.max_batch)

    # -- loading ------------------------------------------------------------------------------
    def load(self) -> None:
        """Open the backend and warm it up (blocking; call from a worker thread)."""
        try:
            self.runtime.open()
        except Exception as exc:
            raise ServeError("INTERNAL", str(exc)) from None
        self.backend_info = info = self.backend.info()
        gauge = Gauge(
            "csp_execution_provider",
            "1 for each execution provider the model's sessions actually loaded",
            ["provider"],
            registry=self.metrics.registry,
        )
        for p in self.providers:
            gauge.labels(p).set(1)
        cap = info.max_batch
        if cap and cap < self.config.max_batch:
            log.warning("max batch %d -> %d: the backend's models take no more", self.config.max_batch, cap)
            self.config.max_batch = int(cap)
        n = max(1, info.max_inflight)
        if n > 1:
            from concurrent.futures import ThreadPoolExecutor

            self._slots = threading.Semaphore(n)
            self._workers = ThreadPoolExecutor(n, thread_name_prefix="csp-batch")
        self._warmup()
        log.info(
            "loaded %s with providers %s (sessions: %s; graphs %s)",
            self.bundle_dir,
            self.providers,
            dict(info.providers),
            sorted(self.runtime.roles),
        )
        if self.config.require_gpu and not self.gpu_loaded():
            self.not_ready_reason = (
                f"--require-gpu: no GPU provider loaded (the graphs run on {self.providers})"
            )
            log.error("%s; the server stays not ready", self.not_ready_reason)
            return
        self.ready = True
        self.metrics.ready.set(1)

    def _warmup(self) -> None:
        """Run every graph at the batch sizes it will see, so the first real request is not slow."""
        sizes = sorted({1, min(2, self.config.max_batch), self.config.max_batch})
        paths = [False] if self.runtime.has_fused else []
        if self.has_stages:
            paths.append(True)
        for _ in range(max(1, self.config.warmup_iters)):
            for b in sizes:
                for stages in paths:
                    self.runtime.compute(self.runtime.example_feeds(b), stages=stages)

    # -- running ------------------------------------------------------------------------------
    async def start(self) -> None:
        """Bind to the running loop and start the batching thread (the model may still be loading)."""
        self._loop = asyncio.get_running_loop()
        self._idle = asyncio.Event()
        self._idle.set()
        self._thread = threading.Thread(target=self._worker, name="csp-batcher", daemon=True)
        self._thread.start()

    async def load_async(self) -> None:
        assert self._loop is not None, "start() first"
        await self._loop.run_in_executor(None, self.load)

    def submit(self, req: InferRequest) -> InferRequest:
        """Queue one request (from the loop thread); its futures resolve on the loop, coarse first."""
        if self.closing:
            raise ServeError("UNAVAILABLE", "server is shutting down")
        if not self.ready or self._loop is None:
            raise ServeError("UNAVAILABLE", self.not_ready_reason)
        health = self.backend.health()
        if not health.ok:
            raise ServeError("UNAVAILABLE", health.reason or "the compute backend is down")
        req.final = self._loop.create_future()
        if req.want_coarse and self.has_stages:
            req.coarse = self._loop.create_future()
        # Sessions count as "about to send" within a few typical latencies: a client that is
        # idle for longer (or gone) must not make a batch wait for it.
        window = min(0.1, max(0.005, 4.0 * self._latency_ema))
        req.expect = self.sessions.recent(window)
        self._inflight += 1
        assert self._idle is not None
        self._idle.clear()
        req.final.add_done_callback(self._on_done)
        self._queue.put(req)
        return req

    def _on_done(self, _fut: asyncio.Future[ChunkResult]) -> None:
        self._inflight -= 1
        if self._inflight == 0 and self._idle is not None:
            self._idle.set()

    async def infer(self, req: InferRequest) -> ChunkResult:
        """Submit and wait for the final chunk (cancelling the wait drops the work)."""
        self.submit(req)
        assert req.final is not None
        return await req.final

    def _worker(self) -> None:
        loop = self._loop
        assert loop is not None
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = self._queue.gather(first, self.config.max_batch, self.config.max_wait_ms)
            self.metrics.queue_depth.set(self._queue.qsize())
            now = time.monotonic()
            live, dead = [], []
            for r in batch:
                why = r.dead(now)
                if why is None:
                    live.append(r)
                else:
                    self.metrics.dropped.labels(why).inc()
                    dead.append(r)
            if dead:
                loop.call_soon_threadsafe(self._fail, dead, None)
            if not live:
                continue
            if self._slots is None:
                self._run_guarded(live)
            else:  # a remote backend: up to max_inflight batches at once; gathering goes on
                self._slots.acquire()
                self._workers.submit(self._run_slot, live)

    def _run_slot(self, batch: list[InferRequest]) -> None:
        try:
            self._run_guarded(batch)
        finally:
            assert self._slots is not None
            self._slots.release()

    def _run_guarded(self, batch: list[InferRequest]) -> None:
        loop = self._loop
        assert loop is not None
        try:
            self._run_batch(batch)
        except ServeError as exc:  # the backend's own verdict (e.g. every Triton host down)
            log.warning("batch of %d failed: %s", len(batch), exc)
            loop.call_soon_threadsafe(self._fail, batch, exc)
        except Exception as exc:  # a model failure must not kill the batcher
            log.exception("batch of %d failed", len(batch))
            loop.call_soon_threadsafe(
                self._fail, batch, ServeError("INTERNAL", f"inference failed ({type(exc).__name__})")
            )

    @staticmethod
    def _fail(batch: list[InferRequest], err: ServeError | None) -> None:
        for r in batch:
            e = err or ServeError("DEADLINE_EXCEEDED", "deadline passed before the request was computed")
            set_exception(r.coarse, e)
            set_exception(r.final, e)

    # -- compute (worker thread) ----------------------------------------------------------------
    def _observe(self, role: str, seconds: float) -> None:
        self.metrics.inference.labels(role).observe(seconds)

    def _run_batch(self, batch: list[InferRequest]) -> None:
        loop = self._loop
        assert loop is not None
        t_start = time.perf_counter()
        n = len(batch)
        self.metrics.batch_size.observe(n)
        for r in batch:
            self.metrics.queue_time.observe(t_start - r.arrival)
        feeds = self.runtime.stack([r.obs for r in batch], [r.lang for r in batch])
        want_coarse = self.has_stages and any(r.coarse is not None for r in batch)

        def on_coarse(actions: np.ndarray, coeff_low: np.ndarray, infer_ms: float) -> bool:
            out = StageOutputs(actions, coeff_low, None, infer_ms)
            results = self._results(Stage.COARSE, batch, t_start, out, scope.model_version)
            loop.call_soon_threadsafe(self._deliver, batch, results, True)
            now = time.monotonic()
            return any(r.dead(now) is None for r in batch)  # the high stage only for someone

        # A remote backend times its calls by the batch's deadlines (None: no deadline) and
        # keeps the batch's stages on one model version; the chunk reports that version.
        deadlines = [r.deadline for r in batch if r.deadline is not None]
        first = min(deadlines) if deadlines else None
        last = max(deadlines) if len(deadlines) == n else None
        with self.backend.batch_context(first, last) as scope:
            out = self.runtime.compute(
                feeds,
                stages=want_coarse or not self.runtime.has_fused,
                on_coarse=on_coarse if want_coarse else None,
                timer=self._observe,
            )
        if out is None:
            self.metrics.dropped.labels("after_coarse").inc()
            loop.call_soon_threadsafe(self._deliver, batch, None, False)
            return
        results = self._results(Stage.FINAL, batch, t_start, out, scope.model_version)
        loop.call_soon_threadsafe(self._deliver, batch, results, False)

    def _results(
        self,
        stage: Stage,
        batch: list[InferRequest],
        t_start: float,
        out: StageOutputs,
        model_version: str | None = None,
    ) -> list[ChunkResult | ServeError | None]:
        """Per-request results of one batch; a request whose chunk is not finite gets an error.

        Finite inputs far outside the training range (say 1e35) can drive a network to NaN: such
        a chunk must never reach a robot, and the metric shows how often it happens.
        """
        done = time.perf_counter()
        n = len(batch)
        actions, coeff_low, coeff_high = out.actions, out.coeff_low, out.coeff_high
        finite = np.isfinite(actions.reshape(n, -1)).all(axis=1)
        results: list[ChunkResult | ServeError | None] = []
        for i, r in enumerate(batch):
            if stage is Stage.COARSE and r.coarse is None:
                results.append(None)
            elif not finite[i]:
                self.metrics.nonfinite.inc()
                results.append(
                    ServeError(
                        "OUT_OF_RANGE",
                        "the policy's actions for this observation are not finite"
                        " (is the observation far outside the training range?)",
                        "actions",
                    )
                )
            else:
                results.append(
                    ChunkResult(
                        stage,
                        actions[i],
                        None if coeff_low is None else coeff_low[i],
                        None if coeff_high is None else coeff_high[i],
                        (t_start - r.arrival) * 1000.0,
                        out.infer_ms,
                        (done - r.arrival) * 1000.0,
                        n,
                        model_version,
                    )
                )
        return results

    def _deliver(
        self,
        batch: list[InferRequest],
        results: list[ChunkResult | ServeError | None] | None,
        coarse: bool,
    ) -> None:
        if results and not coarse and isinstance(results[0], ChunkResult):
            self._latency_ema += 0.1 * (results[0].total_ms / 1000.0 - self._latency_ema)
        for i, r in enumerate(batch):
            fut = r.coarse if coarse else r.final
            if results is None:
                set_exception(fut, ServeError("DEADLINE_EXCEEDED", "dropped after the coarse chunk"))
                continue
            res = results[i]
            if isinstance(res, ServeError):
                set_exception(fut, res)
            elif res is not None:
                set_result(fut, res)

    # -- shutdown -------------------------------------------------------------------------------
    async def close(self, grace_s: float = 10.0) -> None:
        """Refuse new work, let queued and running requests finish, then stop the batcher."""
        self.closing = True
        if self._idle is not None and self._inflight:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._idle.wait(), grace_s)
        if self._thread is not None:
            self._queue.put(None)
            await asyncio.get_running_loop().run_in_executor(None, self._thread.join, grace_s)
            self._thread = None
        if self._workers is not None:
            await asyncio.get_running_loop().run_in_executor(None, self._workers.shutdown, True)
            self._workers = None
        with contextlib.suppress(Exception):
            self.runtime.close()  # a remote backend stops its health thread and channels
        self.ready = False
        self.metrics.ready.set(0)
