"""Connections a token-less peer can hold: caps, idle and head timeouts, 431, accept-log limits.

The attack (issue 23, finding 5): at ``ulimit -n 1024``, 1,100 idle sockets stopped new robots
on every transport and the server logged 845,300 accept errors in 20 s. Here a subprocess
server runs at a 256-descriptor limit against 300 idle sockets on each of HTTP and gRPC.
"""

import json
import logging
import os
import resource
import socket
import subprocess
import sys
import time

import grpc
import httpx
import pytest
from support import FixtureConfig, ServerThread, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import make_observation, pb
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server.app import ServerApp
from csp_server.config import ServerConfig
from csp_server.fdlimit import RESERVED_FDS, RateLimitFilter, connection_cap
from csp_server.grpc_transport import GrpcTransport
from csp_server.http_transport import MAX_HEAD_BYTES


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=16))
    return d


def config(bundle, **kw):
    base = dict(bundle=str(bundle), grpc="127.0.0.1:0", http="127.0.0.1:0", openpi="off", no_zenoh=True)
    return ServerConfig.of(**{**base, "warmup_iters": 1, "global_threadpool": False, **kw})


def hostport(url):
    host, port = url.split("//", 1)[1].rsplit(":", 1)
    return host, int(port)


def idle_sockets(addr, n):
    socks = []
    for _ in range(n):
        s = socket.create_connection(addr, timeout=5)
        socks.append(s)
    return socks


def closed_by_peer(sock, within_s):
    """True when the server closes ``sock`` (EOF or reset) before ``within_s`` passes."""
    end = time.monotonic() + within_s
    try:
        while (left := end - time.monotonic()) > 0:
            sock.settimeout(left)
            if sock.recv(1 << 16) == b"":
                return True
    except (ConnectionResetError, BrokenPipeError):
        return True
    except TimeoutError:
        pass
    return False


def _limit_fds():
    resource.setrlimit(resource.RLIMIT_NOFILE, (256, 256))


