"""--rerun never fails a run (issue 25): no viewer listening -> one warning, an .rrd file, the
same exit code and the --json summary; no display -> no spawn attempt, an .rrd that is named.

The unreachable viewer is a real loopback port with nothing listening (a socket bound, then
closed); the listening one a real socket. Only spawn is replaced, by a stand-in that records
the call and fails as rerun-sdk does when the viewer cannot start: a test must not open a
window.
"""

from __future__ import annotations

import json
import socket

import pytest

rr = pytest.importorskip("rerun")

from csp_core.formats import rerun_log  # noqa: E402
from csp_core.formats.rerun_log import RerunLog, resolve_target  # noqa: E402


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def listening():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(4)
    yield s.getsockname()[1]
    s.close()


def test_an_address_nobody_listens_on_resolves_to_the_fallback_file():
    port = _closed_port()
    where = resolve_target(f"127.0.0.1:{port}", fallback="x.rrd")
    assert where.kind == "file" and where.target == "x.rrd"
    assert f"no Rerun viewer at rerun+http://127.0.0.1:{port}/proxy" in where.note
    # the full URL form is probed the same way; without a fallback it is left to rerun-sdk
    assert resolve_target(f"rerun+http://127.0.0.1:{port}/proxy", fallback="x.rrd").kind == "file"
    assert resolve_target(f"127.0.0.1:{port}").kind == "viewer"


def test_an_address_that_answers_is_used(listening):
    where = resolve_target(f"127.0.0.1:{listening}", fallback="x.rrd")
    assert where.kind == "viewer" and where.note is None
    assert where.target == f"rerun+http://127.0.0.1:{listening}/proxy"


def test_an_rrd_target_is_a_file_and_nothing_is_probed():
    assert resolve_target("run.rrd", fallback="x.rrd") == rerun_log.RerunTarget("run.rrd", "run.rrd", "file")


@pytest.fixture
def spawn_calls(monkeypatch):
    calls = []

    def spawn(self, **kwargs):
        calls.append(kwargs)
        raise RuntimeError("Failed to find Rerun Viewer executable in PATH")  # rerun-sdk's own failure

    monkeypatch.setattr(rr.RecordingStream, "spawn", spawn)
    return calls


def test_no_display_writes_the_file_without_trying_to_spawn(monkeypatch, tmp_path, capsys, spawn_calls):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(rerun_log.sys, "platform", "linux")
    monkeypatch.chdir(tmp_path)
    log = RerunLog("", recording_name="csp-eval-reach")
    log.event(0, "hello")
    log.close()
    assert spawn_calls == []
    assert (tmp_path / "csp-eval-reach.rrd").stat().st_size > 0
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "no display" in err and "csp-eval-reach.rrd" in err
    assert log.summary()["fallback"].startswith("no display")


def test_a_spawn_that_fails_falls_back_too(monkeypatch, tmp_path, capsys, spawn_calls):
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.chdir(tmp_path)
    log = RerunLog("spawn", app_id="csp-client")
    log.close()
    assert len(spawn_calls) == 1 and (tmp_path / "csp-client.rrd").exists()
    assert "the viewer did not start" in capsys.readouterr().err


class _FailingFlush:
    """A RecordingStream whose viewer went away: rerun-sdk raises this on flush."""

    def flush(self, *, timeout_sec: float = 1e38) -> None:
        raise RuntimeError("Flush timed out - not all log messages were sent")

    def disconnect(self) -> None:  # pragma: no cover - never reached after the failed flush
        pass


def test_a_viewer_that_goes_away_is_one_warning_not_an_exception(tmp_path, capsys):
    log = RerunLog(str(tmp_path / "a.rrd"))
    log.close()
    log.rec = _FailingFlush()
    log.flush(timeout=0.2)
    log.close(timeout=0.2)
    assert log.summary()["error"] == "Flush timed out - not all log messages were sent"
    assert capsys.readouterr().err.count("warning:") == 1


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    from csp_training.export import export_bundle
    from csp_training.synthetic import record_synthetic
    from csp_training.trainer import TrainRequest, train

    d = tmp_path_factory.mktemp("rr")
    data = record_synthetic(d / "reach.hdf5", episodes=6, seed=0)
    req = TrainRequest([str(data)], "no_hierarchy", 8, d / "ck", split=3, config="tiny", steps=3,
                       language="learned", show_progress=False)  # fmt: skip
    export_bundle(train(req).checkpoint, d / "b")
    return d / "b"


def test_csp_eval_to_an_unreachable_viewer_exits_0_with_its_json_and_an_rrd(
    bundle, tmp_path, capsys, monkeypatch
):
    from csp_training.eval_cli import main

    monkeypatch.chdir(tmp_path)
    port = _closed_port()
    argv = ["--bundle", str(bundle), "--task", "point_reach", "--episodes", "2", "--quiet", "--json"]
    assert main([*argv, "--rerun", f"127.0.0.1:{port}"]) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["episodes"] == 2 and summary["rerun"]["target"] == "csp-eval-point_reach.rrd"
    assert summary["rerun"]["requested"] == f"127.0.0.1:{port}" and summary["rerun"]["logged"] > 0
    assert err.count("warning:") == 1 and "csp-eval-point_reach.rrd" in err
    assert (tmp_path / "csp-eval-point_reach.rrd").stat().st_size > 1000
