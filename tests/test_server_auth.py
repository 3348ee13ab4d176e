"""The token check on every transport and the Zenoh reply tags, without starting a server.

Fast on purpose: these are the tests ``make mutation`` runs against every mutant of the auth
code (tools/mutation.py), so each check is exercised directly with small fakes for the
transport objects (a gRPC context, a WebSocket handshake, a Zenoh sample). The same checks
over real sockets are in test_server_grpc/http/openpi/zenoh.py.
"""

import asyncio
import contextlib
import hashlib
import hmac

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2

from csp_core.contract import ObservationField, PolicySpec
from csp_protos.codec import pb
from csp_protos.reply_auth import (
    REPLY_PREFIX,
    REQUEST_PREFIX,
    ReplayWindow,
    RequestCounter,
    parse_request,
    reply_counter,
    robot_keys,
    root_key,
    sign_reply,
    sign_request,
    verify_reply,
    verify_request,
)
from csp_server.grpc_transport import GrpcTransport, _Servicer
from csp_server.http_transport import create_app
from csp_server.metrics import Metrics
from csp_server.openpi_transport import OpenpiTransport
from csp_server.service import PolicyService
from csp_server.zenoh_transport import Caller, ZenohTransport

TOKEN = "s3cret"


class FakeEngine:
    """What PolicyService reads from an engine to answer auth, spec and readiness."""

    def __init__(self, ready=True):
        self.metrics = Metrics()
        self.spec = PolicySpec(
            chunk=16, control_hz=20.0, action_dim=7, observation=(ObservationField("x", (3,)),)
        )
        self.ready = ready
        self.not_ready_reason = "still warming up (test engine)"
        self.providers = ["CPUExecutionProvider"]


def service(token=TOKEN, ready=True):
    return PolicyService(FakeEngine(ready), token)


def errors(svc, transport, code="UNAUTHENTICATED"):
    return svc.metrics.errors.labels(transport, code)._value.get()


# -- the shared check ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("header", "ok"),
    [
        ("Bearer s3cret", True),
        ("bearer s3cret", True),  # the scheme is case-insensitive (RFC 7235), the token is not
        ("BEARER s3cret", True),
        ("Bearer  s3cret \n", True),  # surrounding whitespace of the token
        (b"Bearer s3cret", True),  # zenoh attachments are bytes
        ("Bearer S3CRET", False),
        ("Bearer s3cret2", False),
        ("Bearer s3cre", False),
        ("Bearer wrong", False),
        ("s3cret", False),  # no scheme
        ("Bearers3cret", False),
        ("Bearer", False),
        ("Bearer ", False),
        ("", False),
        (None, False),
        ("Api-Key s3cret", False),  # another scheme
        ("xBearer s3cret", False),
    ],
)
def test_authorized_accepts_exactly_bearer_and_the_token(header, ok):
    assert service().authorized(header) is ok


def test_other_schemes_and_no_token():
    svc = service()
    assert svc.auth_required
    assert svc.authorized("Api-Key s3cret", scheme="Api-Key")
    assert svc.authorized("api-key s3cret", scheme="Api-Key")
    assert not svc.authorized("Bearer s3cret", scheme="Api-Key")
    assert not svc.authorized("Api-Key wrong", scheme="Api-Key")
    open_svc = service(token=None)
    assert not open_svc.auth_required and open_svc.zenoh_root_key is None
    for header in (None, "", "Bearer anything", b"junk"):
        assert open_svc.authorized(header)
    assert service(token="").zenoh_root_key is None and not service(token="").auth_required


# -- gRPC -----------------------------------------------------------------------------------------
class Aborted(Exception):
    pass


class FakeContext:
    def __init__(self, metadata):
        self.metadata = metadata
        self.aborted = None

    def invocation_metadata(self):
        return self.metadata

    async def abort(self, code, details):
        self.aborted = (code, details)
        raise Aborted(code)  # like grpc.aio: abort never returns


