"""The one error type transports translate to their own status (gRPC code, HTTP status, frame).

Codes are gRPC status names because gRPC has the richest set and the other transports map
onto it: INVALID_ARGUMENT -> HTTP 400 / an error frame, UNAUTHENTICATED -> 401, ...
"""

from __future__ import annotations

from csp_core.contract import InstructionError
from csp_protos.codec import CodecError

__all__ = ["HTTP_STATUS", "ServeError", "as_serve_error"]

HTTP_STATUS = {
    "INVALID_ARGUMENT": 400,
    "UNAUTHENTICATED": 401,
    "PERMISSION_DENIED": 403,
    "NOT_FOUND": 404,
    "RESOURCE_EXHAUSTED": 429,
    "DEADLINE_EXCEEDED": 504,
    "UNAVAILABLE": 503,
    "CANCELLED": 499,
    "INTERNAL": 500,
}


class ServeError(Exception):
    """A request the server will not (or could not) answer with a chunk."""

    def __init__(self, code: str, message: str, field: str = "") -> None:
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