def test_at_256_descriptors_300_idle_sockets_per_transport_leave_robots_served(bundle):
    proc = subprocess.Popen(
        [sys.executable, "-m", "csp_server.cli", "--bundle", str(bundle), "--json", "--grpc", "127.0.0.1:0",
         "--http", "127.0.0.1:0", "--openpi", "off", "--no-zenoh", "--warmup-iters", "1",
         "--header-timeout-s", "1", "--grpc-handshake-timeout-s", "1", "--grace-s", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_limit_fds,
    )  # fmt: skip
    held = []
    try:
        ready = json.loads(proc.stdout.readline())
        http_addr, grpc_addr = hostport(ready["http"]), hostport(ready["grpc"])
        for addr in (http_addr, grpc_addr):
            held += idle_sockets(addr, 300)  # more than the server has descriptors for
        fds = len(os.listdir(f"/proc/{proc.pid}/fd"))
        assert fds < 256, fds  # the caps kept the server below its limit
        # a robot on HTTP is served at once: the cap evicts a connection that sent nothing
        with httpx.Client(base_url=ready["http"], timeout=5) as http:
            assert http.get("/livez").status_code == 200
        # a robot on gRPC: the idle ones are closed after --grpc-handshake-timeout-s, then it connects
        state, _ = sample_inputs(read_manifest(bundle))
        with grpc.insecure_channel(f"{grpc_addr[0]}:{grpc_addr[1]}") as ch:
            chunk = pb_grpc.PolicyServiceStub(ch).Infer(
                make_observation(state, instruction="press the C key"), timeout=20, wait_for_ready=True
            )
        assert chunk.stage == pb.FINAL
    finally:
        for s in held:
            s.close()
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert err.count("out of system resource") <= 2, err[-2000:]


def test_the_descriptor_share_leaves_room_for_the_rest():
    assert connection_cap(1024, 3) == (1024 - RESERVED_FDS) // 3
    assert 3 * connection_cap(256, 3) + RESERVED_FDS <= 256
    assert connection_cap(100, 2) == 8  # never none at all


def test_the_timeouts_and_cap_reach_uvicorn_and_grpc_core(bundle):
    cfg = config(
        bundle, max_connections=77, idle_timeout_s=3.5, header_timeout_s=1.5, grpc_handshake_timeout_s=2.5
    )
    with ServerThread(cfg) as srv:
        app: ServerApp = srv.app
        opts = dict(app.grpc.channel_options())
        assert opts["grpc.max_allowed_incoming_connections"] == 77
        assert opts["grpc.max_connection_idle_ms"] == 3500
        # its own, short timeout: a silent socket holds a gRPC slot 2.5 s, not the HTTP head's 1.5 s
        assert opts["grpc.server_handshake_timeout_ms"] == 2500
        uv = app.http.config
        assert uv.timeout_keep_alive == 3.5 and uv.h11_max_incomplete_event_size == MAX_HEAD_BYTES
        assert uv.http_protocol_class.limits.max_connections + uv.backlog == 77
        assert uv.http_protocol_class.limits.header_timeout_s == 1.5


def test_without_a_cap_grpc_core_gets_none():
    names = dict(GrpcTransport(None, "127.0.0.1:0").channel_options())  # type: ignore[arg-type]
    assert "grpc.max_allowed_incoming_connections" not in names


def test_http_closes_silent_and_dribbling_connections_after_the_head_timeout(bundle):
    with ServerThread(config(bundle, header_timeout_s=0.5, grpc="off")) as srv:
        addr = hostport(srv.endpoints["http"])
        (silent,) = idle_sockets(addr, 1)
        assert closed_by_peer(silent, within_s=10)
        # slowloris: a byte of the head every 0.1 s never completes it
        slow = socket.create_connection(addr, timeout=5)
        head = b"GET /livez HTTP/1.1\r\nHost: x\r\n" + b"X-Pad: " + b"a" * 400
        closed = False
        for i in range(len(head)):
            try:
                slow.sendall(head[i : i + 1])
            except (BrokenPipeError, ConnectionResetError):
                closed = True
                break
            time.sleep(0.1)
        assert closed or closed_by_peer(slow, within_s=1)
        # a keep-alive client that does send requests is answered on the same connection
        with httpx.Client(base_url=srv.endpoints["http"], timeout=5) as http:
            for _ in range(3):
                assert http.get("/livez").status_code == 200
        silent.close()
        slow.close()


def test_at_the_http_cap_a_new_client_evicts_an_idle_socket(bundle):
    with ServerThread(config(bundle, max_connections=4, grpc="off")) as srv:
        addr = hostport(srv.endpoints["http"])
        held = idle_sockets(addr, 4)
        time.sleep(0.2)  # accepted
        with httpx.Client(base_url=srv.endpoints["http"], timeout=5) as http:
            assert http.get("/livez").status_code == 200
        assert sum(closed_by_peer(s, within_s=2) for s in held) >= 1
        for s in held:
            s.close()


def test_http_probes_answer_head_and_a_huge_header_gets_431(bundle):
    with (
        ServerThread(config(bundle, grpc="off")) as srv,
        httpx.Client(base_url=srv.endpoints["http"], timeout=10) as http,
    ):
        assert http.head("/livez").status_code == 200
        assert http.head("/readyz").status_code == 200
        big = http.get("/livez", headers={"X-Big": "a" * (1 << 20)})
        assert big.status_code == 431
        bad = socket.create_connection(hostport(srv.endpoints["http"]), timeout=5)
        bad.sendall(b"NOT HTTP\r\n\r\n")  # malformed, not too large: still a 400
        assert bad.recv(100).startswith(b"HTTP/1.1 400")
        bad.close()
        # Location is relative: an attacker's Host header does not end up in it
        r = http.get("/metrics/", headers={"Host": "evil.example"}, follow_redirects=False)
        assert r.status_code == 307 and r.headers["location"] == "/metrics"
        assert http.get("//evil.example/", follow_redirects=False).status_code == 404
        assert http.get("/livez").status_code == 200  # a normal header still passes


def test_a_refused_huge_session_id_is_not_echoed_whole(bundle):
    with ServerThread(config(bundle, http="off")) as srv:
        state, _ = sample_inputs(read_manifest(bundle))
        sid = "s" * (1 << 20)
        with grpc.insecure_channel(srv.endpoints["grpc"].removeprefix("grpc://")) as ch:
            stub = pb_grpc.PolicyServiceStub(ch)
            (reply,) = list(stub.StreamInfer(iter([make_observation(state, session_id=sid)]), timeout=10))
        assert reply.error.code == "INVALID_ARGUMENT" and reply.error.field == "session_id"
        assert len(reply.error.session_id) < 300 and reply.error.session_id.startswith("s" * 200)


def test_accept_errors_are_logged_once_per_interval_with_their_count():
    logger = logging.getLogger("test.accept-flood")
    logger.propagate = False
    lines: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record):
            lines.append(record.getMessage())

    logger.addHandler(Keep())
    f = RateLimitFilter(logger, ("socket.accept() out of system resource",), interval_s=0.2)
    logger.addFilter(f)
    for _ in range(1000):
        logger.error("socket.accept() out of system resource\nsocket: <socket fd=3>\nTraceback ...")
    logger.error("another message")  # other lines pass untouched
    time.sleep(0.25)
    logger.error("socket.accept() out of system resource")
    assert lines[0] == "socket.accept() out of system resource"  # the first line only
    assert lines[1] == "another message"
    assert lines[2].endswith("(and 999 more like it in the last 0.2 s)")
    assert len(lines) == 3