def grpc_check(svc, metadata):
    ctx = FakeContext(metadata)
    with contextlib.suppress(Aborted):
        asyncio.run(_Servicer(svc)._check(ctx))
    return ctx.aborted


def test_grpc_checks_the_token_before_readiness():
    svc = service(ready=False)
    code, details = grpc_check(svc, None)
    assert code == grpc.StatusCode.UNAUTHENTICATED
    assert details == "missing or wrong token (authorization: Bearer ...)"
    assert grpc_check(svc, [("authorization", "Bearer wrong")])[0] == grpc.StatusCode.UNAUTHENTICATED
    assert errors(svc, "grpc") == 2 and errors(svc, "grpc", "UNAVAILABLE") == 0
    code, details = grpc_check(svc, [("authorization", "Bearer s3cret")])
    assert code == grpc.StatusCode.UNAVAILABLE and details == "still warming up (test engine)"  # the reason
    assert errors(svc, "grpc", "UNAVAILABLE") == 1 and errors(svc, "grpc") == 2


def test_grpc_reads_the_first_authorization_entry_among_others():
    svc = service()
    good = ("authorization", "Bearer s3cret")
    assert grpc_check(svc, [("x-trace", "1"), good, ("user-agent", "robot")]) is None
    assert grpc_check(svc, [good, ("authorization", "Bearer wrong")]) is None
    assert grpc_check(svc, [("authorization", "Bearer wrong"), good])[0] == grpc.StatusCode.UNAUTHENTICATED
    assert grpc_check(svc, [("x-authorization", "Bearer s3cret")])[0] == grpc.StatusCode.UNAUTHENTICATED
    assert grpc_check(svc, [])[0] == grpc.StatusCode.UNAUTHENTICATED
    assert errors(svc, "grpc") == 3


def test_grpc_without_a_token_only_checks_readiness():
    assert grpc_check(service(token=None), None) is None
    assert grpc_check(service(token=None, ready=False), None)[0] == grpc.StatusCode.UNAVAILABLE


def test_grpc_health_follows_set_serving_for_both_names():
    transport = GrpcTransport(service(), "127.0.0.1:0")

    async def statuses(serving):
        await transport.set_serving(serving)
        out = []
        for name in ("", "csp.v1.PolicyService"):
            resp = await transport.health.Check(health_pb2.HealthCheckRequest(service=name), None)
            out.append(resp.status)
        return out

    serving, not_serving = health_pb2.HealthCheckResponse.SERVING, health_pb2.HealthCheckResponse.NOT_SERVING
    assert asyncio.run(statuses(True)) == [serving, serving]
    assert asyncio.run(statuses(False)) == [not_serving, not_serving]


# -- HTTP -----------------------------------------------------------------------------------------
def http_get(svc, path, headers=None):
    app = create_app(svc, lambda: True, lambda: {"model_version": "m1"})

    async def main():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app), base_url="http://t") as http:
            return await http.get(path, headers=headers or {})

    return asyncio.run(main())


@pytest.mark.parametrize("path", ["/healthz", "/metrics", "/v1/spec"])
def test_http_denies_without_the_token_and_says_how_to_authenticate(path):
    svc = service()
    for headers in (None, {"Authorization": "Bearer nope"}, {"Authorization": "s3cret"}):
        r = http_get(svc, path, headers)
        assert r.status_code == 401 and r.headers["WWW-Authenticate"] == "Bearer"
        assert r.json() == {
            "error": "UNAUTHENTICATED",
            "message": "missing or wrong token (Authorization: Bearer ...)",
        }
    assert errors(svc, "http") == 3
    assert http_get(svc, path, {"Authorization": "Bearer s3cret"}).status_code == 200
    assert http_get(service(token=None), path).status_code == 200
    assert errors(svc, "http") == 3


def test_http_probes_need_no_token():
    svc = service()
    assert http_get(svc, "/livez").status_code == 200
    assert http_get(svc, "/readyz").json() == {"status": "ready"}
    assert errors(svc, "http") == 0


# -- openpi ---------------------------------------------------------------------------------------
class FakeConnection:
    def respond(self, status, text):
        return (int(status), text)


