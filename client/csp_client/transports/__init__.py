"""The links: in-process (tests, benchmarks), gRPC and Zenoh (the wire, docs/interfaces.md §5).

:func:`csp_client.transports.factory.open_link` maps a ``--server`` URL to one of them; the
network links are imported lazily so the client starts without grpcio or zenoh when only
the in-process one is used.
"""

from __future__ import annotations

from .urls import ServerURL, parse_server_url

__all__ = ["ServerURL", "parse_server_url"]
