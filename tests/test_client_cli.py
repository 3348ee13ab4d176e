"""csp-client: flags, exit codes, --json summary, SIGTERM handling (docs/interfaces.md §2)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from csp_client.cli import format_table, main

REQUIRED = (
    "episodes",
    "success_rate",
    "control_hz",
    "starvation_ticks",
    "loop_jitter_p99_ms",
    "chunk_latency_ms_p50",
    "chunk_latency_ms_p99",
)


def test_help_exits_zero(capsys):
    assert main(["--help"]) == 0
    assert "--robot" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["--robot", "mock", "--server", "http://localhost:1"], "unknown scheme"),
        (["--robot", "sim", "--server", "fake://"], "needs --task"),
        (["--robot", "mock", "--server", "fake://", "--episodes", "0"], "--episodes"),
        (["--robot", "mock", "--server", "fake://", "--threshold", "soon"], "--threshold"),
        (["--robot", "mock", "--server", "fake://", "--workspace", "1,2"], "workspace"),
        (["--robot", "mock", "--server", "fake://", "--inject-loss", "2"], "--inject-loss"),
        (["--robot", "tank", "--server", "fake://"], "invalid choice"),
    ],
)
def test_usage_errors_exit_two_with_one_line(capsys, argv, msg):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error:") and msg in err[-1]


def test_unreachable_server_is_a_runtime_error(capsys):
    code = main(["--robot", "mock", "--server", "grpc://127.0.0.1:9", "--connect-timeout", "0.3"])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "Traceback" not in err[0]


def test_json_summary_is_the_last_stdout_line(capsys, tmp_path):
    out = tmp_path / "r.hdf5"
    argv = ["--robot", "mock", "--server", "fake://", "--episodes", "2", "--json", "--record", str(out)]
    argv += ["--inject-latency-ms", "50", "--merge", "crossfade"]
    assert main(argv) == 0
    cap = capsys.readouterr()
    summary = json.loads(cap.out.strip().splitlines()[-1])
    for key in REQUIRED:
        assert key in summary
    assert summary["episodes"] == 2 and summary["success_rate"] == 1.0 and summary["control_hz"] == 20.0
    assert summary["chunk_latency_ms_p50"] >= 45.0
    assert summary["record"] == str(out) and out.exists()
    assert "episode 1/2" in cap.err  # progress on stderr
    table = format_table(summary, "t")
    assert "chunk latency" in table and "starvation ticks" in table


def test_human_output_is_a_table(capsys):
    assert main(["--robot", "mock", "--server", "fake://"]) == 0
    out = capsys.readouterr().out
    assert "success" in out and "loop jitter" in out


def test_sigterm_zeroes_and_exits_cleanly(tmp_path):
    exe = shutil.which("csp-client", path=os.path.dirname(sys.executable))
    if exe is None:
        pytest.skip("csp-client is not installed")
    out = tmp_path / "r.hdf5"
    argv = [
        exe,
        "--robot",
        "mock",
        "--server",
        "fake://",
        "--json",
        "--max-steps",
        "2000",
        "--record",
        str(out),
    ]
    argv += ["--workspace", "none", "--episodes", "3"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(2.5)  # start-up, then some ticks of the first (long) episode
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=20)
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["interrupted"] is True and 1 <= summary["episodes"] <= 3
    assert "Traceback" not in stderr
    assert out.exists()  # what ran is recorded


@pytest.mark.parametrize(
    "extra,msg",
    [
        (["--camera", "agentview_image=webcam:0"], "--camera"),
        (["--camera", "a=file:x.mp4", "--camera", "a=file:y.mp4"], "already given"),
        (["--jpeg-quality", "101"], "--jpeg-quality"),
        (["--max-frame-age-ms", "0"], "--max-frame-age-ms"),
        (["--format", "parquet"], "invalid choice"),
    ],
)
def test_camera_and_recording_flags_are_checked_before_anything_runs(capsys, extra, msg):
    assert main(["--robot", "mock", "--server", "fake://", *extra]) == 2
    assert msg in capsys.readouterr().err.strip().splitlines()[-1]


def test_a_lerobot_recording_must_be_a_new_directory(capsys, tmp_path):
    argv = ["--robot", "mock", "--server", "fake://", "--record", str(tmp_path), "--format", "lerobot"]
    assert main(argv) == 2
    assert "already exists" in capsys.readouterr().err


def test_rerun_takes_an_optional_target():
    from csp_client.cli import build_parser
    from csp_client.options import ClientOptions
    from csp_core import settings

    p = build_parser()
    base = ["--robot", "mock", "--server", "fake://"]
    assert settings.from_args(ClientOptions, p.parse_args(base)).rerun is None
    assert settings.from_args(ClientOptions, p.parse_args([*base, "--rerun"])).rerun == ""
    assert settings.from_args(ClientOptions, p.parse_args([*base, "--rerun", "x.rrd"])).rerun == "x.rrd"
    opts = settings.from_args(
        ClientOptions, p.parse_args([*base, "--camera", "k=file:a.mp4", "--camera", "j=uvc:0"])
    )
    assert (
        opts.camera == ["k=file:a.mp4", "j=uvc:0"]
        and opts.jpeg_quality == 90
        and opts.max_frame_age_ms == 200
    )


def test_record_as_lerobot_with_rerun_logging(capsys, tmp_path):
    pytest.importorskip("rerun")
    from csp_core.formats.convert import open_dataset

    out, rrd = tmp_path / "rollouts", tmp_path / "run.rrd"
    argv = ["--robot", "mock", "--server", "fake://", "--episodes", "2", "--json", "--max-steps", "30"]
    assert main([*argv, "--record", str(out), "--format", "lerobot", "--rerun", str(rrd)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["record"] == str(out) and (out / "meta" / "info.json").exists()
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20 and info["total_episodes"] == 2
    with open_dataset(out) as ds:
        demos = list(ds)
        assert [len(d) for d in demos] == [e["steps"] for e in summary["per_episode"]]
        groups = ds.groups(demos[0].name)["client"]
        assert groups["planned"].shape == (len(demos[0]), 7) and groups["chunk_actions"].shape[1:] == (16, 7)
    rr = summary["rerun"]
    # every tick, every chunk with its seam, and a start and an end line per episode
    assert rr["target"] == str(rrd) and rr["dropped"] == 0
    assert rr["logged"] == summary["steps"] + 2 * summary["chunks"] + 2 * 2
    assert rrd.stat().st_size > 1000
