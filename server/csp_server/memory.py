"""Memory that a refused message frees goes back to the system (glibc ``malloc`` tuning).

Why: four callers sending 24 MiB messages the server refuses took its RSS from 140 to
3,113 MB in 14 s and it never came down, though every buffer had been freed (``malloc_trim``
brought it to 334 MB). glibc serves a freed large block's next request from its heap
instead of ``mmap`` once it has seen one freed (its mmap threshold rises up to 32 MiB), and
each thread that allocates gets an arena of its own; freed heap memory stays mapped. So the
server fixes the mmap threshold at ``MMAP_THRESHOLD`` (a message-sized buffer is mapped and
unmapped with its message), bounds the arenas, and after a large refusal trims the heap (at
most once per ``TRIM_INTERVAL_S``, on a thread: ``malloc_trim`` walks the whole heap).
Other C libraries (musl) ignore all this: :func:`tune_allocator` says whether it applied.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import threading
import time

__all__ = ["MMAP_THRESHOLD", "TRIM_AFTER_BYTES", "released_large", "tune_allocator"]

log = logging.getLogger("csp_server.memory")

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
#: Blocks from this size are mapped on their own and returned to the system when freed.
MMAP_THRESHOLD = 1 << 20
#: A refusal of a message at least this large trims the heap (rate-limited).
TRIM_AFTER_BYTES = 1 << 20
TRIM_INTERVAL_S = 1.0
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
_last_trim = 0.0
_trim_lock = threading.Lock()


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


def released_large(nbytes: int) -> bool:
    """A message of ``nbytes`` was refused and dropped: trim the heap if it was large and no
    trim ran in the last ``TRIM_INTERVAL_S``. Returns True when a trim was started."""
    global _last_trim
    if _LIBC is None or nbytes < TRIM_AFTER_BYTES:
        return False
    now = time.monotonic()
    with _trim_lock:
        if now - _last_trim < TRIM_INTERVAL_S:
            return False
        _last_trim = now
    threading.Thread(target=_LIBC.malloc_trim, args=(0,), name="csp-trim", daemon=True).start()
    return True
