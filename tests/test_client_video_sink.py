"""Episode videos leave the control thread: a bounded queue that drops frames, never a tick.

The fakes stand in for :class:`csp_core.formats.video.VideoWriter` (``add``/``close``/``abort``)
and fail the way it does (:class:`csp_core.formats.video.VideoError` from ``add``/``close``).
"""

import json
import logging
import threading

import numpy as np
import pytest

from csp_client import video_sink
from csp_client.threads import CLIENT_POLICY, scheduling_policy
from csp_client.video_sink import VideoSink
from csp_core.formats.video import VideoError

FRAME = np.zeros((8, 8, 3), np.uint8)


class GatedWriter:
    """A writer whose ``add`` blocks until ``gate`` is set (an encoder that cannot keep up)."""

    def __init__(self, gate: threading.Event, entered: threading.Event) -> None:
        self.gate, self.entered = gate, entered
        self.frames: list[np.ndarray] = []
        self.closed = self.aborted = 0
        self.policy = None

    def add(self, rgb):
        self.policy = scheduling_policy()
        self.entered.set()
        assert self.gate.wait(30), "the test never released the encoder"
        self.frames.append(rgb)

    def close(self):
        self.closed += 1

    def abort(self):
        self.aborted += 1


class Factory:
    def __init__(self, make):
        self.make, self.writers, self.paths = make, [], []

    def __call__(self, path, fps):
        w = self.make()
        self.writers.append(w)
        self.paths.append(path)
        return w


def _put_off_thread(sink, n):
    """``n`` puts from a helper thread; returns how many were kept (None: a put blocked)."""
    kept = []
    t = threading.Thread(target=lambda: kept.extend(sink.put(FRAME) for _ in range(n)), daemon=True)
    t.start()
    t.join(20)  # a deadlock guard, not a timing figure
    return None if t.is_alive() else sum(kept)


def test_put_never_waits_for_a_blocked_encoder_and_drops_beyond_the_bound(tmp_path):
    gate, entered = threading.Event(), threading.Event()
    f = Factory(lambda: GatedWriter(gate, entered))
    sink = VideoSink(20.0, max_frames=3, writer_factory=f)
    sink.open(tmp_path / "a.mp4")
    try:
        assert sink.put(FRAME)
        assert entered.wait(20)  # the encoder holds frame 0 and blocks in add
        assert _put_off_thread(sink, 10) == 3  # exactly the configured bound is queued
        assert sink.stats.dropped == 7
    finally:
        gate.set()
    stats = sink.close()
    w = f.writers[0]
    assert len(w.frames) == 4 and stats.encoded == 4 and w.closed == 1 and stats.files == 1
    assert w.policy == CLIENT_POLICY  # the encoder runs on a thread the client started (start_thread)


def test_frames_are_copied_when_queued(tmp_path):
    gate, entered = threading.Event(), threading.Event()
    f = Factory(lambda: GatedWriter(gate, entered))
    sink = VideoSink(20.0, max_frames=2, writer_factory=f)
    sink.open(tmp_path / "a.mp4")
    buf = np.zeros((8, 8, 3), np.uint8)
    sink.put(buf)
    buf[:] = 255  # a renderer reuses its buffer
    gate.set()
    sink.close()
    assert f.writers[0].frames[0].max() == 0


def test_bound_must_be_positive():
    with pytest.raises(ValueError, match="max_frames"):
        VideoSink(20.0, max_frames=0)


class FailingWriter:
    """Fails like VideoWriter when the encoder breaks (a full disk, a codec error)."""

    def __init__(self, fail_on: int) -> None:
        self.fail_on, self.n, self.aborted, self.closed = fail_on, 0, 0, 0

    def add(self, rgb):
        self.n += 1
        if self.n == self.fail_on:
            raise VideoError("x.mp4: encoding failed (No space left on device)")

    def close(self):
        self.closed += 1

    def abort(self):
        self.aborted += 1


def test_an_encoder_failure_warns_once_aborts_the_file_and_later_episodes_still_write(tmp_path, caplog):
    makes = iter([FailingWriter(2), FailingWriter(1), FailingWriter(99)])
    f = Factory(lambda: next(makes))
    sink = VideoSink(20.0, max_frames=100, writer_factory=f)
    with caplog.at_level(logging.WARNING, logger="csp_client.video_sink"):
        for ep in range(3):
            sink.open(tmp_path / f"{ep}.mp4")
            for _ in range(5):
                sink.put(FRAME)
            sink.end()
        stats = sink.close()
    failed, failed2, ok = f.writers
    assert failed.aborted == 1 and failed.closed == 0 and failed.n == 2  # frames after the error skipped
    assert failed2.aborted == 1 and ok.closed == 1 and ok.n == 5
    assert stats.failures == 2 and stats.files == 1 and "No space left" in stats.error
    writes = [r for r in caplog.records if "writing" in r.getMessage()]
    assert len(writes) == 1  # once, not per frame or per episode
    assert any("failures" in r.getMessage() for r in caplog.records)  # the closing tally


def test_a_writer_that_cannot_open_is_a_failure_not_a_crash(tmp_path):
    def broken(path, fps):
        raise VideoError(f"{path}: cannot open a h264 encoder (Encoder not found)")

    sink = VideoSink(20.0, writer_factory=broken)
    sink.open(tmp_path / "a.mp4")
    sink.put(FRAME)
    sink.end()
    assert sink.close().failures == 1


