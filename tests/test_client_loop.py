"""Control loop with the mock robot and the in-process link: asynchrony, starvation, faults, stop.

Also the link composition under it: the mailbox (one slot, one ticket per request, link
state) and the fault decorator over the in-process link. Loopback only and short: 50 Hz
episodes of at most a few seconds.
"""

import dataclasses
import threading
import time

import numpy as np
import pytest

from csp_client.faults import FaultyLink
from csp_client.link import LinkError
from csp_client.loop import ControlLoop, LoopConfig, LoopError
from csp_client.mailbox import Mailbox
from csp_client.messages import Chunk, ReplyError
from csp_client.policies import GoalPolicy, fake_spec
from csp_client.recorder import EpisodeRecorder, RolloutWriter
from csp_client.results import summarize
from csp_client.robots.mock import MockRobot
from csp_client.safety import SafetyConfig
from csp_client.subscribers import OnTick, Subscriber
from csp_client.transports.inprocess import InProcessLink
from csp_core.dataset import DatasetFile

HZ = 50.0


def setup(latency=0.0, loss=0.0, jitter=0.0, chunk=16, compute=0.0, steps=60, **loop_kw):
    """mailbox -> (FaultyLink ->) InProcessLink, connected; the loop on the mock robot."""
    spec = fake_spec(chunk, HZ)
    inner = InProcessLink(GoalPolicy(spec), spec, compute_s=compute)
    link = (
        FaultyLink(inner, latency_s=latency, loss=loss, jitter_s=jitter, seed=1)
        if latency or loss or jitter
        else inner
    )
    mb = Mailbox(link)
    spec = mb.connect(5.0)
    robot = MockRobot(HZ, max_steps=steps, tolerance=0.0, goal=(0.6, 0.1, 0.25))
    cfg = LoopConfig(max_steps=steps, **loop_kw)
    return mb, link, robot, ControlLoop(robot, mb, spec, cfg), spec


def connected(link):
    mb = Mailbox(link)
    return mb, mb.connect(5.0)


def test_episode_runs_at_the_control_rate_without_starvation():
    tr, _, robot, loop, spec = setup(steps=50)
    with tr:
        t0 = time.monotonic()
        res = loop.run_episode(0)
        wall = time.monotonic() - t0
    assert res.steps == 50 and res.starvation_ticks == 0 and not res.interrupted
    assert 0.9 < wall < 2.5  # 50 ticks at 50 Hz
    assert res.period_error_ms.size == 49
    assert np.median(np.abs(res.period_error_ms)) < 5.0
    assert res.requests >= 3 and res.chunks_accepted >= 3  # the next chunk is asked for while one runs
    assert robot.n_commands == 50
    assert np.linalg.norm(robot.pos - robot.goal) < 0.05  # the policy is actually followed
    s = summarize([res], spec).as_dict()
    for key in ("episodes", "success_rate", "control_hz", "starvation_ticks", "loop_jitter_p99_ms"):
        assert key in s
    assert s["chunk_latency_ms_p50"] is not None and s["control_hz"] == HZ


def test_latency_is_hidden_by_requesting_early():
    tr, _, _robot, loop, _ = setup(latency=0.1, steps=60)
    with tr:
        res = loop.run_episode(0)
    assert res.starvation_ticks == 0
    assert np.median(res.latencies_ms) == pytest.approx(100.0, abs=15.0)
    assert loop.scheduler.threshold >= 6  # ceil(0.1 s * 50 Hz) + 1 + margin


def test_a_chunk_longer_than_the_latency_budget_starves_and_decelerates():
    # 16 ticks at 50 Hz = 320 ms of plan; 400 ms round trips cannot keep up
    tr, _, robot, loop, _ = setup(latency=0.4, steps=60)
    with tr:
        res = loop.run_episode(0)
    assert res.starvation_ticks > 5
    cmds = robot.sent
    speeds = np.linalg.norm(cmds[:, :3], axis=1)
    accel = np.abs(np.diff(speeds)) * HZ
    assert accel.max() <= 2.5 * np.sqrt(3) + 1e-6  # never a jump: acceleration limited throughout


def test_lost_round_trips_are_retried():
    tr, link, _robot, loop, _ = setup(latency=0.02, loss=0.3, steps=80)
    with tr:
        res = loop.run_episode(0)
        dropped = link.fault_stats.dropped_requests
    assert dropped > 0
    assert res.retries > 0
    assert res.starvation_ticks <= 10


