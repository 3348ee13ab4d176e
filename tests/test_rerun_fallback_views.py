"""``csp-data view`` and ``csp-sim record --rerun ADDR`` fall back to an .rrd file (issue 25).

Before: ``csp-data view d.hdf5 --rerun 127.0.0.1:PORT`` with no viewer listening exited 1
after ~12 s (``gRPC has been unable to connect for 6s``) and wrote nothing. Now: one
``warning:`` line naming the file, exit 0, the file written, its name in the ``--json``
summary. The unreachable viewer is a loopback port bound then closed; spawn is never tried
(DISPLAY unset).
"""

from __future__ import annotations

import json
import socket
import sys
from pathlib import Path

import pytest

pytest.importorskip("rerun")
sys.path.insert(0, str(Path(__file__).resolve().parent))


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def headless(monkeypatch, tmp_path):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_csp_data_view_to_an_unreachable_viewer_writes_the_rrd_and_exits_0(headless, capsys):
    from support.demo_data import write_hdf5

    from csp_data.cli import main

    ds = write_hdf5(headless / "demos.hdf5", episodes=2, t=6, size=16)
    port = closed_port()
    assert main(["view", str(ds), "--rerun", f"127.0.0.1:{port}", "--json"]) == 0
    cap = capsys.readouterr()
    summary = json.loads(cap.out.strip().splitlines()[-1])
    assert summary["target"] == "demos.rrd" and summary["episodes"] == [0, 1]
    assert cap.err.count("warning:") == 1 and f"127.0.0.1:{port}" in cap.err and "demos.rrd" in cap.err
    assert (headless / "demos.rrd").stat().st_size > 1000


def test_csp_data_view_rerun_without_a_value_and_no_display_writes_the_rrd(headless, capsys):
    from support.demo_data import write_hdf5

    from csp_data.cli import main

    ds = write_hdf5(headless / "d2.hdf5", episodes=1, t=6, size=16)
    assert main(["view", str(ds), "--rerun", "--episode-ids", "0", "--json"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out.strip().splitlines()[-1])["target"] == "d2.rrd"
    assert "no display" in cap.err and (headless / "d2.rrd").exists()


def test_csp_sim_record_rerun_to_an_unreachable_viewer_keeps_the_recording(headless, capsys):
    pytest.importorskip("mujoco")
    from csp_sim.cli import main

    port = closed_port()
    out = headless / "rec.hdf5"
    argv = ["record", "--task", "reach", "--episodes", "1", "--out", str(out), "--quiet", "--json"]
    assert main([*argv, "--rerun", f"127.0.0.1:{port}"]) == 0
    cap = capsys.readouterr()
    summary = json.loads(cap.out.strip().splitlines()[-1])
    assert summary["rerun"] == "rec.rrd" and out.exists() and (headless / "rec.rrd").exists()
    assert cap.err.count("warning:") == 1
