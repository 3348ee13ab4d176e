"""The chunk scheduler: when to ask for the next chunk, and what to execute at each tick.

Time is counted in control ticks (the loop's step index). A chunk requested with the
observation of tick ``t`` starts at tick ``t``; by the time it arrives, ticks ``t .. a-1``
have been executed from the previous plan, so its first ``a - t`` actions are dropped and
the rest is merged into the plan (:mod:`csp_client.merges`). Chunks older than the newest
one merged so far (reordered by the network) are dropped; so are chunks with NaN/inf.

The request threshold is in ticks of plan left: ask when ``remaining <= threshold``. By
default it follows the measured latency, ``ceil(p90 latency * hz) + 1 + margin`` (one tick
for the reply to be picked up at the next tick boundary), so the next chunk lands just
before the current one runs out; a fixed value can be forced. A request that is not
answered within ``retry_after`` (about twice the p99 latency) is presumed lost and asked
again, so a lost round trip costs little more than one latency.

Every reply gets a :class:`Verdict` (merged, or why not), which the control loop hands to
its subscribers; the scheduler's own :class:`SchedulerStats` are its lifetime counts.

Per tick the scheduler only indexes preallocated arrays; all copying happens when a chunk
arrives (a few times per second).
"""

from __future__ import annotations

import collections
import enum
import math

import numpy as np

from .merges import EnsembleMerge, Junction, Merge
from .messages import Chunk, PolicySpec, Reply, ReplyError, Stage, Ticket

__all__ = ["ChunkScheduler", "LatencyTracker", "SchedulerStats", "Verdict"]


class Verdict(enum.Enum):
    """What :meth:`ChunkScheduler.on_reply` did with a reply; true only for ``MERGED``."""

    MERGED = "merged"
    UNUSED = "unused"  # a COARSE chunk while coarse-first is off
    FOREIGN = "foreign"  # an answer to a previous episode, to nothing we asked, or from before restart()
    STALE = "stale"  # entirely for ticks already executed
    OUT_OF_ORDER = "out_of_order"  # older than what was merged (reordered by the network)
    INVALID = "invalid"  # wrong shape, NaN/inf, or a start tick far in the future
    ERROR = "error"  # a ReplyError

    def __bool__(self) -> bool:
        return self is Verdict.MERGED

    @property
    def rejected(self) -> bool:
        """A chunk refused as unusable (what ``chunks_rejected`` counts)."""
        return self in (Verdict.FOREIGN, Verdict.STALE, Verdict.OUT_OF_ORDER, Verdict.INVALID)


class LatencyTracker:
    """Recent round-trip latencies (seconds, client clock) and their percentiles."""

    def __init__(self, window: int = 32, initial_s: float = 0.05) -> None:
        self._buf = np.full(window, np.nan)
        self._n = 0
        self.initial_s = float(initial_s)
        self._p90 = self.initial_s
        self._p99 = self.initial_s

    def add(self, latency_s: float) -> None:
        if not math.isfinite(latency_s) or latency_s < 0:
            return
        self._buf[self._n % self._buf.size] = latency_s
        self._n += 1
        vals = self._buf[: min(self._n, self._buf.size)]
        self._p90, self._p99 = (float(v) for v in np.percentile(vals, [90, 99]))

    @property
    def count(self) -> int:
        return self._n

    @property
    def p90(self) -> float:
        return self._p90

    @property
    def p99(self) -> float:
        return self._p99


class SchedulerStats:
    """Lifetime counts of one scheduler (per-episode counts are the loop's subscribers')."""

    def __init__(self) -> None:
        self.verdicts: collections.Counter[Verdict] = collections.Counter()
        self.accepted_coarse = 0
        self.dropped_ticks = 0  # chunk actions for ticks already executed
        self.retries = 0
        self.last_error = ""  # the last error reply, "CODE: message (field)"

    @property
    def accepted(self) -> int:
        return self.verdicts[Verdict.MERGED]

    @property
    def stale(self) -> int:
        return self.verdicts[Verdict.STALE] + self.verdicts[Verdict.FOREIGN]

    @property
    def out_of_order(self) -> int:
        return self.verdicts[Verdict.OUT_OF_ORDER]

    @property
    def invalid(self) -> int:
        return self.verdicts[Verdict.INVALID]

    @property
    def errors(self) -> int:
        return self.verdicts[Verdict.ERROR]


