"""Is anything listening there? A server address checked in well under 2 s, with the reason.

Why: a gRPC client asked to wait for a server (``wait_for_ready``) says nothing until its
deadline (``csp-client``: 15 s of silence, then ``DEADLINE_EXCEEDED``), whatever the cause:
nothing listening, a typo in the host, a firewall. A plain TCP connect answers at once
(``connection refused``, ``Name or service not known``) or not at all (a dropped SYN:
``timed out``). So the commands that connect somewhere probe the address first and name it
with the reason and a hint, then leave the waiting for a server that is up but still loading
its model to the transport.

A refused connection is tried again every :data:`RETRY_S` until ``within_s`` (a server being
restarted binds its port again quickly); a name that does not resolve is final at once.
Only TCP transports can be probed (gRPC; Zenoh over tcp, tls, ws); UDP ones (Zenoh udp,
quic) are left to the transport.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

__all__ = ["RETRY_S", "WITHIN_S", "Endpoint", "probe", "unreachable", "unreachable_message"]

#: How long an address may take to accept a connection before it is reported (the whole check).
WITHIN_S = 1.0
#: Pause between two tries of a refused address.
RETRY_S = 0.1


@dataclass(frozen=True)
class Endpoint:
    """One address to check: ``url`` as the user wrote it, the TCP ``host`` and ``port``."""

    url: str
    host: str
    port: int

    @property
    def address(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


def probe(host: str, port: int, timeout_s: float) -> str | None:
    """None when ``host:port`` accepts a TCP connection within ``timeout_s``, else why not
    (``connection refused``, ``timed out``, the resolver's message)."""
    try:
        with socket.create_connection((host, port), timeout=max(timeout_s, 1e-3)):
            return None
    except socket.gaierror as exc:
        return f"cannot resolve {host!r}: {exc.strerror or exc}"
    except TimeoutError:
        return f"no answer within {timeout_s:.1f} s"
    except OSError as exc:
        return (exc.strerror or type(exc).__name__).lower()


def unreachable(
    endpoints: Sequence[Endpoint],
    *,
    within_s: float = WITHIN_S,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> dict[str, str]:
    """``{url: why}`` for every endpoint that did not accept a connection within ``within_s``
    (all of them checked in the same window; empty when all are reachable)."""
    deadline = clock() + within_s
    pending = {e.url: e for e in endpoints}
    why: dict[str, str] = {}
    while pending:
        for url, e in list(pending.items()):
            reason = probe(e.host, e.port, deadline - clock())
            if reason is None:
                why.pop(url, None)
                del pending[url]
                continue
            why[url] = reason
            if reason.startswith("cannot resolve") or reason.startswith("no answer"):
                del pending[url]  # final: retrying will not change a name or a silent host
        if not pending or clock() + RETRY_S >= deadline:
            break
        sleep(RETRY_S)
    return why


def unreachable_message(why: dict[str, str], endpoints: Sequence[Endpoint], hint: str) -> str:
    """``no csp-server answers at 127.0.0.1:50051 (connection refused); <hint>``, every
    unreachable endpoint named."""
    by_url = {e.url: e for e in endpoints}
    where = ", ".join(f"{by_url[u].address} ({r})" for u, r in why.items())
    return f"no csp-server answers at {where}; {hint}"
