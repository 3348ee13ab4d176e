"""FailoverLink driven step by step (issue 24, the failover's mutation target): which server
comes next, what each attempt may take, what is closed and when, what reaches the mailbox.

The links here are scripted fakes whose every call is recorded: a server "dies" by reporting
itself down through the events ``open`` gave it, as the real links do (a killed gRPC stream,
a silent Zenoh peer). Nothing sleeps on a schedule; the failover's own thread is waited for
with a bounded poll.
"""

import dataclasses
import logging
import re
import threading
import time
import types

import numpy as np
import pytest

from csp_client import failover as failover_module
from csp_client.failover import FailoverLink, Switch
from csp_client.link import LinkError
from csp_client.mailbox import Mailbox
from csp_client.messages import Chunk
from csp_client.policies import fake_spec

SPEC = fake_spec(16, 50.0)
OTHER_SHAPE = dataclasses.replace(SPEC, chunk=8, split=4)


class Scripted:
    """A link that does what the test says; ``log`` (shared between links) records each call."""

    def __init__(self, name, log, *, spec=SPEC, alive=True):
        self.name, self.log, self.spec, self.alive = name, log, spec, alive
        self.events = None
        self.timeouts: list[float] = []
        self.fail_opens = 0  # the next n opens fail even while alive
        self.close_gate: threading.Event | None = None  # close() waits for it
        self.open_gate: threading.Event | None = None  # open() waits for it
        self.close_raises = False

    def open(self, events, timeout_s):
        self.log.append(("open", self.name))
        self.timeouts.append(timeout_s)
        if self.open_gate is not None:
            assert self.open_gate.wait(5.0)
        if not self.alive or self.fail_opens > 0:
            self.fail_opens -= 1
            raise LinkError(f"{self.name} refused")
        self.events = events
        return self.spec

    def send(self, request):
        if not self.alive:
            raise LinkError(f"{self.name} is down")
        self.log.append(("send", self.name))

    def close(self):
        self.log.append(("close", self.name))
        if self.close_gate is not None:
            assert self.close_gate.wait(5.0)
        self.log.append(("closed", self.name))
        if self.close_raises:
            raise RuntimeError(f"{self.name}: close failed")

    def die(self):
        self.alive = False
        self.events.link_down()


class Events:
    """What the failover reports upward (the mailbox's side)."""

    def __init__(self):
        self.seen: list[tuple] = []

    def deliver(self, reply):
        self.seen.append(("deliver", reply.request_id))

    def link_up(self):
        self.seen.append(("up",))

    def link_down(self):
        self.seen.append(("down",))

    def unverified(self, what):
        self.seen.append(("unverified", what))


def wait_for(cond, timeout=3.0):
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.002)
    return cond()


def links(*names, log=None):
    log = [] if log is None else log
    return [Scripted(n, log) for n in names], log


def opened(log):
    return [name for what, name in log if what == "open"]


def test_the_next_server_is_the_one_after_the_failed_one_and_the_failed_one_is_tried_last(caplog):
    (a, b, c), log = links("a", "b", "c")
    b.alive = False
    link = FailoverLink([a, b, c], names=["a", "b", "c"])
    events = Events()
    assert link.open(events, 2.0) is SPEC and link.active == "a" and opened(log) == ["a"]
    with caplog.at_level(logging.WARNING, logger="csp_client.failover"):
        a.die()
        assert wait_for(lambda: link.failovers == 1)
        assert opened(log) == ["a", "b", "c"] and link.active == "c"
        assert wait_for(lambda: ("closed", "a") in log)  # the failed link is closed
        a.alive = True
        c.die()  # after c the list wraps around to a
        assert wait_for(lambda: link.failovers == 2)
    assert opened(log) == ["a", "b", "c", "a"] and link.active == "a"
    assert [(s.from_name, s.to_name) for s in link.switches] == [("a", "c"), ("c", "a")]
    assert all(s.down_s >= 0 for s in link.switches) and isinstance(link.switches[0], Switch)
    assert events.seen == [("down",), ("up",), ("down",), ("up",)]
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and re.fullmatch(r"failover: a -> c after \d+\.\d\d s down", lines[0])
    assert re.fullmatch(r"failover: c -> a after \d+\.\d\d s down", lines[1])
    link.close()


def test_a_whole_round_that_fails_pauses_once_briefly_then_starts_again(monkeypatch):
    """No spinning on a list of dead servers, and no long pause either: the failover must find
    the next server within the link timeout."""
    (a, b, c), log = links("a", "b", "c")
    real_sleep = time.sleep

    def sleep(s):
        log.append(("sleep", s))
        real_sleep(s)

    monkeypatch.setattr(failover_module, "time", types.SimpleNamespace(monotonic=time.monotonic, sleep=sleep))
    link = FailoverLink([a, b, c], names=["a", "b", "c"])
    link.open(Events(), 2.0)
    b.fail_opens, c.alive = 1, False
    a.die()
    assert wait_for(lambda: link.failovers == 1)
    steps = [e[1] if e[0] == "open" else "sleep" for e in log if e[0] in ("open", "sleep")]
    assert steps == ["a", "b", "c", "a", "sleep", "b"] and link.active == "b"
    (pause,) = [s for what, s in log if what == "sleep"]
    assert 0 < pause <= 0.1
    link.close()