def test_network_io_never_blocks_the_control_thread():
    """A link whose send blocks for 300 ms must not stretch any control period."""

    class SlowSend(InProcessLink):
        def send(self, request):
            time.sleep(0.3)
            super().send(request)

    spec = fake_spec(16, HZ)
    tr, spec = connected(SlowSend(GoalPolicy(spec), spec))
    robot = MockRobot(HZ, max_steps=40, tolerance=0.0)
    loop = ControlLoop(robot, tr, spec, LoopConfig(max_steps=40, first_chunk_timeout_s=5.0))
    with tr:
        res = loop.run_episode(0)
    assert res.steps == 40
    assert np.percentile(res.work_ms, 99) < 15.0  # the tick's own work stays tiny
    assert np.percentile(np.abs(res.period_error_ms), 50) < 5.0


def test_server_death_drops_the_plan_and_stops_the_robot_quickly():
    tr, inner, _robot, loop, _ = setup(steps=100)
    killed_at = []
    zero_at = []

    def hook(t):
        if t.index == 20:
            inner.kill()
            killed_at.append(time.monotonic())
        if killed_at and not zero_at and np.all(t.cmd[:6] == 0.0):
            zero_at.append(t.now)

    loop.subscribers.append(OnTick(hook))
    with tr:
        res = loop.run_episode(0)
    assert res.link_downs >= 1
    assert zero_at, "the robot never reached zero twist after the server died"
    assert zero_at[0] - killed_at[0] < 0.5
    assert res.starvation_ticks > 0


def test_stop_event_ends_the_episode_with_zero_twist():
    tr, _, robot, loop, _ = setup(steps=500)
    threading.Timer(0.4, loop.stop.set).start()
    with tr:
        res = loop.run_episode(0)
    assert res.interrupted and 10 < res.steps < 100
    assert robot.stops >= 1
    assert np.all(loop.safety.cmd[:6] == 0.0)


class Mute(InProcessLink):
    """Answers the first ``answers`` requests, then nothing (a hung server)."""

    def __init__(self, *a, answers=0, **kw):
        super().__init__(*a, **kw)
        self.answers = answers

    def send(self, request):
        if self.answers > 0:
            self.answers -= 1
            super().send(request)


def test_no_first_chunk_fails_the_episode_not_the_run():
    """A silent server: that episode ends failed with the reason, the robot stopped; the next runs."""
    spec = fake_spec(16, HZ)
    link = Mute(GoalPolicy(spec), spec)
    tr, spec = connected(link)
    robot = MockRobot(HZ, max_steps=20, tolerance=0.0)
    loop = ControlLoop(robot, tr, spec, LoopConfig(first_chunk_timeout_s=0.3, max_steps=20))
    with tr:
        t0 = time.monotonic()
        res = loop.run_episode(0)
        assert 0.3 <= time.monotonic() - t0 < 1.5
        assert res.error is not None and "no action chunk from the server within 0.3 s" in res.error
        assert res.failure and not res.success and res.steps == 0
        assert robot.stops == 1 and robot.n_commands == 0  # stopped, never moved
        link.answers = 10**6  # the server is back
        res2 = loop.run_episode(1)
    assert res2.error is None and res2.steps == 20 and res2.starvation_ticks == 0
    s = summarize([res, res2], spec).as_dict()
    assert s["episodes"] == 2 and s["episode_errors"] == 1
    assert res.as_dict()["error"] == res.error and res2.as_dict()["error"] is None