class FakeRequest:
    def __init__(self, path="/", authorization=None):
        self.path = path
        self.headers = {} if authorization is None else {"Authorization": authorization}


def openpi_check(svc, **kw):
    return OpenpiTransport(svc, "127.0.0.1", 0)._process_request(FakeConnection(), FakeRequest(**kw))


def test_openpi_checks_the_api_key_at_the_handshake():
    svc = service(ready=False)
    assert openpi_check(svc, path="/healthz") == (200, "OK\n")  # the probe needs no key
    for auth in (None, "Api-Key wrong", "Bearer s3cret", "s3cret"):
        status, text = openpi_check(svc, authorization=auth)
        assert status == 401 and text == "missing or wrong api key (Authorization: Api-Key ...)\n"
    assert errors(svc, "openpi") == 4
    assert openpi_check(svc, authorization="Api-Key s3cret") == (503, "still warming up (test engine)\n")
    assert openpi_check(service(), authorization="Api-Key s3cret") is None  # go on to the WebSocket
    assert openpi_check(service(token=None)) is None
    assert errors(svc, "openpi") == 4


# -- Zenoh ----------------------------------------------------------------------------------------
class ZBytes:
    def __init__(self, data):
        self.data = data

    def to_bytes(self):
        return self.data


class FakeQuery:
    """zenoh.Query as the transport uses it: reply / reply_err, and a context manager."""

    def __init__(self, payload=None, attachment=None):
        self.payload = None if payload is None else ZBytes(payload)
        self.attachment = None if attachment is None else ZBytes(attachment)
        self.replies = []
        self.errors = []

    def reply(self, key_expr, payload, attachment=None):
        self.replies.append((key_expr, payload, attachment))

    def reply_err(self, payload):
        self.errors.append(payload)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class FakePublisher:
    def __init__(self):
        self.puts = []

    def put(self, payload, attachment=None):
        self.puts.append((payload, attachment))

    def undeclare(self):
        pass


class FakeSession:
    def __init__(self):
        self.publishers = {}

    def declare_publisher(self, key):
        return self.publishers.setdefault(key, FakePublisher())


class FakeSample:
    def __init__(self, key_expr, payload, attachment):
        self.key_expr = key_expr
        self.payload = ZBytes(payload)
        self.attachment = None if attachment is None else ZBytes(attachment)


class FakeLoop:
    """Runs what the Zenoh callbacks hand to the event loop right away (records it too)."""

    def __init__(self):
        self.calls = []

    def call_soon_threadsafe(self, fn, *args):
        self.calls.append((fn.__name__, args))


KEYS = robot_keys(root_key(TOKEN), "r1")


def transport(token=TOKEN):
    svc = service(token)
    t = ZenohTransport(svc)
    t._session = FakeSession()
    t._loop = FakeLoop()
    return svc, t


def test_zenoh_authenticates_requests_by_tag_and_refuses_bearer_tokens():
    """The token itself is no longer accepted on Zenoh: it would have to cross the bus."""
    _, t = transport()
    att = sign_request(KEYS, "csp/r1/obs", 5, b"obs")
    caller = t.authenticate(att, "csp/r1/obs", b"obs", "r1")
    assert isinstance(caller, Caller) and caller.robot == "r1" and caller.counter == 5
    assert t.authenticate(att, "csp/r1/obs", b"obs", "r1") == "replayed"  # the same request again
    for bad in (None, b"", b"Bearer s3cret", b"s3cret", att[:-3]):  # [:-3]: cut into the tag
        assert t.authenticate(bad, "csp/r1/obs", b"obs", "r1") == "untagged"
    fresh = sign_request(KEYS, "csp/r1/obs", 6, b"obs")
    assert t.authenticate(fresh, "csp/r1/obs", b"obs!", "r1") == "bad tag"  # another payload
    assert t.authenticate(fresh, "csp/r2/obs", b"obs", "r2") == "bad tag"  # another robot's key
    assert t.authenticate(fresh, "csp/infer", b"obs") == "bad tag"  # another key expression
    other = robot_keys(root_key("guess"), "r1")
    assert (
        t.authenticate(sign_request(other, "csp/r1/obs", 7, b"obs"), "csp/r1/obs", b"obs", "r1") == "bad tag"
    )
    assert isinstance(t.authenticate(fresh, "csp/r1/obs", b"obs", "r1"), Caller)  # 6 unused so far
    _, open_t = transport(token=None)
    assert open_t.authenticate(None, "csp/r1/obs", b"obs", "r1") == Caller(None)


