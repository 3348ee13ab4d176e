"""How many connections one server process can hold, and what it logs when it runs out.

Why: every accepted socket is a file descriptor, and all transports share the process's
``RLIMIT_NOFILE``. At ``ulimit -n 1024``, 1,100 idle token-less sockets took every descriptor:
no transport could accept a robot, and asyncio wrote 845,300 ``socket.accept() out of system
resource`` lines (184 MB) in 20 s. So each TCP transport gets a share of the descriptors that
leaves room for the model, the logs and Zenoh (:func:`connection_cap`), idle or half-sent
connections are closed after a timeout (the transports' options), and accept errors are
logged at most once per interval with the count they stand for (:class:`RateLimitFilter`).
"""

from __future__ import annotations

import logging
import resource

from csp_core.ratelimit import RateLimitedLog

__all__ = ["RESERVED_FDS", "RateLimitFilter", "connection_cap", "install_log_limits", "raise_nofile"]

#: Descriptors kept out of the transports' shares: onnxruntime, logs, the recorder, Zenoh's
#: sockets, pipes. A server with every transport on holds ~60 with no client connected.
RESERVED_FDS = 128

#: Log lines an outsider can trigger at any rate, by the logger that writes them: asyncio's
#: accept loop when descriptors run out, uvicorn's per-request warnings.
_FLOODABLE = {
    "asyncio": ("socket.accept() out of system resource",),
    "uvicorn.error": ("Invalid HTTP request received", "Exceeded concurrency limit"),
}


def raise_nofile() -> int:
    """Raise the soft ``RLIMIT_NOFILE`` to the hard limit where allowed; returns the soft limit."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 20)
    if soft != resource.RLIM_INFINITY and soft < want:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            soft = want
        except (ValueError, OSError):  # a container may forbid it: keep what we have
            pass
    return soft if soft != resource.RLIM_INFINITY else 1 << 20


def connection_cap(nofile: int, transports: int, reserved: int = RESERVED_FDS) -> int:
    """Connections each of ``transports`` TCP listeners may hold so that together they stay
    below ``nofile`` descriptors with ``reserved`` left over (at least 8 each)."""
    if transports < 1:
        raise ValueError("transports must be >= 1")
    return max(8, (nofile - reserved) // transports)


class RateLimitFilter(logging.Filter):
    """Lets through at most one record per interval for each of a logger's floodable messages.

    A suppressed message is counted and the next line that gets through says how many it
    stands for (the counting is :class:`~csp_core.ratelimit.RateLimitedLog`'s); the line is
    the message's first line only, without the traceback asyncio attaches to each one.
    """

    def __init__(self, logger: logging.Logger, prefixes: tuple[str, ...], interval_s: float = 10.0) -> None:
        super().__init__()
        self.prefixes = prefixes
        self._log = RateLimitedLog(logger, interval_s)
        self._inside = False

    def filter(self, record: logging.LogRecord) -> bool:
        if self._inside:  # our own summary line, logged through the same logger
            return True
        text = record.getMessage()
        for prefix in self.prefixes:
            if text.startswith(prefix):
                self._inside = True
                try:
                    self._log.warning(prefix, "%s", text.splitlines()[0])
                finally:
                    self._inside = False
                return False
        return True


def install_log_limits(interval_s: float = 10.0) -> list[RateLimitFilter]:
    """Install :class:`RateLimitFilter` on each floodable logger once per process."""
    installed = []
    for name, prefixes in _FLOODABLE.items():
        logger = logging.getLogger(name)
        if any(isinstance(f, RateLimitFilter) for f in logger.filters):
            continue
        f = RateLimitFilter(logger, prefixes, interval_s)
        logger.addFilter(f)
        installed.append(f)
    return installed
