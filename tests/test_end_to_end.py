"""The whole product path, as CI runs it: demos -> train -> export -> csp-server -> csp-client (sim).

Slow (about a minute): it records real sim demonstrations, trains a small CSP policy, exports
the ONNX bundle, starts ``csp-server`` as a separate process on loopback and drives the sim
Panda through ``csp-client``'s demo runner over gRPC.
"""

import json
import subprocess
import sys

import pytest

pytest.importorskip("torch")
pytest.importorskip("mujoco")

pytestmark = pytest.mark.slow


def run(*argv, timeout=600):
    res = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_demos_to_trained_policy_to_server_to_sim_client(tmp_path):
    data, ckpt, bundle, out = (tmp_path / n for n in ("reach.hdf5", "ckpt", "bundle", "out"))
    rec = run(
        "csp_sim.cli",
        "record",
        "--task",
        "reach",
        "--episodes",
        "40",
        "--noise",
        "low",
        "--out",
        str(data),
        "--quiet",
        "--json",
    )
    assert rec["episodes_kept"] >= 38
    train = run(
        "csp_training.train_cli",
        "--dataset",
        str(data),
        "--method",
        "csp",
        "--chunk",
        "16",
        "--split",
        "auto",
        "--config",
        "table_cpu",
        "--steps",
        "600",
        "--out",
        str(ckpt),
        "--threads",
        "1",
        "--json",
    )
    assert train["method"] == "csp" and 0 < train["split"] < 16
    exp = run("csp_training.export_cli", "--checkpoint", str(ckpt), "--out", str(bundle), "--json")
    assert exp["parity_max_abs_err"] <= 1e-4
    summary = run(
        "csp_client.demo",
        "--bundle",
        str(bundle),
        "--task",
        "reach",
        "--episodes",
        "3",
        "--out",
        str(out),
        "--no-video",
        "--json",
    )
    assert summary["episodes"] == 3
    assert summary["chunk_latency_ms_p50"] is not None and summary["chunk_latency_ms_p50"] < 500
    assert summary["starvation_ticks"] == 0
    # reach is the smoke-test task: a policy trained on it must actually get there
    assert summary["success_rate"] >= 2 / 3
    assert (out / "client_reach_rollouts.hdf5").exists()
