"""Concrete transports: in-process (tests, benchmarks), gRPC and Zenoh (the wire, §5).

:func:`csp_client.transports.open_transport` maps a ``--server`` URL to one of them; the
network transports are imported lazily so the client starts without grpcio or zenoh when
only the in-process one is used.
"""

from __future__ import annotations

from .urls import ServerURL, parse_server_url

__all__ = ["ServerURL", "parse_server_url"]
