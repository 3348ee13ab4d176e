"""Failover as a link decorator: several equivalent servers, one in use, the next when it goes down.

``csp-client --server grpc://a:50051,grpc://b:50051`` (or a list of ``zenoh://`` URLs, or
both kinds mixed) runs ``Mailbox(FailoverLink([link_a, link_b]))``. :class:`FailoverLink` is
a :class:`~csp_client.link.Link` like any other, so the mailbox, the fault decorator and the
loop above it do not know there is more than one server:

* ``open`` tries the links in order until one opens (each for at most ``open_timeout_s``,
  cycling through the list until the caller's timeout), and that link's spec is the run's;
* when the link in use reports itself down (a killed server at once, a hung one within its
  link timeout, see :class:`~csp_client.link.Liveness`), the failover thread reports the
  link down upward, then opens the next link in the list (wrapping around, so the failed
  server is tried again last), each attempt bounded by ``open_timeout_s``, until one is up;
  the old one is closed once the new one is in use. A server whose policy shape (chunk
  length, control rate, action layout, observation fields:
  :func:`~csp_client.link.policy_shape_change`) differs from the first one's is skipped;
* every link carries the same session id, so the next server takes the session over: the
  mailbox sends the current observation as soon as the link is up and the episode goes on
  (the loop had already dropped its plan and decelerated when the link went down).

Only the link in use is heard: its replies and state changes go up, a closed one's are
ignored. :attr:`FailoverLink.failovers` counts the switches that found a server (the run
summary's ``failovers``); :attr:`FailoverLink.switches` records each one's duration, from
the link going down to the next one being up.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

from .link import Link, LinkError, LinkEvents, policy_shape_change
from .messages import PolicySpec, Reply, Request
from .threads import start_thread

__all__ = ["FailoverLink", "Switch"]

log = logging.getLogger("csp_client.failover")


@dataclass(frozen=True)
class Switch:
    """One failover: from which link to which, and how long the link was down."""

    from_name: str
    to_name: str
    down_s: float


class _Tap:
    """The events one inner link reports to; forwards only while its link is the one in use."""

    def __init__(self, owner: FailoverLink, index: int) -> None:
        self.owner = owner
        self.index = index

    def _live(self) -> bool:
        return self.owner._active == self.index

    def deliver(self, reply: Reply) -> None:
        events = self.owner._events
        if events is not None and self._live():
            events.deliver(reply)

    def link_up(self) -> None:
        if self._live():
            self.owner._inner_up()

    def link_down(self) -> None:
        if self._live():
            self.owner._inner_down()

    def unverified(self, what: str) -> None:
        events = self.owner._events
        if events is not None:
            events.unverified(what)


def _name(link: Link) -> str:
    return str(getattr(link, "target", None) or getattr(link, "endpoint", None) or type(link).__name__)


class FailoverLink:
    """Use ``links[0]``, or the next that answers when the one in use is down (see module doc).

    Args:
        links: links to equivalent servers, in order of preference, none opened yet.
        open_timeout_s: the longest one attempt to open a link may take during a failover
            (the client passes its link timeout).
        names: how the logs name each link (default: its target or endpoint).
    """

    #: The longest the failover waits for a thread of its own: a link's background close
    #: before that link is opened again, and the failover thread when ``close`` is called
    #: (a close or an open that hangs must not hang the robot's client).
    JOIN_S = 5.0
    #: The pause after a whole round of servers failed, before the next round: servers that
    #: refuse at once (a Zenoh session with nobody there) must not make the client spin a core.
    ROUND_PAUSE_S = 0.05

    def __init__(
        self, links: Sequence[Link], *, open_timeout_s: float = 1.0, names: Sequence[str] | None = None
    ) -> None:
        if not links:
            raise ValueError("FailoverLink needs at least one link")
        self.links = list(links)
        self.names = list(names) if names is not None else [_name(link) for link in self.links]
        self.open_timeout_s = float(open_timeout_s)
        self.spec: PolicySpec | None = None
        self.failovers = 0
        self.switches: list[Switch] = []
        self._events: LinkEvents | None = None
        self._taps = [_Tap(self, i) for i in range(len(self.links))]
        self._active: int | None = None
        self._cv = threading.Condition()
        self._down_since: float | None = None
        self._closed = False
        self._worker: threading.Thread | None = None
        self._closing: dict[int, threading.Thread] = {}

    @property
    def active(self) -> str | None:
        """The name of the link in use (None while failing over)."""
        i = self._active
        return None if i is None else self.names[i]

    # -------------------------------------------------------------------- Link
    def open(self, events: LinkEvents, timeout_s: float) -> PolicySpec:
        self._events = events
        deadline = time.monotonic() + timeout_s
        errors: list[str] = []
        while True:
            for i in range(len(self.links)):
                left = deadline - time.monotonic()
                if left <= 0 and errors:
                    raise LinkError(f"no server answered: {'; '.join(errors[-len(self.links) :])}")
                spec = self._try(i, min(max(left, 0.05), max(self.open_timeout_s, 0.05)), errors)
                if spec is not None:
                    self.spec = spec
                    self._worker = start_thread(self._run, name="FailoverLink")
                    return spec
            left = deadline - time.monotonic()  # a whole round failed: pause, never spin
            if left > 0:
                time.sleep(min(self.ROUND_PAUSE_S, left))

    def send(self, request: Request) -> None:
        i = self._active
        if i is None:
            raise LinkError("failing over: no server in use")
        self.links[i].send(request)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        if self._worker is not None and self._worker is not threading.current_thread():
            self._worker.join(timeout=self.JOIN_S)
        i, self._active = self._active, None
        if i is not None:
            with contextlib.suppress(Exception):
                self.links[i].close()

    # -------------------------------------------------------- from the taps
    def _inner_up(self) -> None:
        with self._cv:
            self._down_since = None
        if self._events is not None:
            self._events.link_up()

    def _inner_down(self) -> None:
        with self._cv:
            if self._down_since is None:
                self._down_since = time.monotonic()
            self._cv.notify_all()
        if self._events is not None:
            self._events.link_down()

    # ------------------------------------------------------------- failover
    def _try(self, i: int, timeout_s: float, errors: list[str]) -> PolicySpec | None:
        """Open link ``i`` and make it the one in use; None (and why, in ``errors``) if it fails."""
        link = self.links[i]
        closing = self._closing.pop(i, None)
        if closing is not None:
            closing.join(timeout=self.JOIN_S)  # a link closed in the background is opened again
        self._active = i  # its tap may report while it opens
        try:
            spec = link.open(self._taps[i], timeout_s)
        except Exception as exc:
            self._active = None
            errors.append(f"{self.names[i]}: {exc}")
            return None
        change = "" if self.spec is None else policy_shape_change(self.spec, spec)
        if change:
            self._active = None
            errors.append(f"{self.names[i]}: serves a different policy shape ({change})")
            log.warning("failover: %s serves another policy shape (%s); skipped", self.names[i], change)
            with contextlib.suppress(Exception):
                link.close()
            return None
        return spec

    def _run(self) -> None:
        """Wait for the link in use to go down, then move to the next one that opens."""
        while True:
            with self._cv:
                while not self._closed and self._down_since is None:
                    self._cv.wait()
                if self._closed:
                    return
                since = self._down_since
            self._fail_over(since)

    def _fail_over(self, since: float) -> None:
        old = self._active
        with self._cv:
            self._down_since = None  # from now on, a down report is the next link's
        if old is None:
            return
        self._active = None  # the old link's reports are ignored from now on
        closer = start_thread(self._close_quietly, name="FailoverLink-close", args=(self.links[old],))
        # ^ in the background: the next server should not wait for it
        self._closing[old] = closer
        n, errors = len(self.links), []
        k = 1
        while not self._closed:
            i = (old + k) % n
            k += 1
            if self._try(i, self.open_timeout_s, errors) is not None:
                down = time.monotonic() - since
                self.failovers += 1
                self.switches.append(Switch(self.names[old], self.names[i], down))
                log.warning("failover: %s -> %s after %.2f s down", self.names[old], self.names[i], down)
                if self._events is not None:
                    self._events.link_up()
                return
            if k > n:  # a whole round failed: try again, without spinning
                time.sleep(self.ROUND_PAUSE_S)

    @staticmethod
    def _close_quietly(link: Link) -> None:
        with contextlib.suppress(Exception):
            link.close()
