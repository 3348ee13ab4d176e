"""The one error type transports translate to their own status (gRPC code, HTTP status, frame).

Codes are gRPC status names because gRPC has the richest set and the other transports map
onto it: INVALID_ARGUMENT -> HTTP 400 / an error frame, UNAUTHENTICATED -> 401, ...
"""

from __future__ import annotations

import logging
import time

from csp_core.contract import InstructionError
from csp_protos.codec import CodecError

__all__ = ["HTTP_STATUS", "MAX_ECHO", "RateLimitedLog", "ServeError", "as_serve_error", "cap"]

HTTP_STATUS = {
    "INVALID_ARGUMENT": 400,
    "UNAUTHENTICATED": 401,
    "PERMISSION_DENIED": 403,
    "NOT_FOUND": 404,
    "RESOURCE_EXHAUSTED": 429,
    "DEADLINE_EXCEEDED": 504,
    "UNAVAILABLE": 503,
    "OUT_OF_RANGE": 400,
    "CANCELLED": 499,
    "INTERNAL": 500,
}


#: Longest message or field name an error carries back: a bad value is quoted, not echoed in
#: full (an 8 MiB prompt must not come back as an 8 MiB error, nor overflow gRPC metadata).
MAX_ECHO = 200


def cap(text: str, limit: int = MAX_ECHO) -> str:
    """``text`` cut to ``limit`` characters, saying how long it was."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


class ServeError(Exception):
    """A request the server will not (or could not) answer with a chunk."""

    def __init__(self, code: str, message: str, field: str = "") -> None:
        message, field = cap(message, 2 * MAX_ECHO), cap(field)
        super().__init__(f"{field}: {message}" if field else message)
        self.code = code
        self.field = field
        self.detail = message


def as_serve_error(exc: BaseException) -> ServeError:
    """Any exception -> ServeError; unexpected ones become INTERNAL without leaking details."""
    if isinstance(exc, ServeError):
        return exc
    if isinstance(exc, CodecError):
        return ServeError(exc.code, exc.detail, exc.field)
    if isinstance(exc, InstructionError):
        return ServeError("INVALID_ARGUMENT", exc.detail, exc.field)
    return ServeError("INTERNAL", f"internal error ({type(exc).__name__})")


class RateLimitedLog:
    """At most one log line per ``interval_s`` for a kind of event, with the count it stands for.

    Malformed requests come from outside at any rate; one line per request would let a
    client fill the disk (a 691-byte traceback per call was measured).
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, kind: str, message: str, *args: object) -> bool:
        now = time.monotonic()
        last = self._last.get(kind)
        if last is not None and now - last < self.interval_s:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return False
        self._last[kind] = now
        n = self._suppressed.pop(kind, 0)
        suffix = f" (and {n} more like it in the last {self.interval_s:g} s)" if n else ""
        self.logger.warning(message + suffix, *args)
        return True
