"""Transports: URL parsing, fault injection, and end to end against a live csp-server on loopback.

The end-to-end tests build a synthetic bundle (csp_server.fixtures, needs onnx) and skip
cleanly when the server side is not installed. One test runs ``csp-server`` as a process so
it can be killed with SIGKILL and restarted on the same port (reconnection, session resume).
"""

import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from csp_client.faults import FaultInjector
from csp_client.loop import ControlLoop, LoopConfig, summarize
from csp_client.policies import GoalPolicy, fake_spec
from csp_client.robots.mock import MockRobot
from csp_client.transports.inprocess import InProcessTransport
from csp_client.transports.urls import parse_server_url


def test_server_urls():
    u = parse_server_url("grpc://127.0.0.1:50051")
    assert (u.scheme, u.target) == ("grpc", "127.0.0.1:50051")
    assert parse_server_url("grpc://[::1]:50051").target == "[::1]:50051"
    z = parse_server_url("zenoh://tcp/127.0.0.1:7447")
    assert (z.scheme, z.endpoint, z.port) == ("zenoh", "tcp/127.0.0.1:7447", 7447)
    assert parse_server_url("fake://").scheme == "fake"
    for bad in ("127.0.0.1:50051", "http://x:1", "grpc://host", "grpc://h:99999", "zenoh://127.0.0.1:7447"):
        with pytest.raises(ValueError):
            parse_server_url(bad)


def test_fault_injector_delays_and_drops():
    spec = fake_spec(8, 50.0)
    inner = InProcessTransport(GoalPolicy(spec), spec)
    obs = {"robot0_eef_pos": np.zeros(3), "object": np.ones(3)}
    with FaultInjector(inner, latency_s=0.06, jitter_s=0.02, seed=3) as tr:
        tr.connect()
        for t in range(5):
            tr.request(obs, t)
        got, deadline = [], time.monotonic() + 2.0
        while len(got) < 5 and time.monotonic() < deadline:
            r = tr.poll()
            if r is None:
                time.sleep(0.002)
            else:
                got.append(r)
    assert len(got) == 5
    lat = [c.latency_s for c in got]
    assert min(lat) >= 0.045 and max(lat) < 0.5
    assert {c.start_tick for c in got} == set(range(5))
    inner = InProcessTransport(GoalPolicy(spec), spec)
    with FaultInjector(inner, loss=0.5, seed=0) as tr:
        tr.connect()
        n = 0
        for t in range(100):  # one at a time: the outbox keeps only the newest unsent request
            tr.request(obs, t)
            time.sleep(0.003)
            while tr.poll() is not None:
                n += 1
        time.sleep(0.05)
        while tr.poll() is not None:
            n += 1
        dropped = tr.fault_stats.dropped_requests
        assert 25 < dropped < 75 and 0 < n <= 100 - dropped  # (a loaded machine may merge unsent ones)
        tr.partition(True)
        assert not tr.connected
        tr.request(obs, 300)
        time.sleep(0.05)
        assert tr.poll() is None


# ----------------------------------------------------------------------- live server
@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    fixtures = pytest.importorskip("csp_server.fixtures")
    d = tmp_path_factory.mktemp("client_bundle")
    fixtures.build_bundle(d, fixtures.FixtureConfig(hidden=16))
    return d


@pytest.fixture(scope="module")
def live(bundle):
    from csp_server.config import ServerConfig
    from csp_server.fixtures import ServerThread, free_port

    zport = free_port()
    cfg = ServerConfig(
        bundle=str(bundle),
        grpc="127.0.0.1:0",
        http="off",
        openpi="off",
        zenoh_listen=[f"tcp/127.0.0.1:{zport}"],
        warmup_iters=1,
        global_threadpool=False,
    )
    with ServerThread(cfg) as srv:
        yield {"grpc": srv.endpoints["grpc"], "zenoh": f"zenoh://tcp/127.0.0.1:{zport}"}


@pytest.mark.parametrize(
    "kind,coarse,zmode",
    [("grpc", False, ""), ("grpc", True, ""), ("zenoh", True, "pubsub"), ("zenoh", False, "query")],
)
def test_end_to_end_against_a_live_server(live, kind, coarse, zmode):
    from csp_client.transports.factory import open_transport

    tr = open_transport(live[kind], session_id=f"arm-{kind}-{zmode or 'g'}", zenoh_mode=zmode or "pubsub")
    with tr:
        spec = tr.connect(10.0)
        assert (spec.chunk, spec.action_dim, spec.control_hz) == (16, 7, 20.0)
        assert spec.coarse_available and spec.instructions
        robot = MockRobot(spec.control_hz, max_steps=40, tolerance=0.0)
        cfg = LoopConfig(max_steps=40, instruction=spec.instructions[0], coarse_first=coarse)
        loop = ControlLoop(robot, tr, spec, cfg)
        res = loop.run_episode(0)
    assert res.steps == 40 and res.starvation_ticks == 0
    assert res.chunks_accepted >= 3 and res.latencies_ms
    if coarse:
        assert loop.scheduler.stats.accepted_coarse > 0
    s = summarize([res], spec).as_dict()
    assert s["chunk_latency_ms_p50"] < 200