# ------------------------------------------------------------------ through the sim robot
sim_env = pytest.importorskip("csp_sim.env", reason="the sim (csp_sim + mujoco) is not available")


def test_sim_loop_keeps_ticking_while_the_encoder_is_blocked(tmp_path, offscreen_gl):
    from support.sim import oracle_mailbox

    from csp_client.loop import ControlLoop, LoopConfig
    from csp_client.robots.sim import SimRobot

    tr, _ = oracle_mailbox("reach")
    spec = tr.connect(5.0)
    gate, entered = threading.Event(), threading.Event()
    f = Factory(lambda: GatedWriter(gate, entered))
    robot = SimRobot(
        "reach", control_hz=20.0, expose_state=True, video=tmp_path / "e_{episode}.mp4",
        video_size=16, video_queue=4, video_writer=f,
    )  # fmt: skip
    with robot, tr:
        try:
            res = ControlLoop(robot, tr, spec, LoopConfig(max_steps=20)).run_episode(0)
            assert res.steps == 20  # all ticks ran with the encoder stuck on the first frame
            assert robot.videos().stats["dropped"] >= 20 - 4
        finally:
            gate.set()
    w = f.writers[0]
    assert w.closed == 1 and 1 <= len(w.frames) <= 5  # finished on close
    stats = robot.videos().stats
    assert stats["encoded"] + stats["dropped"] == 21
    assert w.frames[0].shape == (16, 16, 3)  # drawn from the state on the encoder thread


def test_video_frames_are_drawn_on_the_encoder_thread_never_the_control_thread(
    tmp_path, monkeypatch, offscreen_gl
):
    """The control thread only copies the physics state; rendering (~17 ms at 256 px) is elsewhere."""
    from support.sim import oracle_mailbox

    from csp_client.loop import ControlLoop, LoopConfig
    from csp_client.robots.sim import SimRobot
    from csp_sim import cameras

    drawn_on: list[str] = []
    real = cameras.CameraRenderer.render

    def spy(self, data, camera):
        drawn_on.append(threading.current_thread().name)
        return real(self, data, camera)

    monkeypatch.setattr(cameras.CameraRenderer, "render", spy)
    tr, _ = oracle_mailbox("reach")
    spec = tr.connect(5.0)
    f = Factory(lambda: RecordingWriter())
    robot = SimRobot(
        "reach", control_hz=20.0, expose_state=True, video=tmp_path / "e_{episode}.mp4",
        video_size=16, video_queue=100, video_writer=f,
    )  # fmt: skip
    with robot, tr:
        ControlLoop(robot, tr, spec, LoopConfig(max_steps=10)).run_episode(0)
    assert len(f.writers[0].frames) == 11  # the reset frame and one per tick, none dropped
    assert drawn_on and set(drawn_on) == {"csp-video"}


class RecordingWriter:
    def __init__(self) -> None:
        self.frames: list[np.ndarray] = []

    def add(self, rgb):
        self.frames.append(rgb)

    def close(self):
        pass

    def abort(self):
        pass


def test_a_frame_drawn_from_a_state_copy_is_the_frame_of_the_live_data(offscreen_gl):
    """What the encoder thread draws is what the sim shows at that tick (positions, gripper, objects)."""
    import mujoco

    from csp_sim.cameras import CameraRenderer, StateRenderer, render_state

    env = sim_env.PandaEnv("reach", control_hz=20.0)
    try:
        env.reset(3)
        for _ in range(5):
            env.step(np.array([0.05, -0.03, 0.02, 0, 0, 0, 1.0]))
        state = render_state(env.model, env.data)
        live = mujoco.MjData(env.model)  # the same state, positions recomputed, as a reference
        mujoco.mj_setState(env.model, live, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(env.model, live)
        ref_cam, cam = CameraRenderer(env.model, 32), StateRenderer(env.model, 32, "agentview")
        try:
            want = ref_cam.render(live, "agentview")
            got = cam.frame(state)
            assert np.array_equal(got, want)
            env.step(np.array([0.2, 0.0, 0.0, 0, 0, 0, -1.0]))  # the arm moved: another picture
            assert not np.array_equal(cam.frame(render_state(env.model, env.data)), want)
            with pytest.raises(ValueError, match="render state"):
                cam.frame(state[:-1])
        finally:
            ref_cam.close()
            cam.close()
    finally:
        env.close()


def test_cli_json_summary_and_exit_code_survive_a_failing_encoder(
    tmp_path, monkeypatch, capsys, caplog, offscreen_gl
):
    from csp_client import cli

    def full_disk(path, fps):
        return FailingWriter(3)

    monkeypatch.setattr(video_sink, "_video_writer", full_disk)
    argv = ["--robot", "sim", "--task", "reach", "--server", "fake://", "--episodes", "2"]
    argv += ["--max-steps", "10", "--video", str(tmp_path / "v.mp4"), "--video-size", "16", "--json"]
    with caplog.at_level(logging.WARNING, logger="csp_client.video_sink"):
        rc = cli.main(argv)
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 2 and len(summary["per_episode"]) == 2
    assert summary["videos"] == []  # aborted files are not reported as written
    video = summary["video"]  # what the encoder did, in the summary
    assert video["failures"] == 2 and video["files"] == 0 and "No space left" in video["error"]
    assert video["encoded"] == 2 * 2 and video["dropped"] == 0  # frames 1-2 of each episode
    assert sum("writing" in r.getMessage() for r in caplog.records) == 1