def test_zenoh_junk_is_dropped_on_the_zenoh_thread_before_any_budget():
    """A token-less flood never reaches the loop, so it holds no window or pending slot."""
    svc, t = transport()
    for i in range(50):
        t._on_sample(FakeSample("csp/victim/obs", b"junk %d" % i, None if i % 2 else b"Bearer x"))
    assert t._loop.calls == [] and t._session.publishers == {}
    assert errors(svc, "zenoh_pubsub") == 50
    q = FakeQuery(b"obs", b"Bearer s3cret")
    t._on_query(q)
    assert t._loop.calls == [] and len(q.errors) == 1 and not q.replies
    assert pb.Error.FromString(q.errors[0]).code == "UNAUTHENTICATED" and errors(svc, "zenoh") == 1
    victim = robot_keys(root_key(TOKEN), "victim")
    t._on_sample(FakeSample("csp/victim/obs", b"real", sign_request(victim, "csp/victim/obs", 1, b"real")))
    ((name, (robot, payload, caller, _)),) = t._loop.calls
    assert (name, robot, payload, caller.counter) == ("_admit_sample", "victim", b"real", 1)
    spec = FakeQuery(None, sign_request(victim, "csp/spec", 2, b""))
    t._on_spec(spec)
    assert t._loop.calls[-1][0] == "_spawn" and not spec.errors
    t._loop.calls[-1][1][0].close()  # the coroutine, not run here


def test_zenoh_window_counts_only_authenticated_observations():
    svc, t = transport()
    caller = Caller(robot_keys(root_key(TOKEN), "victim"), 1)
    t.options.window = 2

    async def run():
        t._admit_sample("victim", b"\xff", caller, 0.0)
        t._admit_sample("victim", b"\xff", caller, 0.0)
        assert t._robot_busy == {"victim": 2}
        t._admit_sample("victim", b"\xff", caller, 0.0)  # third: past the window, refused at once
        await asyncio.gather(*list(t._tasks))

    asyncio.run(run())
    assert t._robot_busy == {}
    replies = [pb.StreamReply.FromString(p) for p, _ in t._session.publishers["csp/victim/actions"].puts]
    codes = sorted(r.error.code for r in replies)
    assert codes == ["INVALID_ARGUMENT", "INVALID_ARGUMENT", "RESOURCE_EXHAUSTED"]
    assert errors(svc, "zenoh_pubsub", "RESOURCE_EXHAUSTED") == 1


def test_zenoh_replies_are_bound_to_the_robot_and_the_request():
    _, t = transport()
    caller = Caller(KEYS, 41)
    assert t._tag(caller, "csp/infer", b"x") == sign_reply(KEYS, "csp/infer", 41, b"x")
    q = FakeQuery()
    t._reply(q, caller, "csp/infer", b"chunk")
    ((key_expr, payload, tag),) = q.replies
    assert (key_expr, payload) == ("csp/infer", b"chunk") and verify_reply(KEYS, key_expr, 41, payload, tag)
    assert not verify_reply(KEYS, key_expr, 42, payload, tag)  # not the answer to another request
    pub = FakePublisher()
    reply = pb.StreamReply(error=pb.Error(code="INVALID_ARGUMENT", message="m"))
    t._publish(pub, "csp/r1/actions", caller, reply)
    ((payload, tag),) = pub.puts
    assert payload == reply.SerializeToString() and verify_reply(KEYS, "csp/r1/actions", 41, payload, tag)
    r2 = robot_keys(root_key(TOKEN), "r2")
    assert not verify_reply(r2, "csp/r1/actions", 41, payload, tag)  # another robot's reply key
    assert not verify_reply(r2, "csp/r2/actions", 41, payload, tag)
    _, open_t = transport(token=None)
    assert open_t._tag(Caller(None), "csp/infer", b"x") is None
    q = FakeQuery()
    open_t._reply(q, Caller(None), "csp/infer", b"chunk")
    assert q.replies == [("csp/infer", b"chunk", None)]


