"""A LeRobot v3.0 dataset that we did not write, at 10 Hz and 30 Hz: its rate reaches every reader.

The directory is built here the way LeRobot 0.4.4's ``LeRobotDataset.create`` / ``add_frame``
/ ``save_episode`` / ``finalize`` leave it (checked against a dataset that LeRobot itself
wrote, ``tests/test_data_lerobot_compat.py`` does that where lerobot is installed):
``meta/info.json`` from ``create_empty_dataset_info`` (integer ``fps``, ``splits``, the path
templates), ``meta/tasks.parquet`` as pandas writes ``DataFrame({"task_index": ...},
index=tasks)`` (the tasks in an unnamed index, ``__index_level_0__``), one data file with both
episodes, the episode table without our ``csp/`` columns, no ``meta/csp.json``, and one AV1
video per camera (``encode_video_frames``: libsvtav1, ``g=2``, ``crf=30``, ``yuv420p``) with
the episodes back to back, so the second starts at ``len(first) / fps``.

The rate is ``info.json``'s ``fps``: it must become the file's ``env_args.control_hz``, the
training set's and the policy's ``control_hz``, an HDF5 conversion's ``control_hz``, and the
timestamps at which every camera frame is fetched (frame ``i`` of an episode at
``from_timestamp + i / fps``). Each camera frame here is a flat grey of its own level, so a
frame fetched at the wrong time is seen.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

av = pytest.importorskip("av", reason="the data extra (PyAV) is not installed")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from csp_core.dataset import DatasetFile  # noqa: E402
from csp_core.formats.convert import LeRobotDemoFile, lerobot_to_hdf5, open_dataset  # noqa: E402

LENGTHS = (9, 12)
SIZE = 64  # SVT-AV1 refuses frames much smaller than this
TASK = "pick up the cube"
CAM = "observation.images.front"


def grey(ep: int, i: int) -> int:
    """Frame ``i`` of episode ``ep``: a level 8 apart from its neighbours."""
    return 40 + 100 * ep + 8 * i


def _vec(values: np.ndarray) -> pa.Array:
    """A fixed-size list column, as ``datasets`` stores a float32 feature of shape ``(n,)``."""
    flat = pa.array(values.astype(np.float32).ravel(), type=pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def write_foreign(root: Path, fps: int) -> Path:
    """A LeRobot v3.0 directory as LeRobot 0.4.4 writes it (see the module doc)."""
    features = {
        "observation.state": {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        CAM: {"dtype": "video", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channels"]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    total = sum(LENGTHS)
    info = {
        "codebase_version": "v3.0",
        "robot_type": "so100",
        "total_episodes": len(LENGTHS),
        "total_frames": total,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(LENGTHS)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    }
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
    }  # fmt: skip
    schema = pa.schema(
        [pa.field("task_index", pa.int64()), pa.field("__index_level_0__", pa.large_string())],
        metadata={"pandas": json.dumps(pandas_meta)},
    )
    pq.write_table(
        pa.table({"task_index": [0], "__index_level_0__": [TASK]}, schema=schema),
        root / "meta" / "tasks.parquet",
    )
    ep_idx = np.concatenate([np.full(t, e) for e, t in enumerate(LENGTHS)])
    frame_idx = np.concatenate([np.arange(t) for t in LENGTHS])
    steps = frame_idx.astype(np.float32)
    data = {
        "observation.state": _vec(np.stack([steps, -steps, steps / fps], axis=1)),
        "action": _vec(np.tile(steps[:, None], (1, 7)) / 10.0),
        "timestamp": pa.array((frame_idx / fps).astype(np.float32)),
        "frame_index": pa.array(frame_idx.astype(np.int64)),
        "episode_index": pa.array(ep_idx.astype(np.int64)),
        "index": pa.array(np.arange(total, dtype=np.int64)),
        "task_index": pa.array(np.zeros(total, np.int64)),
    }
    pq.write_table(pa.table(data), root / "data" / "chunk-000" / "file-000.parquet")
    starts = np.cumsum((0, *LENGTHS))
    episodes = {
        "episode_index": list(range(len(LENGTHS))),
        "tasks": [[TASK]] * len(LENGTHS),
        "length": list(LENGTHS),
        "data/chunk_index": [0] * len(LENGTHS),
        "data/file_index": [0] * len(LENGTHS),
        "dataset_from_index": starts[:-1].tolist(),
        "dataset_to_index": starts[1:].tolist(),
        f"videos/{CAM}/chunk_index": [0] * len(LENGTHS),
        f"videos/{CAM}/file_index": [0] * len(LENGTHS),
        f"videos/{CAM}/from_timestamp": (starts[:-1] / fps).tolist(),
        f"videos/{CAM}/to_timestamp": (starts[1:] / fps).tolist(),
        "meta/episodes/chunk_index": [0] * len(LENGTHS),
        "meta/episodes/file_index": [0] * len(LENGTHS),
    }
    pq.write_table(pa.table(episodes), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    video = root / "videos" / CAM / "chunk-000" / "file-000.mp4"
    video.parent.mkdir(parents=True)
    with av.open(str(video), "w") as out:
        stream = out.add_stream("libsvtav1", fps, options={"g": "2", "crf": "30"})
        stream.pix_fmt, stream.width, stream.height = "yuv420p", SIZE, SIZE
        for e, t in enumerate(LENGTHS):
            for i in range(t):
                img = np.full((SIZE, SIZE, 3), grey(e, i), np.uint8)
                out.mux(stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
        out.mux(stream.encode())
    return root


@pytest.fixture(scope="module", params=[10, 30], ids=["10hz", "30hz"])
def foreign(request, tmp_path_factory):
    if "libsvtav1" not in av.codecs_available:
        pytest.skip("this PyAV has no libsvtav1 encoder (LeRobot's default codec)")
    fps = request.param
    return fps, write_foreign(tmp_path_factory.mktemp(f"foreign{fps}") / "ds", fps)


def test_its_rate_is_the_files_control_rate_and_frames_are_fetched_at_it(foreign):
    fps, root = foreign
    with open_dataset(root) as f:
        assert isinstance(f, LeRobotDemoFile) and f.env_args["control_hz"] == fps
        assert f.instruction == TASK and f.demo_names == ["demo_0", "demo_1"]
        for e, t in enumerate(LENGTHS):
            demo = f.load(f"demo_{e}")
            assert demo.actions.shape == (t, 7)
            np.testing.assert_allclose(demo.obs["state"][:, 2], np.arange(t) / fps, rtol=1e-6)
            frames = demo.obs["front_image"]
            assert frames.shape == (t, SIZE, SIZE, 3)
            levels = frames.reshape(t, -1).mean(axis=1)
            np.testing.assert_allclose(levels, [grey(e, i) for i in range(t)], atol=3.0)
            # random frames, seeking as LeRobot's decoder does: from_timestamp + i / fps
            some = [t - 1, 0, t // 2]
            picked = f.frames(f"demo_{e}", "front_image", some)
            np.testing.assert_allclose(
                picked.reshape(3, -1).mean(axis=1), [grey(e, i) for i in some], atol=3.0
            )


def test_its_rate_reaches_the_training_set_and_the_checkpoint(foreign, tmp_path):
    from csp_training.checkpoint import read_checkpoint
    from csp_training.data import load_demos
    from csp_training.trainer import TrainRequest, train

    fps, root = foreign
    demos = load_demos([root], ["state", "front_image"], chunk=4)
    assert demos.control_hz == fps and [len(e) for e in demos.episodes] == list(LENGTHS)
    req = TrainRequest(
        [str(root)], "csp", 4, tmp_path / "ck", split=2, config="tiny", steps=2,
        obs_keys=["state"], language="learned", show_progress=False,
    )  # fmt: skip
    train(req)
    assert read_checkpoint(tmp_path / "ck").meta.control_hz == fps


def test_its_rate_survives_conversion_to_hdf5(foreign, tmp_path):
    fps, root = foreign
    lerobot_to_hdf5(root, tmp_path / "out.hdf5")
    with DatasetFile(tmp_path / "out.hdf5") as f:
        assert f.env_args["control_hz"] == fps and len(f) == len(LENGTHS)
        frames = f.load("demo_1").obs["front_image"]
        np.testing.assert_allclose(frames.reshape(len(frames), -1).mean(axis=1),
                                   [grey(1, i) for i in range(LENGTHS[1])], atol=3.0)  # fmt: skip
