"""csp-sim as a user drives it: the contract's JSON, files that replay, and clear errors."""

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

# csp_sim first: it sets MUJOCO_GL=egl (headless) before MuJoCo is imported and picks its GL backend
pytest.importorskip("csp_sim.env", reason="the sim (csp_sim + mujoco) is not available")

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
    assert s["replay_exact"] is True and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _by_cut(s):
    return {r["cut"]: r for r in s["results"]}


def test_truncation_costs_precision_but_the_coarse_motion_survives(capsys, reach_file):
    """The paper's truncation experiment on the reach demos (K = 16): the high half of the
    coefficients carries nothing the reach needs; keeping only each chunk's mean (cut 15)
    loses precision, yet the arm still arrives within 2 cm of a marker 25-40 cm away."""
    r = _by_cut(
        run_json(capsys, "truncate", "--dataset", str(reach_file), "--chunk", "16", "--cut", "0,8,15")
    )
    exact = r[0]["precision_error_median"]
    assert r[0]["success_rate"] == 1.0 and exact < 0.01  # the recorded demos, within the 1 cm tolerance
    assert r[8]["success_rate"] == 1.0 and r[8]["precision_error_median"] == pytest.approx(exact, rel=0.1)
    assert r[15]["precision_error_median"] > 2 * exact  # precision is in the high coefficients
    with DatasetFile(reach_file) as f:  # object = (marker, marker - fingertip) at the start
        start = [float(np.linalg.norm(f.load(n).obs["object"][0][3:6])) for n in f.demo_names]
    assert r[15]["precision_error_mean"] < 0.02 < 0.1 * min(start)  # the coarse motion: in the low ones


def test_truncation_breaks_a_precision_task(capsys, tmp_path):
    """stack_thin (a thin block on a small base): with only each 8-step chunk's mean the
    placement fails, with half the coefficients it still succeeds."""
    out = tmp_path / "stack.hdf5"
    assert (
        main(
            ["record", "--task", "stack_thin", "--episodes", "3", "--seed", "5", "--out", str(out), "--quiet"]
        )
        == 0
    )
    r = _by_cut(
        run_json(capsys, "truncate", "--dataset", str(out), "--chunk", "8", "--cut", "0,4,7", "--quiet")
    )
    assert r[0]["success_rate"] == 1.0 and r[4]["success_rate"] == 1.0
    assert (
        r[7]["successes"] < 3 and r[7]["precision_error_median"] > 0.05 > 100 * r[0]["precision_error_median"]
    )


def test_spectrum_smooth_and_snap_reach_the_split(capsys, reach_file):
    spectrum = ["spectrum", "--dataset", str(reach_file), "--chunk", "16"]
    base = run_json(capsys, *spectrum)
    assert base["smoothed"] == base["power"]  # the default window of 1 smooths nothing
    p = np.array(base["power"])
    sm = run_json(capsys, *spectrum, "--smooth", "3")
    want = np.convolve(np.pad(p, 1, mode="edge"), np.ones(3) / 3, mode="valid")  # edge-padded 3-tap mean
    assert sm["power"] == base["power"]
    np.testing.assert_allclose(sm["smoothed"], want, rtol=1e-12)
    np.testing.assert_allclose(sm["cumulative_energy"], np.cumsum(want) / want.sum(), rtol=1e-12)
    # decided on the smoothed spectrum: on these demos the elbow moves out by one
    assert (base["elbow"], base["split"]) == (3, 3) and (sm["elbow"], sm["split"]) == (4, 4)
    snap = run_json(capsys, *spectrum, "--snap")
    assert (snap["energy_cutoff"], snap["elbow"]) == (base["energy_cutoff"], base["elbow"])
    assert snap["split"] == 4  # 3 -> the nearest architecture-friendly value below K (4, 8)
    both = run_json(capsys, *spectrum, "--smooth", "5", "--snap")
    assert both["elbow"] == 5 and both["split"] == 4  # 5 -> 4, not 8


def _h5_items(path):
    """Every dataset's bytes and every attribute of an HDF5 file, by name."""
    items = {}
    with h5py.File(path) as f:
        items["/"] = {k: np.asarray(v).tolist() for k, v in f.attrs.items()}

        def visit(name, obj):
            attrs = {k: np.asarray(v).tolist() for k, v in obj.attrs.items()}
            items[name] = (
                (obj[()].tobytes(), obj.dtype.str, obj.shape, attrs)
                if isinstance(obj, h5py.Dataset)
                else attrs
            )

        f.visititems(visit)
    return items


def test_record_with_two_workers_writes_the_same_demos_as_one(capsys, tmp_path):
    """make demo records with --workers 2: the same episodes, noise and order as one process."""
    runs = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}.hdf5"
        argv = ["record", "--task", "peg_insert", "--episodes", "4", "--seed", "3", "--noise", "low"]
        s = run_json(capsys, *argv, "--out", str(out), "--workers", str(workers), "--quiet")
        runs[workers] = (s, _h5_items(out))
    (s1, one), (s2, two) = runs[1], runs[2]
    assert s1["episodes_kept"] == s2["episodes_kept"] >= 2 and s1["failed_seeds"] == s2["failed_seeds"]
    assert one.keys() == two.keys() and "data/demo_1/actions" in one
    for name in one:
        assert one[name] == two[name], name


@pytest.mark.parametrize(
    ("argv", "code", "text"),
    [
        (["record", "--task", "nope", "--out", "x.hdf5"], 2, "unknown task 'nope'"),
        (["record", "--task", "press_key", "--variant", "Q9", "--out", "x.hdf5"], 2, "unknown variant 'Q9'"),
        (["record", "--task", "reach", "--noise", "loud", "--out", "x.hdf5"], 2, "invalid choice"),
        (["record", "--task", "reach", "--out", "/no/such/dir/x.hdf5"], 2, "does not exist"),
        (["record", "--task", "reach", "--episodes", "0", "--out", "x.hdf5"], 2, "positive integer"),
        (["spectrum", "--dataset", "/no/file.hdf5", "--chunk", "8"], 1, "no such dataset file"),
        (["spectrum", "--dataset", "/no/file.hdf5", "--chunk", "8", "--smooth", "2"], 2, "--smooth: "),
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