def test_zenoh_errors_quote_a_huge_session_id():
    """A refused 1 MiB session id came back whole on both Zenoh paths (the README says 200)."""
    _, t = transport()
    huge = "s" * (1 << 20)
    msg = pb.Observation(session_id=huge, request_id=3)

    async def run():
        await t._answer_sample("r1", msg.SerializeToString(), Caller(KEYS, 1), 0.0)
        q = FakeQuery()
        await t._answer_query(q, msg.SerializeToString(), Caller(KEYS, 2), 0.0)
        return q

    q = asyncio.run(run())
    ((payload, _),) = t._session.publishers["csp/r1/actions"].puts
    for err in (pb.StreamReply.FromString(payload).error, pb.Error.FromString(q.errors[0])):
        assert err.code and err.request_id == 3
        assert len(err.session_id) <= 240 and err.session_id.startswith("s" * 200)


# -- the protocol ---------------------------------------------------------------------------------
def test_keys_and_tags_match_the_published_test_vectors():
    """Robots and servers of different versions must agree byte for byte: fixed vectors, and
    the derivation written out with hmac directly."""
    root = root_key(TOKEN)
    assert root == hmac.new(TOKEN.encode(), b"csp.v2 zenoh root key", hashlib.sha256).digest()
    assert root.hex() == "8c1cd625084d26027c46ba2d4ddf9ab053720f26d03b880fe23b844c5538f5f2"
    assert KEYS.request == hmac.new(root, b"csp.v2 request\x00r1", hashlib.sha256).digest()
    assert KEYS.reply == hmac.new(root, b"csp.v2 reply\x00r1", hashlib.sha256).digest()
    assert KEYS.request != KEYS.reply and TOKEN.encode() not in (root, KEYS.request, KEYS.reply)
    req = sign_request(KEYS, "csp/r1/obs", 7, b"\x01\x02payload")
    body = b"csp/r1/obs\x00r1\x00" + (7).to_bytes(8, "big") + b"\x01\x02payload"
    mac = hmac.new(KEYS.request, body, hashlib.sha256).digest()
    assert req == REQUEST_PREFIX + (7).to_bytes(8, "big") + mac + b"r1"
    assert req.hex() == (
        "6373702d7265712d76323a0000000000000007"
        "cac2a2a237be6a39ddd5b39b54a888bfd1bee26a315eb8ae2aa23f58d193b8d97231"
    )
    rep = sign_reply(KEYS, "csp/r1/actions", 7, b"\x01\x02payload")
    assert rep.hex() == (
        "6373702d7265702d76323a0000000000000007"
        "3ffadd96a1f849c45b93d1d4bbb54d9bd6389dea9e8fc35c25af2cb51c7c84bb"
    )
    assert rep.startswith(REPLY_PREFIX) and reply_counter(rep) == 7


