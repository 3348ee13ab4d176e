"""One log line per interval for events that outsiders can trigger at any rate.

Malformed requests reach the server, and forged or replayed replies reach a robot, at
whatever rate the sender likes; one line each would let anyone fill the disk (a 691-byte
traceback per call was measured on the server). Server and client both log through this.
"""

from __future__ import annotations

import logging
import threading
import time

__all__ = ["RateLimitedLog"]


class RateLimitedLog:
    """At most one log line per ``interval_s`` for a kind of event, with the count it stands for."""

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()  # callers are event loops and receive threads alike

    def warning(self, kind: str, message: str, *args: object) -> bool:
        """Log ``message % args`` unless ``kind`` was logged within the interval; True if logged."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(kind)
            if last is not None and now - last < self.interval_s:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return False
            self._last[kind] = now
            n = self._suppressed.pop(kind, 0)
        suffix = f" (and {n} more like it in the last {self.interval_s:g} s)" if n else ""
        self.logger.warning(message + suffix, *args)
        return True
