"""Zenoh transport: query/reply (coarse then final), per-robot pub/sub, errors, token.

Peers only, on loopback, multicast scouting off: the client connects to the server's
tcp/127.0.0.1 endpoint explicitly.
"""

import contextlib
import queue
import time

import numpy as np
import pytest
import zenoh
from support import FixtureConfig, ServerThread, build_bundle, free_port, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import decode_chunk, make_observation, pb, to_tensor
from csp_protos.reply_auth import (
    RequestCounter,
    reply_counter,
    robot_keys,
    root_key,
    sign_request,
    verify_reply,
)
from csp_protos.zenoh_config import build_config
from csp_server.config import ServerConfig


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=16))
    return d


def start(bundle, **kw):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServerConfig.of(
        bundle=str(bundle), grpc="off", http="off", openpi="off", zenoh_listen=[endpoint], warmup_iters=1,
        global_threadpool=False, **kw,
    )  # fmt: skip
    return ServerThread(cfg), endpoint


def client(endpoint):
    return zenoh.open(build_config(connect=[endpoint]))


def obs(bundle, **kw):
    state, _ = sample_inputs(read_manifest(bundle))
    return make_observation(state, instruction="press the C key", **kw)


def query(session, key, payload, attachment=None, want=1, timeout=5.0):
    """Replies of one query as (ok, bytes); waits until ``want`` arrived (the server connects lazily).

    Consolidation NONE: the coarse and the final chunk are two replies on the same key, and
    zenoh's default consolidation would keep only the last.
    """
    deadline = time.monotonic() + timeout
    while True:
        replies = []
        for reply in session.get(
            key,
            payload=payload,
            attachment=attachment,
            timeout=2.0,
            consolidation=zenoh.ConsolidationMode.NONE,
        ):
            if reply.ok is not None:
                replies.append((True, reply.ok.payload.to_bytes()))
            else:
                replies.append((False, reply.err.payload.to_bytes()))
        if len(replies) >= want or time.monotonic() > deadline:
            return replies
        time.sleep(0.05)


@pytest.fixture(scope="module")
def served(bundle):
    srv, endpoint = start(bundle)
    with srv:
        session = client(endpoint)
        yield srv, session
        session.close()


def test_query_reply_coarse_then_final_and_spec(served, bundle):
    _, session = served
    (spec,) = query(session, "csp/spec", b"")
    assert spec[0] and pb.PolicySpec.FromString(spec[1]).chunk == 16
    replies = query(
        session, "csp/infer", obs(bundle, coarse_first=True, request_id=3).SerializeToString(), want=2
    )
    chunks = [decode_chunk(pb.ActionChunk.FromString(b)) for ok, b in replies if ok]
    assert [c.stage.name for c in chunks] == ["COARSE", "FINAL"]
    assert all(c.request_id == 3 and c.actions.shape == (16, 7) for c in chunks)


def test_query_errors_are_reply_errors_naming_the_field(served, bundle):
    _, session = served
    bad = obs(bundle)
    to_tensor(np.zeros(2, np.float32), bad.state["robot0_eef_pos"])
    ((ok, payload),) = query(session, "csp/infer", bad.SerializeToString())
    err = pb.Error.FromString(payload)
    assert not ok and err.code == "INVALID_ARGUMENT" and err.field == "state.robot0_eef_pos"
    ((ok, payload),) = query(session, "csp/infer", b"\xff\xfe not protobuf")
    assert not ok and pb.Error.FromString(payload).field == "payload"
    ((ok, _),) = query(session, "csp/infer", obs(bundle).SerializeToString())
    assert ok  # still serving


def test_pub_sub_per_robot(served, bundle):
    _, session = served
    got: queue.Queue = queue.Queue()
    sub = session.declare_subscriber("csp/arm7/actions", lambda s: got.put(s.payload.to_bytes()))
    pub = session.declare_publisher("csp/arm7/obs")
    msg = obs(bundle, tick=11, coarse_first=True).SerializeToString()
    replies = []
    deadline = time.monotonic() + 5
    while len(replies) < 2 and time.monotonic() < deadline:  # discovery may eat the first samples
        if not replies:
            pub.put(msg)
        with contextlib.suppress(queue.Empty):
            replies.append(pb.StreamReply.FromString(got.get(timeout=0.3)))
    stages = [pb.Stage.Name(r.chunk.stage) for r in replies[:2]]
    assert stages == ["COARSE", "FINAL"]
    assert replies[0].chunk.session_id == "arm7" and replies[0].chunk.start_tick == 11
    bad = obs(bundle)
    bad.instruction = "unknown task"
    pub.put(bad.SerializeToString())
    for _ in range(5):
        r = pb.StreamReply.FromString(got.get(timeout=5))
        if r.WhichOneof("body") == "error":
            break
    assert r.error.code == "INVALID_ARGUMENT" and r.error.field == "instruction"
    sub.undeclare()
    pub.undeclare()