def test_request_tags_parse_and_verify_only_exactly():
    att = sign_request(KEYS, "csp/r1/obs", 9, b"payload")
    claim = parse_request(att)
    assert (claim.robot, claim.counter) == ("r1", 9)
    assert verify_request(KEYS, "csp/r1/obs", b"payload", claim)
    assert not verify_request(KEYS, "csp/r1/obs", b"payload!", claim)
    assert not verify_request(KEYS, "csp/r2/obs", b"payload", claim)
    assert not verify_request(robot_keys(root_key(TOKEN), "r2"), "csp/r1/obs", b"payload", claim)
    assert not verify_request(robot_keys(root_key("other"), "r1"), "csp/r1/obs", b"payload", claim)
    bumped = (
        att[: len(REQUEST_PREFIX) + 7]
        + bytes([att[len(REQUEST_PREFIX) + 7] ^ 1])
        + att[len(REQUEST_PREFIX) + 8 :]
    )
    assert parse_request(bumped).counter == 8 and not verify_request(
        KEYS, "csp/r1/obs", b"payload", parse_request(bumped)
    )
    head = len(REQUEST_PREFIX) + 8 + 32
    assert parse_request(att[:head]) is None  # no robot id
    assert parse_request(att[: head - 1]) is None
    assert parse_request(att + b"x" * 256) is None  # a robot id past 256 bytes is not read
    assert parse_request(att[:head] + b"\xff\xfe") is None  # not UTF-8
    assert parse_request(b"csp-req-v1:" + att[len(REQUEST_PREFIX) :]) is None
    assert parse_request(att[:head] + b"r" * 256) is not None  # exactly 256: read
    for empty in (None, b""):
        assert parse_request(empty) is None


def test_reply_tags_verify_only_exactly():
    tag = sign_reply(KEYS, "csp/r1/actions", 3, b"payload")
    assert verify_reply(KEYS, "csp/r1/actions", 3, b"payload", tag)
    assert not verify_reply(KEYS, "csp/r1/actions", 3, b"payload!", tag)
    assert not verify_reply(KEYS, "csp/r2/actions", 3, b"payload", tag)
    assert not verify_reply(KEYS, "csp/r1/actions", 4, b"payload", tag)
    assert not verify_reply(robot_keys(root_key("other"), "r1"), "csp/r1/actions", 3, b"payload", tag)
    assert not verify_reply(KEYS, "csp/r1/actions", 3, b"payload", tag[:-1])
    assert not verify_reply(KEYS, "csp/r1/actions", 3, b"payload", tag + b"\0")
    assert not verify_reply(KEYS, "csp/r1/actions", 3, b"payload", tag[len(REPLY_PREFIX) :])
    as_request = sign_request(KEYS, "csp/r1/actions", 3, b"payload")  # the request key signs no reply
    assert not verify_reply(KEYS, "csp/r1/actions", 3, b"payload", REPLY_PREFIX + as_request[11:51])
    for empty in (None, b""):
        assert not verify_reply(KEYS, "csp/r1/actions", 3, b"payload", empty)
        assert reply_counter(empty) is None
    assert reply_counter(tag[:-1]) is None and reply_counter(b"csp-rep-v1:" + tag[11:]) is None
    # key expression and robot are separated: moving a byte between them changes the tag
    assert sign_reply(robot_keys(root_key(TOKEN), "b"), "csp/a", 1, b"") != sign_reply(
        robot_keys(root_key(TOKEN), "b"), "csp/ab", 1, b""
    )


def test_replay_window_accepts_each_counter_once_and_reordering_within_it():
    w = ReplayWindow(width=4, robots=2)
    assert w.accept("a", 100) and not w.accept("a", 100)
    assert w.accept("a", 102) and w.accept("a", 101) and not w.accept("a", 101)
    assert w.accept("a", 99)  # 3 below the top of 102: inside the window of 4
    assert not w.accept("a", 98)  # 4 below: outside
    assert w.accept("a", 110) and not w.accept("a", 102) and not w.accept("a", 106)
    assert w.accept("a", 107) and not w.accept("a", 107)
    assert w.accept("b", 5) and w.accept("a", 111)  # robots are independent
    assert w.accept("c", 1)  # a third robot: the least recently seen (b) is forgotten
    assert w.accept("b", 5)  # (so b's old counter passes once more), evicting a in turn
    assert not w.accept("c", 1)  # c is still known


def test_request_counters_increase_and_start_above_any_earlier_run():
    import time

    before = time.time_ns()
    c = RequestCounter()
    first, second = c(), c()
    assert before <= first and second == first + 1
    assert RequestCounter(start=5)() == 5
