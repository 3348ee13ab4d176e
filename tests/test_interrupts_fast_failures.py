"""A wrong path is refused before torch loads; csp-export says what stage it is in (issue 25).

"Before torch loads" is checked, not timed: a fresh interpreter runs the CLI's ``main`` on the
bad path and reports whether ``torch`` is in ``sys.modules`` when the error line is printed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

PROBE = """
import json, sys
from csp_training.{module} import main
code = main({argv!r})
print(json.dumps({{"code": code, "torch": "torch" in sys.modules}}))
"""


def _probe(module: str, argv: list[str]) -> tuple[dict, str]:
    p = subprocess.run(
        [sys.executable, "-c", PROBE.format(module=module, argv=argv)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    return json.loads(p.stdout.strip().splitlines()[-1]), p.stderr


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    from csp_training.synthetic import record_synthetic
    from csp_training.trainer import TrainRequest, train

    d = tmp_path_factory.mktemp("ff")
    data = record_synthetic(d / "a.hdf5", episodes=6, seed=0)
    req = TrainRequest([str(data)], "csp", 8, d / "ck", split=3, config="tiny", steps=2,
                       language="learned", show_progress=False)  # fmt: skip
    train(req)
    return {"data": str(data), "ck": str(d / "ck"), "dir": d}


@pytest.mark.parametrize(
    ("extra", "text"),
    [
        (["--dataset", "/nonexistent/a.hdf5"], "--dataset /nonexistent/a.hdf5: no such file or directory"),
        (
            ["--dataset", "{data}", "--config", "/nonexistent.json"],
            "--config /nonexistent.json: no such config",
        ),
        (["--dataset", "{data}", "--resume"], "holds no checkpoint (checkpoint.json) to continue"),
        (["--dataset", "{dir}"], "a directory without meta/info.json"),
    ],
    ids=["dataset", "config", "resume", "dataset-dir"],
)
def test_csp_train_refuses_a_wrong_path_before_torch(small, tmp_path, extra, text):
    extra = [x.format(**small) for x in extra]
    res, err = _probe("train_cli", [*extra, "--chunk", "8", "--out", str(tmp_path / "new")])
    assert res == {"code": 1, "torch": False}, err
    assert err.strip().splitlines()[-1].startswith("error: ") and text in err


@pytest.mark.parametrize(
    ("argv", "text"),
    [
        (["--checkpoint", "/nonexistent/ck"], "--checkpoint /nonexistent/ck: no such file or directory"),
        (["--checkpoint", "{dir}"], "no checkpoint.json (not a csp-train checkpoint)"),
        (["--checkpoint", "{ck}", "--out", "{data}"], "exists and is not a directory"),
    ],
    ids=["missing", "not-a-checkpoint", "out-is-a-file"],
)
def test_csp_export_refuses_a_wrong_path_before_torch(small, tmp_path, argv, text):
    argv = [x.format(**small) for x in argv]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "b")]
    res, err = _probe("export_cli", argv)
    assert res == {"code": 1, "torch": False}, err
    assert err.strip().splitlines()[-1].startswith("error: ") and text in err


def test_csp_export_shows_each_stage_in_order(small, tmp_path, capsys):
    from csp_training.export_cli import main

    argv = ["--checkpoint", small["ck"], "--out", str(tmp_path / "b"), "--int8", "--json", "--progress"]
    assert main(argv) == 0
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.startswith("csp-export [")]
    stages = [ln.split("] ", 1)[1] for ln in lines]
    wanted = ["import torch", "load the checkpoint", "fused graph", "low graph", "high graph", "quantize",
              "write manifest", "verify: ONNX", "verify: int8", "done"]  # fmt: skip
    found = [next(i for i, s in enumerate(stages) if w in s) for w in wanted]
    assert found == sorted(found), stages
    assert json.loads(out.strip().splitlines()[-1])["bundle"] == str(tmp_path / "b")
    assert main(["--checkpoint", small["ck"], "--out", str(tmp_path / "q")]) == 0  # not a terminal
    assert "csp-export [" not in capsys.readouterr().err


SERVER_PROBE = """
import json, sys
from csp_server.cli import main
code = main({argv!r})
heavy = [m for m in ("onnxruntime", "uvicorn", "fastapi", "csp_server.app") if m in sys.modules]
print(json.dumps({{"code": code, "heavy": heavy}}))
"""


@pytest.mark.parametrize(
    ("bundle", "text"),
    [("/nonexistent/bundle", "not a bundle directory"), ("{dir}", "no manifest.json")],
    ids=["missing", "not-a-bundle"],
)
def test_csp_server_refuses_a_wrong_bundle_before_loading_its_runtime(tmp_path, bundle, text):
    """The wrong path is named before onnxruntime, uvicorn and the server app are imported."""
    argv = ["--bundle", bundle.format(dir=tmp_path), "--grpc", "127.0.0.1:0", "--http", "off", "--no-zenoh"]
    p = subprocess.run(
        [sys.executable, "-c", SERVER_PROBE.format(argv=argv)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out == {"code": 1, "heavy": []}
    assert p.stderr.startswith("error: ") and text in p.stderr
