"""Camera sources, the per-tick snapshot, resize and encode: loopback only, no hardware.

Video clips are written here with cv2.VideoWriter (mp4v); frame i of a clip has red = 20 + 20 i,
green = a per-clip constant and blue = 30, so a test can tell which frame (and which clip, and
whether the channel order is RGB) a source handed out.
"""

from __future__ import annotations

import itertools
import sys
import time
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from csp_client.cameras import (
    CallableSource,
    CameraError,
    CameraRig,
    CameraState,
    FileSource,
    RealSenseSource,
    SimCameraSource,
    UvcSource,
    encode_frame,
    encode_frames,
    fit_to,
    parse_camera_arg,
    parse_camera_args,
)
from csp_protos.codec import decode_image

cv2.setNumThreads(1)

FAST = {"backoff": (0.01, 0.05)}


def write_clip(
    path: Path, frames: int = 10, size: tuple[int, int] = (32, 48), fps: float = 50.0, green: int = 128
):
    h, w = size
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert vw.isOpened()
    for i in range(frames):
        rgb = np.empty((h, w, 3), np.uint8)
        rgb[...] = (20 + 20 * i, green, 30)
        vw.write(np.ascontiguousarray(rgb[:, :, ::-1]))  # the writer takes BGR
    vw.release()
    return path


def frame_index(img: np.ndarray) -> int:
    return round((float(img[..., 0].mean()) - 20.0) / 20.0)


def wait_until(pred, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())


@pytest.fixture
def clip(tmp_path):
    return write_clip(tmp_path / "clip.mp4")


# ------------------------------------------------------------------ file source
def test_file_source_loops_at_its_fps_and_keeps_only_the_latest(clip):
    with FileSource("agentview_image", clip, **FAST) as src:
        first = src.wait_first(5.0)
        assert first.image.shape == (32, 48, 3) and first.image.dtype == np.uint8
        assert not first.image.flags.writeable
        assert first.key == "agentview_image" and first.source == f"file:{clip}" and first.seq == 1
        assert first.t_capture <= time.monotonic()
        # RGB, not BGR: red carries the frame index, blue is 30.
        assert abs(float(first.image[..., 2].mean()) - 30) < 8
        assert frame_index(first.image) == 0
        assert src.fps == pytest.approx(50.0)

        # Latest only: asking twice between frames gives the same frame, nothing queues.
        a, b = src.latest(), src.latest()
        assert b.seq >= a.seq
        if b.seq == a.seq:
            assert src.stats.repeats >= 1

        t0, seqs, indices = time.monotonic(), set(), []
        while time.monotonic() - t0 < 0.6:
            f = src.latest()
            if f.seq not in seqs:
                seqs.add(f.seq)
                indices.append(frame_index(f.image))
            time.sleep(0.004)
        elapsed = time.monotonic() - t0
        # Paced at 50 fps (an unpaced reader would give hundreds), and looped: the 10-frame
        # clip (0.2 s) restarted, so the index went back to 0 at least once.
        n = src.stats.frames
        assert n <= 50 * (elapsed + 0.1) + 3, n
        assert len(seqs) >= 5
        assert src.stats.loops >= 1
        assert any(later < earlier for earlier, later in itertools.pairwise(indices)), indices
        assert set(indices) <= set(range(10))

        # A slow consumer skips frames instead of reading a backlog.
        before = src.latest()
        time.sleep(0.15)
        after = src.latest()
        assert after.seq - before.seq > 1
        assert src.stats.skipped >= 1
        assert src.state is CameraState.OK and src.error is None
    assert src.state is CameraState.CLOSED and src.latest() is None


