"""What we write loads with LeRobot's own ``LeRobotDataset`` v3.0 code, unchanged.

lerobot is no dependency of the project (it needs torch, torchvision and its own pins), so
``make test`` runs this file in an environment of its own, ``.venv-lerobot`` (``make
test-lerobot``, pins in ``constraints/lerobot.txt``); elsewhere it is skipped, with the reason
the Makefile recorded when lerobot could not be had at all. Checked with lerobot 0.4.4 (the
last release for Python 3.11; 0.5+ need 3.12). Video frames are decoded by LeRobot's
``decode_video_frames`` when its backend (torchcodec, or torchvision's pyav reader) works;
otherwise by the pyav decoder of lerobot's current ``video_utils.py`` (seek to the keyframe,
decode forward, 1e-4 s tolerance), copied below.

torchvision: the index has it only as CUDA builds, whose compiled ops (``_C.so``) need
``libtorch_cuda``; with the CPU torch they do not load, which torchvision tolerates except for
two fake-kernel registrations (``nms``, ``qnms``) that it does unguarded at import.
``_torchvision_without_its_ops`` declares those two schemas first, so the real torchvision
Python code imports; LeRobot's loader uses its transforms, never those ops.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import h5py
import numpy as np
import pytest
from support.demo_data import write_hdf5
from support.extras import missing

from csp_core.formats.convert import hdf5_to_lerobot


def _torchvision_without_its_ops(torch_module) -> None:
    """Let torchvision import when its compiled ops cannot load (a CUDA build beside the CPU torch)."""
    spec = importlib.util.find_spec("torchvision")
    if spec is None or spec.origin is None:
        return
    lib = next(Path(spec.origin).parent.glob("_C*.so"), None)
    try:
        if lib is not None:
            torch_module.ops.load_library(str(lib))  # what torchvision.extension does first
            return
    except (ImportError, OSError):  # as torchvision.extension catches it
        pass
    for op in ("nms", "qnms"):  # the two schemas torchvision's _meta_registrations needs
        torch_module.library.define(
            f"torchvision::{op}", "(Tensor dets, Tensor scores, float iou_threshold) -> Tensor"
        )


try:
    import torch

    _torchvision_without_its_ops(torch)
    from lerobot.datasets import lerobot_dataset
except ImportError:
    missing("lerobot", "lerobot 0.4.4 (with torch and torchvision)")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _pyav_decode(video_path, timestamps, tolerance_s, backend=None, **_):
    """lerobot/datasets/video_utils.py ``decode_video_frames_pyav`` (lerobot main, 2026)."""
    import av

    first_ts, last_ts = min(timestamps), max(timestamps)
    frames, loaded = [], []
    with av.open(str(video_path)) as container:
        stream = container.streams.video[0]
        container.seek(round(first_ts / stream.time_base) - 1, backward=True, any_frame=False, stream=stream)
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            ts = float(frame.pts * stream.time_base)
            frames.append(torch.from_numpy(frame.to_ndarray(format="rgb24")).permute(2, 0, 1))
            loaded.append(ts)
            if ts >= last_ts:
                break
    q = torch.tensor(timestamps)
    dist = torch.cdist(q[:, None], torch.tensor(loaded)[:, None], p=1)
    min_, arg = dist.min(1)
    assert (min_ <= tolerance_s).all(), (timestamps, loaded)
    return torch.stack([frames[i] for i in arg]).float() / 255


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("compat")
    src = write_hdf5(d / "a.hdf5", episodes=3, t=12, cameras=("agentview", "eye_in_hand"))
    hdf5_to_lerobot([src], d / "v3")
    return src, d / "v3"


def test_lerobot_loads_it(dataset, monkeypatch):
    src, root = dataset
    try:
        ds = lerobot_dataset.LeRobotDataset("local/csp", root=root, video_backend="pyav")
        ds[0]
    except Exception:  # no working video backend here: lerobot's current pyav decoder
        monkeypatch.setattr(lerobot_dataset, "decode_video_frames", _pyav_decode)
        ds = lerobot_dataset.LeRobotDataset("local/csp", root=root, video_backend="pyav")
    assert ds.meta.total_episodes == 3 and len(ds) == 12 + 13 + 14 and ds.fps == 20
    assert ds.meta.camera_keys == ["observation.images.agentview", "observation.images.eye_in_hand"]
    assert ds.meta.tasks.index.tolist() == ["move the gripper to the red marker"]
    with h5py.File(src) as h:
        for idx in (0, 11, 12, 24, 38):
            item = ds[idx]
            ep, fi = int(item["episode_index"]), int(item["frame_index"])
            demo = h[f"data/demo_{ep}"]
            # float64 features come out as float32 tensors (LeRobot's torch transform)
            assert np.allclose(item["action"].numpy(), demo["actions"][fi], rtol=1e-6, atol=0)
            assert np.array_equal(item["observation.robot0_eef_pos"].numpy(), demo["obs/robot0_eef_pos"][fi])
            assert item["task"] == "move the gripper to the red marker"
            img = item["observation.images.agentview"].numpy()  # (3, H, W) float in [0, 1]
            want = demo["obs/agentview_image"][fi].transpose(2, 0, 1) / 255.0
            assert img.shape == (3, 32, 32) and np.abs(img - want).mean() < 0.03
    stats = ds.meta.stats
    assert stats["observation.images.agentview"]["mean"].shape == (3, 1, 1)
    assert stats["action"]["mean"].shape == (7,)


def test_lerobot_delta_timestamps(dataset, monkeypatch):
    """Action chunks the way LeRobot policies ask for them (delta_timestamps, padding)."""
    _, root = dataset
    monkeypatch.setattr(lerobot_dataset, "decode_video_frames", _pyav_decode)
    ds = lerobot_dataset.LeRobotDataset(
        "local/csp", root=root, video_backend="pyav", delta_timestamps={"action": [i / 20 for i in range(8)]}
    )
    item = ds[10]
    assert item["action"].shape == (8, 7)
    assert item["action_is_pad"].tolist() == [False, False] + [True] * 6


@pytest.mark.parametrize("fps", [10, 30])
def test_a_dataset_lerobot_writes_is_read_at_its_rate(tmp_path, fps):
    """The other way: LeRobot's own writer (``create`` / ``add_frame`` / ``save_episode``, its
    default AV1 video) at 10 and 30 Hz; our reader and the training set take its rate, and
    every camera frame comes from the time ``frame_index / fps`` of its episode."""
    from csp_core.formats.convert import open_dataset
    from csp_training.data import load_demos

    size, lengths = 64, (5, 7)  # SVT-AV1 (LeRobot's default codec) refuses much smaller frames
    feats = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
        "observation.images.front": {
            "dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channels"],
        },
    }  # fmt: skip
    ds = lerobot_dataset.LeRobotDataset.create(
        "local/foreign", fps=fps, root=tmp_path / "ds", features=feats, robot_type="so100", use_videos=True
    )
    for ep, t in enumerate(lengths):
        for i in range(t):
            ds.add_frame(
                {
                    "observation.state": np.full(3, i, np.float32),
                    "action": np.full(7, i / 10, np.float32),
                    "observation.images.front": np.full((size, size, 3), 40 + 100 * ep + 8 * i, np.uint8),
                    "task": "pick up the cube",
                }
            )
        ds.save_episode()
    ds.finalize()
    with open_dataset(tmp_path / "ds") as f:
        assert f.env_args["control_hz"] == fps and f.instruction == "pick up the cube"
        for ep, t in enumerate(lengths):
            frames = f.load(f"demo_{ep}").obs["front_image"]
            levels = frames.reshape(t, -1).mean(axis=1)
            assert np.allclose(levels, [40 + 100 * ep + 8 * i for i in range(t)], atol=3.0), levels
    assert load_demos([tmp_path / "ds"], ["state", "front_image"], chunk=4).control_hz == fps
