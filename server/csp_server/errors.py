"""The one error type transports translate to their own status (gRPC code, HTTP status, frame).

Codes are gRPC status names because gRPC has the richest set and the other transports map
onto it: INVALID_ARGUMENT -> HTTP 400 / an error frame, UNAUTHENTICATED -> 401, ...
"""

from __future__ import annotations

from csp_core.contract import InstructionError
from csp_protos.codec import CodecError

__all__ = ["HTTP_STATUS", "MAX_ECHO", "ServeError", "as_serve_error", "cap"]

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
