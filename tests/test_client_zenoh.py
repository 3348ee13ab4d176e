"""The client over Zenoh against a live csp-server: authenticated replies, replays, config file, prefix.

Issue 10 defect 1: with a token, any Zenoh peer could publish chunks on
``csp/<robot>/actions`` and the robot executed them. The server now tags every reply
(``csp_protos.reply_auth``); these tests put a rogue peer (no token) on the same network
as a real server and a real client, and check that nothing it sends is executed, that
every piece is counted, and that a genuine chunk it captured and replays is refused too.
"""

import contextlib
import json
import threading
import time
import types

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

import zenoh
from support import FixtureConfig, ServerThread, build_bundle, free_port

from csp_client.loop import ControlLoop, LoopConfig
from csp_client.mailbox import Mailbox
from csp_client.robots.mock import MockRobot
from csp_client.subscribers import Subscriber
from csp_client.transports.zenoh_link import ZenohLink
from csp_protos.codec import pb, to_tensor
from csp_protos.reply_auth import parse_request, reply_counter, robot_keys, root_key, sign_reply, verify_reply
from csp_protos.zenoh_config import build_config

TOKEN = "s3cret-token"
ROBOT = "arm7"


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("zenoh_bundle")
    build_bundle(d, FixtureConfig(hidden=16))
    return d


def _server(bundle, zport, **kw):
    from csp_server.config import ServerConfig

    cfg = ServerConfig.of(
        bundle=str(bundle),
        grpc="off",
        http="off",
        openpi="off",
        zenoh_listen=[f"tcp/127.0.0.1:{zport}"],
        warmup_iters=1,
        global_threadpool=False,
        grace_s=0.5,
        **kw,
    )
    return ServerThread(cfg)


@pytest.fixture(scope="module")
def secured(bundle, tmp_path_factory):
    token = tmp_path_factory.mktemp("tok") / "token"
    token.write_text(TOKEN + "\n")
    zport = free_port()
    with _server(bundle, zport, token_file=str(token)):
        yield f"tcp/127.0.0.1:{zport}"


class Replies(Subscriber):
    def __init__(self):
        self.versions = []

    def on_reply(self, reply, tick, verdict):
        self.versions.append(getattr(reply, "model_version", "error"))


def _wait(cond, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.02)
    return cond()


def test_a_rogue_peer_drives_nothing_and_every_injection_is_counted(secured):
    """A peer without the token reads the robot's observations and answers each with a chunk
    for exactly that request (the strongest forgery it can make), tagged with a wrong key or
    not at all, and replays genuine signed chunks it captured. None is executed."""
    rport = free_port()
    rogue = zenoh.open(build_config(listen=[f"tcp/127.0.0.1:{rport}"], connect=[secured]))
    link = ZenohLink(secured, robot_id=ROBOT, token=TOKEN)
    mb = Mailbox(link)
    forged, captured, stop = [0], [], threading.Event()
    actions_key = f"csp/{ROBOT}/actions"
    wrong_keys = robot_keys(root_key("guessed-token"), ROBOT)

    def forge(sample):  # on the rogue: answer the robot's observation before the server does
        if stop.is_set():
            return
        obs = pb.Observation.FromString(sample.payload.to_bytes())
        chunk = pb.ActionChunk(start_tick=obs.tick, request_id=obs.request_id, stage=pb.FINAL,
                               model_version="rogue")  # fmt: skip
        acts = np.zeros((16, 7), np.float32)
        acts[:, 2] = 0.25  # straight up at full speed, as in the attack of issue 10
        to_tensor(acts, chunk.actions)
        payload = pb.StreamReply(chunk=chunk).SerializeToString()
        claim = parse_request(sample.attachment.to_bytes())  # the request's counter is public
        tag = sign_reply(wrong_keys, actions_key, claim.counter, payload) if forged[0] % 2 else None
        rogue.put(actions_key, payload, attachment=tag)
        forged[0] += 1

    def capture(sample):  # the rogue sees the server's genuine, signed replies too
        att = sample.attachment
        captured.append((sample.payload.to_bytes(), att.to_bytes() if att is not None else None))

    subs = [
        rogue.declare_subscriber(f"csp/{ROBOT}/obs", forge),
        rogue.declare_subscriber(actions_key, capture),
    ]
    try:
        spec = mb.connect(20.0)
        assert _wait(lambda: len(list(link._session.info.peers_zid())) >= 2)  # gossip: linked to the rogue
        robot = MockRobot(spec.control_hz, max_steps=60, tolerance=0.0, observation=spec.observation)
        seen = Replies()
        loop = ControlLoop(robot, mb, spec, LoopConfig(max_steps=60, instruction=spec.instructions[0]),
                           subscribers=[seen])  # fmt: skip
        res = loop.run_episode(0)
        stop.set()
        assert forged[0] >= 3 and _wait(lambda: mb.stats.unverified == forged[0])
        assert "rogue" not in seen.versions and set(seen.versions) == {"fixture-1"}
        assert res.steps == 60 and res.chunks_accepted >= 3
        assert np.abs(robot.sent[:, 2]).max() < 0.25  # never the injected full-speed climb
        # replay: genuine signed chunks, already answered -> matched to nothing, refused
        keys = robot_keys(root_key(TOKEN), ROBOT)
        genuine = [
            c for c in captured if verify_reply(keys, actions_key, reply_counter(c[1]), *c)
        ]  # not its own
        assert len(genuine) >= 3
        before, unmatched = mb.stats.chunks, mb.stats.unmatched
        for payload, tag in genuine:
            rogue.put(actions_key, payload, attachment=tag)
        assert _wait(lambda: mb.stats.unmatched - unmatched == len(genuine))
        assert mb.stats.chunks == before and mb.poll() is None  # nothing reached the loop
    finally:
        stop.set()
        for s in subs:
            s.undeclare()
        mb.close()
        rogue.close()


