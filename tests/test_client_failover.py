"""Failover between servers (issue 11 section 3): ``--server URL,URL`` moves to the next server
within the link timeout when the link is down, and the episode goes on there.

The unit tests use in-process links; the live ones two real servers on loopback (gRPC, and
Zenoh), the first stopped mid-episode.
"""

import dataclasses
import json
import threading
import time

import numpy as np
import pytest

from csp_client.failover import FailoverLink
from csp_client.link import LinkError, policy_shape_change, same_policy_shape
from csp_client.loop import ControlLoop, LoopConfig
from csp_client.mailbox import Mailbox
from csp_client.messages import Chunk, ObservationField
from csp_client.policies import GoalPolicy, fake_spec
from csp_client.robots.mock import MockRobot
from csp_client.subscribers import OnTick, Subscriber
from csp_client.transports.inprocess import InProcessLink

HZ = 50.0


class Versions(Subscriber):
    """Which server answered, per tick of arrival."""

    def __init__(self):
        self.seen: list[tuple[int, str]] = []

    def on_reply(self, reply, tick, verdict):
        if isinstance(reply, Chunk) and verdict:
            self.seen.append((tick, reply.model_version))


def _inproc(name, spec=None):
    spec = spec or fake_spec(16, HZ)
    return InProcessLink(GoalPolicy(spec, max_speed=0.2), spec, model_version=name)


def test_a_killed_server_is_replaced_by_the_next_within_the_link_timeout():
    a, b = _inproc("a"), _inproc("b")
    link = FailoverLink([a, b], open_timeout_s=0.5)
    mb = Mailbox(link)
    spec = mb.connect(5.0)
    robot = MockRobot(HZ, max_steps=100, tolerance=0.0, goal=(0.9, 0.3, 0.1))
    versions = Versions()
    loop = ControlLoop(robot, mb, spec, LoopConfig(max_steps=100), subscribers=[versions])
    ev = {}

    def hook(t):
        if t.index == 40:
            a.kill()
            ev["kill"] = time.monotonic()
        if "kill" in ev and "b" not in ev and versions.seen and versions.seen[-1][1] == "b":
            ev["b"] = time.monotonic()

    loop.subscribers.append(OnTick(hook))
    with mb:
        res = loop.run_episode(0)
        active = link.active
    assert res.steps == 100 and res.error is None
    assert link.failovers == 1 and active == "InProcessLink" and link.switches[0].down_s < 0.5
    assert ev["b"] - ev["kill"] < 0.5  # the next chunk comes from b within the link timeout
    assert {v for t, v in versions.seen if t <= 40} == {"a"} and versions.seen[-1][1] == "b"
    assert mb.stats.disconnects == 1 and mb.stats.reconnects == 1 and res.link_downs <= 1
    assert res.starvation_ticks < 15  # a short ramp down and back, not the rest of the episode


def test_open_skips_dead_servers_and_servers_of_another_policy_shape():
    dead = _inproc("dead")
    dead.kill()
    other = _inproc("other", fake_spec(8, HZ))
    good = _inproc("good")
    link = FailoverLink([dead, good, other], open_timeout_s=0.2, names=["dead", "good", "other"])
    with Mailbox(link) as mb:
        assert mb.connect(2.0).chunk == 16 and link.active == "good"
        good.kill()  # the next in the list is "other", whose chunk length differs: skipped
        deadline = time.monotonic() + 3.0
        while link.failovers == 0 and time.monotonic() < deadline:
            if time.monotonic() > deadline - 2.5:
                dead.revive()  # ... and the list wraps around to "dead", back by now
            time.sleep(0.01)
        assert link.failovers == 1 and link.active == "dead" and mb.connected
    everyone_down = FailoverLink([_inproc("x"), _inproc("y")])
    for inner in everyone_down.links:
        inner.kill()
    with pytest.raises(LinkError, match="no server answered"):
        everyone_down.open(Mailbox(everyone_down), 0.3)


def _fields(spec, **change):
    """The spec's observation fields with one replaced: ``key=(new key, shape, dtype)``."""
    out = []
    for f in spec.observation:
        key, shape, dtype = change.get(f.key, (f.key, f.shape, f.dtype))
        out.append(ObservationField(key, shape, dtype))
    return tuple(out)


