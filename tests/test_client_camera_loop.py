"""The control loop with a camera rig: frames to requests, staleness, a camera that fails, Rerun.

No server and no hardware: cameras are :class:`CallableSource` threads making 320x240 frames
on demand (they can stall or fail), and the link is the in-process policy behind the real
wire mapping (:func:`encode_request`, exactly what the gRPC and Zenoh links send), so each
test sees the very ``csp.v1.Observation`` a server would get. 50 Hz episodes of a few seconds.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import numpy as np
import pytest

from csp_client.cameras import CallableSource, CameraRig, FrameEncoder
from csp_client.loop import ControlLoop, LoopConfig
from csp_client.mailbox import Mailbox
from csp_client.messages import ObservationField, Request, Ticket
from csp_client.policies import GoalPolicy, fake_spec
from csp_client.robots.mock import MockRobot
from csp_client.scheduler import Verdict
from csp_client.subscribers import OnTick, RerunLogging, Subscriber
from csp_client.transports.inprocess import InProcessLink
from csp_client.transports.wire import encode_request
from csp_protos.codec import decode_image, encode_image, pb

HZ = 50.0
SIZES = {"agentview_image": (32, 32, 3), "robot0_eye_in_hand_image": (24, 24, 3)}
GREEN = {"agentview_image": 40, "robot0_eye_in_hand_image": 220}
FAST = (0.01, 0.05)


def image_spec(chunk=16, keys=tuple(SIZES)):
    base = fake_spec(chunk, HZ)
    fields = (*base.observation, *(ObservationField(k, SIZES[k], "uint8") for k in keys))
    return dataclasses.replace(base, observation=fields)


class Camera:
    """Frames on demand: red = frame number (mod 256), green = the camera's own constant.

    ``mode``: ``ok`` (a new frame each call), ``stall`` (the last frame again: it ages),
    ``fail`` (raises, as an unplugged device does)."""

    def __init__(self, green: int, shape=(240, 320)):
        self.green, self.shape = green, shape
        self.mode = "ok"
        self.n = 0
        self.made: dict[int, float] = {}  # red value -> when that frame was made
        self.last = None

    def __call__(self):
        if self.mode == "fail":
            raise OSError("device unplugged")
        if self.mode == "stall" and self.last is not None:
            return self.last
        self.n += 1
        img = np.empty((*self.shape, 3), np.uint8)
        img[...] = (self.n % 256, self.green, 30)
        self.made[self.n % 256] = time.monotonic()
        self.last = img
        return img


class WireLink(InProcessLink):
    """The in-process policy behind the real wire mapping (see the module doc)."""

    def __init__(self, spec, **kw):
        super().__init__(GoalPolicy(spec), spec, **kw)
        self.sent: list[tuple[Request, pb.Observation, str]] = []

    def send(self, request):
        msg = encode_request(request, self.spec, "robot")
        self.sent.append((request, msg, threading.current_thread().name))
        super().send(request)


def rig_for(cams, max_age_ms=60.0, keys=tuple(SIZES), wait=True):
    return CameraRig(
        [
            CallableSource(
                k,
                cams[k],
                threaded=True,
                fps=100.0,
                name=f"cam:{k}",
                size=SIZES[k][:2],
                max_frame_age_ms=max_age_ms,
                backoff=FAST,
            )
            for k in keys
        ]
    ).start(wait_s=5.0 if wait else None)


def run(cams, steps=60, keys=tuple(SIZES), encoder=None, compute=0.0, subscribers=(), wait=True, **cfg):
    spec = image_spec(keys=keys)
    link = WireLink(spec, compute_s=compute)
    mb = Mailbox(link)
    mb.connect(5.0)
    rig = rig_for(cams, keys=keys, wait=wait)
    robot = MockRobot(HZ, max_steps=steps, tolerance=0.0, goal=(0.6, 0.1, 0.25))
    loop = ControlLoop(robot, mb, spec, LoopConfig(max_steps=steps, **cfg), cameras=rig, encoder=encoder,
                       subscribers=subscribers)  # fmt: skip
    try:
        with mb:
            res = loop.run_episode(0)
    finally:
        rig.close()
    return res, link, loop, robot, rig


def speed(cmds):
    return np.linalg.norm(cmds[:, :3], axis=1)


def test_each_request_carries_its_ticks_frames_resized_and_encoded_once_under_their_own_keys():
    cams = {k: Camera(GREEN[k]) for k in SIZES}
    res, link, loop, _, rig = run(cams)
    assert res.error is None and res.steps == 60 and res.chunks_accepted >= 3
    assert res.stale_ticks == 0 and res.camera_error_ticks == 0
    assert len(link.sent) == res.requests >= 3
    for req, msg, _thread in link.sent:
        assert set(msg.images) == set(SIZES)
        for key, img in msg.images.items():
            h, w, _ = SIZES[key]
            assert (img.height, img.width, img.encoding) == (h, w, pb.Image.JPEG)  # never full size
            frame = req.obs[key]
            assert frame.shape == SIZES[key]  # resized on the capture thread (from 240x320)
            # exactly this tick's frame, encoded once at the default quality, sent as encoded
            assert img.data == encode_image(frame, "jpeg", 90).data
            got = decode_image(img, f"images.{key}", SIZES[key])
            assert abs(float(got[..., 1].mean()) - GREEN[key]) < 6  # its own camera, never the other
        assert set(msg.state) == {"robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"}
    summary = loop.encoder.summary()
    assert summary["encoded_on"] == "control thread" and summary["requests"] == len(link.sent)
    sent_bytes = [sum(len(i.data) for i in m.images.values()) for _, m, _ in link.sent]
    assert summary["bytes_per_request_mean"] == pytest.approx(np.mean(sent_bytes))
    assert summary["encode_ms_p50"] < 5.0
    stats = rig.stats()
    assert all(stats[k]["frames"] >= 10 and stats[k]["errors"] == 0 for k in SIZES)


def test_encoded_images_go_out_as_they_are_and_raw_frames_are_encoded_by_the_link():
    spec = image_spec(keys=("agentview_image",))
    obs = {"robot0_eef_pos": np.zeros(3), "robot0_eef_quat": np.zeros(4), "robot0_gripper_qpos": np.zeros(2),
           "object": np.zeros(3), "agentview_image": np.zeros((32, 32, 3), np.uint8)}  # fmt: skip
    marked = pb.Image(
        encoding=pb.Image.JPEG, data=b"\xff\xd8 not re-encoded", height=32, width=32, channels=3
    )
    msg = encode_request(Request(Ticket(1, 0, 0.0), obs, images={"agentview_image": marked}), spec, "r")
    assert msg.images["agentview_image"].data == marked.data
    called = []
    lazy = Request(Ticket(2, 0, 0.0), obs, images=lambda: called.append(1) or {"agentview_image": marked})
    assert encode_request(lazy, spec, "r").images["agentview_image"].data == marked.data and called == [1]
    raw = encode_request(Request(Ticket(3, 0, 0.0), obs), spec, "r", jpeg_quality=20)
    assert raw.images["agentview_image"].data == encode_image(obs["agentview_image"], "jpeg", 20).data


def test_encoding_moves_to_the_sender_thread_when_it_costs_more_than_the_budget():
    cams = {k: Camera(GREEN[k]) for k in SIZES}
    enc = FrameEncoder(SIZES, budget_ms=0.0, calibrate=2)
    res, link, _, _, _ = run(cams, encoder=enc, steps=50)
    assert enc.where == "sender" and enc.summary()["encoded_on"] == "sender thread"
    first, later = link.sent[:2], link.sent[2:]
    assert later and all(not callable(r.images) for r, _, _ in first)
    assert all(callable(r.images) for r, _, _ in later)  # encoded when the sender sends it
    assert {t for _, _, t in link.sent} == {"Mailbox-send"}
    for req, msg, _ in later:
        for key in SIZES:
            assert msg.images[key].data == encode_image(req.obs[key], "jpeg", 90).data
    assert enc.requests == len(link.sent) and res.chunks_accepted >= 3


def test_all_frames_stale_decelerates_as_on_starvation_and_no_stale_frame_is_sent():
    cams = {"agentview_image": Camera(GREEN["agentview_image"])}
    keys = ("agentview_image",)
    cam = cams["agentview_image"]

    def script(t):
        if t.index == 20:
            cam.mode = "stall"  # the device keeps the connection but delivers nothing new
        elif t.index == 60:
            cam.mode = "ok"

    res, link, _, robot, rig = run(cams, keys=keys, steps=100, subscribers=[OnTick(script)])
    assert res.error is None and res.camera_error_ticks == 0
    # 40 ticks of stall = 0.8 s; frames turn stale after 60 ms, the first such tick ~3 later
    assert 25 <= res.stale_ticks <= 40, res.stale_ticks
    assert res.starvation_ticks >= res.stale_ticks and res.requests_held >= 1
    v = speed(robot.sent)
    assert v[15:20].min() > 0.05  # moving towards the goal before
    stalled = v[24:60]
    assert stalled[-1] == 0.0 and np.all(np.diff(stalled[stalled > 0]) <= 1e-9)  # ramps to zero
    assert v[80:].max() > 0.05  # and moves on once frames are fresh again
    assert rig.stats()["agentview_image"]["stale"] >= res.stale_ticks
    for req, _, _ in link.sent:  # judged fresh when taken, one tick before it was sent
        red = int(req.obs["agentview_image"][0, 0, 0])
        assert req.ticket.sent_at - cam.made[red] <= 0.060 + 1.5 / HZ, (red, req.ticket.tick)


def test_a_camera_that_fails_stops_the_robot_drops_the_plan_and_the_run_resumes_when_it_is_back(caplog):
    cams = {k: Camera(GREEN[k]) for k in SIZES}
    cam = cams["robot0_eye_in_hand_image"]
    marks: dict[str, int] = {}

    class Verdicts(Subscriber):
        def __init__(self):
            self.seen = []

        def on_reply(self, reply, tick, verdict):
            self.seen.append((tick, verdict))

    verdicts = Verdicts()

    def script(t):
        if t.index == 25:
            cam.mode = "fail"
            marks["failed"] = t.index
        elif t.index == 55:
            cam.mode = "ok"

    with caplog.at_level(logging.WARNING):
        res, link, _, robot, rig = run(cams, steps=110, compute=0.03, subscribers=[OnTick(script), verdicts])
    assert res.error is None and res.camera_error_ticks >= 20
    stats = rig.stats()["robot0_eye_in_hand_image"]
    assert stats["errors"] >= 1 and stats["reconnects"] >= 1 and "device unplugged" in stats["last_error"]
    v = speed(robot.sent)
    assert v[20:25].min() > 0.05 and v[50:56].max() == 0.0  # a safe stop while the camera is gone
    assert v[95:].max() > 0.02  # and the episode goes on
    # Nothing was sent while the camera was failing, and nothing asked for before it failed ran
    # after the stop: a chunk arriving meanwhile is refused.
    in_error = [req.ticket.tick for req, _, _ in link.sent if 28 <= req.ticket.tick <= 54]
    assert in_error == []
    assert all(vd is not Verdict.MERGED for tick, vd in verdicts.seen if 28 <= tick <= 54)
    assert any(vd is Verdict.MERGED for tick, vd in verdicts.seen if tick > 56)
    text = "\n".join(caplog.messages)
    assert (
        "robot0_eye_in_hand_image" in text and "device unplugged" in text and "stopping, reconnecting" in text
    )


def test_a_camera_that_stays_gone_fails_the_episode_naming_it():
    cams = {k: Camera(GREEN[k]) for k in SIZES}
    cams["agentview_image"].mode = "fail"
    res, link, *_ = run(cams, first_chunk_timeout_s=0.4, wait=False)
    assert link.sent == [] and res.steps == 0
    assert res.error.startswith("no observation to send within 0.4 s: cameras: agentview_image:")
    assert "device unplugged" in res.error
    cams = {k: Camera(GREEN[k]) for k in SIZES}
    cam = cams["agentview_image"]
    res, *_ = run(cams, steps=200, first_chunk_timeout_s=0.4,
                  subscribers=[OnTick(lambda t: t.index == 10 and setattr(cam, "mode", "fail"))])  # fmt: skip
    assert res.error is not None and res.error.startswith("camera error for ")
    assert "agentview_image" in res.error and "device unplugged" in res.error and res.steps < 60


class FakeRerun:
    def __init__(self):
        self.calls = []

    def tick(self, tick, **kw):
        self.calls.append(("tick", tick, kw))

    def chunk(self, tick, start, actions, **kw):
        self.calls.append(("chunk", tick, {"start": start, "actions": actions, **kw}))

    def seam(self, tick, text="merge seam"):
        self.calls.append(("seam", tick, {}))

    def event(self, tick, text, level="INFO"):
        self.calls.append(("event", tick, {"text": text}))

    def close(self):
        self.calls.append(("close", -1, {}))


def test_rerun_logging_gets_ticks_chunks_and_seams_without_the_loops_buffers():
    cams = {k: Camera(GREEN[k]) for k in SIZES}
    log = FakeRerun()
    rr = RerunLogging(log, tuple(SIZES))
    res, _, loop, robot, _ = run(cams, steps=40, subscribers=[rr])
    ticks = [c for c in log.calls if c[0] == "tick"]
    chunks = [c for c in log.calls if c[0] == "chunk"]
    seams = [c for c in log.calls if c[0] == "seam"]
    assert [c[1] for c in ticks] == list(range(40))
    assert len(chunks) >= res.chunks_accepted >= 3 and len(seams) == res.chunks_accepted
    for _, i, kw in ticks:
        np.testing.assert_array_equal(kw["commanded"], robot.sent[i])  # a copy, taken then
        assert kw["commanded"] is not loop.safety.cmd
        assert set(kw["images"]) == set(SIZES) and kw["images"]["agentview_image"].shape == (32, 32, 3)
        assert kw["starved"] is False and kw["ee_pos"].shape == (3,)
    for _, _, kw in chunks:
        assert kw["stage"] == "FINAL" and kw["actions"].shape == (16, 7) and kw["latency_ms"] > 0
    rr.on_episode_start(type("S", (), {"seed": 1, "instruction": "x"})())
    rr.on_tick(loop._tick)
    assert log.calls[-1][0] == "tick" and log.calls[-1][1] == 40 + loop._tick.index  # one timeline
    rr.close()
    assert log.calls[-1][0] == "close"