def test_without_the_token_replies_cannot_be_checked_and_a_wrong_token_is_refused(secured):
    with Mailbox(ZenohLink(secured, robot_id="arm8", token="wrong")) as mb, pytest.raises(Exception) as err:
        mb.connect(5.0)
    assert "UNAUTHENTICATED" in str(err.value)


def test_cli_with_zenoh_config_file_prefix_and_mock_from_the_spec(bundle, tmp_path, capsys):
    """--zenoh-config (Zenoh's JSON5, used as is but connecting to the URL) and --zenoh-prefix
    reach a server with a non-default prefix; the mock observes what that bundle needs."""
    from csp_client.cli import main

    zport = free_port()
    conf = tmp_path / "client.json5"
    conf.write_text("{ mode: 'peer', scouting: { multicast: { enabled: false } }, // JSON5\n"
                    " connect: { endpoints: ['tcp/127.0.0.1:1'] } }")  # fmt: skip
    token = tmp_path / "t"
    token.write_text(TOKEN)
    with _server(bundle, zport, zenoh_prefix="fleet/cell3", token_file=str(token)):
        argv = ["--robot", "mock", "--server", f"zenoh://tcp/127.0.0.1:{zport}", "--zenoh-config", str(conf),
                "--zenoh-prefix", "fleet/cell3", "--token-file", str(token), "--max-steps", "30", "--json",
                "--session-id", "cell3-arm"]  # fmt: skip
        assert main(argv) == 0, capsys.readouterr().err
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert summary["chunks"] >= 2 and summary["steps"] == 30 and summary["unverified_replies"] == 0
        code = main([*argv[:6], "--max-steps", "30", "--connect-timeout", "2"])  # the default prefix: no spec
        assert code == 1 and "no policy spec on csp/spec" in capsys.readouterr().err
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    assert main(["--robot", "mock", "--server", "zenoh://tcp/127.0.0.1:1", "--zenoh-config", str(bad)]) == 1
    assert "--zenoh-config" in capsys.readouterr().err


def test_zenoh_query_mode_verifies_answers(secured):
    """In query mode a chunk answers a get; with the token it must carry the server's tag."""
    link = ZenohLink(secured, robot_id="arm9", token=TOKEN, mode="query")
    with Mailbox(link) as mb:
        spec = mb.connect(20.0)
        robot = MockRobot(spec.control_hz, max_steps=30, tolerance=0.0, observation=spec.observation)
        loop = ControlLoop(robot, mb, spec, LoopConfig(max_steps=30, instruction=spec.instructions[0]))
        res = loop.run_episode(0)
    assert res.steps == 30 and res.chunks_accepted >= 2 and mb.stats.unverified == 0
    with contextlib.suppress(Exception):
        link.close()