def test_server_errors_come_back_as_replies(live):
    """An instruction the bundle does not know is refused per observation; the link stays up."""
    from csp_client.transports.factory import open_transport

    tr = open_transport(live["grpc"], session_id="arm-err")
    with tr:
        spec = tr.connect(10.0)
        obs = {
            "robot0_eef_pos": np.zeros(3),
            "robot0_eef_quat": np.zeros(4),
            "robot0_gripper_qpos": np.zeros(2),
        }
        tr.request(obs, 0, instruction="juggle three oranges")
        deadline, reply = time.monotonic() + 5, None
        while reply is None and time.monotonic() < deadline:
            reply = tr.poll() or time.sleep(0.01)
        assert reply is not None and not hasattr(reply, "actions")
        assert reply.code == "INVALID_ARGUMENT" and tr.connected
        tr.request(obs, 1, instruction=spec.instructions[0])
        deadline, reply = time.monotonic() + 5, None
        while reply is None and time.monotonic() < deadline:
            reply = tr.poll() or time.sleep(0.01)
        assert reply is not None and reply.actions.shape == (16, 7)


def _server_cmd(bundle, port):
    exe = shutil.which("csp-server", path=os.path.dirname(sys.executable))
    if exe is None:
        pytest.skip("csp-server is not installed")
    return [exe, "--bundle", str(bundle), "--grpc", f"127.0.0.1:{port}", "--http", "off", "--openpi", "off",
            "--no-zenoh", "--warmup-iters", "1"]  # fmt: skip


@pytest.mark.slow
def test_server_kill_zero_twist_then_reconnect_and_resume(bundle):
    """SIGKILL the server mid-episode: zero twist quickly; restart it: the same episode resumes."""
    from csp_client.transports.grpc_transport import GrpcTransport
    from csp_server.fixtures import free_port

    port = free_port()
    proc = subprocess.Popen(_server_cmd(bundle, port), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    tr = GrpcTransport(f"127.0.0.1:{port}", session_id="arm-restart")
    procs = [proc]
    try:
        spec = tr.connect(30.0)
        robot = MockRobot(spec.control_hz, max_steps=400, tolerance=0.0)
        loop = ControlLoop(robot, tr, spec, LoopConfig(max_steps=400, instruction=spec.instructions[0]))
        events = {}

        def hook(tick, now, cmd):
            if tick == 20:
                procs[0].send_signal(signal.SIGKILL)
                events["killed"] = time.monotonic()
                events["accepted"] = loop.scheduler.stats.accepted
            if "killed" in events and "zero" not in events and np.all(cmd[:6] == 0.0):
                events["zero"] = now
                procs.append(subprocess.Popen(_server_cmd(bundle, port), stdout=subprocess.DEVNULL,
                                              stderr=subprocess.DEVNULL))  # fmt: skip
            if "zero" in events and "resumed_at" not in events:
                if loop.scheduler.stats.accepted > events["accepted"]:
                    events["resumed_at"] = tick
            elif "resumed_at" in events and tick > events["resumed_at"] + 10:
                loop.stop.set()

        loop.tick_hook = hook
        res = loop.run_episode(0)
    finally:
        tr.close()
        for p in procs:
            p.kill()
            p.wait(10)
    assert events["zero"] - events["killed"] < 0.6
    assert res.link_downs >= 1
    assert "resumed_at" in events, f"no chunk after the restart ({tr.stats})"
    assert tr.stats.reconnects >= 1


def test_signal_handler_thread_safety_smoke():
    """The stop event is a plain threading.Event: setting it from another thread ends the loop."""
    spec = fake_spec(16, 50.0)
    tr = InProcessTransport(GoalPolicy(spec), spec)
    spec = tr.connect()
    loop = ControlLoop(MockRobot(50.0, max_steps=1000, tolerance=0.0), tr, spec, LoopConfig(max_steps=1000))
    threading.Timer(0.3, loop.stop.set).start()
    with tr:
        res = loop.run_episode(0)
    assert res.interrupted
