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
from csp_protos.reply_auth import TAG_PREFIX, reply_key, sign_reply, verify_reply
from csp_server.errors import ServeError
from csp_server.grpc_transport import GrpcTransport, _Servicer
from csp_server.http_transport import create_app
from csp_server.metrics import Metrics
from csp_server.openpi_transport import OpenpiTransport
from csp_server.service import PolicyService
from csp_server.zenoh_transport import ZenohTransport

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
    assert not open_svc.auth_required and open_svc.reply_key is None
    for header in (None, "", "Bearer anything", b"junk"):
        assert open_svc.authorized(header)
    assert service(token="").reply_key is None and not service(token="").auth_required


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
    def __init__(self):
        self.replies = []

    def reply(self, key_expr, payload, attachment=None):
        self.replies.append((key_expr, payload, attachment))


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


def test_zenoh_auth_takes_the_token_from_the_attachment():
    t = ZenohTransport(service())
    t._auth(ZBytes(b"Bearer s3cret"))
    for bad in (None, ZBytes(b""), ZBytes(b"Bearer wrong"), ZBytes(b"s3cret")):
        with pytest.raises(ServeError) as info:
            t._auth(bad)
        assert info.value.code == "UNAUTHENTICATED"
        assert info.value.detail == "missing or wrong token (attachment 'Bearer <token>')"
    ZenohTransport(service(token=None))._auth(None)


def test_zenoh_replies_and_publications_carry_a_verifiable_tag():
    svc = service()
    t = ZenohTransport(svc)
    key = reply_key(TOKEN)
    assert t._tag("csp/infer", b"x") == sign_reply(key, "csp/infer", b"x")
    q = FakeQuery()
    t._reply(q, "csp/infer", b"chunk")
    ((key_expr, payload, tag),) = q.replies
    assert (key_expr, payload) == ("csp/infer", b"chunk") and verify_reply(key, key_expr, payload, tag)
    pub = FakePublisher()
    reply = pb.StreamReply(error=pb.Error(code="INVALID_ARGUMENT", message="m"))
    t._publish(pub, "csp/r1/actions", reply)
    ((payload, tag),) = pub.puts
    assert payload == reply.SerializeToString() and verify_reply(key, "csp/r1/actions", payload, tag)
    assert not verify_reply(key, "csp/r2/actions", payload, tag)
    open_t = ZenohTransport(service(token=None))
    assert open_t._tag("csp/infer", b"x") is None
    q = FakeQuery()
    open_t._reply(q, "csp/infer", b"chunk")
    assert q.replies == [("csp/infer", b"chunk", None)]


def test_zenoh_pubsub_ignores_unauthenticated_samples_without_publishing():
    """No reply at all to an outsider: answering would let anyone make the server publish."""
    svc = service()
    t = ZenohTransport(svc)
    t._session = FakeSession()
    for attachment in (None, b"Bearer wrong"):
        asyncio.run(t._answer_sample(FakeSample("csp/r1/obs", b"\xff junk", attachment), 0.0))
    assert t._session.publishers == {} and errors(svc, "zenoh_pubsub") == 2
    asyncio.run(t._answer_sample(FakeSample("csp/r1/obs", b"\xff junk", b"Bearer s3cret"), 0.0))
    ((payload, tag),) = t._session.publishers["csp/r1/actions"].puts  # a tagged error reply
    assert pb.StreamReply.FromString(payload).error.code == "INVALID_ARGUMENT"
    assert verify_reply(reply_key(TOKEN), "csp/r1/actions", payload, tag)
    assert errors(svc, "zenoh_pubsub") == 2


# -- reply tags -----------------------------------------------------------------------------------
def test_reply_tags_match_the_published_test_vector():
    """Robots and servers of different versions must agree byte for byte: fixed vector."""
    key = reply_key(TOKEN)
    assert key.hex() == "0ca5f1a7b9db449251be98d0b154f915d00960b9b3979ff048e768fb796fb9cc"
    tag = sign_reply(key, "csp/r1/actions", b"\x01\x02payload")
    assert tag.startswith(b"csp-hmac-sha256-v1:") and tag.startswith(TAG_PREFIX)
    assert tag.hex() == (
        "6373702d686d61632d7368613235362d76313a"
        "f334cda5eacad2a98ab59537d1a7986000203597b7ad42e418e167a6b3bf849e"
    )
    label_mac = hmac.new(TOKEN.encode(), b"csp.v1 zenoh reply authentication", hashlib.sha256)
    assert key == label_mac.digest() and key != TOKEN.encode()


def test_verify_refuses_anything_but_the_exact_tag():
    key = reply_key(TOKEN)
    tag = sign_reply(key, "csp/r1/actions", b"payload")
    assert verify_reply(key, "csp/r1/actions", b"payload", tag)
    assert not verify_reply(key, "csp/r1/actions", b"payload!", tag)
    assert not verify_reply(key, "csp/r2/actions", b"payload", tag)
    assert not verify_reply(reply_key("other"), "csp/r1/actions", b"payload", tag)
    assert not verify_reply(key, "csp/r1/actions", b"payload", tag[:-1])
    assert not verify_reply(key, "csp/r1/actions", b"payload", tag + b"\0")
    assert not verify_reply(key, "csp/r1/actions", b"payload", tag[len(TAG_PREFIX) :])  # bare MAC
    assert not verify_reply(key, "csp/r1/actions", b"payload", b"csp-hmac-sha256-v2:" + tag[19:])
    for empty in (None, b""):
        assert not verify_reply(key, "csp/r1/actions", b"payload", empty)
    # key and payload are separated: moving a byte between them changes the tag
    assert sign_reply(key, "csp/a", b"bc") != sign_reply(key, "csp/ab", b"c")
    assert reply_key("a") != reply_key("b")
