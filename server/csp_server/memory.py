"""Memory that large messages cost goes back to the system, and is bounded while they are held.

Why: four callers sending 24 MiB messages the server refused took its RSS from 140 to
3,113 MB in 14 s and it never came down, though every buffer had been freed (``malloc_trim``
brought it to 334 MB). glibc serves a freed large block's next request from its heap
instead of ``mmap`` once it has seen one freed (its mmap threshold rises up to 32 MiB), each
thread that allocates gets an arena of its own, and gRPC core reads a message into many
small slices on its own threads; freed heap memory stays mapped. So:

* :func:`tune_allocator` fixes the mmap threshold at ``MMAP_THRESHOLD`` (a message-sized
  buffer is mapped and unmapped with its message) and bounds the arenas;
* a :class:`Trimmer` thread calls ``malloc_trim`` (ctypes releases the GIL while it walks the
  heap) soon after large messages were freed, on any transport and whatever their outcome
  (answered, refused, unauthenticated), and also when the process's RSS rose by
  ``rss_rise_bytes`` since its last trim (what no transport saw: a message gRPC core refused
  for its size); at most once per ``interval_s``, and always once more after the last one.
  Earlier a trim ran only after some gRPC refusals and skipped those within a second of the
  previous one, so the last burst's memory stayed (1,716 MB after the run);
* an :class:`InflightBudget` bounds the bytes of large messages held at once, across
  transports; past it a message is refused ``RESOURCE_EXHAUSTED`` before it is parsed (each
  parse copies it), so many callers cannot make the server hold gigabytes.

Other C libraries (musl) ignore all this: :func:`tune_allocator` says whether it applied and
the trimmer does nothing. The process-wide :data:`MEMORY` is what the transports use; tests
give them their own :class:`MessageMemory`.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
import threading
from collections.abc import Callable, Iterator

from csp_server.errors import ServeError

__all__ = [
    "LARGE_BYTES",
    "MEMORY",
    "MMAP_THRESHOLD",
    "InflightBudget",
    "MessageMemory",
    "Trimmer",
    "tune_allocator",
]

log = logging.getLogger("csp_server.memory")

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
#: Blocks from this size are mapped on their own and returned to the system when freed.
MMAP_THRESHOLD = 1 << 20
#: A message at least this large is "large": it counts against the in-flight budget and its
#: freeing wakes the trimmer. Smaller ones cost one comparison.
LARGE_BYTES = 1 << 20
#: Default in-flight budget of large messages (``--max-inflight-mb``).
DEFAULT_BUDGET_BYTES = 128 << 20
_ARENAS = 4


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        lib = ctypes.CDLL(name or "libc.so.6")
        lib.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        lib.malloc_trim.argtypes = [ctypes.c_size_t]
        return lib
    except (OSError, AttributeError):  # not glibc
        return None


_LIBC = _libc()
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def tune_allocator() -> bool:
    """Fix glibc's mmap and trim thresholds and bound its arenas, process-wide (the server
    process only, like its switch interval); False where the C library is not glibc."""
    if _LIBC is None:
        return False
    ok = (
        _LIBC.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
        and _LIBC.mallopt(_M_TRIM_THRESHOLD, 2 * MMAP_THRESHOLD) == 1
        and _LIBC.mallopt(_M_ARENA_MAX, _ARENAS) == 1
    )
    if not ok:
        log.debug("mallopt refused a setting; the allocator keeps its defaults")
    return ok


def _malloc_trim() -> None:
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


def rss_bytes() -> int:
    """This process's resident set (``/proc/self/statm``); 0 where there is none."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * _PAGE
    except (OSError, ValueError, IndexError):
        return 0