def test_each_attempt_is_bounded_by_open_timeout_and_by_what_is_left_of_the_callers_timeout():
    (a, b), _ = links("a", "b")
    a.alive = False
    link = FailoverLink([a, b], open_timeout_s=0.5)
    link.open(Events(), 5.0)
    assert a.timeouts == [0.5] and b.timeouts == [0.5]
    b.die()
    a.alive = True
    assert wait_for(lambda: link.failovers == 1) and a.timeouts == [0.5, 0.5]
    link.close()
    (c, d), _ = links("c", "d")
    short = FailoverLink([c, d], open_timeout_s=0.5)
    c.alive = False
    short.open(Events(), 0.3)  # less than open_timeout_s left: the attempt gets what is left
    assert 0 < c.timeouts[0] <= 0.3 and 0 < d.timeouts[0] <= 0.3  # d is tried with < 1 s left
    short.close()
    (e,), _ = links("e")
    default = FailoverLink([e])
    default.open(Events(), 10.0)
    assert e.timeouts == [1.0]  # an attempt takes at most 1 s unless told otherwise
    default.close()


def test_a_failed_open_names_every_server_and_why_and_leaves_nothing_in_use():
    """Reopened (the run's shape is known): a is down, b serves another shape."""
    (a, b), _ = links("a", "b")
    link = FailoverLink([a, b], names=["a", "b"])
    link.open(Events(), 1.0)
    link.close()
    a.alive, b.spec = False, OTHER_SHAPE
    with pytest.raises(LinkError) as info:
        link.open(Events(), 0.2)
    msg = str(info.value)
    assert msg.startswith("no server answered: ")
    # only the last round is named, one part per server, joined by "; "
    last = msg.removeprefix("no server answered: ").split("; ")
    assert len(last) == 2 and {p.split(":")[0] for p in last} == {"a", "b"}
    assert "a: a refused" in last
    assert [p for p in last if p.startswith("b: ")] == ["b: serves a different policy shape (chunk 16 -> 8)"]
    assert link.active is None
    with pytest.raises(LinkError, match=r"^failing over: no server in use$"):
        link.send(object())
    link.close()  # a link whose open failed closes without error


def test_a_server_of_another_shape_is_closed_logged_and_skipped_even_if_its_close_fails(caplog):
    (a, b, c), log = links("a", "b", "c")
    b.spec, b.close_raises = OTHER_SHAPE, True
    link = FailoverLink([a, b, c], names=["a", "b", "c"])
    link.open(Events(), 2.0)
    with caplog.at_level(logging.WARNING, logger="csp_client.failover"):
        a.die()
        assert wait_for(lambda: link.failovers == 1)
    assert link.active == "c" and ("closed", "b") in log
    assert "failover: b serves another policy shape (chunk 16 -> 8); skipped" in [
        r.getMessage() for r in caplog.records
    ]
    link.close()
    (d, e), _ = links("d", "e")
    again = FailoverLink([d, e], names=["d", "e"])
    again.open(Events(), 1.0)
    again.close()
    d.alive, e.spec, e.close_raises = False, OTHER_SHAPE, True  # reopened: e is refused, not raised
    with pytest.raises(LinkError, match="e: serves a different policy shape"):
        again.open(Events(), 0.1)
    again.close()


def test_a_link_is_opened_again_only_after_its_background_close_has_finished():
    """The old link is closed on a thread of its own (the next server must not wait); if the
    list comes back to it, it is reopened after that close, never while it is closing."""
    (a, b), log = links("a", "b")
    gate = threading.Event()
    a.close_gate = gate
    link = FailoverLink([a, b], names=["a", "b"])
    link.open(Events(), 2.0)
    a.die()
    assert wait_for(lambda: link.failovers == 1) and ("close", "a") in log
    a.alive = True
    b.die()  # back to a, which is still closing
    assert not wait_for(lambda: log.count(("open", "a")) == 2, timeout=0.2)
    gate.set()
    assert wait_for(lambda: link.failovers == 2) and link.active == "a"
    a_calls = [what for what, name in log if name == "a" and what in ("open", "close", "closed")]
    assert a_calls == ["open", "close", "closed", "open"]
    link.close()


