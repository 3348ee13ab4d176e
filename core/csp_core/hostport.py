"""``HOST:PORT`` text, parsed and written one way for every part (server flags, client URLs).

``127.0.0.1:50051``, ``localhost:0``, ``[::1]:50051`` (IPv6 in brackets, as in URLs). The
server binds port 0 to mean "any free port", so whether 0 is allowed is the caller's choice;
a client connecting somewhere needs a real port. Errors are :class:`ValueError` naming
``what`` (a flag, a URL) so each CLI can turn them into its own usage error.
"""

from __future__ import annotations

__all__ = ["format_hostport", "parse_hostport"]


def parse_hostport(text: str, what: str = "address", *, allow_port_zero: bool = False) -> tuple[str, int]:
    """``"[::1]:50051"`` -> ``("::1", 50051)``; ValueError when it is not ``HOST:PORT``."""
    t = text.strip()
    if t.startswith("["):
        host, sep, port_text = t[1:].partition("]:")
    else:
        host, sep, port_text = t.rpartition(":")
    if not sep or not host or not port_text:
        raise ValueError(f"{what} must be HOST:PORT, got {text!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"{what} has a non-numeric port {port_text!r}") from None
    low = 0 if allow_port_zero else 1
    if not low <= port <= 65535:
        raise ValueError(f"{what} has port {port} outside {low}..65535")
    return host, port


def format_hostport(host: str, port: int) -> str:
    """The inverse of :func:`parse_hostport`: IPv6 hosts get their brackets back."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
