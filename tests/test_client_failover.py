"""Failover between servers (issue 11 section 3): ``--server URL,URL`` moves to the next server
within the link timeout when the link is down, and the episode goes on there.

The unit tests use in-process links; the live ones two real servers on loopback (gRPC, and
Zenoh), the first stopped mid-episode.
"""

import json
import threading
import time

import numpy as np
import pytest

from csp_client.failover import FailoverLink
from csp_client.link import LinkError
from csp_client.loop import ControlLoop, LoopConfig
from csp_client.mailbox import Mailbox
from csp_client.messages import Chunk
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
