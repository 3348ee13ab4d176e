"""What the Zenoh link accepts, without a network: only replies the server tagged for this
robot and for a request this link sent, naming that request's id (issue 23 finding 1)."""

import numpy as np
import pytest

pytest.importorskip("zenoh")

from csp_client.messages import Chunk
from csp_client.transports.zenoh_link import ZenohLink
from csp_protos.codec import pb, to_tensor
from csp_protos.reply_auth import robot_keys, root_key, sign_reply

TOKEN = "t0ken"
KEYS = robot_keys(root_key(TOKEN), "r1")


class ZBytes:
    def __init__(self, data):
        self.data = data

    def to_bytes(self):
        return self.data


class Sample:
    def __init__(self, payload, attachment):
        self.payload = ZBytes(payload)
        self.attachment = None if attachment is None else ZBytes(attachment)


class Reply:
    """zenoh.Reply: ``ok`` is a sample, ``err`` None."""

    def __init__(self, payload, attachment):
        self.ok = Sample(payload, attachment)
        self.err = None


class Events:
    def __init__(self):
        self.delivered, self.refused = [], []

    def deliver(self, reply):
        self.delivered.append(reply)

    def unverified(self, what):
        self.refused.append(what)


def chunk(rid):
    c = pb.ActionChunk(request_id=rid, stage=pb.FINAL, model_version="m")
    to_tensor(np.zeros((4, 2), np.float32), c.actions)
    return c


def link():
    lk = ZenohLink("tcp/127.0.0.1:1", robot_id="r1", token=TOKEN)
    lk._events = Events()
    return lk


def test_pubsub_replies_must_answer_a_request_this_link_sent():
    lk = link()
    lk._sent[5] = 77  # what send() records: request counter 5 carried request id 77
    key = "csp/r1/actions"
    good = pb.StreamReply(chunk=chunk(77)).SerializeToString()
    lk._on_sample(Sample(good, sign_reply(KEYS, key, 5, good)))
    assert [type(r) for r in lk._events.delivered] == [Chunk] and not lk._events.refused
    lk._on_sample(Sample(good, sign_reply(KEYS, key, 6, good)))  # a counter it never sent
    other = pb.StreamReply(chunk=chunk(78)).SerializeToString()
    lk._on_sample(Sample(other, sign_reply(KEYS, key, 5, other)))  # another request's id
    b = robot_keys(root_key(TOKEN), "r2")
    lk._on_sample(Sample(good, sign_reply(b, key, 5, good)))  # robot r2's reply key
    lk._on_sample(Sample(good, None))
    assert len(lk._events.delivered) == 1 and len(lk._events.refused) == 4


def test_query_replies_must_carry_the_tag_of_their_own_request():
    lk = link()
    good = chunk(9).SerializeToString()
    lk._on_reply(3, 9, Reply(good, sign_reply(KEYS, "csp/infer", 3, good)))
    assert len(lk._events.delivered) == 1
    lk._on_reply(4, 9, Reply(good, sign_reply(KEYS, "csp/infer", 3, good)))  # tag of query 3
    lk._on_reply(3, 10, Reply(good, sign_reply(KEYS, "csp/infer", 3, good)))  # names request 9
    assert len(lk._events.delivered) == 1 and len(lk._events.refused) == 2


def test_the_token_is_not_in_any_request_attachment():
    lk = link()
    for key in ("csp/r1/obs", "csp/infer", "csp/spec"):
        counter, att = lk._sign(key, b"payload")
        assert TOKEN.encode() not in att and KEYS.request not in att and root_key(TOKEN) not in att
        assert lk._sign(key, b"payload")[0] == counter + 1  # every request its own counter
    assert ZenohLink("tcp/127.0.0.1:1", robot_id="r1")._sign("csp/infer", b"x")[1] is None


class ErrReply:
    """zenoh.Reply for ``reply_err``: ``ok`` None, ``err`` a sample without an attachment."""

    def __init__(self, payload):
        self.ok = None
        self.err = Sample(payload, None)


def test_refusals_name_the_key_and_whether_the_reply_was_for_another_request():
    """What the mailbox logs for each refused reply (the operator's clue to a forger)."""
    lk = link()
    lk._sent[5] = 77
    key = "csp/r1/actions"
    other = pb.StreamReply(chunk=chunk(78)).SerializeToString()
    lk._on_sample(Sample(other, None))
    lk._on_sample(Sample(other, sign_reply(KEYS, key, 5, other)))
    good = chunk(9).SerializeToString()
    lk._on_reply(3, 9, Reply(good, None))
    lk._on_reply(3, 10, Reply(good, sign_reply(KEYS, "csp/infer", 3, good)))
    untagged = "reply without a valid tag (not from the server)"
    assert lk._events.refused == [
        f"zenoh {key}: {untagged}",
        f"zenoh {key} (a reply for another request): {untagged}",
        f"zenoh csp/infer: {untagged}",
        f"zenoh csp/infer (a reply for another request): {untagged}",
    ]
    assert not lk._events.delivered


@pytest.mark.parametrize("token", [TOKEN, None])
def test_a_query_error_keeps_everything_it_says_and_is_trusted_only_without_a_token(token):
    """reply_err has no attachment: with a token it is passed on untrusted (reported, completing
    nothing); without one nothing is checked anyway. Its code, message, request and field are
    what the loop reports (``last_error``) either way."""
    lk = ZenohLink("tcp/127.0.0.1:1", robot_id="r1", token=token, mode="query")
    lk._events = Events()
    err = pb.Error(code="INVALID_ARGUMENT", message="bad obs", request_id=9, field="state.x")
    lk._on_reply(3, 9, ErrReply(err.SerializeToString()))
    (got,) = lk._events.delivered
    assert (got.code, got.message, got.request_id, got.field) == ("INVALID_ARGUMENT", "bad obs", 9, "state.x")
    assert bool(got.trusted) is (token is None) and not lk._events.refused


def test_without_a_token_pubsub_replies_are_delivered_as_they_come():
    """Nothing can be verified without a token, but the robot must still run on its replies."""
    lk = ZenohLink("tcp/127.0.0.1:1", robot_id="r1")
    lk._events = Events()
    data = pb.StreamReply(chunk=chunk(41)).SerializeToString()
    lk._on_sample(Sample(data, None))
    (got,) = lk._events.delivered
    assert isinstance(got, Chunk) and got.request_id == 41 and not lk._events.refused


@pytest.mark.parametrize("token", [TOKEN, None])
def test_a_reply_with_a_body_this_client_does_not_know_is_heard_but_not_delivered(token):
    """A newer server's StreamReply kind: a sign of life from the server, nothing for the loop."""
    lk = ZenohLink("tcp/127.0.0.1:1", robot_id="r1", token=token)
    lk._events = Events()
    lk._sent[5] = 77
    data = pb.StreamReply().SerializeToString()  # no body set
    att = sign_reply(KEYS, "csp/r1/actions", 5, data) if token else None
    lk.liveness._heard = before = lk.liveness.last_heard - 100.0
    lk._on_sample(Sample(data, att))
    assert lk._events.delivered == [] and not lk._events.refused and lk.liveness.last_heard > before
