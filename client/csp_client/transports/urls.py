"""``--server`` URLs (docs/interfaces.md §2): ``grpc://HOST:PORT``, ``zenoh://tcp/HOST:PORT``.

``fake://`` (the client's own extension) selects the in-process policy that tests, the
benchmark and the demo use when no server is running; it is never a network address.
``HOST:PORT`` is read by :func:`csp_core.hostport.parse_hostport`, the server's parser too.
"""

from __future__ import annotations

from dataclasses import dataclass

from csp_core.hostport import format_hostport, parse_hostport

__all__ = ["ServerURL", "parse_server_url"]


@dataclass(frozen=True)
class ServerURL:
    scheme: str  # "grpc" | "zenoh" | "fake"
    host: str = ""
    port: int = 0
    #: Zenoh endpoint in Zenoh's own syntax, e.g. ``tcp/127.0.0.1:7447``.
    endpoint: str = ""
    #: For ``fake://NAME``: which fake policy.
    name: str = ""

    @property
    def target(self) -> str:
        """``HOST:PORT`` (gRPC target string)."""
        return format_hostport(self.host, self.port)


def parse_server_url(url: str) -> ServerURL:
    """Parse a ``--server`` value; ValueError with the accepted forms otherwise."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        raise ValueError(f"server URL {url!r} needs a scheme: grpc://HOST:PORT or zenoh://tcp/HOST:PORT")
    scheme = scheme.lower()
    rest = rest.rstrip("/")
    what = f"server URL {url!r}"
    if scheme == "grpc":
        host, port = parse_hostport(rest, what)
        return ServerURL("grpc", host, port)
    if scheme == "zenoh":
        proto, slash, addr = rest.partition("/")
        if not slash or proto not in ("tcp", "udp", "tls", "quic", "ws"):
            raise ValueError(f"server URL {url!r} must look like zenoh://tcp/HOST:PORT")
        host, port = parse_hostport(addr, what)
        return ServerURL("zenoh", host, port, endpoint=f"{proto}/{addr}")
    if scheme == "fake":
        return ServerURL("fake", name=rest or "auto")
    raise ValueError(
        f"server URL {url!r}: unknown scheme {scheme!r} (use grpc://HOST:PORT or zenoh://tcp/HOST:PORT)"
    )
