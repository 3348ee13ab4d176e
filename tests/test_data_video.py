"""One video writer (csp_core.formats.video): H.264 yuv420p MP4 with faststart that browsers
play, frame times exactly i / fps, frame-accurate seeking, clear errors."""

from __future__ import annotations

import av
import numpy as np
import pytest
from support.demo_data import smooth_frames

from csp_core.formats.video import VideoError, VideoReader, VideoWriter, probe_video, read_video, write_video


def test_h264_yuv420p_faststart_browser_playable(tmp_path):
    frames = smooth_frames(30, 64)
    p = write_video(tmp_path / "ep.mp4", frames, fps=20)
    info = probe_video(p)
    assert info["video.codec"] == "h264" and info["video.pix_fmt"] == "yuv420p"
    assert info["frames"] == 30 and info["video.fps"] == 20 and abs(info["duration_s"] - 1.5) < 1e-9
    with av.open(str(p)) as c:
        assert c.streams.video[0].profile in ("High", "Main", "Constrained Baseline", "Baseline")
    raw = p.read_bytes()
    assert raw.index(b"moov") < raw.index(b"mdat")  # faststart: the index comes first
    back = read_video(p)
    assert back.shape == frames.shape
    mse = np.mean((back.astype(np.float64) - frames) ** 2)
    assert 10 * np.log10(255**2 / mse) > 30  # PSNR: codec loss only
    assert not list(tmp_path.glob(".*tmp*"))


def test_odd_sizes_are_padded_to_even(tmp_path):
    frames = smooth_frames(5, 33)
    p = write_video(tmp_path / "odd.mp4", frames, fps=10)
    info = probe_video(p)
    assert (info["video.width"], info["video.height"]) == (34, 34) and info["video.pix_fmt"] == "yuv420p"
    with (
        pytest.raises(VideoError, match="even frame size"),
        VideoWriter(tmp_path / "x.mp4", 10, pad_even=False) as w,
    ):
        w.add(frames[0])
    with VideoWriter(tmp_path / "y.mp4", 10, pix_fmt="yuv444p", pad_even=False) as w:
        w.extend(frames)
    assert read_video(tmp_path / "y.mp4").shape == frames.shape


def test_frames_at_is_frame_accurate(tmp_path):
    frames = smooth_frames(40, 32)
    # a bright marker column that moves one pixel a frame identifies each frame exactly
    for i in range(40):
        frames[i, :, :, 2] = 0
        frames[i, :, i % 32, 2] = 255
    p = write_video(tmp_path / "m.mp4", frames, fps=20, crf=12)
    with VideoReader(p) as r:
        got = r.frames_at([1.95, 0.0, 0.5, 0.55, 1.2], tolerance_s=1e-4)
    for frame, i in zip(got, [39, 0, 10, 11, 24], strict=True):
        assert int(np.argmax(frame[:, :, 2].mean(axis=0))) == i % 32
    with VideoReader(p) as r, pytest.raises(VideoError, match=r"no frame at t=0\.512"):
        r.frames_at([0.5125])
    with VideoReader(p) as r, pytest.raises(VideoError, match="ends before"):
        r.frames_at([2.5])


def test_av1_option(tmp_path):
    p = write_video(tmp_path / "a.mp4", smooth_frames(6, 64), fps=10, codec="av1")
    assert probe_video(p)["video.codec"] == "av1"
    assert read_video(p).shape == (6, 64, 64, 3)


def test_errors_name_the_file(tmp_path):
    with pytest.raises(VideoError, match="unknown codec 'mp4v'"):
        VideoWriter(tmp_path / "a.mp4", 10, codec="mp4v")
    with pytest.raises(VideoError, match=r"a\.mp4: frames must be uint8"):
        write_video(tmp_path / "a.mp4", [np.zeros((8, 8, 3), np.float32)], 10)
    with pytest.raises(VideoError, match="no frames"):
        write_video(tmp_path / "a.mp4", [], 10)
    with pytest.raises(VideoError, match="frame 1 is 16x8"):
        write_video(tmp_path / "a.mp4", [np.zeros((8, 8, 3), np.uint8), np.zeros((8, 16, 3), np.uint8)], 10)
    assert not list(tmp_path.iterdir())  # nothing half-written
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 100)
    with pytest.raises(VideoError, match=r"bad\.mp4"):
        read_video(bad)
    with pytest.raises(VideoError, match="no such video"):
        VideoReader(tmp_path / "none.mp4")
    with pytest.raises(VideoError, match="fps must be a positive"):
        VideoWriter(tmp_path / "a.mp4", 0)