def test_token_in_the_attachment(bundle, tmp_path):
    (tmp_path / "t").write_text("zz")
    srv, endpoint = start(bundle, token_file=str(tmp_path / "t"))
    with srv:
        session = client(endpoint)
        try:
            payload = obs(bundle).SerializeToString()
            ((ok, err),) = query(session, "csp/infer", payload)
            assert not ok and pb.Error.FromString(err).code == "UNAUTHENTICATED"
            ((ok, err),) = query(session, "csp/infer", payload, attachment=b"Bearer zz")
            assert not ok and pb.Error.FromString(err).code == "UNAUTHENTICATED"  # no token on the wire
            keys, count = robot_keys(root_key("zz"), "r1"), RequestCounter()
            signed = sign_request(keys, "csp/infer", count(), payload)
            ((ok, _),) = query(session, "csp/infer", payload, attachment=signed)
            assert ok
            ((ok, err),) = query(session, "csp/infer", payload, attachment=signed)  # the same again
            assert not ok and pb.Error.FromString(err).code == "UNAUTHENTICATED"
        finally:
            session.close()


def test_replies_are_authenticated_and_outsiders_get_no_answer(bundle, tmp_path):
    """With a token every reply carries an HMAC tag for its robot and request; a peer
    without the token can neither get an answer published on a robot's key nor forge a tag."""
    (tmp_path / "t").write_text("zz")
    keys, count = robot_keys(root_key("zz"), "r7"), RequestCounter()
    srv, endpoint = start(bundle, token_file=str(tmp_path / "t"))
    with srv:
        session = client(endpoint)
        got: queue.Queue = queue.Queue()
        sub = session.declare_subscriber(
            "csp/r7/actions",
            lambda s: got.put(
                (str(s.key_expr), s.payload.to_bytes(), s.attachment and s.attachment.to_bytes())
            ),
        )
        pub = session.declare_publisher("csp/r7/obs")
        sent = []
        try:
            deadline = time.monotonic() + 10
            while got.empty() and time.monotonic() < deadline:  # peers link lazily: resend
                payload = obs(bundle).SerializeToString()
                sent.append(count())
                pub.put(payload, attachment=sign_request(keys, "csp/r7/obs", sent[-1], payload))
                with contextlib.suppress(queue.Empty):
                    got.put(got.get(timeout=0.3))
            key_expr, payload, tag = got.get(timeout=5)
            assert pb.StreamReply.FromString(payload).WhichOneof("body") == "chunk"
            counter = reply_counter(tag)
            assert counter in sent and verify_reply(keys, key_expr, counter, payload, tag)
            assert not verify_reply(keys, "csp/r8/actions", counter, payload, tag)  # bound to the key
            assert not verify_reply(robot_keys(root_key("zz"), "r8"), key_expr, counter, payload, tag)
            assert not verify_reply(keys, key_expr, counter + 1, payload, tag)  # and to the request
            assert not verify_reply(robot_keys(root_key("other"), "r7"), key_expr, counter, payload, tag)
            while not got.empty():
                got.get_nowait()
            for _ in range(5):  # an outsider's observations are ignored, not answered
                pub.put(obs(bundle).SerializeToString())
            pub.put(payload, attachment=b"Bearer zz")
            time.sleep(0.5)
            assert got.empty()
            data = obs(bundle).SerializeToString()
            n = count()
            for reply in session.get(
                "csp/infer", payload=data, attachment=sign_request(keys, "csp/infer", n, data), timeout=5
            ):
                assert reply.ok is not None
                tag = reply.ok.attachment.to_bytes()
                assert verify_reply(keys, "csp/infer", n, reply.ok.payload.to_bytes(), tag)
        finally:
            sub.undeclare()
            pub.undeclare()
            session.close()


