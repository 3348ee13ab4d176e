"""csp-data convert / info: the shared CLI conventions (docs/interfaces.md §2)."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
from support.demo_data import write_hdf5

from csp_data.cli import main


def last_json(capsys):
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_convert_both_ways_and_info(tmp_path, capsys):
    src = write_hdf5(tmp_path / "a.hdf5", episodes=2, t=8)
    assert main(["convert", str(src), str(tmp_path / "v3"), "--format", "lerobot", "--quiet", "--json"]) == 0
    s = last_json(capsys)
    assert s["episodes"] == 2 and s["frames"] == 17 and s["to"] == "lerobot" and s["bytes_out"] > 0
    assert main(["info", str(tmp_path / "v3"), "--json"]) == 0
    info = last_json(capsys)
    assert info["format"] == "lerobot" and info["episodes"] == 2 and info["control_hz"] == 20
    assert info["features"]["observation.images.agentview"] == {"dtype": "video", "shape": [32, 32, 3]}
    assert (
        main(["convert", str(tmp_path / "v3"), str(tmp_path / "b.hdf5"), "--format", "hdf5", "--quiet"]) == 0
    )
    with h5py.File(src) as a, h5py.File(tmp_path / "b.hdf5") as b:
        assert np.array_equal(a["data/demo_1/actions"][()], b["data/demo_1/actions"][()])
    assert main(["info", str(tmp_path / "b.hdf5"), "--json"]) == 0
    assert last_json(capsys)["format"] == "hdf5"


def test_convert_errors(tmp_path, capsys):
    src = write_hdf5(tmp_path / "a.hdf5", episodes=1, t=4)
    assert main(["convert", str(tmp_path / "none.hdf5"), str(tmp_path / "o"), "--format", "lerobot"]) == 1
    assert "no such file" in capsys.readouterr().err
    assert main(["convert", str(src), str(tmp_path / "o"), "--format", "zarr"]) == 2
    (tmp_path / "exists").mkdir()
    assert main(["convert", str(src), str(tmp_path / "exists"), "--format", "lerobot"]) == 1
    assert "already exists" in capsys.readouterr().err
    assert (
        main(["convert", str(src), str(tmp_path / "o.hdf5"), "--format", "hdf5"]) == 1
    )  # not a v3 directory
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "a.hdf5: no such dataset directory" in err and err.count("\n") == 1
    assert main([]) == 2


def test_console_script_help():
    out = subprocess.run(
        [sys.executable, "-m", "csp_data.cli", "--help"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and "convert" in out.stdout and "replay" in out.stdout