def test_a_server_that_hangs_mid_episode_ends_it_failed_with_zero_twist():
    spec = fake_spec(16, HZ)
    link = Mute(GoalPolicy(spec, max_speed=0.2), spec, answers=2)
    tr, spec = connected(link)
    robot = MockRobot(HZ, max_steps=400, tolerance=0.0, goal=(0.9, 0.3, 0.1))
    loop = ControlLoop(robot, tr, spec, LoopConfig(first_chunk_timeout_s=0.4, max_steps=400))
    with tr:
        res = loop.run_episode(0)
    assert res.error is not None and "no action chunk from the server for 0.4 s" in res.error
    assert res.failure and 16 <= res.steps < 100  # ran on the two chunks, then gave up
    sent = robot.sent
    assert np.abs(sent[: res.steps // 2, :3]).max() > 0.05  # it moved on the plan
    assert np.all(sent[-1, :6] == 0.0) and robot.stops == 1  # and ended stopped
    step = np.abs(np.diff(sent[:, :3], axis=0)).max()
    assert step <= 2.5 / HZ + 1e-9  # the ramp down stayed within the acceleration limit


def test_missing_observation_is_reported_before_anything_moves():
    spec = fake_spec(16, HZ)
    cam = type(spec.observation[0])("cam", (8, 8, 3), "uint8")
    spec = dataclasses.replace(spec, observation=(*spec.observation, cam))
    tr, spec = connected(InProcessLink(GoalPolicy(spec), spec))
    robot = MockRobot(HZ, max_steps=10)
    loop = ControlLoop(robot, tr, spec, LoopConfig())
    with tr, pytest.raises(LoopError, match="'cam'"):
        loop.run_episode(0)
    assert robot.n_commands == 0


def test_unknown_instructions_are_refused_unless_the_spec_accepts_free_text():
    spec = dataclasses.replace(fake_spec(16, HZ), instructions=("press the C key",))
    robot = MockRobot(HZ, max_steps=10)
    strict = ControlLoop(robot, None, spec, LoopConfig())
    strict.check_instruction("Press the C key.")  # the server's spelling rule
    with pytest.raises(LoopError, match="does not know the instruction 'push the C key'"):
        strict.check_instruction("push the C key")
    free = ControlLoop(robot, None, dataclasses.replace(spec, free_text=True), LoopConfig())
    free.check_instruction("push the C key")  # the server embeds it


@pytest.mark.parametrize("merge", ["replace", "crossfade", "ensemble", "spectral"])
def test_every_merge_reaches_the_goal(merge):
    tr, _, robot, loop, _ = setup(latency=0.03, steps=60, merge=merge)
    with tr:
        res = loop.run_episode(0)
    assert res.starvation_ticks == 0
    assert np.linalg.norm(robot.pos - robot.goal) < 0.05


def test_coarse_first_executes_coarse_chunks_then_final_ones():
    tr, _, _robot, loop, _ = setup(compute=0.04, steps=50, coarse_first=True)
    with tr:
        res = loop.run_episode(0)
    assert loop.scheduler.stats.accepted_coarse > 0
    assert res.coarse_latencies_ms and np.median(res.coarse_latencies_ms) < np.median(res.latencies_ms)


def test_recording_writes_the_dataset_layout(tmp_path):
    spec = fake_spec(16, HZ)
    tr, spec = connected(InProcessLink(GoalPolicy(spec), spec))
    robot = MockRobot(HZ, max_steps=30, tolerance=0.0)
    rec = EpisodeRecorder(spec.action_dim, spec.chunk)
    loop = ControlLoop(robot, tr, spec, LoopConfig(max_steps=30), recorder=rec)
    out = tmp_path / "rollouts.hdf5"
    with tr:
        results = [loop.run_episode(s) for s in (0, 1)]
    with RolloutWriter(out, env_args={"env_name": "mock", "control_hz": HZ}, instruction="reach") as w:
        for r in results:
            w.add_rollout(r.record)
        w.commit()
    with DatasetFile(out) as ds:
        assert len(ds) == 2 and ds.instruction == "reach"
        demo = ds.load("demo_0")
        assert demo.actions.shape == (30, 7)
        np.testing.assert_array_equal(ds.load("demo_1").actions, robot.sent)  # exactly what was sent
        assert set(demo.obs) >= {"robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"}
        assert demo.dones[-1] == 1 and demo.attrs["seed"] == 0
        import h5py

        with h5py.File(out) as h:
            g = h["data/demo_0/client"]
            assert g["chunk_actions"].shape[1:] == (16, 7)
            assert g["chunk_actions"].shape[0] == g["chunk_start_tick"].shape[0] >= 2
            assert g["planned"].shape == (30, 7) and g["tick_time_s"].shape == (30,)
    # replaying the recorded commands on a fresh mock reproduces the rollout
    replay = MockRobot(HZ, max_steps=30, tolerance=0.0)
    replay.reset(1)
    with DatasetFile(out) as ds:
        d1 = ds.load("demo_1")
    for a in d1.actions:
        replay.apply(a)
    np.testing.assert_allclose(replay.pos, d1.obs["robot0_eef_pos"][-1] + d1.actions[-1, :3] / HZ)


def test_safety_limits_from_the_config_are_applied():
    spec = fake_spec(16, HZ)
    tr, spec = connected(InProcessLink(GoalPolicy(spec, max_speed=0.2), spec))
    robot = MockRobot(HZ, max_steps=40, tolerance=0.0)
    loop = ControlLoop(robot, tr, spec, LoopConfig(max_steps=40), safety=SafetyConfig(max_twist=(0.05,) * 6))
    with tr:
        loop.run_episode(0)
    assert np.abs(robot.sent[:, :6]).max() <= 0.05 + 1e-12


# ------------------------------------------------------------------ the link composition
OBS = {"robot0_eef_pos": np.zeros(3), "object": np.ones(3)}


def next_reply(mb, timeout=2.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        reply = mb.poll()
        if reply is not None:
            return reply
        time.sleep(0.002)
    return None


class Gated(InProcessLink):
    """Holds its first send until ``gate`` is set; remembers which ticks it was given."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.gate = threading.Event()
        self.seen = []

    def send(self, request):
        self.seen.append(request.tick)
        self.gate.wait(5.0)
        super().send(request)


def test_mailbox_keeps_only_the_newest_unsent_observation():
    spec = fake_spec(8, HZ)
    link = Gated(GoalPolicy(spec), spec)
    mb, _ = connected(link)
    with mb:
        mb.request(OBS, 0)
        deadline = time.monotonic() + 2.0
        while link.seen != [0] and time.monotonic() < deadline:
            time.sleep(0.002)
        t1, t2 = mb.request(OBS, 1), mb.request(OBS, 2)  # the link is busy: 2 replaces 1
        assert t2.request_id == t1.request_id + 1 and mb.stats.replaced_unsent == 1
        link.gate.set()
        replies = [next_reply(mb), next_reply(mb)]
    assert link.seen == [0, 2]
    assert [r.start_tick for r in replies] == [0, 2] and mb.stats.sent == 2


def test_the_ticket_is_the_one_send_time_record_latency_is_measured_from():
    spec = fake_spec(8, HZ)
    mb, _ = connected(FaultyLink(InProcessLink(GoalPolicy(spec), spec), latency_s=0.06))
    with mb:
        ticket = mb.request(OBS, 5)
        reply = next_reply(mb)
    assert isinstance(reply, Chunk) and reply.start_tick == 5
    assert reply.ticket is ticket  # no copy of the send time anywhere on the way
    assert reply.latency_s == reply.received_at - ticket.sent_at
    assert 0.055 <= reply.latency_s < 0.5  # the decorator's delay is in it


def test_loop_latencies_come_from_the_tickets_it_requested():
    class Watch(Subscriber):
        def __init__(self):
            self.tickets, self.chunks = {}, []

        def on_request(self, ticket):
            self.tickets[ticket.request_id] = ticket

        def on_reply(self, reply, tick, verdict):
            self.chunks.append(reply)

    mb, _link, _robot, loop, _ = setup(latency=0.04, steps=40)
    watch = Watch()
    loop.subscribers.append(watch)
    with mb:
        res = loop.run_episode(0)
    assert watch.chunks and all(c.ticket is watch.tickets[c.request_id] for c in watch.chunks)
    assert res.latencies_ms == pytest.approx([1000.0 * c.latency_s for c in watch.chunks])
    assert min(res.latencies_ms) >= 35.0


def test_an_outage_holds_requests_back_and_drops_the_stale_one_at_reconnect():
    spec = fake_spec(8, HZ)
    inner = InProcessLink(GoalPolicy(spec), spec)
    mb = Mailbox(inner, stale_s=0.05)
    mb.connect(5.0)
    with mb:
        inner.kill()
        assert not mb.connected and mb.stats.disconnects == 1
        mb.request(OBS, 1)
        time.sleep(0.1)  # older than stale_s when the server is back
        inner.revive()
        assert mb.connected and mb.stats.reconnects == 1
        assert next_reply(mb, 0.2) is None and mb.stats.stale_unsent == 1 and mb.stats.sent == 0
        mb.request(OBS, 2)
        reply = next_reply(mb)
    assert reply.start_tick == 2 and mb.stats.sent == 1


def test_a_request_the_link_cannot_encode_is_answered_and_the_link_stays_up():
    class Picky(InProcessLink):
        def send(self, request):
            if request.tick == 1:
                raise ValueError("images.cam: expected (H, W, 3) uint8")
            if request.tick == 2:
                raise LinkError("cable pulled")
            super().send(request)

    spec = fake_spec(8, HZ)
    mb, _ = connected(Picky(GoalPolicy(spec), spec))
    with mb:
        t1 = mb.request(OBS, 1)
        err = next_reply(mb)
        assert isinstance(err, ReplyError) and err.request_id == t1.request_id
        assert err.code == "INVALID_ARGUMENT" and "uint8" in err.message and mb.connected
        mb.request(OBS, 3)
        assert next_reply(mb).start_tick == 3
        mb.request(OBS, 2)
        deadline = time.monotonic() + 2.0
        while mb.connected and time.monotonic() < deadline:
            time.sleep(0.002)
        assert not mb.connected and mb.stats.disconnects == 1


def test_episode_counts_are_the_episodes_own():
    """Counters come from the subscriber, reset per episode: a bad first episode leaves no trace."""
    mb, inner, _robot, loop, _ = setup(steps=60)
    loop.subscribers.append(OnTick(lambda t: t.index == 20 and inner.kill()))
    with mb:
        first = loop.run_episode(0)
        loop.subscribers.pop()
        inner.revive()
        second = loop.run_episode(1)
    assert first.link_downs >= 1 and first.starvation_ticks > 0 and first.watchdog_trips >= 1
    assert second.link_downs == 0 and second.starvation_ticks == 0 and second.watchdog_trips == 0
    assert second.requests >= 3 and second.chunks_accepted >= 3 and second.steps == 60
    assert len(second.latencies_ms) >= second.chunks_accepted
    assert loop.scheduler.stats.accepted == first.chunks_accepted + second.chunks_accepted


def test_a_flood_of_unmatched_and_unverified_replies_is_one_log_line_per_kind(caplog):
    """Replays and forgeries arrive at the sender's rate: the mailbox logs them through the
    server's rate limiter (csp_core.ratelimit), one line per kind, the next one counting."""
    spec = fake_spec(8, HZ)
    mb, _ = connected(InProcessLink(GoalPolicy(spec), spec))
    with mb, caplog.at_level("WARNING", logger="csp_client.mailbox"):
        mb._warn.interval_s = 0.2
        for i in range(50):
            mb.deliver(Chunk(start_tick=0, actions=np.zeros((8, 7)), request_id=10**9 + i))
            mb.unverified("bad tag")
        assert mb.stats.unmatched == 50 and mb.stats.unverified == 50 and mb.poll() is None
        assert len(caplog.messages) == 2
        time.sleep(0.25)
        mb.deliver(Chunk(start_tick=0, actions=np.zeros((8, 7)), request_id=1))
    assert caplog.messages[0] == "refused a chunk for request 1000000000, which is not pending (a replay?)"
    assert caplog.messages[1] == "refused an unauthenticated reply: bad tag"
    assert caplog.messages[2].endswith("(and 49 more like it in the last 0.2 s)")


class _RecoveringRobot(MockRobot):
    """The mock arm, reporting an automatic recovery at chosen ticks (as PandaRobot does)."""

    def __init__(self, *a, recover_at=(), fault_at=None, **kw):
        super().__init__(*a, **kw)
        self.recover_at = set(recover_at)
        self.fault_at = fault_at
        self.n = 0
        self.stops = 0

    def apply(self, action):
        from csp_client.robots.base import RobotFault

        self.n += 1
        if self.fault_at is not None and self.n >= self.fault_at:
            raise RobotFault("contact", "motion: contact: cartesian_reflex")
        step = super().apply(action)
        step.recovered = self.n in self.recover_at
        return step


def test_after_a_recovery_the_plan_is_dropped_and_only_a_fresh_chunk_runs():
    """Issue 22: after a recovery that took seconds the client resumed a stale plan."""
    mb, _link, _robot, _loop, spec = setup(steps=80)
    robot = _RecoveringRobot(HZ, max_steps=80, tolerance=0.0, goal=(0.6, 0.1, 0.25), recover_at=(20,))
    planned: list[bool] = []
    loop = ControlLoop(robot, mb, spec, LoopConfig(max_steps=80),
                       subscribers=[OnTick(lambda t: planned.append(t.planned is not None))])  # fmt: skip
    with mb:
        res = loop.run_episode(0)
    assert res.steps == 80 and res.recoveries == 1 and res.fault is None
    assert all(planned[:20]) and planned[20] is False  # the plan is gone the tick after
    assert any(planned[21:])  # and a chunk asked for after the recovery runs again
    assert res.as_dict()["recoveries"] == 1


def test_a_robot_fault_ends_the_episode_with_it_and_nothing_is_applied_after():
    mb, _link, _robot, _loop, spec = setup(steps=80)
    robot = _RecoveringRobot(HZ, max_steps=80, tolerance=0.0, goal=(0.6, 0.1, 0.25), fault_at=15)
    loop = ControlLoop(robot, mb, spec, LoopConfig(max_steps=80))
    with mb:
        res = loop.run_episode(0)
    assert res.fault == "contact" and res.failure and "cartesian_reflex" in res.error
    assert res.steps == 15 and robot.n == 15  # the faulted tick counts; nothing after it
    s = summarize([res], spec).as_dict()
    assert s["arm_faults"] == 1 and "cartesian_reflex" in s["fault"]
