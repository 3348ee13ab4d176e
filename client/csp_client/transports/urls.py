"""``--server`` URLs (CONTRACTS §2): ``grpc://HOST:PORT``, ``zenoh://tcp/HOST:PORT``.

``fake://`` (the client's own extension) selects the in-process policy that tests, the
benchmark and the demo use when no server is running; it is never a network address.
"""

from __future__ import annotations

from dataclasses import dataclass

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
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"


def _host_port(text: str, url: str) -> tuple[str, int]:
    if text.startswith("["):
        host, _, rest = text[1:].partition("]")
        port_text = rest[1:] if rest.startswith(":") else ""
    else:
        host, _, port_text = text.rpartition(":")
    if not host or not port_text:
        raise ValueError(f"server URL {url!r} must name HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"server URL {url!r} has a non-numeric port {port_text!r}") from None
    if not 0 < port < 65536:
        raise ValueError(f"server URL {url!r} has port {port} outside 1..65535")
    return host, port


def parse_server_url(url: str) -> ServerURL:
    """Parse a ``--server`` value; ValueError with the accepted forms otherwise."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        raise ValueError(f"server URL {url!r} needs a scheme: grpc://HOST:PORT or zenoh://tcp/HOST:PORT")
    scheme = scheme.lower()
    rest = rest.rstrip("/")
    if scheme == "grpc":
        host, port = _host_port(rest, url)
        return ServerURL("grpc", host, port)
    if scheme == "zenoh":
        proto, slash, addr = rest.partition("/")
        if not slash or proto not in ("tcp", "udp", "tls", "quic", "ws"):
            raise ValueError(f"server URL {url!r} must look like zenoh://tcp/HOST:PORT")
        host, port = _host_port(addr, url)
        return ServerURL("zenoh", host, port, endpoint=f"{proto}/{addr}")
    if scheme == "fake":
        return ServerURL("fake", name=rest or "auto")
    raise ValueError(
        f"server URL {url!r}: unknown scheme {scheme!r} (use grpc://HOST:PORT or zenoh://tcp/HOST:PORT)"
    )
