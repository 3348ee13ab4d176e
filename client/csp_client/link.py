"""A link to a policy server: the small interface that gRPC, Zenoh and the in-process policy implement.

A link only moves messages. It is told ``send(request)`` (on the mailbox's sender thread,
never the control thread) and tells its :class:`LinkEvents` what happens on the other side:
a reply arrived, the link went down, it came back. It keeps no request ids, no send times,
no outbox and no connection flag for anyone else: all of that is the
:class:`~csp_client.mailbox.Mailbox`'s, tracked once.

Behaviour is added by wrapping, as openpi wraps a policy in ``ActionChunkBroker``: a
decorator is a link whose ``open`` hands *itself* (or a small proxy) to the inner link as
its events, so it sees every reply and state change on the way up and every request on the
way down (:class:`csp_client.faults.FaultyLink` adds latency, jitter, loss and partitions
that way; :class:`csp_client.failover.FailoverLink` moves between servers). A decorator
keeps the link it wraps as ``inner`` (:func:`chain` walks them).

Network links also keep a :class:`Liveness`: a server that is killed or hangs, or stops
answering, is reported down within the link timeout, whatever the transport's keepalive.
A link that cannot authenticate a reply (Zenoh with a token) drops it and tells
``events.unverified``.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Iterator
from typing import Protocol, runtime_checkable

from .messages import PolicySpec, Reply, Request

__all__ = [
    "Backoff",
    "Link",
    "LinkError",
    "LinkEvents",
    "Liveness",
    "chain",
    "policy_shape_change",
    "same_policy_shape",
]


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

    def unverified(self, what: str) -> None:
        """A reply arrived that failed authentication; it was not delivered (counted, logged)."""
        ...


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

    def close(self) -> None:
        """Stop reporting and release the connection; ``open`` may be called again afterwards."""
        ...


def chain(link: Link) -> Iterator[Link]:
    """``link``, then the links it decorates (each decorator's ``inner``), outermost first."""
    seen: Link | None = link
    while seen is not None:
        yield seen
        seen = getattr(seen, "inner", None)


def policy_shape_change(a: PolicySpec, b: PolicySpec) -> str:
    """What differs between a run's spec ``a`` and a server's new spec ``b`` that stops ``b``
    taking the episode over ("" when nothing does): the chunk length and control rate (the
    plan and the loop's clock), the action layout (its size, names and gripper dims: what each
    number the robot is sent means) and the observation fields (keys, shapes and dtypes, in
    order: every observation the robot builds)."""
    for name in ("chunk", "control_hz", "action_dim", "action_names", "gripper_dims"):
        old, new = getattr(a, name), getattr(b, name)
        if old != new:
            return f"{name} {old} -> {new}"
    if a.observation != b.observation:
        fields = [(f.key, f.shape, f.dtype) for f in b.observation]
        return f"observation {[(f.key, f.shape, f.dtype) for f in a.observation]} -> {fields}"
    return ""


def same_policy_shape(a: PolicySpec, b: PolicySpec) -> bool:
    """Whether a server's new spec can take over an episode run on ``a``
    (see :func:`policy_shape_change`)."""
    return not policy_shape_change(a, b)


class Liveness:
    """When the server was last heard from: probe it when quiet, call it hung when silent.

    Why: a server that hangs (stopped, deadlocked, its host frozen) keeps its TCP connection
    open, so no error ever arrives, and gRPC's keepalive may not ping more often than every
    5 s (the server's minimum). So each network link calls :meth:`heard` on every message
    from the server, sends a cheap request of its own (a probe) whenever :meth:`probe_due`
    says so (the server was quiet for ``probe_s``), and reports itself down when
    :meth:`silent` (nothing for ``silence_s``, probes included). A server that is merely
    busy computing a slow chunk still answers the probes, so it is not called hung; a hung
    one is found within ``silence_s`` of its last message. ``silence_s <= 0`` turns it off.
    """

    def __init__(self, silence_s: float = 1.0, probe_s: float | None = None) -> None:
        self.silence_s = float(silence_s)
        self.probe_s = float(probe_s) if probe_s is not None else max(0.02, min(0.25, self.silence_s / 4))
        self.restart()

    def restart(self) -> None:
        """A new connection: count the silence from now."""
        self._heard = time.monotonic()
        self._probed = -math.inf

    def heard(self) -> None:
        self._heard = time.monotonic()

    @property
    def last_heard(self) -> float:
        return self._heard

    def probe_due(self, now: float) -> bool:
        """True (once per ``probe_s``) while the server has been quiet for ``probe_s``."""
        if self.silence_s <= 0 or now - self._heard < self.probe_s or now - self._probed < self.probe_s:
            return False
        self._probed = now
        return True

    def silent(self, now: float) -> bool:
        return self.silence_s > 0 and now - self._heard > self.silence_s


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