def test_from_the_moment_the_failed_link_is_dropped_no_server_is_in_use(monkeypatch):
    """A send in the window between dropping the failed link and opening the next must be a
    LinkError (the mailbox marks the link down and keeps the observation for the next one)."""
    (a, b), _ = links("a", "b")
    link = FailoverLink([a, b], names=["a", "b"])
    seen = {}
    real = failover_module.start_thread

    def start_thread(target, *, name, args=()):
        if args and args[0] is a:  # the close of the dropped link: the failover thread is here
            seen["active"] = link.active
            try:
                link.send(object())
            except LinkError as exc:
                seen["send"] = str(exc)
        return real(target, name=name, args=args)

    monkeypatch.setattr(failover_module, "start_thread", start_thread)
    link.open(Events(), 2.0)
    a.die()
    assert wait_for(lambda: link.failovers == 1)
    assert seen == {"active": None, "send": "failing over: no server in use"}
    link.close()


def test_close_closes_the_link_in_use_and_stops_the_failover_thread_even_if_the_link_fails_to_close():
    (a, b), log = links("a", "b")
    a.close_raises = True
    link = FailoverLink([a, b])
    link.open(Events(), 2.0)
    worker = link._worker
    assert worker.is_alive() and worker.name == "FailoverLink"
    link.close()
    assert ("closed", "a") in log and ("close", "b") not in log
    assert not worker.is_alive() and link.active is None
    a.die()  # a report from the closed link starts nothing
    time.sleep(0.05)
    assert link.failovers == 0 and opened(log) == ["a"]
    never = FailoverLink(links("c")[0])
    assert never.active is None
    never.close()  # never opened: nothing to close, no thread to wait for


def test_the_old_link_is_closed_on_a_named_thread_and_a_failing_close_is_swallowed(monkeypatch):
    (a, b), log = links("a", "b")
    a.close_raises = True
    raised = []
    monkeypatch.setattr(threading, "excepthook", lambda args: raised.append(args.exc_value))
    names = []
    real = failover_module.start_thread

    def start_thread(target, *, name, args=()):
        names.append(name)
        return real(target, name=name, args=args)

    monkeypatch.setattr(failover_module, "start_thread", start_thread)
    link = FailoverLink([a, b])
    link.open(Events(), 2.0)
    a.die()
    assert wait_for(lambda: link.failovers == 1) and wait_for(lambda: ("closed", "a") in log)
    time.sleep(0.05)
    assert raised == [] and names == ["FailoverLink", "FailoverLink-close"]
    link.close()


def test_the_link_in_use_is_heard_and_only_it_while_unverified_replies_are_counted_from_any():
    (a, b), _ = links("a", "b")
    link = FailoverLink([a, b], names=["a", "b"])
    events = Events()
    link.open(events, 2.0)
    tap_a = a.events
    tap_a.deliver(Chunk(start_tick=0, actions=np.zeros((16, 7)), request_id=5))
    tap_a.unverified("zenoh x: forged")
    assert events.seen == [("deliver", 5), ("unverified", "zenoh x: forged")]
    tap_a.link_up()  # the link in use says it is (still, again) up: no failover
    time.sleep(0.05)
    assert link.failovers == 0 and link.active == "a"
    a.die()
    assert wait_for(lambda: link.failovers == 1)
    events.seen.clear()
    tap_a.deliver(Chunk(start_tick=0, actions=np.zeros((16, 7)), request_id=6))
    tap_a.link_up()
    tap_a.link_down()
    tap_a.unverified("zenoh y: replayed")  # still counted: someone is forging replies
    assert events.seen == [("unverified", "zenoh y: replayed")]
    link.close()


def test_an_up_report_from_the_link_in_use_brings_the_mailbox_back():
    """The mailbox marks the link down itself when a send fails; the link in use reporting up
    again (its own reconnection) must reach it, or nothing would be sent for the rest of the run."""
    (a, b), log = links("a", "b")
    link = FailoverLink([a, b])
    with Mailbox(link) as mb:
        mb.connect(2.0)
        mb.link_down()  # what the sender thread does after a LinkError from send
        assert not mb.connected
        a.events.link_up()
        assert mb.connected and link.failovers == 0 and opened(log) == ["a"]


def test_links_are_named_by_their_target_or_endpoint_by_default():
    grpc_link = pytest.importorskip("csp_client.transports.grpc_link")
    zenoh_link = pytest.importorskip("csp_client.transports.zenoh_link")
    g = grpc_link.GrpcLink("127.0.0.1:1")
    z = zenoh_link.ZenohLink("tcp/127.0.0.1:2")
    plain = Scripted("p", [])
    link = FailoverLink([g, z, plain])
    assert link.names == ["127.0.0.1:1", "tcp/127.0.0.1:2", "Scripted"]
    with pytest.raises(ValueError, match=r"^FailoverLink needs at least one link$"):
        FailoverLink([])


