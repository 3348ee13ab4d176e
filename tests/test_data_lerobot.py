"""LeRobotDataset v3.0 both ways (csp_core.formats): round trips, the layout LeRobot's code
expects (rules from lerobot/datasets/*.py, checked field by field here and, when installed,
by lerobot itself in test_data_lerobot_compat.py), and one clear error for bad data."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from support.demo_data import ENV_ARGS, write_hdf5

from csp_core.dataset import DatasetError, DatasetFile
from csp_core.formats.convert import (
    LeRobotDemoFile,
    hdf5_to_lerobot,
    lerobot_to_hdf5,
    open_dataset,
    open_writer,
)
from csp_core.formats.lerobot import LeRobotDataset, LeRobotFormatError, LeRobotWriter
from csp_core.formats.video import VideoReader

# lerobot.datasets.utils.DatasetInfo: every field of meta/info.json (v3.0)
INFO_KEYS = {
    "codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
    "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features",
}  # fmt: skip
DEFAULTS = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
STATS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


def _walk(g, out, pre=""):
    for k, v in g.items():
        if isinstance(v, h5py.Group):
            _walk(v, out, pre + k + "/")
        else:
            out[pre + k] = v[()]
    return out


def _attrs(obj):
    return {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in obj.attrs.items() if k != "total"}


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0**2 / max(mse, 1e-12))


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    d = tmp_path_factory.mktemp("lr")
    src = write_hdf5(d / "reach.hdf5", episodes=3, t=12, client_group=True)
    summary = hdf5_to_lerobot([src], d / "reach_v3")
    return src, d / "reach_v3", summary


def test_hdf5_to_v3_to_hdf5_identical_arrays_and_attrs(converted, tmp_path):
    src, root, summary = converted
    assert summary["episodes"] == 3 and summary["frames"] == 12 + 13 + 14
    back = lerobot_to_hdf5(root, tmp_path / "back.hdf5")
    with h5py.File(src) as a, h5py.File(back["out"]) as b:
        A, B = _walk(a, {}), _walk(b, {})
        assert sorted(A) == sorted(B)
        for key in A:
            if key.endswith("_image"):
                assert A[key].shape == B[key].shape and B[key].dtype == np.uint8
                assert psnr(A[key], B[key]) > 30, key  # H.264 at CRF 23: codec loss only
            else:
                assert A[key].dtype == B[key].dtype, key
                assert np.array_equal(A[key], B[key]), key
        assert _attrs(a["data"]) == _attrs(b["data"])
        for name in a["data"]:
            assert _attrs(a["data"][name]) == _attrs(b["data"][name]), name
    with DatasetFile(back["out"]) as f:
        assert f.env_args == ENV_ARGS and f.instruction == "move the gripper to the red marker"


def test_v3_directory_layout_and_info(converted):
    _, root, _ = converted
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    assert files == [
        "data/chunk-000/file-000.parquet",
        "meta/csp.json",
        "meta/csp_extras.npz",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "videos/observation.images.agentview/chunk-000/file-000.mp4",
    ]
    info = json.loads((root / "meta/info.json").read_text())
    assert set(info) == INFO_KEYS
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20 and isinstance(info["fps"], int)
    assert info["total_episodes"] == 3 and info["total_frames"] == 39 and info["total_tasks"] == 1
    assert info["splits"] == {"train": "0:3"} and info["robot_type"] == "panda"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (
        1000,
        100,
        200,
    )
    f = info["features"]
    for k, dtype in DEFAULTS.items():
        assert f[k] == {"dtype": dtype, "shape": [1], "names": None}
    assert f["action"] == {"dtype": "float64", "shape": [7], "names": ENV_ARGS["action_layout"]["dims"]}
    assert f["observation.robot0_eef_pos"]["dtype"] == "float32" and f["observation.robot0_eef_pos"][
        "shape"
    ] == [3]
    assert f["observation.state"]["dtype"] == "float32" and f["observation.state"]["shape"] == [15]
    assert f["sim.state"]["shape"] == [20] and f["next.reward"]["shape"] == [1]
    cam = f["observation.images.agentview"]
    assert (
        cam["dtype"] == "video"
        and cam["shape"] == [32, 32, 3]
        and cam["names"] == ["height", "width", "channels"]
    )
    assert cam["info"] == {
        "video.height": 32, "video.width": 32, "video.codec": "h264", "video.pix_fmt": "yuv420p",
        "video.is_depth_map": False, "video.fps": 20, "video.channels": 3, "has_audio": False,
    }  # fmt: skip
    assert all("/" not in k for k in f)  # lerobot's _validate_feature_names


def test_v3_frames_episodes_tasks_stats(converted):
    _, root, _ = converted
    info = json.loads((root / "meta/info.json").read_text())
    data = pq.ParquetFile(root / "data/chunk-000/file-000.parquet")
    assert data.metadata.num_row_groups == 3  # one row group per episode
    t = data.read()
    video_keys = [k for k, v in info["features"].items() if v["dtype"] == "video"]
    assert t.column_names == [k for k in info["features"] if k not in video_keys]
    schema = t.schema
    assert schema.field("timestamp").type == pa.float32() and schema.field("index").type == pa.int64()
    assert (
        pa.types.is_fixed_size_list(schema.field("action").type)
        and schema.field("action").type.list_size == 7
    )
    assert schema.field("next.reward").type == pa.float64()  # shape (1,) -> a scalar column
    hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["action"] == {"feature": {"dtype": "float64", "_type": "Value"}, "length": 7, "_type": "List"}
    assert hf["timestamp"] == {"dtype": "float32", "_type": "Value"}
    ep_idx = t.column("episode_index").to_numpy()
    fi = t.column("frame_index").to_numpy()
    assert np.array_equal(t.column("index").to_numpy(), np.arange(39))
    assert np.array_equal(fi[:12], np.arange(12)) and np.array_equal(fi[12:25], np.arange(13))
    assert np.array_equal(t.column("timestamp").to_numpy(), (fi / 20).astype(np.float32))
    assert np.array_equal(np.bincount(ep_idx), [12, 13, 14])
    assert set(t.column("task_index").to_pylist()) == {0}

    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    cols = eps.column_names
    head = [
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
    ]
    assert cols[: len(head)] == head
    assert cols[-2:] == ["meta/episodes/chunk_index", "meta/episodes/file_index"]
    v = "videos/observation.images.agentview/"
    assert {v + c for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")} <= set(cols)
    assert {"seed", "noise", "csp/attrs", "csp/source"} <= set(cols)
    rows = eps.to_pylist()
    assert [r["dataset_from_index"] for r in rows] == [0, 12, 25] and [r["length"] for r in rows] == [
        12,
        13,
        14,
    ]
    assert [r[v + "from_timestamp"] for r in rows] == [0.0, 0.6, 1.25]
    assert [r[v + "to_timestamp"] for r in rows] == [0.6, 1.25, 1.95]
    assert [r["seed"] for r in rows] == [0, 1, 2] and json.loads(rows[2]["noise"])["stream_seed"] == 102
    assert rows[0]["tasks"] == ["move the gripper to the red marker"]
    assert set(rows[0]["stats/action/count"]) == {12} and len(rows[0]["stats/action/mean"]) == 7
    assert np.asarray(rows[0]["stats/observation.images.agentview/mean"]).shape == (3, 1, 1)

    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column_names == ["task_index", "task"]
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["task"]  # pd.read_parquet restores the task index

    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats) == set(info["features"])
    for k, st in stats.items():
        assert set(st) == STATS, k
        assert st["count"] == (
            [100 if False else 39] if info["features"][k]["dtype"] != "video" else [12 + 13 + 14]
        )
    assert np.asarray(stats["observation.images.agentview"]["mean"]).shape == (3, 1, 1)
    img = np.asarray(stats["observation.images.agentview"]["max"])
    assert (img <= 1).all() and (img > 0.3).all()  # scaled to [0, 1]
    act = LeRobotDataset(root)
    all_actions = np.concatenate([act.frames(i, ["action"])["action"] for i in range(3)])
    assert np.allclose(stats["action"]["mean"], all_actions.mean(0)) and np.allclose(
        stats["action"]["std"], all_actions.std(0)
    )
    assert np.allclose(stats["action"]["min"], all_actions.min(0))


def test_v3_video_timestamps_are_what_lerobot_asks_for(converted):
    src, root, _ = converted
    ds = LeRobotDataset(root)
    path = ds.video_file(1, "observation.images.agentview")
    with VideoReader(path) as r:
        want = ds.episodes[1]["videos/observation.images.agentview/from_timestamp"] + np.arange(13) / 20
        frames = r.frames_at(want, tolerance_s=1e-4)  # LeRobot's default tolerance_s
    with h5py.File(src) as h:
        assert psnr(frames, h["data/demo_1/obs/agentview_image"][()]) > 30
    some = ds.video_frames(2, "observation.images.agentview", [13, 0, 7])
    assert some.shape == (3, 32, 32, 3)
    assert np.array_equal(some[1], ds.video(2, "observation.images.agentview")[0])
    # the open file is reused: an earlier read must not shift a later one (episode 0 starts at 0 s)
    first = ds.video_frames(0, "observation.images.agentview", [0, 11])
    assert np.array_equal(first, ds.video(0, "observation.images.agentview")[[0, 11]])


def test_rerun_reads_it_as_lerobot_v3(converted):
    """An independent reader of the format (Rerun's, in Rust) accepts the directory."""
    experimental = pytest.importorskip("rerun.experimental")
    reader = experimental.LeRobotReader(str(converted[1]))
    assert reader.version == "v3" and reader.episodes() == [0, 1, 2]


def test_files_roll_over_like_lerobot(tmp_path):
    src = write_hdf5(tmp_path / "a.hdf5", episodes=5, t=10)
    root = tmp_path / "v3"
    hdf5_to_lerobot([src], root, chunks_size=2, data_files_size_in_mb=1e-6, video_files_size_in_mb=1e-6)
    ds = LeRobotDataset(root)
    got = [(e["data/chunk_index"], e["data/file_index"]) for e in ds.episodes]
    assert got == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    vid = [
        (
            e["videos/observation.images.agentview/chunk_index"],
            e["videos/observation.images.agentview/file_index"],
        )
        for e in ds.episodes
    ]
    assert vid == got
    assert all(e["videos/observation.images.agentview/from_timestamp"] == 0.0 for e in ds.episodes)
    assert (root / "videos/observation.images.agentview/chunk-002/file-000.mp4").is_file()
    f = LeRobotDemoFile(root)
    with DatasetFile(src) as h:
        for name in h.demo_names:
            assert np.array_equal(
                f.load(name, ["object"]).obs["object"], h.load(name, ["object"]).obs["object"]
            )


def test_several_files_become_several_tasks(tmp_path):
    a = write_hdf5(tmp_path / "a.hdf5", episodes=2, instruction="press the red key")
    b = write_hdf5(tmp_path / "b.hdf5", episodes=1, instruction="insert the peg", seed=5)
    hdf5_to_lerobot([a, b], tmp_path / "v3")
    ds = LeRobotDataset(tmp_path / "v3")
    assert ds.tasks == ["press the red key", "insert the peg"]
    assert [ds.episode(i)["task"] for i in range(3)] == ["press the red key"] * 2 + ["insert the peg"]
    assert [e["tasks"] for e in ds.episodes][-1] == ["insert the peg"]
    back = lerobot_to_hdf5(tmp_path / "v3", tmp_path / "back.hdf5")
    with DatasetFile(back["out"]) as f:
        assert [f.demo_attrs(n)["seed"] for n in f.demo_names] == [0, 1, 5]


def test_open_dataset_reads_both_formats_the_same(converted):
    src, root, _ = converted
    with open_dataset(src) as h, open_dataset(root) as v:
        assert isinstance(v, LeRobotDemoFile)
        assert (
            h.demo_names == v.demo_names and h.obs_keys() == v.obs_keys() and h.action_dim() == v.action_dim()
        )
        assert h.env_args == v.env_args and h.instruction == v.instruction
        for name in h.demo_names:
            a = h.load(name, ["robot0_eef_pos", "agentview_image"])
            b = v.load(name, ["robot0_eef_pos", "agentview_image"])
            assert np.array_equal(a.actions, b.actions) and np.array_equal(a.states, b.states)
            assert a.obs["robot0_eef_pos"].dtype == b.obs["robot0_eef_pos"].dtype == np.float32
            assert np.array_equal(a.obs["robot0_eef_pos"], b.obs["robot0_eef_pos"])
            assert b.obs["agentview_image"].shape == a.obs["agentview_image"].shape
            assert a.attrs == b.attrs
        with pytest.raises(DatasetError, match="no observation 'nope'"):
            v.load("demo_0", ["nope"])


def test_open_writer_writes_v3_like_the_hdf5_writer(tmp_path):
    t = 9
    kw = {"env_args": {"env_name": "x", "control_hz": 10}, "problem_info": {"language_instruction": "go"}}
    with open_writer(tmp_path / "roll", format="lerobot", **kw) as w:
        w.add(
            actions=np.ones((t, 4), np.float32),
            states=None,
            obs={"q": np.zeros((t, 2))},
            attrs={"success": True},
        )
        w.commit()
    ds = LeRobotDataset(tmp_path / "roll")
    assert ds.fps == 10 and ds.tasks == ["go"] and "sim.state" not in ds.features
    with pytest.raises(DatasetError, match="unknown dataset format"):
        open_writer(tmp_path / "x", format="zarr", **kw)
    w = open_writer(tmp_path / "gone", format="lerobot", **kw)
    w.add(actions=np.ones((t, 4)), states=None, obs={})
    w.abort()
    assert not (tmp_path / "gone").exists() and not list(tmp_path.glob(".gone*"))


def test_interrupted_writer_leaves_nothing(tmp_path):
    feats = {"action": {"dtype": "float32", "shape": [2]}}
    with pytest.raises(RuntimeError), LeRobotWriter(tmp_path / "ds", fps=10, features=feats) as w:
        w.add_episode({"action": np.zeros((3, 2), np.float32)}, "t")
        raise RuntimeError("ctrl-c")
    assert list(tmp_path.iterdir()) == []


# -- bad data: one clear error naming the file and the field ------------------------------------
@pytest.fixture
def copy(converted, tmp_path):
    dst = tmp_path / "bad"
    shutil.copytree(converted[1], dst)
    return dst


def _rewrite(path, fn):
    t = pq.read_table(path)
    pq.write_table(fn(t), path)


def test_unknown_codebase_version(copy):
    info = json.loads((copy / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (copy / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotFormatError, match=r"meta/info\.json: field 'codebase_version' is 'v2\.1'"):
        LeRobotDataset(copy)


def test_missing_column_in_data(copy):
    p = copy / "data/chunk-000/file-000.parquet"
    _rewrite(p, lambda t: t.drop_columns(["action"]))
    ds = LeRobotDataset(copy)
    with pytest.raises(
        LeRobotFormatError, match=r"data/chunk-000/file-000\.parquet: missing column 'action'"
    ):
        ds.episode(0)


def test_missing_column_in_episodes(copy):
    p = copy / "meta/episodes/chunk-000/file-000.parquet"
    _rewrite(p, lambda t: t.drop_columns(["dataset_to_index"]))
    with pytest.raises(
        LeRobotFormatError, match=r"episodes/chunk-000/file-000\.parquet: missing column 'dataset_to_index'"
    ):
        LeRobotDataset(copy)


def test_missing_tasks_column(copy):
    _rewrite(copy / "meta/tasks.parquet", lambda t: t.drop_columns(["task"]))
    with pytest.raises(LeRobotFormatError, match=r"meta/tasks\.parquet: missing column 'task'"):
        LeRobotDataset(copy)


def test_mismatched_lengths(copy):
    p = copy / "meta/episodes/chunk-000/file-000.parquet"

    def longer(t):
        i = t.column_names.index("length")
        return t.set_column(i, "length", pa.array([12, 14, 14]))

    _rewrite(p, longer)
    with pytest.raises(LeRobotFormatError, match=r"episode 1: column 'length' \(14\)"):
        LeRobotDataset(copy)


def test_data_rows_disagree_with_the_episode_table(copy):
    p = copy / "data/chunk-000/file-000.parquet"
    _rewrite(p, lambda t: t.slice(0, 30))
    ds = LeRobotDataset(copy)
    with pytest.raises(
        LeRobotFormatError, match=r"file-000\.parquet: column 'episode_index' has 5 rows for episode 2"
    ):
        ds.episode(2)


def test_wrong_vector_length(copy):
    info = json.loads((copy / "meta/info.json").read_text())
    info["features"]["action"]["shape"] = [6]
    (copy / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotFormatError, match=r"file-000\.parquet: column 'action' rows are not \[6\]"):
        LeRobotDataset(copy).episode(0)


def test_undecodable_video(copy):
    p = copy / "videos/observation.images.agentview/chunk-000/file-000.mp4"
    raw = bytearray(p.read_bytes())
    p.write_bytes(bytes(raw[:64]) + b"\x00" * 512)
    ds = LeRobotDataset(copy)
    with pytest.raises(
        LeRobotFormatError, match=r"file-000\.mp4.*field videos/observation\.images\.agentview"
    ):
        ds.episode(0)


def test_video_with_too_few_frames(copy, converted):
    root = converted[1]
    ds = LeRobotDataset(root)
    # a file with only the first episode's frames where three episodes are expected
    p = copy / "videos/observation.images.agentview/chunk-000/file-000.mp4"
    from csp_core.formats.video import write_video

    write_video(p, ds.video(0, "observation.images.agentview"), 20, crf=10)
    bad = LeRobotDataset(copy)
    with pytest.raises(
        LeRobotFormatError,
        match=r"file-000\.mp4: field videos/observation\.images\.agentview of episode 1 holds 0 frames",
    ):
        bad.episode(1)


def test_not_a_dataset(tmp_path):
    with pytest.raises(LeRobotFormatError, match=r"meta/info\.json: missing"):
        LeRobotDataset(tmp_path)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text("{nope")
    with pytest.raises(LeRobotFormatError, match=r"meta/info\.json: not valid JSON"):
        LeRobotDataset(tmp_path)
    with pytest.raises(DatasetError, match="not a LeRobot dataset"):
        open_dataset(tmp_path / "meta")


def test_writer_refuses_bad_episodes(tmp_path):
    feats = {
        "action": {"dtype": "float32", "shape": [2]},
        "observation.images.c": {"dtype": "video", "shape": [8, 8, 3]},
    }
    w = LeRobotWriter(tmp_path / "ds", fps=10, features=feats)
    good = {"action": np.zeros((4, 2), np.float32), "observation.images.c": np.zeros((4, 8, 8, 3), np.uint8)}
    with pytest.raises(LeRobotFormatError, match="missing features"):
        w.add_episode({"action": good["action"]}, "t")
    with pytest.raises(LeRobotFormatError, match=r"observation\.images\.c has 3 frames, expected 4"):
        w.add_episode({**good, "observation.images.c": good["observation.images.c"][:3]}, "t")
    with pytest.raises(LeRobotFormatError, match="must be uint8"):
        w.add_episode({**good, "observation.images.c": good["observation.images.c"].astype(np.float32)}, "t")
    w.abort()
    with pytest.raises(LeRobotFormatError, match="fps must be a positive integer"):
        LeRobotWriter(tmp_path / "x", fps=12.5, features=feats)
    with pytest.raises(LeRobotFormatError, match="may not contain '/'"):
        LeRobotWriter(tmp_path / "x", fps=10, features={"a/b": {"dtype": "float32", "shape": [1]}})


def test_per_frame_groups_are_declared_not_guessed_from_the_first_demo(tmp_path):
    """A per-chunk array that has one row per tick in the first demo must not become a column."""
    from csp_core.dataset import DatasetError
    from csp_core.formats.convert import LeRobotDemoWriter, open_dataset

    def demo(t, n_chunks):
        rng = np.random.default_rng(t)
        client = {"planned": rng.normal(size=(t, 7)), "chunk_start_tick": np.arange(n_chunks)}
        obs = {"pos": rng.normal(size=(t, 3))}
        return dict(actions=rng.normal(size=(t, 7)), states=None, obs=obs), client

    env = {"control_hz": 20, "robot": "panda"}
    frames = {"client": ["planned"]}
    w = LeRobotDemoWriter(tmp_path / "ok", env_args=env, problem_info={}, frame_groups=frames)
    for t, n in ((6, 6), (9, 2)):
        kw, client = demo(t, n)
        w.add(**kw, groups={"client": client})
    w.commit()
    with open_dataset(tmp_path / "ok") as f:  # the per-chunk array is kept per episode, not as a column
        assert f.groups("demo_0")["client"]["chunk_start_tick"].tolist() == list(range(6))
        assert f.groups("demo_1")["client"]["chunk_start_tick"].tolist() == [0, 1]
        assert f.groups("demo_1")["client"]["planned"].shape == (9, 7)
    guess = LeRobotDemoWriter(tmp_path / "guess", env_args=env, problem_info={})
    kw, client = demo(6, 6)
    guess.add(**kw, groups={"client": client})
    kw, client = demo(9, 2)
    with pytest.raises(DatasetError, match=r"client/chunk_start_tick has 2 rows, not one per frame \(9\)"):
        guess.add(**kw, groups={"client": client})
    guess.abort()


def test_actions_and_states_keep_their_own_stored_dtypes(tmp_path):
    """float32 actions beside float64 states: each converts with its own dtype, both ways."""
    src = tmp_path / "mixed.hdf5"
    with DatasetFile(write_hdf5(src, episodes=1, t=5, cameras=())) as f:
        assert f.stored_dtype("demo_0", "states") == np.float64
    with h5py.File(src, "a") as f:
        a = f["data/demo_0/actions"][()]
        del f["data/demo_0/actions"]
        f["data/demo_0/actions"] = a.astype(np.float32)
    hdf5_to_lerobot([src], tmp_path / "v3")
    feats = LeRobotDataset(tmp_path / "v3").features
    assert feats["action"]["dtype"] == "float32" and feats["sim.state"]["dtype"] == "float64"
    lerobot_to_hdf5(tmp_path / "v3", tmp_path / "back.hdf5")
    with h5py.File(tmp_path / "back.hdf5") as f:
        assert f["data/demo_0/actions"].dtype == np.float32 and f["data/demo_0/states"].dtype == np.float64


def test_open_writer_without_a_format_is_the_hdf5_writer_given_everything(tmp_path):
    """The other half of ``open_writer`` (issue 24: no test wrote HDF5 through it): without a
    format it writes the robomimic HDF5 file, with the file's env_args, problem_info and attrs
    and the writer's own options (here the image filter) all passed on."""
    t = 5
    kw = {"env_args": {"env_name": "x", "control_hz": 10}, "problem_info": {"language_instruction": "go"}}
    with open_writer(tmp_path / "roll.hdf5", attrs={"operator": "me"}, image_filter="lzf", **kw) as w:
        w.add(actions=np.ones((t, 4)), states=None, obs={"agentview_image": np.zeros((t, 8, 8, 3), np.uint8)})
        w.commit()
    with DatasetFile(tmp_path / "roll.hdf5") as f:
        assert f.env_args["control_hz"] == 10 and f.problem_info["language_instruction"] == "go"
        assert f.attrs["operator"] == "me" and f.demo_names == ["demo_0"]
    with h5py.File(tmp_path / "roll.hdf5", "r") as h:
        assert h["data/demo_0/obs/agentview_image"].compression == "lzf"