def test_staleness_is_judged_on_the_frame_sent_and_counted(clip):
    with FileSource("cam", clip, max_frame_age_ms=50, **FAST) as src:
        f = src.wait_first(5.0)
        assert not src.is_stale(f.t_capture + 0.010, f)
        assert src.is_stale(f.t_capture + 0.060, f)
        assert src.is_stale(f.t_capture, None)  # no frame is stale too
        assert src.stats.stale == 2
        rig = CameraRig([src])
        snap = rig.snapshot(now=time.monotonic() + 10.0)
        assert snap.all_stale and snap.stale == ("cam",) and not snap.ok
        assert "cam: stale" in snap.describe_problems()
        fresh = rig.snapshot()
        assert fresh.ok and not fresh.all_stale and fresh.frames["cam"].key == "cam"
        assert 0 <= fresh.ages_ms()["cam"] < 1000


def test_a_disappearing_file_is_an_error_and_comes_back(tmp_path):
    clip = write_clip(tmp_path / "short.mp4", frames=4)
    away = tmp_path / "away.mp4"
    with FileSource("cam", clip, **FAST) as src:
        src.wait_first(5.0)
        clip.rename(away)
        assert wait_until(lambda: src.state is CameraState.ERROR)
        assert "does not exist" in src.error and str(clip) in src.error
        assert src.latest() is None  # never a frame from before the failure
        errors = src.stats.errors
        assert wait_until(lambda: src.stats.errors > errors)  # it keeps trying
        away.rename(clip)
        assert wait_until(lambda: src.state is CameraState.OK and src.latest() is not None)
        assert src.stats.reconnects >= 1 and src.error is None and "does not exist" in src.last_error


def test_not_a_video_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "notes.mp4"
    bad.write_text("not a video")
    with FileSource("cam", bad, **FAST) as src:
        assert wait_until(lambda: src.state is CameraState.ERROR)
        assert str(bad) in src.error
        with pytest.raises(CameraError, match=r"cam\): no frame within"):
            src.wait_first(0.05)


# ------------------------------------------------------------------ other sources
def test_uvc_source_without_the_device_reports_and_retries():
    with UvcSource("cam", "/dev/video99", **FAST) as src:
        assert wait_until(lambda: src.stats.errors >= 2)
        assert src.state is CameraState.ERROR
        assert "uvc:/dev/video99" in src.error and "does not exist" in src.error
        assert src.latest() is None
    assert UvcSource("cam", 3).describe == "uvc:3"


class FakeRobot:
    def __init__(self, size=(24, 32)):
        self.size = size
        self.obs = {}
        self.steps = 0

    def step(self):
        self.steps += 1
        img = np.zeros((*self.size, 3), np.uint8)
        img[..., 0] = self.steps
        self.obs = {"agentview_image": img, "robot0_eef_pos": np.zeros(3)}

    def observe(self):
        return self.obs


def test_sim_camera_source_is_inline_and_counts_frames_once():
    robot = FakeRobot()
    src = SimCameraSource("agentview_image", robot, size=(12, 16), **FAST).start()
    assert src.latest() is None and src.state is CameraState.ERROR
    assert "create SimRobot with cameras" in src.error
    robot.step()
    f1 = src.latest()
    assert f1.seq == 1 and f1.image.shape == (12, 16, 3) and f1.source == "sim:agentview_image"
    assert src.stats.reconnects == 1
    assert src.latest().seq == 1 and src.stats.repeats == 1  # the same observation: no new frame
    robot.step()
    f2 = src.latest()
    assert f2.seq == 2 and int(f2.image[0, 0, 0]) == 2
    assert robot.obs["agentview_image"].flags.writeable  # the robot's own array is untouched
    assert src.wait_first(0.0).seq == 2
    src.close()
    assert src.latest() is None


def test_callable_source_on_its_thread_recovers_from_failures():
    calls = {"n": 0}

    def fn():
        calls["n"] += 1
        if 5 <= calls["n"] < 10:
            raise OSError("renderer lost")
        return np.full((8, 8, 3), calls["n"] % 256, np.uint8)

    with CallableSource("cam", fn, threaded=True, fps=200.0, name="render", **FAST) as src:
        src.wait_first(5.0)
        assert wait_until(lambda: src.stats.errors >= 1)
        assert wait_until(lambda: src.stats.reconnects >= 1 and src.state is CameraState.OK)
        assert "renderer lost" in src.last_error and "render failed" in src.last_error
        assert src.latest().image.shape == (8, 8, 3)


