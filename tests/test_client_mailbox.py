"""The mailbox's pending requests: forgotten by age, bounded in count, newest kept (issue 24).

On a lossy link requests go unanswered; the mailbox must forget them, by age (``pending_s``)
and, whatever their age, past ``MAX_PENDING``, oldest first: a wrong order would forget each
new request at once and refuse every answer from then on. A fake clock (the module's
``time``) makes the ages exact; no test here sleeps.
"""

import time
import types

import numpy as np
import pytest

from csp_client import mailbox as mailbox_module
from csp_client.mailbox import Mailbox
from csp_client.messages import Chunk, PolicySpec, ReplyError, Stage

OBS = {"state": np.zeros(3, np.float32)}


class Clock:
    def __init__(self):
        self.now = 1000.0

    def monotonic(self):
        return self.now


class SilentLink:
    """A link that is up and never answers (the test delivers the replies itself)."""

    def open(self, events, timeout_s):
        return PolicySpec(chunk=4, control_hz=10.0, action_dim=2)

    def send(self, request):
        pass

    def close(self):
        pass


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(mailbox_module, "time", types.SimpleNamespace(monotonic=c.monotonic))
    return c


def chunk(rid, stage=Stage.FINAL):
    return Chunk(start_tick=0, actions=np.zeros((4, 2)), stage=stage, request_id=rid)


def replies(mb):
    out = []
    while (r := mb.poll()) is not None:
        out.append(r)
    return out


def test_a_request_unanswered_for_pending_s_is_forgotten_and_its_late_chunk_refused(clock):
    mb = Mailbox(SilentLink(), pending_s=2.0)  # never connected: nothing is sent, all stays pending
    old = mb.request(OBS, 0)
    clock.now += 1.5
    kept = mb.request(OBS, 1)
    clock.now += 0.5  # old is exactly pending_s old: still answerable
    mb.deliver(chunk(old.request_id, Stage.COARSE))
    assert [r.request_id for r in replies(mb)] == [old.request_id] and mb.stats.expired == 0
    clock.now += 0.01  # now older than pending_s: forgotten; kept (0.51 s) is not
    mb.deliver(chunk(old.request_id))
    mb.deliver(chunk(kept.request_id))
    got = replies(mb)
    assert [r.request_id for r in got] == [kept.request_id] and got[0].ticket == kept
    assert mb.stats.expired == 1 and mb.stats.unmatched == 1 and mb.stats.chunks == 2


def test_expiry_also_happens_when_only_requests_arrive(clock):
    """A link that answers nothing: each new request forgets the ones past their age."""
    mb = Mailbox(SilentLink(), pending_s=1.0)
    for tick in range(50):
        mb.request(OBS, tick)
        clock.now += 0.1
    assert len(mb._pending) <= 11 and mb.stats.expired >= 39 and mb.stats.evicted == 0


def test_past_max_pending_the_oldest_are_forgotten_and_the_newest_still_answered(clock):
    mb = Mailbox(SilentLink(), pending_s=1e9)
    tickets = [mb.request(OBS, tick) for tick in range(Mailbox.MAX_PENDING + 44)]
    assert mb.stats.evicted == 44 and mb.stats.expired == 0
    for t in (tickets[0], tickets[43], tickets[44], tickets[-1]):
        mb.deliver(chunk(t.request_id))
    assert [r.request_id for r in replies(mb)] == [tickets[44].request_id, tickets[-1].request_id]
    assert mb.stats.unmatched == 2


def test_an_untrusted_error_does_not_complete_its_request_but_a_trusted_one_does(clock):
    mb = Mailbox(SilentLink())
    t = mb.request(OBS, 0)
    mb.deliver(ReplyError("INTERNAL", "forged", t.request_id, trusted=False))
    mb.deliver(chunk(t.request_id))  # the genuine chunk still executes
    assert [type(r) for r in replies(mb)] == [ReplyError, Chunk] and mb.stats.unmatched == 0
    u = mb.request(OBS, 1)
    mb.deliver(ReplyError("INVALID_ARGUMENT", "bad obs", u.request_id))
    mb.deliver(chunk(u.request_id))
    assert [type(r) for r in replies(mb)] == [ReplyError] and mb.stats.unmatched == 1


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_pending_s_must_be_a_positive_finite_number(bad):
    with pytest.raises(ValueError, match=r"^pending_s must be a positive number of seconds"):
        Mailbox(SilentLink(), pending_s=bad)