def test_a_hung_background_close_delays_reopening_that_link_by_join_s_at_most(monkeypatch):
    monkeypatch.setattr(FailoverLink, "JOIN_S", 0.2)
    (a, b), _ = links("a", "b")
    gate = threading.Event()
    a.close_gate = gate  # a's close hangs until the end of the test
    link = FailoverLink([a, b], names=["a", "b"])
    link.open(Events(), 2.0)
    a.die()
    assert wait_for(lambda: link.failovers == 1)
    a.alive = True
    b.die()
    assert wait_for(lambda: link.failovers == 2, timeout=2.0) and link.active == "a"
    gate.set()
    link.close()


def test_close_waits_join_s_at_most_for_a_failover_stuck_in_a_hung_open(monkeypatch):
    monkeypatch.setattr(FailoverLink, "JOIN_S", 0.2)
    (a, b), log = links("a", "b")
    link = FailoverLink([a, b], names=["a", "b"])
    link.open(Events(), 2.0)
    b.open_gate = gate = threading.Event()
    a.die()
    assert wait_for(lambda: ("open", "b") in log)
    done = threading.Event()
    closer = threading.Thread(target=lambda: (link.close(), done.set()), daemon=True)
    closer.start()
    assert done.wait(2.0)  # close returned while b's open still hangs
    assert link._worker.is_alive()
    gate.set()
    assert wait_for(lambda: not link._worker.is_alive())


def test_the_callers_timeout_is_a_deadline_no_attempt_starts_when_it_is_reached(monkeypatch):
    """With a clock the test moves: a's attempt ends exactly at the deadline, so b is not tried
    (an attempt then would run past the caller's timeout); with time left, b gets exactly that."""
    now = [100.0]
    monkeypatch.setattr(failover_module, "time", types.SimpleNamespace(monotonic=lambda: now[0], sleep=None))
    (a, b), log = links("a", "b")

    def slow_refusal(events, timeout_s):
        log.append(("open", "a"))
        a.timeouts.append(timeout_s)
        now[0] += timeout_s  # a's attempt uses its whole time, then fails
        raise LinkError("a timed out")

    a.open = slow_refusal
    link = FailoverLink([a, b], open_timeout_s=0.75, names=["a", "b"])
    with pytest.raises(LinkError, match=r"^no server answered: a: a timed out$"):
        link.open(Events(), 0.75)
    assert opened(log) == ["a"] and a.timeouts == [0.75] and link.active is None
    log.clear()
    link.open(Events(), 1.0)  # 0.25 s left after a's attempt: b is tried with exactly that
    assert opened(log) == ["a", "b"] and b.timeouts == [0.25]
    link.close()
    # reopened: a refuses again, b now serves another shape and its answer ends at the deadline;
    # whichever kind of failure came last, nothing is left in use
    b.spec, b_open = OTHER_SHAPE, b.open

    def slow_other_shape(events, timeout_s):
        now[0] += timeout_s
        return b_open(events, timeout_s)

    b.open = slow_other_shape
    with pytest.raises(LinkError, match=r"b: serves a different policy shape \(chunk 16 -> 8\)$"):
        link.open(Events(), 1.0)
    assert link.active is None
    with pytest.raises(LinkError, match=r"^failing over: no server in use$"):
        link.send(object())


def test_servers_that_refuse_at_once_are_retried_in_paused_rounds_never_in_a_spin(monkeypatch):
    """Every server refuses instantly (nobody listening): each failed round is followed by one
    ROUND_PAUSE_S pause until the caller's deadline, instead of 96,000 attempts in 0.2 s."""
    now, pauses = [0.0], []

    def sleep(s):
        pauses.append(s)
        now[0] += s

    monkeypatch.setattr(failover_module, "time", types.SimpleNamespace(monotonic=lambda: now[0], sleep=sleep))
    (a, b), log = links("a", "b")
    for x in (a, b):
        x.alive = False
        real_open = x.open

        def counted(events, timeout_s, _open=real_open):
            if len(log) > 1000:  # no pause: the clock never moves; end the spin, let the asserts say so
                now[0] = 1e9
            return _open(events, timeout_s)

        x.open = counted
    link = FailoverLink([a, b], names=["a", "b"])
    with pytest.raises(LinkError, match=r"^no server answered: a: a refused; b: b refused$"):
        link.open(Events(), 0.97)
    rounds = len(opened(log)) / 2
    assert opened(log)[:4] == ["a", "b", "a", "b"]
    assert 19 <= rounds <= 21  # 0.97 s of 0.05 s pauses
    assert all(0 < p <= FailoverLink.ROUND_PAUSE_S for p in pauses)
    assert sum(pauses) == pytest.approx(0.97)  # the last pause ends at the deadline, not past it
    assert len(pauses) in (rounds - 1, rounds)
