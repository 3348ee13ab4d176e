"""The mailbox between the control loop and a link: the one place that tracks requests.

The control thread must never block on the network, so it only ever calls two things, both
O(1): :meth:`Mailbox.request` puts an observation in a single slot and returns its
:class:`~csp_client.messages.Ticket` at once, and :meth:`Mailbox.poll` pops a received reply
or returns None. A sender thread takes the slot and calls ``link.send`` (encoding and
network I/O happen there); the link reports replies and its state through the mailbox's
:class:`~csp_client.link.LinkEvents` methods, on its own threads.

What the mailbox tracks, and nothing else does:

* the slot: the latest observation not yet sent. A newer one replaces it (a stale
  observation is worth nothing), counted in ``stats.replaced_unsent``;
* the pending requests: request id -> :class:`Ticket` (its tick and send time), the only
  record of when a request was sent; each reply is stamped with its ticket and arrival time.
  A request unanswered for ``pending_s`` is forgotten (``stats.expired``): on a lossy link
  lost requests would otherwise pile up until the ``MAX_PENDING`` bound, which then forgets
  the oldest (``stats.evicted``), so the newest requests are always the ones answerable;
* the link's state: up or down, with disconnect / reconnect counts. While the link is down
  nothing is sent; an observation that waited through the outage and is older than
  ``stale_s`` when the link comes back is dropped rather than sent late.

What it refuses: a chunk whose request id is not pending (never asked for, or already
answered with its FINAL chunk or an error) is dropped and counted in ``stats.unmatched``,
so an old chunk replayed, or one injected for a request that does not exist, is never
executed; replies a link could not authenticate are counted in ``stats.unverified``. Both
are logged at most once per 10 s per kind, the next line saying how many it stands for
(:class:`csp_core.ratelimit.RateLimitedLog`, the server's too). Request ids start at a
random point per mailbox, so a chunk recorded in an earlier run matches nothing in this one.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from csp_core.ratelimit import RateLimitedLog

from .link import Link, LinkError
from .messages import Chunk, PolicySpec, Reply, ReplyError, Request, Stage, Ticket
from .threads import start_thread

__all__ = ["Mailbox", "MailboxStats"]

log = logging.getLogger("csp_client.mailbox")


@dataclass
class MailboxStats:
    requests: int = 0
    sent: int = 0
    replaced_unsent: int = 0
    stale_unsent: int = 0  # dropped at a reconnect: older than stale_s
    not_encodable: int = 0  # the link could not encode it (answered with a ReplyError)
    chunks: int = 0
    errors: int = 0
    disconnects: int = 0
    reconnects: int = 0
    unverified: int = 0  # replies a link refused: they failed authentication
    unmatched: int = 0  # chunks for no pending request (never asked, answered, or forgotten)
    expired: int = 0  # pending requests forgotten unanswered after pending_s
    evicted: int = 0  # pending requests forgotten (the oldest) at MAX_PENDING


class Mailbox:
    """The control loop's side of a :class:`~csp_client.link.Link` (see module doc).

    Args:
        link: the link (possibly wrapped by decorators), not yet opened.
        stale_s: at a reconnect, an unsent observation older than this is dropped.
        pending_s: a request unanswered for this long is forgotten; a chunk for it arriving
            later is refused like any unmatched one (a chunk that late is worth nothing:
            the loop has long given it up, see ``ChunkScheduler.retry_after``).
    """

    #: At most this many requests are pending, whatever their age; the oldest is forgotten.
    MAX_PENDING = 256

    def __init__(self, link: Link, *, stale_s: float = 0.5, pending_s: float = 10.0) -> None:
        if not (pending_s > 0 and math.isfinite(pending_s)):
            raise ValueError(f"pending_s must be a positive number of seconds, got {pending_s}")
        self.link = link
        self.stale_s = float(stale_s)
        self.pending_s = float(pending_s)
        self.spec: PolicySpec | None = None
        self.stats = MailboxStats()
        self._cv = threading.Condition()  # guards everything below
        self._slot: Request | None = None
        self._pending: collections.OrderedDict[int, Ticket] = collections.OrderedDict()
        self._next_id = 1 + secrets.randbits(48)  # see the module doc: replays from other runs
        self._warn = RateLimitedLog(log, 10.0)
        self._up = False
        self._closed = False
        self._inbox: collections.deque[Reply] = collections.deque()
        self._sender: threading.Thread | None = None

    # ------------------------------------------------------------- control thread
    def connect(self, timeout_s: float = 10.0) -> PolicySpec:
        """Open the link and return the policy spec (blocking; before the loop starts)."""
        with self._cv:
            self._up = True  # a link that fails while opening reports down through us
        spec = self.link.open(self, timeout_s)
        self.spec = spec
        if self._sender is None:
            self._sender = start_thread(self._send_loop, name="Mailbox-send")
        return spec

    def request(
        self,
        obs: Mapping[str, np.ndarray],
        tick: int,
        *,
        instruction: str = "",
        coarse_first: bool = False,
        images: Mapping[str, Any] | Callable[[], Mapping[str, Any]] | None = None,
    ) -> Ticket:
        """Queue an observation taken at ``tick``; never blocks. ``images``: see
        :class:`~csp_client.messages.Request` (encoded camera frames, or how to encode them)."""
        with self._cv:
            ticket = Ticket(self._next_id, int(tick), time.monotonic())
            self._next_id += 1
            if self._slot is not None:
                self.stats.replaced_unsent += 1
            self._slot = Request(ticket, obs, instruction, coarse_first, images)
            self.stats.requests += 1
            self._pending[ticket.request_id] = ticket
            self._forget_old(ticket.sent_at)
            self._cv.notify()
        return ticket

    def poll(self) -> Reply | None:
        """The next received reply, or None; never blocks."""
        try:
            return self._inbox.popleft()
        except IndexError:
            return None

    @property
    def connected(self) -> bool:
        return self._up and not self._closed

    def close(self) -> None:
        with self._cv:
            if self._closed:
                return
            self._closed = True
            self._cv.notify_all()
        with contextlib.suppress(Exception):
            self.link.close()
        if self._sender is not None and self._sender is not threading.current_thread():
            self._sender.join(timeout=2.0)

    def __enter__(self) -> Mailbox:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _forget_old(self, now: float) -> None:
        """Forget pending requests older than ``pending_s``, then the oldest past
        ``MAX_PENDING`` (under ``_cv``). The dict is in request order, which is ticket time
        order, so only its head is ever looked at: O(1) per forgotten request."""
        pending = self._pending
        while pending:
            rid, ticket = next(iter(pending.items()))
            if now - ticket.sent_at <= self.pending_s:
                break
            del pending[rid]
            self.stats.expired += 1
        while len(pending) > self.MAX_PENDING:
            pending.popitem(last=False)
            self.stats.evicted += 1

    # --------------------------------------------------- LinkEvents (link threads)
    def deliver(self, reply: Reply) -> None:
        """Stamp a reply with its arrival time and its request's ticket, then queue it.

        A chunk whose request is not pending is refused (see the module doc). A FINAL chunk
        or a trusted error completes its request: anything for it after that is refused.
        """
        now = time.monotonic()
        with self._cv:
            self._forget_old(now)
            rid = reply.request_id
            ticket = self._pending.get(rid)
            if isinstance(reply, Chunk):
                if ticket is None:
                    self.stats.unmatched += 1
                    unmatched = True
                else:
                    unmatched = False
                    self.stats.chunks += 1
                    if reply.stage != Stage.COARSE:
                        del self._pending[rid]
            else:
                unmatched = False
                self.stats.errors += 1
                if ticket is not None and reply.trusted:
                    del self._pending[rid]
        if unmatched:
            self._warn.warning(
                "unmatched", "refused a chunk for request %s, which is not pending (a replay?)", rid
            )
            return
        reply.received_at = now
        if isinstance(reply, Chunk):
            reply.ticket = ticket
        self._inbox.append(reply)

    def unverified(self, what: str) -> None:
        with self._cv:
            self.stats.unverified += 1
        self._warn.warning("unverified", "refused an unauthenticated reply: %s", what)

    def link_up(self) -> None:
        with self._cv:
            if self._up:
                return
            self._up = True
            self.stats.reconnects += 1
            slot = self._slot
            if slot is not None and time.monotonic() - slot.ticket.sent_at > self.stale_s:
                self._slot = None
                self.stats.stale_unsent += 1
            self._cv.notify_all()

    def link_down(self) -> None:
        with self._cv:
            if self._up:
                self._up = False
                self.stats.disconnects += 1

    # -------------------------------------------------------------- sender thread
    def _take(self) -> Request | None:
        """The slot's request once the link is up, or None on close (or after 0.5 s)."""
        with self._cv:
            if not self._closed and (self._slot is None or not self._up):
                self._cv.wait(0.5)
            if self._closed or not self._up:
                return None
            req, self._slot = self._slot, None
            return req

    def _send_loop(self) -> None:
        while not self._closed:
            req = self._take()
            if req is None:
                continue
            try:
                self.link.send(req)
            except LinkError:
                self.link_down()
                continue
            except Exception as exc:  # this observation cannot be encoded: say so, like a server would
                self.stats.not_encodable += 1
                self.deliver(ReplyError.not_sent(req, exc))
                continue
            self.stats.sent += 1