def _certs(d):
    """A CA, and server and robot certificates it signed (CN server / robot, for 127.0.0.1)."""
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")

    def run(*args):
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=csp-test-ca")
    for name in ("server", "robot"):
        (d / f"{name}.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
        run("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")  # fmt: skip


@pytest.mark.slow
def test_zenoh_mutual_tls_and_access_control_from_config_files(bundle, tmp_path, capsys):
    """The README's recipe: the server listens on TLS only, requires client certificates and
    lets the robot's certificate use only its own keys; the robot connects with its own."""
    from csp_client.cli import main

    _certs(tmp_path)
    port = free_port()
    d = tmp_path
    tls_server = (
        f'tls: {{ listen_certificate: "{d}/server.pem", listen_private_key: "{d}/server.key", '
        f'root_ca_certificate: "{d}/ca.pem", enable_mtls: true }}'
    )
    acl = """access_control: { enabled: true, default_permission: "deny",
      rules: [
        { id: "in", permission: "allow", flows: ["ingress"],
          messages: ["put", "query", "declare_subscriber"],
          key_exprs: ["csp/robot/obs", "csp/robot/actions", "csp/infer", "csp/spec"] },
        { id: "out", permission: "allow", flows: ["egress"],
          messages: ["put", "reply", "declare_subscriber", "declare_queryable"],
          key_exprs: ["csp/*/obs", "csp/robot/actions", "csp/infer", "csp/spec"] } ],
      subjects: [ { id: "robots", cert_common_names: ["robot"] } ],
      policies: [ { rules: ["in", "out"], subjects: ["robots"] } ] }"""
    (d / "server.json5").write_text(
        f'{{ mode: "peer", listen: {{ endpoints: ["tls/127.0.0.1:{port}"] }},'
        f" scouting: {{ multicast: {{ enabled: false }} }},"
        f" transport: {{ link: {{ {tls_server} }} }}, {acl} }}"
    )
    (d / "robot.json5").write_text(
        f'{{ mode: "client", transport: {{ link: {{ tls: {{ root_ca_certificate: "{d}/ca.pem",'
        f' enable_mtls: true, connect_certificate: "{d}/robot.pem",'
        f' connect_private_key: "{d}/robot.key" }} }} }} }}'
    )
    (d / "nocert.json5").write_text(
        f'{{ mode: "client", transport: {{ link: {{ tls: {{ root_ca_certificate: "{d}/ca.pem" }} }} }} }}'
    )
    (d / "token").write_text(TOKEN)
    from csp_server.config import ServerConfig

    cfg = ServerConfig.of(
        bundle=str(bundle),
        grpc="off",
        http="off",
        openpi="off",
        zenoh_config=str(d / "server.json5"),
        token_file=str(d / "token"),
        warmup_iters=1,
        global_threadpool=False,
        grace_s=0.5,
    )
    with ServerThread(cfg):
        url = f"zenoh://tls/127.0.0.1:{port}"
        base = ["--robot", "mock", "--server", url, "--token-file", str(d / "token"), "--max-steps", "20",
                "--json", "--connect-timeout", "3", "--first-chunk-timeout", "5"]  # fmt: skip
        assert main([*base, "--zenoh-config", str(d / "robot.json5"), "--session-id", "robot"]) == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert summary["steps"] == 20 and summary["chunks"] >= 1
        # another robot id: the access control lets none of its observations through
        assert main([*base, "--zenoh-config", str(d / "robot.json5"), "--session-id", "other"]) == 1
        assert "no action chunk from the server within 5 s" in capsys.readouterr().err
        # no client certificate: no TLS session at all
        assert main([*base, "--zenoh-config", str(d / "nocert.json5"), "--session-id", "robot"]) == 1
        assert "cannot open a session" in capsys.readouterr().err


class _Payload:
    def __init__(self, data):
        self.data = data

    def to_bytes(self):
        return self.data


class _Answer:
    """zenoh.Reply as the link's get() callback receives it: ``ok`` a sample or ``err`` an error
    (reply_err carries a payload and no attachment, so it cannot carry the server's tag)."""

    def __init__(self, ok=None, err=None):
        self.ok, self.err = ok, err


def test_query_mode_an_untagged_error_from_a_rogue_cancels_no_genuine_request():
    """Issue 24: a rogue answering a get with reply_err (which has no tag) must not complete the
    request: the genuine chunk that follows still reaches the loop; a forged chunk never does."""
    link = ZenohLink("tcp/127.0.0.1:1", robot_id=ROBOT, token=TOKEN, mode="query")
    mb = Mailbox(link)
    link._events = mb
    ticket = mb.request({}, 0)
    counter, rid = 7, ticket.request_id
    err = pb.Error(code="INTERNAL", message="rogue", request_id=rid)
    rogue_err = types.SimpleNamespace(payload=_Payload(err.SerializeToString()))
    link._on_reply(counter, rid, _Answer(err=rogue_err))
    forged = pb.ActionChunk(request_id=rid, stage=pb.FINAL, model_version="forged")
    to_tensor(np.ones((16, 7), np.float32), forged.actions)
    data = forged.SerializeToString()
    rogue_keys = robot_keys(root_key("not-the-token"), ROBOT)
    for att in (None, _Payload(sign_reply(rogue_keys, link.keys.infer, counter, data))):
        sample = types.SimpleNamespace(payload=_Payload(data), attachment=att)
        link._on_reply(counter, rid, _Answer(ok=sample))
    good = pb.ActionChunk(request_id=rid, stage=pb.FINAL, model_version="genuine")
    to_tensor(np.zeros((16, 7), np.float32), good.actions)
    data = good.SerializeToString()
    att = _Payload(sign_reply(robot_keys(root_key(TOKEN), ROBOT), link.keys.infer, counter, data))
    link._on_reply(counter, rid, _Answer(ok=types.SimpleNamespace(payload=_Payload(data), attachment=att)))
    got = []
    while (r := mb.poll()) is not None:
        got.append(r)
    assert [getattr(r, "model_version", r.__class__.__name__) for r in got] == ["ReplyError", "genuine"]
    assert not got[0].trusted and mb.stats.unverified == 2 and mb.stats.unmatched == 0
