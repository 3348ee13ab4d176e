"""Hostile LeRobot v3 directories (issue 23 findings 6, 7 and 10): paths out of the dataset
(``..``, absolute, symlinks), format-string bombs in ``data_path``, non-finite ``fps``, and a
"video" that is an ffconcat list. Each test builds the real attack directory; without the
fix the outside file's actions reach the converted HDF5 (MARK values) or the reader
allocates what the file asks for."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from support.demo_data import write_hdf5

from csp_core.formats.convert import LeRobotDemoFile, hdf5_to_lerobot, lerobot_to_hdf5
from csp_core.formats.lerobot import (
    DATA_PATH_FIELDS,
    VIDEO_PATH_FIELDS,
    LeRobotDataset,
    LeRobotFormatError,
    render_path_template,
)
from csp_core.formats.video import write_video

MARK = 4242.0


def _lerobot(tmp_path: Path, name: str, value: float | None = None, cameras: tuple[str, ...] = ()) -> Path:
    """A converted LeRobot dir; ``value`` fills every action (the outside dataset's MARK)."""
    src = write_hdf5(tmp_path / f"{name}.hdf5", episodes=2, t=6, cameras=cameras, size=16)
    if value is not None:
        with h5py.File(src, "a") as f:
            for d in f["data"].values():
                d["actions"][...] = value
    out = tmp_path / name
    hdf5_to_lerobot([src], out)
    return out


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """(victim, outside): two datasets with the same layout, the outside one all MARK."""
    tmp = tmp_path_factory.mktemp("lerobot_pair")
    return _lerobot(tmp, "victim"), _lerobot(tmp, "outside", MARK)


@pytest.fixture
def victim(pair, tmp_path):
    d = tmp_path / "victim"
    shutil.copytree(pair[0], d, symlinks=True)
    return d


def _info(root: Path, **change) -> None:
    p = root / "meta/info.json"
    info = json.loads(p.read_text())
    info.update(change)
    p.write_text(json.dumps(info))


def _no_mark_reaches(root: Path, tmp_path: Path, match: str) -> None:
    """Reading and converting ``root`` is refused with ``match``; no output appears."""
    with pytest.raises(LeRobotFormatError, match=match):
        LeRobotDemoFile(root).load("demo_0")
    out = tmp_path / "converted.hdf5"
    with pytest.raises(LeRobotFormatError, match=match):
        lerobot_to_hdf5(root, out)
    assert not out.exists()


def test_data_path_going_up_is_refused(victim, pair, tmp_path):
    rel = os.path.relpath(pair[1], victim)  # ../../lerobot_pair0/outside
    _info(victim, data_path=rel + "/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
    _no_mark_reaches(victim, tmp_path, r"field 'data_path' of episode 0.* goes up with '\.\.'")


def test_absolute_data_path_is_refused(victim, pair, tmp_path):
    _info(victim, data_path=str(pair[1]) + "/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
    _no_mark_reaches(victim, tmp_path, r"field 'data_path' of episode 0.* is absolute")


def test_a_data_file_symlinked_out_of_the_dataset_is_refused(victim, pair, tmp_path):
    f = victim / "data/chunk-000/file-000.parquet"
    f.unlink()
    f.symlink_to(pair[1] / "data/chunk-000/file-000.parquet")
    _no_mark_reaches(victim, tmp_path, r"resolves to .*outside .*a symlink out of the folder")


def test_a_data_directory_symlinked_out_is_refused(victim, pair, tmp_path):
    shutil.rmtree(victim / "data")
    (victim / "data").symlink_to(pair[1] / "data")
    _no_mark_reaches(victim, tmp_path, r"a symlink out of the folder")


def test_a_symlink_that_stays_inside_still_reads(victim, tmp_path):
    (victim / "data/chunk-000/file-000.parquet").rename(victim / "data/real.parquet")
    (victim / "data/chunk-000/file-000.parquet").symlink_to("../real.parquet")
    d = LeRobotDemoFile(victim).load("demo_0")
    assert d.actions.shape == (6, 7) and not np.any(d.actions == MARK)


@pytest.mark.parametrize(
    "rel",
    ["meta/episodes/chunk-000/file-000.parquet", "meta/tasks.parquet", "meta/info.json", "meta/csp.json"],
)
def test_metadata_symlinked_out_is_refused(victim, pair, tmp_path, rel):
    (victim / rel).unlink()
    (victim / rel).symlink_to(pair[1] / rel)
    with pytest.raises(LeRobotFormatError, match=r"a symlink out of the folder"):
        LeRobotDemoFile(victim)


def test_extras_npz_symlinked_out_is_refused(victim, tmp_path):
    outside = tmp_path / "secret.npz"
    np.savez(outside, **{"0|client/planned": np.full(3, MARK)})
    (victim / "meta/csp_extras.npz").symlink_to(outside)
    f = LeRobotDemoFile(victim)
    with pytest.raises(LeRobotFormatError, match=r"meta/csp_extras\.npz.*a symlink out of the folder"):
        f.groups("demo_0")


# -- video paths (one camera) ---------------------------------------------------------------
@pytest.fixture(scope="module")
def cam_pair(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lerobot_cam")
    victim = _lerobot(tmp, "victim", cameras=("agentview",))
    outside = tmp / "outside_video.mp4"
    write_video(outside, np.full((12, 16, 16, 3), 250, np.uint8), fps=20)  # a white "secret" video
    return victim, outside


@pytest.fixture
def cam_victim(cam_pair, tmp_path):
    d = tmp_path / "cam_victim"
    shutil.copytree(cam_pair[0], d, symlinks=True)
    return d


def _load_images(root: Path) -> np.ndarray:
    return LeRobotDemoFile(root).load("demo_0", ["agentview_image"]).obs["agentview_image"]


def test_video_path_going_up_or_absolute_is_refused(cam_victim, cam_pair):
    assert _load_images(cam_victim).shape == (6, 16, 16, 3)
    rel = os.path.relpath(cam_pair[1], cam_victim)
    for path, match in ((rel, r"goes up with '\.\.'"), (str(cam_pair[1]), r"is absolute")):
        _info(cam_victim, video_path=path)  # a template without fields: every camera, that file
        with pytest.raises(LeRobotFormatError, match=rf"field 'video_path' of episode 0.*{match}"):
            _load_images(cam_victim)


def test_a_video_symlinked_out_is_refused(cam_victim, cam_pair):
    v = next((cam_victim / "videos").rglob("file-000.mp4"))
    v.unlink()
    v.symlink_to(cam_pair[1])
    with pytest.raises(LeRobotFormatError, match=r"a symlink out of the folder"):
        _load_images(cam_victim)


def test_a_video_that_is_an_ffconcat_list_is_not_followed(cam_victim, cam_pair):
    """An ``ffconcat`` text in place of the MP4 names a file inside the folder that is a
    symlink out; FFmpeg's content sniffing would follow it. Read as MP4 only, it is no video."""
    v = next((cam_victim / "videos").rglob("file-000.mp4"))
    (v.parent / "x.mp4").symlink_to(cam_pair[1])
    v.write_text("ffconcat version 1.0\nfile x.mp4\n")
    with pytest.raises(LeRobotFormatError, match=r"not a readable video"):
        _load_images(cam_victim)


def test_a_video_larger_than_the_feature_is_refused_before_decoding(cam_victim, tmp_path):
    v = next((cam_victim / "videos").rglob("file-000.mp4"))
    write_video(v, np.zeros((12, 64, 64, 3), np.uint8), fps=20)
    with pytest.raises(LeRobotFormatError, match=r"frames are 64x64, meta/info.json features.* says 16x16"):
        _load_images(cam_victim)


# -- format strings --------------------------------------------------------------------------
def test_a_format_spec_bomb_in_data_path_is_refused_on_open_with_a_short_message(victim):
    _info(victim, data_path="data/chunk-{chunk_index:>400000000}/file-{file_index:03d}.parquet")
    with pytest.raises(LeRobotFormatError, match=r"field 'data_path'.* is not a LeRobot path template") as e:
        LeRobotDataset(victim)
    assert len(str(e.value)) < 600


@pytest.mark.parametrize(
    "template",
    [
        "data/{chunk_index.__class__}/x.parquet",
        "data/{0}/x.parquet",
        "data/{chunk_index!r}/x.parquet",
        "data/{chunk_index:010d}/x.parquet",  # a two-digit width
        "data/{chunk_index:x}/x.parquet",
        "data/{{chunk_index}}/x.parquet",
        "data/{chunk_index:03d/x.parquet",
        "data/chunk_index}/x.parquet",
        "data/{video_key}/x.parquet",  # not a data_path field
        "data/{episode_index:06d}.parquet",  # v2.1's field, not v3's
    ],
)
def test_data_path_templates_outside_the_grammar_are_refused(victim, template):
    _info(victim, data_path=template)
    with pytest.raises(LeRobotFormatError, match=r"field 'data_path'"):
        LeRobotDataset(victim)


def test_lerobot_templates_render_like_str_format():
    for template, fields in (
        ("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", DATA_PATH_FIELDS),
        ("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", VIDEO_PATH_FIELDS),
        ("d/{chunk_index}/{file_index:d}/{file_index:9d}/{chunk_index:09d}", DATA_PATH_FIELDS),
    ):
        values = {"video_key": "observation.images.cam", "chunk_index": 7, "file_index": 123}
        assert render_path_template(template, values, fields, "t") == template.format(**values)


@pytest.mark.parametrize("value", [-1, 10**9, 10**100, 1.0, "1", True, None])
def test_an_index_from_the_episode_table_must_be_a_small_int(value):
    with pytest.raises(LeRobotFormatError, match=r"chunk_index must be an integer in \[0, 1000000000\)"):
        render_path_template(
            "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            {"chunk_index": value, "file_index": 0},
            DATA_PATH_FIELDS,
            "t",
        )
    assert render_path_template("{chunk_index:03d}", {"chunk_index": 10**9 - 1}, DATA_PATH_FIELDS, "t")


# -- fps -------------------------------------------------------------------------------------
@pytest.mark.parametrize("fps", [float("nan"), float("inf"), float("-inf"), 0, -20, 10**400, 100_001])
def test_non_finite_or_absurd_fps_is_refused(victim, fps):
    p = victim / "meta/info.json"
    info = json.loads(p.read_text())
    info["fps"] = fps
    p.write_text(json.dumps(info))  # json writes NaN / Infinity, which json.loads reads back
    with pytest.raises(LeRobotFormatError, match=r"field 'fps' must be a finite number in \(0, 100000\]"):
        LeRobotDataset(victim)


def test_fps_at_the_bound_is_accepted(victim):
    _info(victim, fps=100_000)
    assert LeRobotDataset(victim).fps == 100_000


def test_our_writer_output_still_reads_and_converts_back(victim, tmp_path):
    out = lerobot_to_hdf5(victim, tmp_path / "back.hdf5")
    assert out["episodes"] == 2
    with h5py.File(tmp_path / "back.hdf5") as f:
        assert f["data/demo_0/actions"].shape == (6, 7)


# -- dtypes and shapes named by the metadata --------------------------------------------------
@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"dtype": "U1000000000"}, r"features\.action\.dtype' is 'U1000000000'; expected a number type"),
        ({"dtype": "object"}, r"features\.action\.dtype' is 'object'"),
        ({"shape": [0]}, r"features\.action\.shape' must be a list of positive integers"),
        ({"shape": [1 << 14, 1 << 14]}, r"with at most 67108864 elements, got '\[16384, 16384\]'"),
        ({"shape": "7"}, r"features\.action\.shape' must be a list"),
    ],
)
def test_feature_dtypes_and_shapes_in_info_json_are_checked_on_open(victim, change, match):
    p = victim / "meta/info.json"
    info = json.loads(p.read_text())
    info["features"]["action"].update(change)
    p.write_text(json.dumps(info))
    with pytest.raises(LeRobotFormatError, match=match):
        LeRobotDataset(victim)


def test_a_string_dtype_in_csp_json_never_becomes_an_allocation(victim):
    """``meta/csp.json`` maps a column back to an HDF5 dtype; ``U1000000000`` would make
    ``astype`` allocate 4 GB per value."""
    p = victim / "meta/csp.json"
    meta = json.loads(p.read_text())
    meta["features"]["action"]["dtype"] = "U1000000000"
    p.write_text(json.dumps(meta))
    with pytest.raises(
        LeRobotFormatError, match=r"features\.action: dtype 'U1000000000' is not a number type"
    ):
        LeRobotDemoFile(victim).load("demo_0")
    meta["features"]["action"].update(dtype="float64", shape=[8])
    p.write_text(json.dumps(meta))
    with pytest.raises(LeRobotFormatError, match=r"features\.action: shape \[8\] does not fit the column"):
        LeRobotDemoFile(victim).load("demo_0")
