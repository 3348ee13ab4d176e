"""LeRobot v3 through the whole training side: csp-sim record --format lerobot, then
csp-train --dataset DIR sees exactly the demonstrations the HDF5 file holds."""

import json

import numpy as np
import pytest

pytest.importorskip("csp_sim.env", reason="the MuJoCo sim is not installed")
pytest.importorskip("av", reason="the data extra (PyAV) is not installed")

from csp_sim.cli import main as sim_main
from csp_training.data import load_demos
from csp_training.train_cli import main as train_main

KEYS = ["robot0_eef_pos", "robot0_gripper_qpos", "agentview_image"]


def test_record_as_lerobot_and_train_from_the_directory(tmp_path, capsys):
    common = ["record", "--task", "reach", "--episodes", "3", "--seed", "4", "--cameras", "agentview"]
    common += ["--image-size", "32", "--quiet"]
    h5, lr = tmp_path / "reach.hdf5", tmp_path / "reach_lerobot"
    assert sim_main([*common, "--out", str(h5)]) == 0
    assert sim_main([*common, "--out", str(lr), "--format", "lerobot", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes_kept"] == 3
    info = json.loads((lr / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 3
    a, b = load_demos([h5], KEYS), load_demos([lr], KEYS)
    assert [len(e) for e in a.episodes] == [len(e) for e in b.episodes]
    for ea, eb in zip(a.episodes, b.episodes, strict=True):
        np.testing.assert_array_equal(ea.actions, eb.actions)
        np.testing.assert_array_equal(ea.obs["robot0_eef_pos"], eb.obs["robot0_eef_pos"])
        diff = np.abs(ea.obs["agentview_image"].astype(int) - eb.obs["agentview_image"].astype(int))
        assert diff.mean() < 6  # frames within H.264's loss
    assert a.instructions == b.instructions
    args = ["--dataset", str(lr), "--method", "csp", "--chunk", "8", "--config", "tiny", "--steps", "3"]
    args += ["--obs-keys", ",".join(KEYS), "--out", str(tmp_path / "ck"), "--quiet", "--json"]
    args += ["--threads", "1"]
    assert train_main(args) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["steps"] == 3


def test_record_shows_the_demos_in_rerun(tmp_path, capsys):
    pytest.importorskip("rerun", reason="the viz extra (rerun-sdk) is not installed")
    rrd = tmp_path / "demos.rrd"
    argv = ["record", "--task", "reach", "--episodes", "2", "--cameras", "agentview", "--image-size", "32"]
    argv += ["--out", str(tmp_path / "d.hdf5"), "--rerun", str(rrd), "--quiet", "--json"]
    assert sim_main(argv) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rerun"] == str(rrd)
    assert rrd.stat().st_size > 10_000  # actions, observations and frames of both demos
