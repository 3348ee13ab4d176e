"""A link to a policy server: the small interface that gRPC, Zenoh and the in-process policy implement.

A link only moves messages. It is told ``send(request)`` (on the mailbox's sender thread,
never the control thread) and tells its :class:`LinkEvents` what happens on the other side:
a reply arrived, the link went down, it came back. It keeps no request ids, no send times,
no outbox and no connection flag for anyone else: all of that is the
:class:`~csp_client.mailbox.Mailbox`'s, tracked once.

Behaviour is added by wrapping, as openpi wraps a policy in ``ActionChunkBroker``: a
decorator is a link whose ``open`` hands *itself* to the inner link as its events, so it
sees every reply and state change on the way up and every request on the way down
(:class:`csp_client.faults.FaultyLink` adds latency, jitter, loss and partitions that way).
"""

from __future__ import annotations

import random
from typing import Protocol, runtime_checkable

from .messages import PolicySpec, Reply, Request

__all__ = ["Backoff", "Link", "LinkError", "LinkEvents"]


class LinkError(RuntimeError):
    """The server cannot be reached, or answered something unusable (the link is down)."""


@runtime_checkable
class LinkEvents(Protocol):
    """What a link reports, from whatever thread it learns it on; all calls are idempotent."""

    def deliver(self, reply: Reply) -> None:
        """A reply (chunk or per-observation error) arrived."""
        ...

    def link_up(self) -> None: ...

    def link_down(self) -> None: ...


@runtime_checkable
class Link(Protocol):
    """One way to reach a policy server."""

    def open(self, events: LinkEvents, timeout_s: float) -> PolicySpec:
        """Connect, fetch the spec, and report to ``events`` from now on (blocking)."""
        ...

    def send(self, request: Request) -> None:
        """Put one request on the wire. May block (it runs on the mailbox's sender thread).

        Raise :class:`LinkError` when the link is down (the request is lost and the mailbox
        marks the link down); any other exception means this request could not be encoded,
        which the mailbox answers with a :class:`~csp_client.messages.ReplyError`.
        """
        ...

    def close(self) -> None: ...


class Backoff:
    """Exponential backoff with full jitter (so many clients do not reconnect in step)."""

    def __init__(self, initial_s: float = 0.05, max_s: float = 2.0, seed: int | None = None) -> None:
        self.initial_s = initial_s
        self.max_s = max_s
        self._n = 0
        self._rng = random.Random(seed)

    def next(self) -> float:
        cap = min(self.max_s, self.initial_s * (2.0**self._n))
        self._n += 1
        return cap * (0.5 + 0.5 * self._rng.random())

    def reset(self) -> None:
        self._n = 0