def test_realsense_without_pyrealsense2_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # makes the import fail
    spec = parse_camera_arg("wrist_image=realsense:123622270136")
    with pytest.raises(CameraError, match=r"pip install 'causal-spectral-policy\[realsense\]'"):
        spec.open()


def _fake_pyrealsense2(state):
    """A stand-in for pyrealsense2: one device, whose frames stop when ``state['gone']``."""
    rs = types.ModuleType("pyrealsense2")
    rs.camera_info = types.SimpleNamespace(serial_number="serial")
    rs.stream = types.SimpleNamespace(color="color")
    rs.format = types.SimpleNamespace(rgb8="rgb8")

    class Device:
        def get_info(self, what):
            return "1234"

    class Context:
        def query_devices(self):
            return [] if state["gone"] else [Device()]

    class Config:
        def enable_device(self, serial):
            state["enabled"] = serial

        def enable_stream(self, *args):
            state["stream"] = args

    buf = np.zeros((6, 8, 3), np.uint8)

    class Color:
        def __bool__(self):
            return True

        def get_data(self):
            buf[...] = state["n"] % 256  # librealsense reuses its buffers: the source must copy
            return buf

    class Frames:
        def get_color_frame(self):
            return Color()

    class Pipeline:
        def start(self, cfg):
            state["starts"] += 1

        def wait_for_frames(self, timeout_ms):
            if state["gone"]:
                raise RuntimeError("Frame didn't arrive within 1000")
            time.sleep(0.005)
            state["n"] += 1
            return Frames()

        def stop(self):
            pass

    rs.context, rs.config, rs.pipeline = Context, Config, Pipeline
    return rs


def test_realsense_source_opens_by_serial_copies_frames_and_reconnects(monkeypatch):
    state = {"gone": False, "n": 0, "starts": 0}
    monkeypatch.setitem(sys.modules, "pyrealsense2", _fake_pyrealsense2(state))
    src = parse_camera_arg("wrist_image=realsense:1234,size=8x6,fps=15").open(**FAST)
    assert isinstance(src, RealSenseSource) and src.describe == "realsense:1234"
    with src:
        f1 = src.wait_first(5.0)
        assert state["enabled"] == "1234" and state["stream"] == ("color", 8, 6, "rgb8", 15)
        assert wait_until(lambda: src.latest().seq > f1.seq + 1)
        assert int(f1.image[0, 0, 0]) != int(src.latest().image[0, 0, 0])  # a copy, not the pool buffer
        state["gone"] = True
        assert wait_until(lambda: src.state is CameraState.ERROR)
        assert wait_until(lambda: src.error is not None and "no RealSense with serial 1234" in src.error)
        state["gone"] = False
        assert wait_until(lambda: src.state is CameraState.OK and src.latest() is not None)
        assert state["starts"] >= 2 and src.stats.reconnects >= 1
    other = parse_camera_arg("wrist_image=realsense:999").open(**FAST)
    with other:
        assert wait_until(lambda: other.error is not None)
        assert "no RealSense with serial 999 (connected: 1234)" in other.error