BASE = fake_spec(16, HZ)
WITH_CAMERA = dataclasses.replace(
    BASE, observation=(*BASE.observation, ObservationField("cam", (8, 8, 3), "uint8"))
)
SHAPE_CHANGES = {  # what changes -> (the new spec, how policy_shape_change names it)
    "control rate": (dataclasses.replace(BASE, control_hz=HZ / 2), "control_hz 50.0 -> 25.0"),
    "chunk length": (dataclasses.replace(BASE, chunk=8, split=4), "chunk 16 -> 8"),
    "action size": (dataclasses.replace(BASE, action_dim=8), "action_dim 7 -> 8"),
    "action names": (
        dataclasses.replace(BASE, action_names=("vx", "vy", "vz", "wx", "wy", "wz", "grip")),
        "action_names () -> ('vx'",
    ),
    "gripper dims": (dataclasses.replace(BASE, gripper_dims=()), "gripper_dims (6,) -> ()"),
    "observation key": (
        dataclasses.replace(BASE, observation=_fields(BASE, object=("goal", (3,), "float32"))),
        "observation [",
    ),
    "observation shape": (
        dataclasses.replace(BASE, observation=_fields(BASE, object=("object", (4,), "float32"))),
        "observation [",
    ),
    "observation order": (dataclasses.replace(BASE, observation=BASE.observation[::-1]), "observation ["),
    "observation added": (WITH_CAMERA, "observation ["),
    "image size": (
        dataclasses.replace(WITH_CAMERA, observation=_fields(WITH_CAMERA, cam=("cam", (16, 8, 3), "uint8"))),
        "observation [",
    ),
}


@pytest.mark.parametrize("what", SHAPE_CHANGES)
def test_every_part_of_the_policy_shape_is_compared(what):
    """Issue 24: only the chunk length was ever changed in a test; a rate, layout or observation
    that differs would have let another server take the episode over."""
    other, named = SHAPE_CHANGES[what]
    first = WITH_CAMERA if what == "image size" else BASE
    assert not same_policy_shape(first, other) and not same_policy_shape(other, first)
    assert policy_shape_change(first, other).startswith(named)


def test_an_observation_change_is_named_field_by_field_old_then_new():
    """The failover's log line is all the operator sees of a skipped server: it must say which
    fields the run uses and which the other server wants (key, shape, dtype, in order)."""
    other, _ = SHAPE_CHANGES["observation shape"]
    old = [(f.key, f.shape, f.dtype) for f in BASE.observation]
    new = [(f.key, f.shape, f.dtype) for f in other.observation]
    assert ("object", (4,), "float32") in new and old != new
    assert policy_shape_change(BASE, other) == f"observation {old} -> {new}"


def test_what_is_not_the_policy_shape_may_differ():
    new = dataclasses.replace(BASE, model_version="v2", instructions=("pick",), max_batch=4, method="other")
    assert same_policy_shape(BASE, new) and policy_shape_change(BASE, new) == ""


@pytest.mark.parametrize("what", ["control rate", "action names", "observation shape"])
def test_failover_skips_a_server_of_another_rate_layout_or_observation(what):
    a, other = _inproc("a"), _inproc("other", SHAPE_CHANGES[what][0])
    link = FailoverLink([a, other], open_timeout_s=0.2, names=["a", "other"])
    with Mailbox(link) as mb:
        mb.connect(2.0)
        a.kill()  # "other" is tried, refused for its shape, and a again, until it is back
        deadline = time.monotonic() + 3.0
        while link.failovers == 0 and time.monotonic() < deadline:
            if time.monotonic() > deadline - 2.7:
                a.revive()
            time.sleep(0.01)
        assert link.failovers == 1 and link.active == "a" and link.switches[0].to_name == "a"


def test_a_resumed_grpc_stream_refuses_a_server_of_another_shape():
    """GrpcLink re-reads the spec when its stream comes back: a changed rate is a LinkError."""
    pytest.importorskip("grpc")
    from csp_client.transports.grpc_link import GrpcLink

    link = GrpcLink("127.0.0.1:1")
    link.spec = BASE
    started = []
    link._start_stream = lambda: started.append(True)
    link._get_spec = lambda timeout_s: BASE
    link._resume()
    assert started == [True]
    link._get_spec = lambda timeout_s: SHAPE_CHANGES["observation shape"][0]
    with pytest.raises(LinkError, match="now serves"):
        link._resume()
    assert started == [True] and link.spec == BASE