class RecordingLink(SilentLink):
    def __init__(self):
        self.sent = []

    def send(self, request):
        self.sent.append(request)


def test_what_is_queued_is_what_the_link_is_given_and_a_newer_observation_replaces_it():
    link = RecordingLink()
    mb = Mailbox(link)
    images = {"cam": object()}
    first = mb.request(OBS, 3, instruction="a")  # not connected yet: waits in the slot
    second = mb.request(OBS, 4, instruction="pick", coarse_first=True, images=images)
    assert second.request_id == first.request_id + 1 and (first.tick, second.tick) == (3, 4)
    assert mb.stats.requests == 2 and mb.stats.replaced_unsent == 1 and len(mb._pending) == 2
    with mb:
        mb.connect(1.0)
        for _ in range(200):
            if link.sent:
                break
            time.sleep(0.01)
        (req,) = link.sent
        assert req.ticket == second and req.obs is OBS and req.instruction == "pick"
        assert req.coarse_first is True and req.images is images


def test_a_request_without_options_asks_for_no_prompt_and_one_final_chunk():
    """The defaults reach the link: no instruction (the server's own prompt, not a made-up one)
    and no COARSE-first reply (two replies per request only when the loop asks for them)."""
    link = RecordingLink()
    with Mailbox(link) as mb:
        mb.connect(1.0)
        ticket = mb.request(OBS, 7)
        for _ in range(200):
            if link.sent:
                break
            time.sleep(0.01)
        (req,) = link.sent
    assert req.ticket == ticket and req.instruction == "" and req.coarse_first is False and req.images is None


def test_every_request_is_sent_replaced_or_waiting_in_the_slot(clock):
    """The summary's accounting: while nothing can be sent, each new observation replaces the
    one waiting, so of n requests n - 1 were replaced unsent and one waits."""
    mb = Mailbox(SilentLink())
    for tick in range(5):
        mb.request(OBS, tick)
    assert mb.stats.requests == 5 and mb.stats.replaced_unsent == 4 and mb.stats.sent == 0
    assert mb._slot is not None and mb._slot.ticket.tick == 4


def test_each_reply_is_stamped_with_its_arrival_and_every_error_is_counted_and_passed_on(clock):
    """The latency the scheduler's threshold learns from is arrival minus send time, both on the
    mailbox's clock; errors (trusted, untrusted, or for a request no longer pending) are all
    passed on to the loop, which reports them, and all counted."""
    mb = Mailbox(SilentLink())
    t = mb.request(OBS, 0)
    clock.now += 0.25
    mb.deliver(chunk(t.request_id, Stage.COARSE))
    clock.now += 0.5
    mb.deliver(ReplyError("INTERNAL", "forged", t.request_id, trusted=False))
    mb.deliver(ReplyError("INVALID_ARGUMENT", "bad obs", t.request_id))
    mb.deliver(ReplyError("INVALID_ARGUMENT", "late", t.request_id))  # no longer pending
    coarse, *errors = replies(mb)
    assert coarse.ticket == t and coarse.received_at == 1000.25 and coarse.latency_s == 0.25
    assert [e.message for e in errors] == ["forged", "bad obs", "late"]
    assert all(e.received_at == 1000.75 for e in errors)
    assert mb.stats.errors == 3 and mb.stats.chunks == 1 and mb.stats.unmatched == 0


def test_a_refused_chunk_is_logged_naming_its_request(clock, caplog):
    """The operator's one clue to a replay: the log line names the request id it claimed."""
    mb = Mailbox(SilentLink())
    with caplog.at_level("WARNING", logger="csp_client.mailbox"):
        mb.deliver(chunk(123456789))
    assert mb.poll() is None and mb.stats.unmatched == 1
    assert [r.getMessage() for r in caplog.records] == [
        "refused a chunk for request 123456789, which is not pending (a replay?)"
    ]