# ------------------------------------------------------------------ parsing
@pytest.mark.parametrize(
    ("value", "fragment"),
    [
        ("agentview_image", "expected KEY=SOURCE"),
        ("=uvc:0", "empty KEY"),
        ("bad key=uvc:0", "not an observation key"),
        ("cam=", "unknown camera source ''"),
        ("cam=webcam:0", "unknown camera source 'webcam:0'"),
        ("cam=/dev/video0", "unknown camera source"),
        ("cam=uvc:", "uvc needs a device index"),
        ("cam=uvc:-1", "uvc needs a device index"),
        ("cam=uvc:video0", "uvc needs a device index"),
        ("cam=realsense:", "serial number"),
        ("cam=realsense:12 34", "serial number"),
        ("cam=file:", "file needs a path"),
        ("cam=uvc:0,size=640", "size must be WIDTHxHEIGHT"),
        ("cam=uvc:0,size=0x480", "size must be WIDTHxHEIGHT"),
        ("cam=uvc:0,fps=fast", "fps must be a number"),
        ("cam=uvc:0,fps=0", "fps must be a number"),
        ("cam=uvc:0,fourcc=MJPEG", "fourcc must be 4 characters"),
        ("cam=uvc:0,zoom=2", "unknown option 'zoom=2' for uvc"),
        ("cam=file:a.mp4,size=64x64", "unknown option 'size=64x64' for file"),
        ("cam=uvc:0,fps=30,fps=15", "given twice"),
    ],
)
def test_camera_arg_errors_name_the_flag_value(value, fragment):
    with pytest.raises(ValueError) as err:
        parse_camera_arg(value)
    assert str(err.value).startswith(f"--camera {value!r}: ")
    assert fragment in str(err.value)


def test_camera_args_parse_and_duplicates_are_refused():
    spec = parse_camera_arg("agentview_image=uvc:0")
    assert (spec.key, spec.kind, spec.target, dict(spec.options)) == ("agentview_image", "uvc", 0, {})
    spec = parse_camera_arg(" wrist = uvc:/dev/v4l/by-id/usb-cam-index0,size=320x240,fps=15,fourcc=YUYV")
    assert spec.key == "wrist" and spec.target == "/dev/v4l/by-id/usb-cam-index0"
    assert dict(spec.options) == {"size": (320, 240), "fps": 15.0, "fourcc": "YUYV"}
    src = spec.open()
    assert (src.width, src.height, src.fps, src.fourcc) == (320, 240, 15.0, "YUYV")
    assert parse_camera_arg("k=file:clips/a.mp4,fps=10").open().fps == 10.0
    assert parse_camera_arg("k=realsense:123622270136").target == "123622270136"

    specs = parse_camera_args(["a=file:x.mp4", "b=file:x.mp4", "c=uvc:1"])  # one clip for two keys: fine
    assert list(specs) == ["a", "b", "c"]
    with pytest.raises(ValueError, match=r"--camera 'a=uvc:1': key 'a' already given by 'a=uvc:0'"):
        parse_camera_args(["a=uvc:0", "a=uvc:1"])
    with pytest.raises(ValueError, match=r"the same device as 'a=uvc:0'"):
        parse_camera_args(["a=uvc:0", "b=uvc:/dev/video0"])
    with pytest.raises(ValueError, match=r"the same device as 'a=realsense:42'"):
        parse_camera_args(["a=realsense:42", "b=realsense:42"])
    with pytest.raises(ValueError, match=r"--cam 'x'"):
        parse_camera_args(["x"], flag="--cam")


# ------------------------------------------------------------------ rig
def test_rig_frames_stay_with_their_keys(tmp_path):
    a = write_clip(tmp_path / "a.mp4", green=40)
    b = write_clip(tmp_path / "b.mp4", green=220)
    sizes = {"agentview_image": (16, 16, 3), "robot0_eye_in_hand_image": (20, 24, 3)}
    rig = CameraRig.from_args(
        [f"agentview_image=file:{a}", f"robot0_eye_in_hand_image=file:{b}"],
        sizes=sizes,
        max_frame_age_ms=500,
        **FAST,
    )
    rig.check_keys(sizes)
    with pytest.raises(ValueError, match=r"needs images \['other_image'\]"):
        rig.check_keys([*sizes, "other_image"])
    with pytest.raises(ValueError, match=r"'robot0_eye_in_hand_image' is not an image input"):
        rig.check_keys(["agentview_image"])
    with rig.start(wait_s=5.0):
        for _ in range(20):
            snap = rig.snapshot()
            assert set(snap.frames) == set(sizes)
            for key, f in snap.frames.items():
                assert f.key == key and f.image.shape == sizes[key]  # resized on the capture thread
                green = float(f.image[..., 1].mean())
                assert abs(green - (40 if key == "agentview_image" else 220)) < 12, (key, green)
            time.sleep(0.01)
        images = rig.encode(snap, sizes, jpeg_quality=80)
        for key, msg in images.items():
            assert decode_image(msg, f"images.{key}", sizes[key]).shape == sizes[key]
        stats = rig.stats()
        assert stats["agentview_image"]["frames"] >= 1 and stats["agentview_image"]["state"] == "ok"
    with pytest.raises(ValueError, match=r"the policy has no image input 'extra_image'"):
        CameraRig.from_args(["extra_image=file:x.mp4"], sizes=sizes)
    with pytest.raises(ValueError, match=r"two camera sources for key 'k'"):
        CameraRig([FileSource("k", a), FileSource("k", b)])


