"""The inference core every transport shares: onnxruntime sessions, micro-batching, stages.

Why it looks like this:

* **One batching thread.** onnxruntime releases the GIL and already parallelises inside
  an op; running several batches at once on a few cores only makes each slower. So one
  thread gathers requests and runs batches one after another (the event loop never blocks
  on the model), and each batch takes whatever arrived while the previous one ran: under
  load, batches form by themselves without adding latency when the server is idle. Results
  go back to the loop with one ``call_soon_threadsafe`` per batch and stage.
* **A short wait only when it pays.** After the first request of a batch the thread waits
  up to ``max_wait_ms`` for more, but only while fewer requests are queued than sessions sent
  one within the last few typical latencies (a lone client never waits, nor does anyone for
  a client that went quiet). Thread waits have microsecond resolution; the event
  loop's timers round up to milliseconds.
* **Coarse first.** With stage graphs, the low stage runs, its chunk is decoded with the
  high band at its mean (``Manifest.decode(coeff_low, None, gripper)``) and delivered
  before the high stage starts. Without a coarse request the fused graph runs (one call).
* **Dropped, not computed.** A request whose future was cancelled (client gone, gRPC
  deadline) or whose deadline passed is removed before its batch runs.
* **One global thread pool.** In the server process all sessions (low, high, fused) share
  onnxruntime's global intra/inter-op pools instead of each creating its own threads.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.bundle import Manifest, load_language_table, read_manifest
from csp_server.errors import ServeError
from csp_server.metrics import Metrics

__all__ = [
    "ChunkResult",
    "EngineConfig",
    "InferRequest",
    "LanguageTable",
    "PolicyEngine",
    "Sessions",
    "resolve_providers",
]

log = logging.getLogger("csp_server.engine")


@dataclass
class EngineConfig:
    """Knobs of the inference core; every one is a ``csp-server`` flag too."""

    providers: str = "auto"  # "auto" or a comma list of cpu, cuda, tensorrt
    intra_op_threads: int = 0  # 0: onnxruntime's default (one per core)
    inter_op_threads: int = 1
    # Share onnxruntime's process-wide pools between the sessions. Process-wide for real:
    # afterwards *every* InferenceSession in the process must opt out of per-session threads,
    # so the server process turns it on and library users (tests, notebooks) leave it off.
    global_thread_pool: bool = False
    max_batch: int = 16  # 1 turns batching off
    max_wait_ms: float = 1.0
    warmup_iters: int = 3
    session_window_s: float = 2.0  # a session counts as active this long after its last request
    max_sessions: int = 10000


def resolve_providers(spec: str, available: Sequence[str]) -> list[str]:
    """``"auto"`` -> TensorRT, CUDA, CPU in that order of what this onnxruntime build has."""
    names = {
        "cpu": "CPUExecutionProvider",
        "cuda": "CUDAExecutionProvider",
        "tensorrt": "TensorrtExecutionProvider",
    }
    if spec.strip().lower() == "auto":
        wanted = ["tensorrt", "cuda", "cpu"]
        return [names[w] for w in wanted if names[w] in available] or ["CPUExecutionProvider"]
    out = []
    for part in spec.split(","):
        p = part.strip().lower()
        if not p:
            continue
        if p not in names:
            raise ValueError(f"unknown execution provider {part!r} (cpu, cuda, tensorrt or auto)")
        if names[p] not in available:
            raise ValueError(
                f"execution provider {p!r} is not available in this onnxruntime build ({list(available)})"
            )
        out.append(names[p])
    if "CPUExecutionProvider" not in out:
        out.append("CPUExecutionProvider")  # the fallback for ops an accelerator lacks
    return out


class LanguageTable:
    """Instruction text -> embedding row of the bundle's table (no text encoder, no torch).

    Lookup is on a normalized form (case, surrounding and repeated whitespace, a trailing
    full stop) so ``"Press the C key."`` finds ``"press the C key"``; results are cached per
    raw string because robots send the same instruction every tick.
    """

    def __init__(self, instructions: Sequence[str], table: np.ndarray) -> None:
        self.instructions = list(instructions)
        self.table = np.ascontiguousarray(table, dtype=np.float32)
        self.table.setflags(write=False)
        self._index = {self.normalize(t): i for i, t in enumerate(self.instructions)}
        self._cache: dict[str, int] = {}

    @staticmethod
    def normalize(text: str) -> str:
        return " ".join(text.strip().rstrip(".").lower().split())

    def index(self, text: str) -> int:
        i = self._cache.get(text)
        if i is None:
            i = self._index.get(self.normalize(text))
            if i is None:
                raise ServeError(
                    "INVALID_ARGUMENT",
                    f"unknown instruction {text!r}; this bundle knows {self.instructions}",
                    "instruction",
                )
            if len(self._cache) < 4096:
                self._cache[text] = i
        return i

    def embed(self, text: str) -> np.ndarray:
        return self.table[self.index(text)]


@dataclass
class SessionState:
    session_id: str
    instruction: str = ""
    lang: np.ndarray | None = None
    last_tick: int = -1
    last_seen: float = 0.0
    requests: int = 0


class Sessions:
    """Per-session state (last instruction, last tick) and the active-session estimate."""

    def __init__(self, language: LanguageTable, window_s: float = 2.0, max_sessions: int = 10000) -> None:
        self.language = language
        self.window_s = window_s
        self.max_sessions = max_sessions
        self._states: dict[str, SessionState] = {}
        self._recent: OrderedDict[str, float] = OrderedDict()  # session -> last request, oldest first
        self._active = 0
        self._active_at = 0.0

    def touch(self, session_id: str, instruction: str, tick: int) -> tuple[SessionState, np.ndarray]:
        """Record one request; returns the state and the embedding it should use.

        An empty instruction means "the session's last one" (or the bundle's only one), so a
        client can send the text once instead of every tick.
        """
        now = time.monotonic()
        st = self._states.get(session_id)
        if st is None:
            if len(self._states) >= self.max_sessions:
                self._evict(now)
            st = SessionState(session_id)
            self._states[session_id] = st
        if instruction:
            if instruction != st.instruction or st.lang is None:
                st.lang = self.language.embed(instruction)
                st.instruction = instruction
        elif st.lang is None:
            if len(self.language.instructions) != 1:
                raise ServeError(
                    "INVALID_ARGUMENT",
                    f"required for this session (one of {self.language.instructions})",
                    "instruction",
                )
            st.instruction = self.language.instructions[0]
            st.lang = self.language.table[0]
        st.last_tick = tick
        st.last_seen = now
        st.requests += 1
        recent = self._recent
        recent[session_id] = now
        recent.move_to_end(session_id)
        while len(recent) > 64 and next(iter(recent.values())) < now - 1.0:
            recent.popitem(last=False)
        return st, st.lang

    def recent(self, window_s: float) -> int:
        """Distinct sessions with a request in the last ``window_s``: how many requests a batch can
        expect soon. O(result), newest first, so it is cheap on the hot path."""
        cutoff = time.monotonic() - window_s
        n = 0
        for seen in reversed(self._recent.values()):
            if seen < cutoff:
                break
            n += 1
        return max(1, n)

    def _evict(self, now: float) -> None:
        stale = [k for k, s in self._states.items() if now - s.last_seen > self.window_s]
        for k in (
            stale or sorted(self._states, key=lambda k: self._states[k].last_seen)[: len(self._states) // 2]
        ):
            del self._states[k]
            self._recent.pop(k, None)

    def forget(self, session_id: str) -> None:
        self._states.pop(session_id, None)
        self._recent.pop(session_id, None)

    def active(self) -> int:
        """Sessions seen within the window (recomputed at most every 50 ms: it is on the hot path)."""
        now = time.monotonic()
        if now - self._active_at > 0.05:
            cutoff = now - self.window_s
            self._active = sum(1 for s in self._states.values() if s.last_seen >= cutoff)
            self._active_at = now
        return self._active

    def get(self, session_id: str) -> SessionState | None:
        return self._states.get(session_id)


@dataclass
class ChunkResult:
    """One delivered chunk: ``actions`` (K, A); coefficients (normalized) when present."""

    stage: str  # "COARSE" or "FINAL"
    actions: np.ndarray
    coeff_low: np.ndarray | None
    coeff_high: np.ndarray | None
    queue_ms: float
    infer_ms: float
    total_ms: float
    batch_size: int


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


def _set_result(fut: asyncio.Future[ChunkResult] | None, value: ChunkResult) -> None:
    if fut is not None and not fut.done():
        fut.set_result(value)


def _set_exception(fut: asyncio.Future[Any] | None, exc: BaseException) -> None:
    if fut is not None and not fut.done():
        fut.set_exception(exc)
        fut.exception()  # mark retrieved: a coarse future nobody awaits must not log an error


class PolicyEngine:
    """Loads a bundle, warms it up and serves batched inference to coroutines on one loop."""

    def __init__(
        self, bundle_dir: str | Path, config: EngineConfig | None = None, metrics: Metrics | None = None
    ):
        self.bundle_dir = Path(bundle_dir)
        self.config = config or EngineConfig()
        self.metrics = metrics or Metrics()
        self.manifest: Manifest = read_manifest(self.bundle_dir)
        self.language = LanguageTable(
            self.manifest.instructions, load_language_table(self.bundle_dir, self.manifest)
        )
        self.sessions = Sessions(self.language, self.config.session_window_s, self.config.max_sessions)
        self.metrics.track_sessions(self.sessions.active)
        g = self.manifest.graphs
        self.has_stages = "low" in g and "high" in g and self.manifest.split is not None
        if not self.has_stages and "fused" not in g:
            raise ServeError(
                "INTERNAL", f"{self.bundle_dir}: bundle has neither a fused graph nor low+high stages"
            )
        self.obs_keys = [o.key for o in self.manifest.observation]
        self._feed_names = [f"obs.{k}" for k in self.obs_keys]
        self.providers: list[str] = []
        self._sess: dict[str, Any] = {}
        self._queue: queue.SimpleQueue[InferRequest | None] = queue.SimpleQueue()
        self._want = 0  # requests the batching thread is waiting for (0: not waiting)
        self._enough = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._inflight = 0
        self._idle: asyncio.Event | None = None
        self._latency_ema = 0.005  # seconds, arrival -> final chunk, smoothed
        self.ready = False
        self.closing = False
        # Manifest.decode converts normalization lists on every call; make them arrays once.
        norm = self.manifest.normalization
        for key in ("coeff_mean", "coeff_std", "gripper_mean", "gripper_std"):
            if key in norm:
                norm[key] = np.asarray(norm[key], dtype=np.float32)

    # -- loading ------------------------------------------------------------------------------
    def load(self) -> None:
        """Create the sessions and warm them up (blocking; call from a worker thread)."""
        import onnxruntime as ort

        from csp_core.onnx_sessions import open_session

        self.providers = resolve_providers(self.config.providers, ort.get_available_providers())
        if self.providers[0] != "CPUExecutionProvider" and hasattr(ort, "preload_dlls"):
            # onnxruntime-gpu[cuda,cudnn] ships the CUDA/cuDNN libraries as pip packages; this
            # makes them loadable without a CUDA base image (a no-op when the system has them).
            with contextlib.suppress(Exception):
                ort.preload_dlls()
        for role, name in self.manifest.graphs.items():
            if role not in ("fused", "low", "high"):
                continue
            sess = open_session(
                self.bundle_dir / name,
                providers=self.providers,
                intra_op_threads=self.config.intra_op_threads,
                inter_op_threads=self.config.inter_op_threads,
                shared_pool=self.config.global_thread_pool,
            )
            self._check_io(role, sess)
            self._sess[role] = sess
        self._warmup()
        self.ready = True
        self.metrics.ready.set(1)
        log.info("loaded %s with %s (graphs %s)", self.bundle_dir, self.providers, sorted(self._sess))

    def _check_io(self, role: str, sess: Any) -> None:
        ins = {i.name for i in sess.get_inputs()}
        outs = {o.name for o in sess.get_outputs()}
        need_in = {*self._feed_names, "lang"} | ({"coeff_low"} if role == "high" else set())
        need_out = {"fused": {"actions"}, "low": {"coeff_low", "gripper"}, "high": {"coeff_high"}}[role]
        if not need_in <= ins or not need_out <= outs:
            raise ServeError(
                "INTERNAL",
                f"graph {role!r} has inputs {sorted(ins)} / outputs {sorted(outs)}; "
                f"expected {sorted(need_in)} / {sorted(need_out)}",
            )
        if role == "fused":
            self._fused_outputs = [
                o.name for o in sess.get_outputs() if o.name in ("actions", "coeff_low", "coeff_high")
            ]

    def _example(self, batch: int) -> dict[str, np.ndarray]:
        feeds: dict[str, np.ndarray] = {}
        for o in self.manifest.observation:
            feeds[f"obs.{o.key}"] = np.zeros((batch, *o.shape), dtype=np.dtype(o.dtype))
        feeds["lang"] = np.repeat(self.language.table[:1], batch, axis=0)
        return feeds

    def _warmup(self) -> None:
        """Run every graph at the batch sizes it will see, so the first real request is not slow."""
        sizes = sorted({1, min(2, self.config.max_batch), self.config.max_batch})
        paths = [(False, True)] if "fused" in self._sess else []
        if self.has_stages:
            paths.append((True, False))
        for _ in range(max(1, self.config.warmup_iters)):
            for b in sizes:
                for coarse, fused in paths:
                    self._compute_arrays(self._example(b), coarse=coarse, fused=fused)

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
            raise ServeError("UNAVAILABLE", "model is not loaded yet")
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
        want = self._want
        if want and self._queue.qsize() >= want:
            self._enough.set()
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

    def _drain(self, batch: list[InferRequest], cap: int) -> bool:
        """Move queued requests into ``batch`` (up to ``cap``); False once the stop mark is seen."""
        q = self._queue
        with contextlib.suppress(queue.Empty):
            while len(batch) < cap:
                item = q.get_nowait()
                if item is None:
                    q.put(None)  # leave the stop mark for the worker loop
                    return False
                batch.append(item)
        return True

    def _gather(self, first: InferRequest) -> list[InferRequest]:
        """First request + whatever is queued; then wait briefly while more sessions are active.

        A thread (not the event loop) does this: its timed waits have microsecond resolution,
        where the loop's timers round up to whole milliseconds. It sleeps on one event that
        ``submit`` sets when enough requests are queued, so it wakes once per batch instead of
        once per request (each wake costs a GIL hand-over from a busy loop thread).
        """
        batch = [first]
        cap = self.config.max_batch
        if not self._drain(batch, cap):
            return batch
        if len(batch) < cap and self.config.max_wait_ms > 0:
            target = min(cap, max(r.expect for r in batch))
            remaining = first.arrival + self.config.max_wait_ms / 1000.0 - time.perf_counter()
            if len(batch) < target and remaining > 0:
                self._enough.clear()
                self._want = target - len(batch)
                if self._queue.qsize() < self._want:
                    self._enough.wait(remaining)
                self._want = 0
                self._drain(batch, cap)
        self.metrics.queue_depth.set(self._queue.qsize())
        return batch

    def _worker(self) -> None:
        loop = self._loop
        assert loop is not None
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = self._gather(first)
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
            try:
                self._run_batch(live)
            except Exception as exc:  # a model failure must not kill the batcher
                log.exception("batch of %d failed", len(live))
                loop.call_soon_threadsafe(
                    self._fail, live, ServeError("INTERNAL", f"inference failed ({type(exc).__name__})")
                )

    @staticmethod
    def _fail(batch: list[InferRequest], err: ServeError | None) -> None:
        for r in batch:
            e = err or ServeError("DEADLINE_EXCEEDED", "deadline passed before the request was computed")
            _set_exception(r.coarse, e)
            _set_exception(r.final, e)

    # -- compute (worker thread) ----------------------------------------------------------------
    def _compute_arrays(
        self,
        feeds: dict[str, np.ndarray],
        coarse: bool,
        fused: bool,
        on_coarse: Callable[[np.ndarray, np.ndarray, float], None] | None = None,
        still_wanted: Callable[[], bool] | None = None,
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, float] | None:
        """Run the graphs on batched feeds -> (actions, coeff_low, coeff_high, infer_ms)."""
        if fused and not coarse:
            t0 = time.perf_counter()
            outs = self._sess["fused"].run(self._fused_outputs, feeds)
            dt = time.perf_counter() - t0
            self.metrics.inference.labels("fused").observe(dt)
            named = dict(zip(self._fused_outputs, outs, strict=True))
            return named["actions"], named.get("coeff_low"), named.get("coeff_high"), dt * 1000.0
        t0 = time.perf_counter()
        coeff_low, gripper = self._sess["low"].run(["coeff_low", "gripper"], feeds)
        t1 = time.perf_counter()
        self.metrics.inference.labels("low").observe(t1 - t0)
        if on_coarse is not None:
            on_coarse(self.manifest.decode(coeff_low, None, gripper), coeff_low, (t1 - t0) * 1000.0)
        if still_wanted is not None and not still_wanted():
            return None
        feeds["coeff_low"] = coeff_low
        t2 = time.perf_counter()
        (coeff_high,) = self._sess["high"].run(["coeff_high"], feeds)
        t3 = time.perf_counter()
        self.metrics.inference.labels("high").observe(t3 - t2)
        actions = self.manifest.decode(coeff_low, coeff_high, gripper)
        return actions, coeff_low, coeff_high, ((t1 - t0) + (t3 - t2)) * 1000.0

    def _run_batch(self, batch: list[InferRequest]) -> None:
        loop = self._loop
        assert loop is not None
        t_start = time.perf_counter()
        n = len(batch)
        self.metrics.batch_size.observe(n)
        if n == 1:
            r0 = batch[0]
            feeds = {name: r0.obs[k][None] for name, k in zip(self._feed_names, self.obs_keys, strict=True)}
            feeds["lang"] = r0.lang[None]
        else:
            feeds = {
                name: np.stack([r.obs[k] for r in batch])
                for name, k in zip(self._feed_names, self.obs_keys, strict=True)
            }
            feeds["lang"] = np.stack([r.lang for r in batch])
        want_coarse = self.has_stages and any(r.coarse is not None for r in batch)
        use_fused = "fused" in self._sess

        def on_coarse(actions: np.ndarray, coeff_low: np.ndarray, infer_ms: float) -> None:
            done = time.perf_counter()
            results = [
                ChunkResult(
                    "COARSE",
                    actions[i],
                    coeff_low[i],
                    None,
                    (t_start - r.arrival) * 1000.0,
                    infer_ms,
                    (done - r.arrival) * 1000.0,
                    n,
                )
                if r.coarse is not None
                else None
                for i, r in enumerate(batch)
            ]
            loop.call_soon_threadsafe(self._deliver, batch, results, True)

        def still_wanted() -> bool:
            now = time.monotonic()
            return any(r.dead(now) is None for r in batch)

        out = self._compute_arrays(
            feeds,
            coarse=want_coarse or not use_fused,
            fused=use_fused,
            on_coarse=on_coarse if want_coarse else None,
            still_wanted=still_wanted if want_coarse else None,
        )
        if out is None:
            self.metrics.dropped.labels("after_coarse").inc()
            loop.call_soon_threadsafe(self._deliver, batch, None, False)
            return
        actions, coeff_low, coeff_high, infer_ms = out
        done = time.perf_counter()
        results = [
            ChunkResult(
                "FINAL",
                actions[i],
                None if coeff_low is None else coeff_low[i],
                None if coeff_high is None else coeff_high[i],
                (t_start - r.arrival) * 1000.0,
                infer_ms,
                (done - r.arrival) * 1000.0,
                n,
            )
            for i, r in enumerate(batch)
        ]
        loop.call_soon_threadsafe(self._deliver, batch, results, False)

    def _deliver(
        self, batch: list[InferRequest], results: list[ChunkResult | None] | None, coarse: bool
    ) -> None:
        if results and not coarse and results[0] is not None:
            self._latency_ema += 0.1 * (results[0].total_ms / 1000.0 - self._latency_ema)
        for i, r in enumerate(batch):
            fut = r.coarse if coarse else r.final
            if results is None:
                _set_exception(fut, ServeError("DEADLINE_EXCEEDED", "dropped after the coarse chunk"))
                continue
            res = results[i]
            if res is not None:
                _set_result(fut, res)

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
        self.ready = False
        self.metrics.ready.set(0)
