"""csp-train end to end: JSON summary, checkpoint contents, resume, DDP, errors."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from safetensors.numpy import load_file

from csp_core.dataset import DatasetWriter
from csp_core.split_selection import episode_chunks, mean_power_spectrum, select_split
from csp_training.data import load_demos
from csp_training.synthetic import record_synthetic
from csp_training.train_cli import main

BASE = ["--config", "tiny", "--language", "learned", "--quiet", "--json"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    return {
        "a": record_synthetic(d / "a.hdf5", episodes=8, seed=0),
        "b": record_synthetic(d / "b.hdf5", episodes=4, seed=1, instruction="grasp at the target"),
        "four": record_synthetic(d / "four.hdf5", episodes=4, seed=2, action_dim=4),
    }


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def train(capsys, *argv):
    code = main([*argv, *BASE])
    out, err = capsys.readouterr()
    return code, (json.loads(out.strip().splitlines()[-1]) if code == 0 else None), err


def test_multi_task_training_writes_a_complete_checkpoint(capsys, data, tmp_path):
    out = tmp_path / "ck"
    code, summary, _ = train(
        capsys, "--dataset", data["a"], data["b"], "--chunk", "8", "--steps", "30", "--out", str(out)
    )
    assert code == 0
    assert {"checkpoint", "method", "chunk", "split", "steps", "final_loss"} <= set(summary)
    assert summary["method"] == "csp" and summary["chunk"] == 8 and summary["steps"] == 30
    # --split auto is the shared heuristic run on the training episodes only
    ck = json.loads((out / "checkpoint.json").read_text())
    demos = load_demos([data["a"], data["b"]], chunk=8)
    train_eps = [
        e.actions for e in demos.episodes if f"{e.file}:{e.name}" in set(ck["info"]["train_episodes"])
    ]
    expect = select_split(mean_power_spectrum(episode_chunks(train_eps, 8, dims=range(6)))).split
    assert summary["split"] == expect == ck["meta"]["split"]
    assert ck["meta"]["instructions"] == ["reach the red target and close the gripper", "grasp at the target"]
    assert ck["meta"]["lang_encoder"] == "learned" and len(ck["normalization"]["coeff_mean"]) == 8
    assert "first.trunk.pos" in load_file(str(out / "model.safetensors"))
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 30 and "val_loss" in log[-1] and np.isfinite(summary["final_loss"])


def test_resume_continues_exactly_where_the_run_stopped(capsys, data, tmp_path):
    common = ["--dataset", data["a"], "--chunk", "8", "--split", "3", "--seed", "5"]
    assert train(capsys, *common, "--steps", "24", "--out", str(tmp_path / "straight"))[0] == 0
    code, summary, _ = train(
        capsys, *common, "--steps", "24", "--stop-after", "12", "--out", str(tmp_path / "resumed")
    )
    assert code == 0 and summary["steps"] == 12
    code, summary, _ = train(capsys, *common, "--steps", "24", "--out", str(tmp_path / "resumed"), "--resume")
    assert code == 0 and summary["steps"] == 24
    a = load_file(str(tmp_path / "straight" / "model.safetensors"))
    b = load_file(str(tmp_path / "resumed" / "model.safetensors"))
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=1e-6, err_msg=k)
    # resuming as another method is refused, naming the checkpoint's method
    code, _, err = train(
        capsys,
        *common,
        "--method",
        "time_chunk",
        "--steps",
        "30",
        "--out",
        str(tmp_path / "resumed"),
        "--resume",
    )
    assert code == 1 and "trained with method 'csp', not 'time_chunk'" in err
    code, _, err = train(capsys, *common, "--steps", "30", "--out", str(tmp_path / "resumed"))
    assert code == 1 and "already holds a checkpoint" in err


def test_four_dim_layout_trains_with_xyz_through_the_dct(capsys, data, tmp_path):
    code, _, _ = train(
        capsys,
        "--dataset",
        data["four"],
        "--chunk",
        "8",
        "--split",
        "2",
        "--steps",
        "10",
        "--method",
        "no_hierarchy",
        "--out",
        str(tmp_path / "four"),
    )
    assert code == 0
    ck = json.loads((tmp_path / "four" / "checkpoint.json").read_text())
    assert ck["meta"]["action_dim"] == 4 and ck["meta"]["spectral_dims"] == [0, 1, 2]


def test_bad_input_gives_one_error_line_naming_the_problem(capsys, data, tmp_path):
    bad = tmp_path / "nan.hdf5"
    with DatasetWriter(bad, env_args={}, problem_info={"language_instruction": "x"}) as w:
        a = np.zeros((20, 7))
        a[3, 0] = np.nan
        w.add(actions=a, states=None, obs={"robot0_eef_pos": np.zeros((20, 3))})
        w.commit()
    cases = [
        (["--dataset", str(bad), "--obs-keys", "robot0_eef_pos"], 1, "nan.hdf5: demo_0/actions has NaN"),
        (["--dataset", data["a"], data["four"]], 1, "four.hdf5: actions have 4 dims but"),
        (
            ["--dataset", data["a"], "--obs-keys", "robot0_eef_pos,wrist_cam"],
            1,
            "has no observation 'wrist_cam'",
        ),
        (["--dataset", data["a"], "--split", "half"], 2, "--split must be 'auto' or an integer"),
        (["--dataset", data["a"], "--split", "8"], 1, "0 < split < chunk=8"),
    ]
    for argv, code_expected, msg in cases:
        code, _, err = train(capsys, *argv, "--chunk", "8", "--steps", "2", "--out", str(tmp_path / "x"))
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == code_expected and lines[-1].startswith("error: ") and msg in lines[-1], (argv, err)
    code, _, err = train(
        capsys, "--dataset", data["a"], "--chunk", "400", "--steps", "2", "--out", str(tmp_path / "x")
    )
    assert code == 1 and "K=400 is longer than every episode" in err


@pytest.mark.slow
def test_two_gloo_processes_follow_the_single_process_trajectory(data, tmp_path):
    """torchrun, 2 CPU processes with batch 16 each == 1 process with batch 32."""
    common = [
        "--dataset",
        data["a"],
        "--chunk",
        "8",
        "--split",
        "3",
        "--steps",
        "6",
        "--batch-size",
        "32",
        *BASE,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        str(free_port()),
        "-m",
        "csp_training.train_cli",
        *common,
        "--out",
        str(tmp_path / "ddp"),
    ]
    res = subprocess.run(run, capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["world_size"] == 2 and summary["steps"] == 6
    single = subprocess.run(
        [sys.executable, "-m", "csp_training.train_cli", *common, "--out", str(tmp_path / "one")],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert single.returncode == 0, single.stderr[-2000:]
    a = load_file(str(tmp_path / "ddp" / "model.safetensors"))
    b = load_file(str(tmp_path / "one" / "model.safetensors"))
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=2e-4, err_msg=k)