def test_a_replaced_link_that_reports_late_is_not_heard():
    """A link's own threads may report after the failover replaced it (a chunk in flight, its
    down and up): none of it reaches the mailbox, which hears only the link in use."""
    a, b = _inproc("a"), _inproc("b")
    link = FailoverLink([a, b], open_timeout_s=0.5)
    with Mailbox(link) as mb:
        mb.connect(2.0)
        late = a._events  # what a's threads report to
        a.kill()
        deadline = time.monotonic() + 3.0
        while not (link.failovers == 1 and mb.connected) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert link.failovers == 1 and mb.connected
        ticket = mb.request({}, 0)
        before = dataclasses.replace(mb.stats)
        late.deliver(Chunk(start_tick=0, actions=np.zeros((16, 7)), request_id=ticket.request_id))
        late.link_down()
        late.link_up()
        assert mb.connected and mb.stats.disconnects == before.disconnects == 1
        assert mb.stats.reconnects == before.reconnects and mb.stats.chunks == before.chunks
        assert link.active == "InProcessLink" and link.links[link._active] is b and link.failovers == 1
        while (r := mb.poll()) is not None:
            assert not (isinstance(r, Chunk) and r.model_version == "a"), r


# ---------------------------------------------------------------------- live servers
@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from support import FixtureConfig, build_bundle

    out = []
    for name in ("a", "b"):
        d = tmp_path_factory.mktemp(f"failover_{name}")
        build_bundle(d, FixtureConfig(hidden=16, model_version=f"server-{name}"))
        out.append(d)
    return out


def _server(bundle, *, zenoh_port=None):
    from support import ServerThread

    from csp_server.config import ServerConfig

    cfg = ServerConfig.of(
        bundle=str(bundle),
        grpc="off" if zenoh_port else "127.0.0.1:0",
        http="off",
        openpi="off",
        no_zenoh=zenoh_port is None,
        zenoh_listen=[f"tcp/127.0.0.1:{zenoh_port}"] if zenoh_port else [],
        warmup_iters=1,
        global_threadpool=False,
        grace_s=0.2,
    )
    return ServerThread(cfg)


def _stop_in_background(srv):
    t = threading.Thread(target=srv.stop, daemon=True)
    t.start()
    return t


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["grpc", "zenoh"])
def test_two_live_servers_one_stopped_mid_episode(bundles, kind):
    from support import free_port

    from csp_client.transports.factory import open_link

    ports = [free_port(), free_port()] if kind == "zenoh" else [None, None]
    servers = [_server(b, zenoh_port=p) for b, p in zip(bundles, ports, strict=True)]
    for s in servers:
        s.__enter__()
    stopper = None
    try:
        urls = (
            [s.endpoints["grpc"] for s in servers]
            if kind == "grpc"
            else [f"zenoh://tcp/127.0.0.1:{p}" for p in ports]
        )
        link = FailoverLink(
            [open_link(u, session_id="arm-failover") for u in urls], open_timeout_s=1.0, names=urls
        )
        mb = Mailbox(link)
        spec = mb.connect(20.0)
        robot = MockRobot(spec.control_hz, max_steps=120, tolerance=0.0, observation=spec.observation)
        versions = Versions()
        loop = ControlLoop(robot, mb, spec, LoopConfig(max_steps=120, instruction=spec.instructions[0]),
                           subscribers=[versions])  # fmt: skip
        ev = {}

        def hook(t):
            nonlocal stopper
            if t.index == 30:
                stopper = _stop_in_background(servers[0])
                ev["stop"] = time.monotonic()
            if "stop" in ev and "b" not in ev and versions.seen and versions.seen[-1][1] == "server-b":
                ev["b"] = time.monotonic()

        loop.subscribers.append(OnTick(hook))
        with mb:
            res = loop.run_episode(0)
            active = link.active
        assert res.steps == 120 and res.error is None
        assert link.failovers == 1 and active == urls[1]
        assert {v for t, v in versions.seen if t < 30} == {"server-a"} and versions.seen[-1][1] == "server-b"
        assert link.switches[0].down_s < 1.0  # within the link timeout
        assert ev["b"] - ev["stop"] < 1.5  # the server's 0.2 s grace, then under a second
        assert np.all(np.isfinite(robot.sent)) and res.starvation_ticks < 40
    finally:
        if stopper is not None:
            stopper.join(30)
        for s in servers[1:]:
            s.stop()


@pytest.mark.slow
def test_cli_counts_the_failover_in_its_summary(bundles, capsys):
    from csp_client.cli import main

    servers = [_server(b) for b in bundles]
    for s in servers:
        s.__enter__()
    stopper = threading.Timer(1.5, servers[0].stop)
    try:
        urls = ",".join(s.endpoints["grpc"] for s in servers)
        stopper.start()
        code = main(["--robot", "mock", "--server", urls, "--max-steps", "80", "--json"])
        cap = capsys.readouterr()
        assert code == 0, cap.err
        summary = json.loads(cap.out.strip().splitlines()[-1])
        assert summary["failovers"] == 1 and summary["steps"] == 80 and summary["episode_errors"] == 0
        assert summary["server"] == urls
    finally:
        stopper.join(30)
        servers[1].stop()
