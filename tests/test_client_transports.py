"""Links: URL parsing, the wire mapping, fault injection, and end to end against a live csp-server.

The end-to-end tests build a synthetic bundle (support, needs onnx) and skip
cleanly when the server side is not installed. One test runs ``csp-server`` as a process so
it can be killed with SIGKILL and restarted on the same port (reconnection, session resume).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from csp_client.faults import FaultyLink
from csp_client.loop import ControlLoop, LoopConfig
from csp_client.mailbox import Mailbox
from csp_client.messages import Chunk, ReplyError, Request, Stage, Ticket
from csp_client.policies import GoalPolicy, fake_spec
from csp_client.results import summarize
from csp_client.robots.mock import MockRobot
from csp_client.subscribers import OnTick
from csp_client.transports.inprocess import InProcessLink
from csp_client.transports.urls import parse_server_url
from csp_core.hostport import format_hostport, parse_hostport


def test_hostport_is_parsed_one_way():
    assert parse_hostport("127.0.0.1:50051") == ("127.0.0.1", 50051)
    assert parse_hostport(" [::1]:7447 ") == ("::1", 7447)
    assert parse_hostport("localhost:0", allow_port_zero=True) == ("localhost", 0)
    assert format_hostport("::1", 50051) == "[::1]:50051" and format_hostport("h", 1) == "h:1"
    for bad, msg in [("localhost:0", "outside 1..65535"), ("h:x", "non-numeric"), ("h", "HOST:PORT"),
                     (":80", "HOST:PORT"), ("[::1]", "HOST:PORT"), ("h:65536", "outside")]:  # fmt: skip
        with pytest.raises(ValueError, match=msg):
            parse_hostport(bad, "--grpc")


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


def test_wire_casts_to_the_spec_and_refuses_bad_chunks_as_replies():
    pytest.importorskip("grpc")
    from csp_client.transports.wire import encode_request, reply_from_chunk
    from csp_protos.codec import ObservationSchema, pb, to_tensor

    spec = fake_spec(8, 20.0)
    obs = {"robot0_eef_pos": np.arange(3.0), "robot0_eef_quat": np.zeros(4), "robot0_gripper_qpos": [0, 0]}
    obs |= {"object": np.ones(3), "_sim_state": np.zeros(9), "extra": np.zeros(2)}
    msg = encode_request(Request(Ticket(7, 3, 0.0), obs, "reach", True), spec, "arm")
    assert (msg.request_id, msg.tick, msg.session_id, msg.coarse_first) == (7, 3, "arm", True)
    assert set(msg.state) == set(spec.obs_keys)  # exactly the spec's keys
    decoded = ObservationSchema(spec.observation).decode(msg)  # what the server accepts: float32
    np.testing.assert_array_equal(decoded["robot0_eef_pos"], np.arange(3, dtype=np.float32))
    good = pb.ActionChunk(start_tick=3, request_id=7, stage=pb.FINAL, model_version="m")
    to_tensor(np.ones((8, 7), np.float32), good.actions)
    chunk = reply_from_chunk(good)
    assert isinstance(chunk, Chunk) and chunk.stage is Stage.FINAL and chunk.actions.shape == (8, 7)
    assert not chunk.actions.flags.writeable  # a view of the message, not a copy
    bad = pb.ActionChunk(start_tick=3, request_id=8)
    to_tensor(np.full((8, 7), np.nan, np.float32), bad.actions)
    err = reply_from_chunk(bad)
    assert isinstance(err, ReplyError) and err.code == "DATA_LOSS" and err.request_id == 8


def test_fault_decorator_over_the_in_process_link_delays_drops_and_partitions():
    spec = fake_spec(8, 50.0)
    obs = {"robot0_eef_pos": np.zeros(3), "object": np.ones(3)}
    link = FaultyLink(InProcessLink(GoalPolicy(spec), spec), latency_s=0.06, jitter_s=0.02, seed=3)
    with Mailbox(link) as mb:
        mb.connect()
        got, deadline = [], time.monotonic() + 2.0
        for t in range(5):
            mb.request(obs, t)
            time.sleep(0.005)  # one at a time: the slot keeps only the newest unsent observation
        while len(got) < 5 and time.monotonic() < deadline:
            r = mb.poll()
            if r is None:
                time.sleep(0.002)
            else:
                got.append(r)
    assert len(got) == 5
    lat = [c.latency_s for c in got]
    assert min(lat) >= 0.045 and max(lat) < 0.5
    assert {c.start_tick for c in got} == set(range(5))
    link = FaultyLink(InProcessLink(GoalPolicy(spec), spec), loss=0.5, seed=0)
    with Mailbox(link) as mb:
        mb.connect()
        n = 0
        for t in range(100):
            mb.request(obs, t)
            time.sleep(0.003)
            while mb.poll() is not None:
                n += 1
        time.sleep(0.05)
        while mb.poll() is not None:
            n += 1
        dropped = link.fault_stats.dropped_requests
        assert 25 < dropped < 75 and 0 < n <= 100 - dropped  # (a loaded machine may merge unsent ones)
        link.partition(True)
        assert not mb.connected and mb.stats.disconnects == 1
        mb.request(obs, 300)
        time.sleep(0.05)
        assert mb.poll() is None and mb.stats.sent == 100 - mb.stats.replaced_unsent
        link.loss = 0.0
        link.partition(False)  # healed: the held-back observation goes out now
        assert mb.connected and mb.stats.reconnects == 1
        deadline, reply = time.monotonic() + 2.0, None
        while reply is None and time.monotonic() < deadline:
            reply = mb.poll() or time.sleep(0.002)
    assert reply is not None and reply.start_tick == 300


def test_reply_loss_drops_single_replies():
    spec = fake_spec(8, 50.0)
    link = FaultyLink(InProcessLink(GoalPolicy(spec), spec), reply_loss=1.0)
    with Mailbox(link) as mb:
        mb.connect()
        mb.request({"robot0_eef_pos": np.zeros(3), "object": np.ones(3)}, 0, coarse_first=True)
        time.sleep(0.05)
        assert mb.poll() is None and link.fault_stats.dropped_replies == 2  # COARSE and FINAL
        assert mb.connected


# ----------------------------------------------------------------------- live server
@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    fixtures = pytest.importorskip("support")
    d = tmp_path_factory.mktemp("client_bundle")
    fixtures.build_bundle(d, fixtures.FixtureConfig(hidden=16))
    return d


@pytest.fixture(scope="module")
def live(bundle):
    from support import ServerThread, free_port

    from csp_server.config import ServerConfig

    zport = free_port()
    cfg = ServerConfig.of(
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
    from csp_client.transports.factory import open_link

    link = open_link(live[kind], session_id=f"arm-{kind}-{zmode or 'g'}", zenoh_mode=zmode or "pubsub")
    with Mailbox(link) as tr:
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
    from csp_client.transports.factory import open_link

    with Mailbox(open_link(live["grpc"], session_id="arm-err")) as tr:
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
    from support import free_port

    from csp_client.transports.grpc_link import GrpcLink

    port = free_port()
    proc = subprocess.Popen(_server_cmd(bundle, port), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    tr = Mailbox(GrpcLink(f"127.0.0.1:{port}", session_id="arm-restart"))
    procs = [proc]
    try:
        spec = tr.connect(30.0)
        robot = MockRobot(spec.control_hz, max_steps=400, tolerance=0.0)
        loop = ControlLoop(robot, tr, spec, LoopConfig(max_steps=400, instruction=spec.instructions[0]))
        events = {}

        def hook(t):
            tick, now, cmd = t.index, t.now, t.cmd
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

        loop.subscribers.append(OnTick(hook))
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


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_real_signal_finishes_the_tick_zeroes_the_twist_summarises_and_exits_128_plus_it(
    sig, monkeypatch, capsys
):
    """csp-client's own handler, a real signal: it arrives inside the robot's apply() of the
    fifth tick; that tick finishes, no other starts, the twist is zeroed and the robot stopped,
    the summary is printed, and the exit code is 128 + the signal."""
    from csp_client.cli import main
    from csp_client.safety import SafetyFilter

    events = []
    apply, stop, zero = MockRobot.apply, MockRobot.stop, SafetyFilter.zero

    def apply_then_signal(self, action):
        events.append(("apply", action.copy()))
        if sum(e[0] == "apply" for e in events) == 5:
            os.kill(os.getpid(), sig)  # Python runs the handler here, mid-tick
            events.append(("signalled",))
        return apply(self, action)

    def recorded_stop(self):
        events.append(("stop",))
        stop(self)

    def recorded_zero(self):
        cmd = zero(self)
        events.append(("zero", cmd.copy()))
        return cmd

    monkeypatch.setattr(MockRobot, "apply", apply_then_signal)
    monkeypatch.setattr(MockRobot, "stop", recorded_stop)
    monkeypatch.setattr(SafetyFilter, "zero", recorded_zero)
    unhandled = []  # a net, so a client that installs no handler fails this test, not the run
    previous = signal.signal(sig, lambda signum, frame: unhandled.append(signum))
    try:
        code = main(["--robot", "mock", "--server", "fake://", "--episodes", "3", "--max-steps", "400",
                     "--json"])  # fmt: skip
    finally:
        signal.signal(sig, previous)
    out, err = capsys.readouterr()
    assert not unhandled and code == 128 + sig, err
    kinds = [e[0] for e in events]
    # no tick after it; the filter's twist zeroed, the robot told to stop (Robot.stop: zero
    # twist now), and again when the robot is closed
    assert kinds == ["apply"] * 5 + ["signalled", "zero", "stop", "stop"]
    assert np.all(events[6][1][:6] == 0.0)
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["interrupted"] is True and summary["episodes"] == 1 and summary["steps"] == 5
    assert summary["per_episode"][0]["interrupted"] is True
    assert "episode 1/3: interrupted, 5 steps" in err


def test_mock_robot_observes_what_any_bundle_needs(tmp_path, capsys):
    """Issue 10 defect 11: --robot mock builds its observation from the served PolicySpec
    (here the sim reach's 6-D object, joint angles and a camera), so it fits the bundle."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from support import FixtureConfig, ServerThread, build_bundle

    from csp_client.cli import main
    from csp_server.config import ServerConfig

    state = {"robot0_eef_pos": (3,), "robot0_joint_pos": (7,), "object": (6,), "robot0_gripper_qpos": (2,)}
    build_bundle(tmp_path, FixtureConfig(hidden=16, state=state, images={"agentview_image": (24, 24)}))
    cfg = ServerConfig.of(bundle=str(tmp_path), grpc="127.0.0.1:0", http="off", openpi="off", no_zenoh=True,
                          warmup_iters=1, global_threadpool=False)  # fmt: skip
    with ServerThread(cfg) as srv:
        argv = ["--robot", "mock", "--server", srv.endpoints["grpc"], "--max-steps", "20", "--json",
                "--first-chunk-timeout", "5"]  # fmt: skip
        assert main(argv) == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 20 and summary["chunks"] >= 1 and summary["episode_errors"] == 0
    robot = MockRobot(20.0, observation=_fields(state))
    obs = robot.reset(0)
    assert obs["object"].shape == (6,) and obs["object"].dtype == np.float32
    np.testing.assert_array_equal(obs["object"][:3], robot.goal.astype(np.float32))


def _fields(state):
    from csp_core.contract import ObservationField

    return [ObservationField(k, s) for k, s in state.items()]
