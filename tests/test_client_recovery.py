"""Client recovery (issue 10 defect 10): a hung server is a link-down within a second, a restarted
one is in use again within half a second of being ready, and a server silent longer than the
first-chunk timeout fails that episode only: the run and its summary go on.

The live tests run ``csp-server`` as a process so it can be stopped (SIGSTOP: a hang, the
TCP connection stays open and silent), resumed, killed and restarted on the same port.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from csp_client.loop import ControlLoop, LoopConfig
from csp_client.mailbox import Mailbox
from csp_client.policies import GoalPolicy, fake_spec
from csp_client.robots.mock import MockRobot
from csp_client.subscribers import OnTick
from csp_client.transports.inprocess import InProcessLink


class _Mute(InProcessLink):
    """Answers the first ``answers`` requests, then nothing (a hung server)."""

    def __init__(self, *a, answers=0, **kw):
        super().__init__(*a, **kw)
        self.answers = answers

    def send(self, request):
        if self.answers > 0:
            self.answers -= 1
            super().send(request)


def test_cli_summarises_a_run_whose_server_hung_and_exits_one(monkeypatch, capsys):
    """Before: the run aborted at the first-chunk timeout with exit 1 and no summary."""
    from csp_client import runner
    from csp_client.cli import main

    spec = fake_spec(16, 20.0)
    monkeypatch.setattr(runner, "_link", lambda opts: _Mute(GoalPolicy(spec), spec, answers=1))
    argv = ["--robot", "mock", "--server", "fake://", "--episodes", "2", "--first-chunk-timeout", "0.5",
            "--max-steps", "200", "--json"]  # fmt: skip
    assert main(argv) == 1
    cap = capsys.readouterr()
    summary = json.loads(cap.out.strip().splitlines()[-1])
    assert summary["episodes"] == 2 and summary["episode_errors"] == 2
    first, second = summary["per_episode"]
    assert "no action chunk from the server for 0.5 s" in first["error"] and first["steps"] >= 16
    assert "within 0.5 s" in second["error"] and second["steps"] == 0
    err = cap.err.strip().splitlines()
    assert err[-1] == f"error: 2 of 2 episodes failed: {first['error']}"
    assert "episode 1/2: failure (no action chunk" in cap.err


# ----------------------------------------------------------------------- live server
@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    support = pytest.importorskip("support")
    d = tmp_path_factory.mktemp("recovery_bundle")
    support.build_bundle(d, support.FixtureConfig(hidden=16))
    return d


class Server:
    """``csp-server --json`` on a fixed port; ``ready`` holds when each start said it serves."""

    def __init__(self, bundle, port):
        exe = shutil.which("csp-server", path=os.path.dirname(sys.executable))
        if exe is None:
            pytest.skip("csp-server is not installed")
        self.cmd = [exe, "--bundle", str(bundle), "--grpc", f"127.0.0.1:{port}", "--http", "off",
                    "--openpi", "off", "--no-zenoh", "--warmup-iters", "1", "--json"]  # fmt: skip
        self.ready: list[float] = []
        self.procs: list[subprocess.Popen] = []

    def start(self):
        p = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self.procs.append(p)

        def watch():
            for line in p.stdout:
                if '"ready"' in line:
                    self.ready.append(time.monotonic())

        threading.Thread(target=watch, daemon=True).start()
        return p

    def signal(self, sig):
        self.procs[-1].send_signal(sig)

    def close(self):
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
            p.wait(10)


@pytest.fixture
def server(bundle):
    from support import free_port

    srv = Server(bundle, free_port())
    yield srv
    srv.close()


def _loop(port, steps, **cfg):
    from csp_client.transports.grpc_link import GrpcLink

    link = GrpcLink(f"127.0.0.1:{port}", session_id="arm-recovery")
    mb = Mailbox(link)
    spec = mb.connect(60.0)
    robot = MockRobot(spec.control_hz, max_steps=steps, tolerance=0.0, observation=spec.observation)
    loop = ControlLoop(robot, mb, spec, LoopConfig(max_steps=steps, instruction=spec.instructions[0], **cfg))
    return link, mb, robot, loop


@pytest.mark.slow
def test_a_hung_grpc_server_is_a_link_down_within_a_second_and_resumes(server):
    """SIGSTOP mid-episode: before, the link was never reported down (20 s hang)."""
    server.start()
    port = int(server.cmd[server.cmd.index("--grpc") + 1].rsplit(":", 1)[1])
    link, mb, _robot, loop = _loop(port, 400, first_chunk_timeout_s=10.0)
    ev: dict[str, float] = {}

    def hook(t):
        if t.index == 20:
            server.signal(signal.SIGSTOP)
            ev["hang"] = time.monotonic()
        if "hang" not in ev:
            return
        if "down" not in ev and not mb.connected:
            ev["down"] = time.monotonic()
        if "zero" not in ev and not t.cmd[:6].any():
            ev["zero"] = t.now
        if "down" in ev and "cont" not in ev and time.monotonic() - ev["hang"] > 2.0:
            server.signal(signal.SIGCONT)
            ev["cont"], ev["accepted"] = time.monotonic(), loop.scheduler.stats.accepted
        if "cont" in ev and "back" not in ev and loop.scheduler.stats.accepted > ev["accepted"]:
            ev["back"] = time.monotonic()
            loop.stop.set()

    loop.subscribers.append(OnTick(hook))
    with mb:
        res = loop.run_episode(0)
    assert "down" in ev, f"a 2 s hang was never reported down ({mb.stats})"
    assert ev["down"] - ev["hang"] < 1.15  # 1 s link timeout, from the server's last message
    assert link.hangs >= 1 and mb.stats.disconnects >= 1 and res.link_downs >= 1
    assert ev["zero"] < ev["down"] + 0.3  # the plan is dropped with the link: zero twist
    assert "back" in ev and ev["back"] - ev["cont"] < 0.5  # resumed: the same stream's session
    assert res.error is None


@pytest.mark.slow
def test_a_restarted_server_is_used_again_within_half_a_second_of_ready(server):
    """SIGKILL mid-episode, 3 s down, restart; then the same between two episodes (4.5 s).

    Before: the link's backoff had grown to seconds (up to 2 s, plus gRPC's own 1 s channel
    backoff), and between episodes the loop's first-chunk retry had grown to 4 s.
    """
    server.start()
    port = int(server.cmd[server.cmd.index("--grpc") + 1].rsplit(":", 1)[1])
    _link, mb, _robot, loop = _loop(port, 2000, first_chunk_timeout_s=20.0)
    ev: dict[str, float] = {}

    def hook(t):
        if t.index == 20:
            server.signal(signal.SIGKILL)
            ev["kill"] = time.monotonic()
        if "kill" in ev and "zero" not in ev and not t.cmd[:6].any():
            ev["zero"] = t.now
        if "kill" in ev and "restart" not in ev and time.monotonic() - ev["kill"] > 3.0:
            server.start()
            ev["restart"], ev["accepted"] = time.monotonic(), loop.scheduler.stats.accepted
        if len(server.ready) > 1 and "back" not in ev and loop.scheduler.stats.accepted > ev["accepted"]:
            ev["back"] = time.monotonic()
            loop.stop.set()

    loop.subscribers.append(OnTick(hook))
    with mb:
        res = loop.run_episode(0)
        assert "back" in ev, f"no chunk after the restart ({mb.stats})"
        assert ev["zero"] - ev["kill"] < 0.3 and res.link_downs >= 1
        assert ev["back"] - server.ready[1] < 0.5
        # between episodes: killed, down for 4.5 s while the next episode waits for its first
        # chunk (before, what it asked at 3.5 s was stale when the link came back, and the next
        # retry was due at 7.5 s)
        server.signal(signal.SIGKILL)
        threading.Timer(4.5, server.start).start()
        loop.stop.clear()
        first: dict[str, float] = {}
        loop.subscribers[-1] = OnTick(lambda t: first.setdefault("t", t.now) and loop.stop.set())
        res2 = loop.run_episode(1)
    assert res2.error is None and len(server.ready) == 3
    assert first["t"] - server.ready[2] < 0.5, first["t"] - server.ready[2]
    assert mb.stats.reconnects >= 2


@pytest.mark.slow
def test_kill_mid_episode_decelerates_within_the_acceleration_limit(server):
    """The ramp to zero after a kill respects the filter's limits on every tick."""
    server.start()
    port = int(server.cmd[server.cmd.index("--grpc") + 1].rsplit(":", 1)[1])
    _link, mb, robot, loop = _loop(port, 60)
    loop.subscribers.append(OnTick(lambda t: t.index == 20 and server.signal(signal.SIGKILL)))
    with mb:
        res = loop.run_episode(0)
    sent = robot.sent
    limit = np.asarray(loop.safety.config.max_accel[:3]) * loop.spec.dt
    assert np.all(np.abs(np.diff(sent[:, :3], axis=0)) <= limit + 1e-9)
    assert np.all(sent[25:, :6] == 0.0) and res.link_downs >= 1
