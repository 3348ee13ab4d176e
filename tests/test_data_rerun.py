"""Rerun (csp_core.formats.rerun_log, csp-data view): .rrd written and read back, and the
logging call never waits on Rerun."""

from __future__ import annotations

import time

import numpy as np
import pytest
from support.demo_data import smooth_frames, write_hdf5

from csp_data.cli import main as data_main

rr_chunk = pytest.importorskip("rerun.chunk")
from csp_core.formats.rerun_log import RerunLog, open_rerun  # noqa: E402


def entities(path):
    return {str(c.entity_path) for c in rr_chunk.RrdReader(str(path)).stream().to_chunks()}


def test_control_loop_log_to_rrd_and_back(tmp_path):
    path = tmp_path / "run.rrd"
    log = RerunLog(str(path), action_names=["vx", "vy", "vz", "wx", "wy", "wz", "gripper"])
    frames = smooth_frames(20, 32)
    for tick in range(20):
        log.tick(
            tick, t=tick / 20, commanded=np.full(7, 0.1), planned=np.full(7, 0.2),
            images={"agentview": frames[tick]}, starved=tick == 5, clamped=tick == 7,
            ee_pos=np.array([0.4, 0.0, 0.2 + tick / 100]), target=np.array([0.5, 0.1, 0.1]),
        )  # fmt: skip
        if tick % 8 == 0:
            log.chunk(tick, tick + 1, np.zeros((16, 7)), stage="COARSE", latency_ms=3.0, request_id=tick)
            log.chunk(tick, tick + 1, np.ones((16, 7)), stage="FINAL", latency_ms=5.0, request_id=tick)
            log.seam(tick + 1)
    log.event(19, "episode 0 done: success")
    log.close()
    assert log.summary()["dropped"] == 0 and log.logged == 20 + 6 + 3 + 1
    got = entities(path)
    want = {
        "/camera/agentview", "/action/commanded/vx", "/action/planned/gripper", "/plan/COARSE/vx",
        "/plan/FINAL/wz", "/events", "/timing/chunk_latency_ms", "/timing/starved", "/safety/clamped",
        "/world/ee", "/world/ee_path", "/world/target",
    }  # fmt: skip
    assert want <= got


def test_logging_never_waits(tmp_path, monkeypatch):
    log = RerunLog(str(tmp_path / "slow.rrd"), queue_size=50)
    monkeypatch.setattr(log, "_handle", lambda item: time.sleep(0.05))  # a viewer that cannot keep up
    img = np.zeros((96, 96, 3), np.uint8)
    t0 = time.perf_counter()
    for tick in range(500):
        log.tick(tick, commanded=np.zeros(7), images={"cam": img})
    per_call_us = (time.perf_counter() - t0) / 500 * 1e6
    assert per_call_us < 100 and log.dropped > 400
    log._q.clear()
    log.close()


def test_open_rerun_flag():
    assert open_rerun(None) is None


def test_csp_data_view_writes_rrd_for_both_formats(tmp_path, capsys):
    src = write_hdf5(tmp_path / "a.hdf5", episodes=2, t=6)
    assert data_main(["convert", str(src), str(tmp_path / "v3"), "--format", "lerobot", "--quiet"]) == 0
    for ds in (src, tmp_path / "v3"):
        out = tmp_path / f"{ds.name}.rrd"
        assert data_main(["view", str(ds), "--rerun", str(out), "--episode-ids", "1", "--json"]) == 0
        got = entities(out)
        assert {
            "/episode_1/action/vx",
            "/episode_1/camera/agentview_image",
            "/episode_1/obs/object/9",
            "/episode_1/info",
        } <= got
        assert not any(e.startswith("/episode_0") for e in got)
    assert data_main(["view", str(tmp_path / "none"), "--rerun", str(tmp_path / "x.rrd")]) == 1
    assert "no such file" in capsys.readouterr().err