class Trimmer:
    """A daemon thread that gives freed heap back to the system (see the module doc).

    ``freed(nbytes, transport)`` is called by the transports once a message's handling is over
    (whatever its outcome); it costs a comparison for a small message and a lock and an event
    for a large one, never a trim on the caller's thread. The thread waits ``settle_s`` after
    being woken (the message's last references go right after the call), trims, and sleeps
    ``interval_s``; large frees meanwhile make it trim again after that. Between wake-ups it
    polls the RSS every ``poll_s`` and trims when it rose ``rss_rise_bytes`` since the last
    trim. ``trim`` and ``rss`` are injectable (tests); ``trim=None`` uses glibc's and does
    nothing where the C library is not glibc.
    """

    def __init__(
        self,
        trim: Callable[[], object] | None = None,
        rss: Callable[[], int] = rss_bytes,
        *,
        interval_s: float = 1.0,
        settle_s: float = 0.2,
        poll_s: float = 2.0,
        rss_rise_bytes: int = 64 << 20,
        large_bytes: int = LARGE_BYTES,
    ) -> None:
        self._trim = trim if trim is not None else (_malloc_trim if _LIBC is not None else None)
        self._rss = rss
        self.interval_s = interval_s
        self.settle_s = settle_s
        self.poll_s = poll_s
        self.rss_rise_bytes = rss_rise_bytes
        self.large_bytes = large_bytes
        self.trims = 0
        #: bytes of large messages freed, per transport, since the start (what woke the thread)
        self.freed_bytes: dict[str, int] = {}
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rss_after = 0

    def freed(self, nbytes: int, transport: str) -> bool:
        """A message of ``nbytes`` received on ``transport`` is done with; True when it was
        large and the thread was woken to trim."""
        if nbytes < self.large_bytes or self._trim is None:
            return False
        with self._lock:
            self.freed_bytes[transport] = self.freed_bytes.get(transport, 0) + nbytes
            if self._thread is None:
                self._start_locked()
        self._wake.set()
        return True

    def start(self) -> None:
        """Start the thread (also started by the first large free); idempotent."""
        if self._trim is None:
            return
        with self._lock:
            if self._thread is None:
                self._start_locked()

    def _start_locked(self) -> None:
        self._stop.clear()
        self._rss_after = self._rss()
        self._thread = threading.Thread(target=self._run, name="csp-trim", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        with self._lock:
            thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            self._wake.set()
            thread.join(timeout_s)

    def _run(self) -> None:
        while not self._stop.is_set():
            woken = self._wake.wait(self.poll_s)
            if self._stop.is_set():
                return
            if woken:
                self._wake.clear()
                if self._stop.wait(self.settle_s):
                    return
            elif self._rss() - self._rss_after < self.rss_rise_bytes:
                continue
            self._trim_now()
            if self._stop.wait(self.interval_s):  # rate limit; frees meanwhile trim again after
                return

    def _trim_now(self) -> None:
        assert self._trim is not None
        try:
            self._trim()
        except Exception:  # a failing trim must not end the thread
            log.debug("malloc_trim failed", exc_info=True)
        self.trims += 1
        self._rss_after = self._rss()


class InflightBudget:
    """Bytes of large messages held at once, across transports (``--max-inflight-mb``).

    A large message is admitted while the held bytes plus its own fit ``budget_bytes``, or
    when nothing large is held (so one message of any size the transports accept always
    passes); else it is refused ``RESOURCE_EXHAUSTED`` (safe to retry). Small messages are
    not counted. Thread-safe: Zenoh's callbacks run on its own threads.
    """

    def __init__(self, budget_bytes: int = DEFAULT_BUDGET_BYTES, large_bytes: int = LARGE_BYTES) -> None:
        if budget_bytes < 1:
            raise ValueError("budget_bytes must be >= 1")
        self.budget_bytes = budget_bytes
        self.large_bytes = large_bytes
        self.held_bytes = 0
        self.refused = 0
        self._lock = threading.Lock()

    def admit(self, nbytes: int) -> bool:
        if nbytes < self.large_bytes:
            return True
        with self._lock:
            if self.held_bytes and self.held_bytes + nbytes > self.budget_bytes:
                self.refused += 1
                return False
            self.held_bytes += nbytes
            return True

    def release(self, nbytes: int) -> None:
        if nbytes >= self.large_bytes:
            with self._lock:
                self.held_bytes -= nbytes

    @contextlib.contextmanager
    def held(self, nbytes: int) -> Iterator[None]:
        """Hold ``nbytes`` for the block; a ServeError RESOURCE_EXHAUSTED past the budget."""
        if not self.admit(nbytes):
            raise ServeError(
                "RESOURCE_EXHAUSTED",
                f"{nbytes >> 20} MiB message refused: {self.held_bytes >> 20} MiB of large messages are"
                f" already being handled (--max-inflight-mb {self.budget_bytes >> 20}); retry",
            )
        try:
            yield
        finally:
            self.release(nbytes)


class MessageMemory:
    """What a transport needs: the in-flight :attr:`budget` and the :attr:`trimmer`."""

    def __init__(self, budget: InflightBudget | None = None, trimmer: Trimmer | None = None) -> None:
        self.budget = budget or InflightBudget()
        self.trimmer = trimmer or Trimmer()

    def held(self, nbytes: int) -> contextlib.AbstractContextManager[None]:
        return self.budget.held(nbytes)

    def freed(self, nbytes: int, transport: str) -> bool:
        return self.trimmer.freed(nbytes, transport)

    def configure(self, budget_bytes: int) -> None:
        """``--max-inflight-mb`` (csp_server.cli, before any transport starts)."""
        self.budget = InflightBudget(budget_bytes, self.budget.large_bytes)


#: The server process's (the transports' default).
MEMORY = MessageMemory()
