"""csp-sim as a user drives it: the contract's JSON, files that replay, and clear errors."""

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

pytest.importorskip("mujoco")

from csp_core.dataset import DatasetFile, DatasetWriter
from csp_sim.cli import main


def run_json(capsys, *argv):
    code = main([*argv, "--json"])
    out = capsys.readouterr()
    assert code == 0, out.err
    return json.loads(out.out.strip().splitlines()[-1])


def run_err(capsys, *argv):
    code = main(list(argv))
    err = capsys.readouterr().err.strip().splitlines()
    return code, err[-1] if err else ""


@pytest.fixture(scope="module")
def reach_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "reach.hdf5"
    assert (
        main(["record", "--task", "reach", "--episodes", "3", "--seed", "5", "--out", str(out), "--quiet"])
        == 0
    )
    return out


def test_tasks_lists_the_precision_tasks(capsys):
    s = run_json(capsys, "tasks")
    names = {t["name"]: t for t in s["tasks"]}
    assert {"reach", "press_key", "stack_thin", "peg_insert"} <= set(names) and len(names) >= 5
    assert len(names["press_key"]["variants"]) >= 2
    assert all(t["instruction"] for t in s["tasks"])


def test_record_writes_the_contract_layout(capsys, tmp_path):
    out = tmp_path / "r.hdf5"
    s = run_json(
        capsys, "record", "--task", "reach", "--episodes", "2", "--seed", "1", "--out", str(out), "--quiet"
    )
    assert s["task"] == "reach" and s["episodes_attempted"] == 2 and s["out"] == str(out)
    assert s["episodes_kept"] == 2 and s["expert_success_rate"] == 1.0
    with DatasetFile(out) as f:
        assert f.instruction and f.env_args["control_hz"] == 20 and f.attrs["total"] > 0
        d = f.load("demo_0")
        assert d.actions.shape[1] == 7 and d.states.shape[0] == len(d)
        assert {"robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"} <= set(d.obs)
        assert d.attrs["seed"] == 1 and json.loads(d.attrs["noise"])["regime"] == "none"
        assert d.dones[-1] == 1 and d.rewards[-1] == 1.0


def test_noise_changes_the_executed_actions_reproducibly(tmp_path):
    paths = {}
    for name, noise in (("clean", "none"), ("low", "low"), ("low2", "low")):
        paths[name] = tmp_path / f"{name}.hdf5"
        argv = ["record", "--task", "reach", "--episodes", "1", "--seed", "3", "--noise", noise]
        assert main([*argv, "--out", str(paths[name]), "--quiet"]) == 0
    acts = {}
    for name, p in paths.items():
        with DatasetFile(p) as f:
            acts[name] = f.load("demo_0").actions
    assert np.array_equal(acts["low"], acts["low2"])
    n = min(len(acts["low"]), len(acts["clean"]))
    assert not np.allclose(acts["low"][:n, :6], acts["clean"][:n, :6])


def test_spectrum_reports_split_and_draws_it(capsys, reach_file, tmp_path):
    png = tmp_path / "s.png"
    s = run_json(capsys, "spectrum", "--dataset", str(reach_file), "--chunk", "8", "--plot", str(png))
    assert s["chunk"] == 8 and len(s["power"]) == 8
    assert 1 <= s["split"] < 8 and s["split"] == max(s["energy_cutoff"], s["elbow"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_truncate_replays_exactly_at_cut_zero(capsys, reach_file, tmp_path):
    png = tmp_path / "t.png"
    s = run_json(
        capsys, "truncate", "--dataset", str(reach_file), "--chunk", "8", "--cut", "0,7", "--plot", str(png)
    )
    assert s["chunk"] == 8 and [r["cut"] for r in s["results"]] == [0, 7]
    assert s["results"][0]["success_rate"] == 1.0 and s["results"][0]["episodes"] == 3
    assert s["replay_exact"] is True and png.exists()


@pytest.mark.parametrize(
    ("argv", "code", "text"),
    [
        (["record", "--task", "nope", "--out", "x.hdf5"], 2, "unknown task 'nope'"),
        (["record", "--task", "press_key", "--variant", "Q9", "--out", "x.hdf5"], 2, "unknown variant 'Q9'"),
        (["record", "--task", "reach", "--noise", "loud", "--out", "x.hdf5"], 2, "invalid choice"),
        (["record", "--task", "reach", "--out", "/no/such/dir/x.hdf5"], 2, "does not exist"),
        (["record", "--task", "reach", "--episodes", "0", "--out", "x.hdf5"], 2, "positive integer"),
        (["spectrum", "--dataset", "/no/file.hdf5", "--chunk", "8"], 1, "no such dataset file"),
        (["truncate", "--dataset", "/no/file.hdf5", "--chunk", "8", "--cut", "a,b"], 2, "comma-separated"),
        (["truncate", "--dataset", "/no/file.hdf5", "--chunk", "8", "--cut", "9"], 2, "out of range"),
    ],
)
def test_bad_input_gives_one_error_line(capsys, tmp_path, monkeypatch, argv, code, text):
    monkeypatch.chdir(tmp_path)
    got, line = run_err(capsys, *argv)
    assert got == code and line.startswith("error: ") and text in line
    assert not (tmp_path / "x.hdf5").exists()


def test_data_errors_name_the_problem(capsys, reach_file, tmp_path):
    corrupt = tmp_path / "corrupt.hdf5"
    corrupt.write_bytes(b"\x89HDF garbage")
    assert run_err(capsys, "spectrum", "--dataset", str(corrupt), "--chunk", "8")[1].startswith("error: ")
    code, line = run_err(capsys, "spectrum", "--dataset", str(reach_file), "--chunk", "4000")
    assert code == 1 and "longer than every episode" in line
    code, line = run_err(capsys, "truncate", "--dataset", str(reach_file), "--chunk", "4000", "--cut", "0")
    assert code == 1 and "shorter than the chunk K=4000" in line
    stateless = tmp_path / "stateless.hdf5"
    with (
        h5py.File(reach_file) as src,
        DatasetWriter(stateless, env_args=json.loads(src["data"].attrs["env_args"]), problem_info={}) as w,
    ):
        w.add(actions=src["data/demo_0/actions"][()], states=None, obs={}, attrs={"seed": 5})
        w.commit()
    code, line = run_err(capsys, "truncate", "--dataset", str(stateless), "--chunk", "8", "--cut", "0")
    assert code == 1 and "demo_0 has no 'states'" in line


def test_console_script_exit_codes_and_debug():
    r = subprocess.run(
        [sys.executable, "-m", "csp_sim.cli", "spectrum", "--dataset", "/nope", "--chunk", "8"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1 and r.stderr.strip().splitlines() == ["error: /nope: no such dataset file"]
    r = subprocess.run(
        [sys.executable, "-m", "csp_sim.cli", "spectrum", "--dataset", "/nope", "--chunk", "8", "--debug"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "Traceback" in r.stderr