class ChunkScheduler:
    """Plan buffer + request policy for one episode (call :meth:`reset` between episodes).

    Requests are pipelined: several may be in flight (at most ``MAX_IN_FLIGHT``), since a
    chunk on its way counts as coverage (:meth:`covered_until`). With a latency well below
    the chunk's duration this is one request per chunk; near it, requests overlap so the
    plan does not run dry while waiting.

    Args:
        spec: the policy spec (chunk length, action dim, control rate).
        merge: how overlapping chunks are combined.
        threshold: fixed request threshold in ticks, or None to follow the latency.
        margin_ticks: extra ticks of safety in the automatic threshold.
        initial_latency_s: latency assumed before any has been measured.
        retry_after_s: fixed timeout for an unanswered request, or None for automatic.
        use_coarse: merge COARSE chunks when they arrive (else only FINAL ones).
    """

    MAX_IN_FLIGHT = 8

    def __init__(
        self,
        spec: PolicySpec,
        merge: Merge,
        *,
        threshold: int | None = None,
        margin_ticks: int = 1,
        initial_latency_s: float = 0.05,
        retry_after_s: float | None = None,
        use_coarse: bool = False,
    ) -> None:
        if threshold is not None and threshold < 0:
            raise ValueError("threshold must be >= 0")
        self.spec = spec
        self.merge = merge
        self.fixed_threshold = threshold
        self.margin_ticks = int(margin_ticks)
        self.retry_after_s = retry_after_s
        self.use_coarse = use_coarse
        self.latency = LatencyTracker(initial_s=initial_latency_s)
        k, a = spec.chunk, spec.action_dim
        self._cap = 2 * k + 2
        self._plan = np.zeros((self._cap, a))
        self._weights = np.zeros(self._cap)
        self._snap_plan = np.zeros((self._cap, a))
        self._snap_weights = np.zeros(self._cap)
        self._out = np.zeros((k, a))
        self._w_out = np.zeros(k)
        self._prefix = np.zeros((k, a))
        self._hist = np.zeros((self._cap, a))
        self._hist_tick = np.full(self._cap, -1, dtype=np.int64)
        self._accumulates = isinstance(merge, EnsembleMerge)
        self.stats = SchedulerStats()
        self.reset()

    # ------------------------------------------------------------------ episode
    def reset(self) -> None:
        self._start = 0
        self._len = 0
        self._last_key: tuple[int, int] = (-(2**62), 0)
        self._coarse_rid = -1
        self._snap_start = 0
        self._snap_len = 0
        self._inflight: dict[int, Ticket] = {}  # the mailbox's tickets, by request id
        self._first_rid: int | None = None  # replies to requests of earlier episodes are stale
        self._blind = False  # restart(): refuse every chunk until the next request
        self._hist_tick[:] = -1
        self.last_chunk_at = -math.inf

    def clear(self) -> None:
        """Forget the plan (the link went down: an open-loop plan is no longer trusted)."""
        self._len = 0
        self._coarse_rid = -1
        self._inflight.clear()

    def restart(self) -> None:
        """Forget the plan and refuse every chunk for a request made before the next one.

        For when the loop went blind (a camera failed): what it asked for before must not be
        executed after it has stopped, so those chunks are refused as ``FOREIGN``."""
        self.clear()
        self._blind = True

    def forget_requests(self) -> None:
        """Stop waiting for the requests in flight (the link came back: they were lost), so the
        next :meth:`should_request` asks again at once instead of after ``retry_after``."""
        self._inflight.clear()

    # ----------------------------------------------------------------- requests
    @property
    def threshold(self) -> int:
        if self.fixed_threshold is not None:
            return self.fixed_threshold
        lat = self.latency.p90 if self.latency.count else self.latency.initial_s
        return math.ceil(lat * self.spec.control_hz - 1e-9) + 1 + self.margin_ticks

    @property
    def retry_after(self) -> float:
        if self.retry_after_s is not None:
            return self.retry_after_s
        lat = self.latency.p99 if self.latency.count else max(self.latency.initial_s, 0.25)
        return max(2.0 * lat, lat + 2.0 * self.spec.dt, 3.0 * self.spec.dt)

    def remaining(self, tick: int) -> int:
        return max(0, self._start + self._len - tick)

    def expire(self, now: float) -> tuple[Ticket, ...]:
        """Forget requests unanswered for ``retry_after`` (presumed lost); returns them."""
        if not self._inflight:
            return ()
        retry = self.retry_after
        if all(now - t.sent_at < retry for t in self._inflight.values()):
            return ()  # the common case, without building anything
        lost = tuple(t for t in self._inflight.values() if now - t.sent_at >= retry)
        for t in lost:
            del self._inflight[t.request_id]
        self.stats.retries += len(lost)
        return lost

    def covered_until(self, now: float) -> int:
        """First tick not covered by the plan or by a chunk still on its way.

        A request sent at tick ``t`` will bring ticks up to ``t + K``; counting them lets
        requests overlap (pipelining) when the latency is a large part of the chunk: the
        next request goes out when even the chunks in flight will not last.
        """
        self.expire(now)
        end = self._start + self._len
        for t in self._inflight.values():
            end = max(end, t.tick + self.spec.chunk)
        return end

    def should_request(self, tick: int, now: float) -> bool:
        covered = self.covered_until(now)  # expires lost requests first
        return len(self._inflight) < self.MAX_IN_FLIGHT and covered - tick <= self.threshold

    def on_request(self, ticket: Ticket) -> None:
        if self._first_rid is None or self._blind:
            self._first_rid = ticket.request_id
            self._blind = False
        self._inflight[ticket.request_id] = ticket

    @property
    def in_flight(self) -> bool:
        return bool(self._inflight)

    # ------------------------------------------------------------------ replies
    def on_reply(self, reply: Reply, tick: int, now: float) -> Verdict:
        """Take one reply; ``tick`` is the next tick to execute."""
        verdict = self._judge(reply, tick, now)
        self.stats.verdicts[verdict] += 1
        return verdict

    def _judge(self, reply: Reply, tick: int, now: float) -> Verdict:
        if isinstance(reply, ReplyError):
            where = f" ({reply.field})" if reply.field else ""
            self.stats.last_error = f"{reply.code}: {reply.message}{where}"
            self._inflight.pop(reply.request_id, None)
            return Verdict.ERROR
        chunk = reply
        if self._blind or (self._first_rid is not None and chunk.request_id < self._first_rid):
            return Verdict.FOREIGN
        coarse = chunk.stage == Stage.COARSE
        lat = chunk.latency_s
        if coarse == self.use_coarse and math.isfinite(lat):
            self.latency.add(lat)  # the threshold follows the stage that is executed first
        if coarse and not self.use_coarse:
            return Verdict.UNUSED
        if not coarse:
            self._inflight.pop(chunk.request_id, None)
        verdict = self._check(chunk, tick)
        if verdict is Verdict.MERGED:
            self._merge(chunk, tick)
            self._last_key = (int(chunk.start_tick), int(chunk.stage))
            self.last_chunk_at = now
            if coarse:
                self.stats.accepted_coarse += 1
        return verdict

    def _check(self, chunk: Chunk, tick: int) -> Verdict:
        """Whether ``chunk`` can be merged when ``tick`` is the next tick."""
        acts = chunk.actions
        k, s = self.spec.chunk, int(chunk.start_tick)
        if acts.ndim != 2 or not 1 <= acts.shape[0] <= k or acts.shape[1] != self.spec.action_dim:
            return Verdict.INVALID
        if not np.isfinite(acts).all():
            return Verdict.INVALID
        if (s, int(chunk.stage)) <= self._last_key:
            return Verdict.OUT_OF_ORDER
        if s > tick + k:  # starts far in the future: not an answer to us
            return Verdict.INVALID
        if s + acts.shape[0] <= tick:
            self.stats.dropped_ticks += acts.shape[0]
            return Verdict.STALE
        return Verdict.MERGED

    def _merge(self, chunk: Chunk, a: int) -> None:
        acts = chunk.actions
        s = int(chunk.start_tick)
        refine = chunk.stage == Stage.FINAL and chunk.request_id == self._coarse_rid
        if refine and self._accumulates:
            # The FINAL chunk replaces its own COARSE prediction in the ensemble.
            self._plan[: self._snap_len] = self._snap_plan[: self._snap_len]
            self._weights[: self._snap_len] = self._snap_weights[: self._snap_len]
            self._start, self._len = self._snap_start, self._snap_len
        self._compact(a)
        b = max(a, s)
        first = b - s
        m = acts.shape[0] - first
        o = b - self._start  # == b - a after compaction (>= 0)
        # gap between the plan's end and the chunk: holes (weight 0, see action()); no later chunk
        # can fill them, since chunks merge in start order (an earlier start is OUT_OF_ORDER)
        if self._len < o:
            self._plan[self._len : o] = 0.0
            self._weights[self._len : o] = 0.0
            self._len = o
        n = max(0, min(self._len - o, m))
        p = b - s if s < a else 0
        prefix = self._prefix[:p]
        for i in range(p):
            t = s + i
            j = t % self._cap
            prefix[i] = self._hist[j] if self._hist_tick[j] == t else acts[i]
        if chunk.stage == Stage.COARSE:
            self._snap_plan[: self._len] = self._plan[: self._len]
            self._snap_weights[: self._len] = self._weights[: self._len]
            self._snap_start, self._snap_len = self._start, self._len
            self._coarse_rid = chunk.request_id
        elif not refine:
            self._coarse_rid = -1
        j = Junction(  # views into preallocated buffers: one small object per chunk
            prefix=prefix,
            head=acts[:p],
            old=self._plan[o : o + n],
            weights_old=self._weights[o : o + n],
            new=acts[first:],
            out=self._out[:m],
            weights_out=self._w_out[:m],
        )
        self.merge.merge(j)
        self._plan[o : o + m] = j.out
        self._weights[o : o + m] = j.weights_out
        self._len = o + m
        self.stats.dropped_ticks += first

    def _compact(self, a: int) -> None:
        """Drop plan rows for ticks before ``a`` so row 0 is tick ``a``."""
        drop = a - self._start
        if drop <= 0:
            if self._len == 0:
                self._start = a
            return
        keep = max(0, self._len - drop)
        if keep:
            self._plan[:keep] = self._plan[drop : drop + keep]
            self._weights[:keep] = self._weights[drop : drop + keep]
        self._start, self._len = a, keep

    # -------------------------------------------------------------------- ticks
    def action(self, tick: int) -> np.ndarray | None:
        """The planned action for ``tick`` (a view; do not modify), or None (starvation).

        A hole, a tick between the plan's end and a chunk that started later (a reply lost
        between two pipelined ones), is starvation too: the safety filter decelerates and
        holds the gripper there, instead of executing a made-up zero action."""
        i = tick - self._start
        if 0 <= i < self._len and self._weights[i] != 0.0:
            return self._plan[i]
        return None

    def record_executed(self, tick: int, action: np.ndarray) -> None:
        """Remember what was actually commanded at ``tick`` (the spectral merge's prefix)."""
        j = tick % self._cap
        self._hist[j] = action
        self._hist_tick[j] = tick