def test_zenoh_config_file_is_used_as_is(bundle, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = tmp_path / "zenoh.json5"
    listen = '{ endpoints: ["%s"] }'.replace("%s", endpoint)
    conf.write_text("{ mode: 'peer', listen: " + listen + ", scouting: { multicast: { enabled: false } } }")
    srv, _ = start(bundle, zenoh_config=str(conf))  # its own listen endpoint is ignored
    with srv:
        session = client(endpoint)
        try:
            replies = query(session, "csp/spec", b"")
            assert replies and replies[0][0] and pb.PolicySpec.FromString(replies[0][1]).chunk == 16
        finally:
            session.close()
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ValueError, match="not a valid Zenoh config"):
        build_config(config_file=str(bad))


def test_a_robot_flooding_its_key_is_held_to_its_window_while_others_are_answered(served, bundle):
    """One publisher puts thousands of observations on its key at once. It used to queue every
    one of them (7900 tasks, 6900 engine requests for 20000 samples), delaying every robot by
    seconds; now at most the window's 8 are in flight, the rest get RESOURCE_EXHAUSTED at once,
    and another robot (its own Zenoh session, as on its own computer) is answered meanwhile."""
    import threading

    srv, session = served
    endpoint = srv.endpoints["zenoh"]["listen"][0]
    engine = srv.app.engine
    other = client(endpoint)
    flood_replies: queue.Queue = queue.Queue()
    victim_replies: queue.Queue = queue.Queue()
    decls = [
        session.declare_subscriber("csp/flood/actions", lambda s: flood_replies.put(s.payload.to_bytes())),
        other.declare_subscriber("csp/victim/actions", lambda s: victim_replies.put(s.payload.to_bytes())),
    ]
    flood, victim = session.declare_publisher("csp/flood/obs"), other.declare_publisher("csp/victim/obs")
    decls += [flood, victim]
    msg = obs(bundle).SerializeToString()

    def until_answered(pub, replies, payload, tick=None, timeout=10.0):
        """Put ``payload`` every 0.3 s until a chunk (for ``tick``) comes back: discovery may eat
        the first samples, and a robot whose observation went unanswered sends again."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            pub.put(payload)
            with contextlib.suppress(queue.Empty):
                while True:
                    r = pb.StreamReply.FromString(replies.get(timeout=0.3))
                    if r.WhichOneof("body") == "chunk" and (tick is None or r.chunk.start_tick == tick):
                        return r
        return None

    try:
        assert until_answered(flood, flood_replies, msg) and until_answered(victim, victim_replies, msg)
        time.sleep(0.3)
        while not flood_replies.empty():
            flood_replies.get()
        peak, stop = [0], threading.Event()

        def watch():
            while not stop.is_set():
                peak[0] = max(peak[0], engine._inflight)
                time.sleep(0.0005)

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        try:
            for _ in range(3000):
                flood.put(msg)
            answer = until_answered(victim, victim_replies, obs(bundle, tick=5).SerializeToString(), tick=5)
        finally:
            stop.set()
            watcher.join()
        assert answer is not None, "the other robot got no chunk within 10 s of the flood"
        time.sleep(0.5)
        kinds: dict[str, int] = {}
        busy = None
        while not flood_replies.empty():
            r = pb.StreamReply.FromString(flood_replies.get())
            kinds[r.WhichOneof("body")] = kinds.get(r.WhichOneof("body"), 0) + 1
            if r.WhichOneof("body") == "error":
                busy = r.error
    finally:
        for d in decls:
            d.undeclare()
        other.close()
    assert peak[0] <= 8 + 1, f"{peak[0]} requests in the engine at once"  # the window, plus the victim
    assert kinds.get("chunk", 0) >= 8 and kinds.get("error", 0) > 0, kinds
    assert busy.code == "RESOURCE_EXHAUSTED" and "'flood' has 8 observations in flight" in busy.message
    assert busy.session_id == "flood"


def test_queries_past_max_pending_are_refused_with_a_reply_error(served, bundle):
    srv, session = served
    transport = srv.app.zenoh
    before = transport.options.max_pending
    transport.options.max_pending = 0  # every query is one too many
    try:
        replies = query(session, "csp/infer", obs(bundle).SerializeToString())
    finally:
        transport.options.max_pending = before
    assert len(replies) == 1 and not replies[0][0]
    err = pb.Error.FromString(replies[0][1])
    assert err.code == "RESOURCE_EXHAUSTED" and "in progress" in err.message
    assert query(session, "csp/infer", obs(bundle).SerializeToString())[0][0]  # and back to normal