def test_rig_start_names_cameras_without_frames(tmp_path, clip):
    rig = CameraRig.from_args([f"good=file:{clip}", f"bad=file:{tmp_path / 'missing.mp4'}"], **FAST)
    try:
        with pytest.raises(
            CameraError, match=r"cameras not ready: bad=file:.*missing\.mp4 does not exist"
        ) as err:
            rig.start(wait_s=0.5)
        assert "good=" not in str(err.value)
        snap = rig.snapshot()
        assert "bad" in snap.errors and not snap.ok and not snap.all_stale
    finally:
        rig.close()


# ------------------------------------------------------------------ resize / encode
def test_fit_to_crops_to_the_aspect_then_resizes_with_area():
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[:, :80] = (255, 0, 0)
    frame[:, 80:560] = (0, 255, 0)
    frame[:, 560:] = (0, 0, 255)
    out = fit_to(frame, (96, 96))
    assert out.shape == (96, 96, 3) and out.flags.c_contiguous
    assert (out == (0, 255, 0)).all()  # the centre 480x480, nothing of the side bands
    squashed = fit_to(frame, (96, 96), crop=False)
    assert squashed[:, 0, 0].min() > 200 and squashed[:, -1, 2].min() > 200
    tall = fit_to(np.zeros((100, 50, 3), np.uint8), (20, 20))
    assert tall.shape == (20, 20, 3)
    up = fit_to(np.full((8, 8, 3), 7, np.uint8), (32, 32))
    assert up.shape == (32, 32, 3) and (up == 7).all()
    same = np.zeros((96, 96, 3), np.uint8)
    assert fit_to(same, (96, 96)) is same  # already the size: no copy
    for bad in (np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3), np.float32), np.zeros((0, 4, 3), np.uint8)):
        with pytest.raises(ValueError):
            fit_to(bad, (2, 2))
    with pytest.raises(ValueError):
        fit_to(same, (0, 2))


def test_encode_frame_resizes_and_honours_jpeg_quality():
    rng = np.random.default_rng(0)
    frame = cv2.resize(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8), (640, 480))
    low = encode_frame(frame, (96, 96), jpeg_quality=30)
    high = encode_frame(frame, (96, 96), jpeg_quality=95)
    assert (low.height, low.width, high.height, high.width) == (96, 96, 96, 96)
    assert len(low.data) < len(high.data) < 96 * 96 * 3
    assert decode_image(high, "images.cam", (96, 96, 3)).shape == (96, 96, 3)
    raw = encode_frame(frame, (8, 8), encoding="raw")
    assert len(raw.data) == 8 * 8 * 3
    out = encode_frames({"cam": frame}, {"cam": (64, 64, 3)}, jpeg_quality=50)
    assert (out["cam"].height, out["cam"].width) == (64, 64)
    with pytest.raises(ValueError, match=r"images\.other: the policy has no image input"):
        encode_frames({"other": frame}, {"cam": (64, 64, 3)})
