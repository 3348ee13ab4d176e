"""csp-train keeps its work on Ctrl-C / SIGTERM, refuses a second run on one --out, and a
resumed log does not repeat steps (issue 25).

The signals are real, sent to a real ``csp-train`` process once its log shows it is past a
given step (polled from the file, no sleeps standing in for progress).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from csp_training.run_lock import LOCK_FILE
from csp_training.synthetic import record_synthetic
from csp_training.train_cli import main

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
COMMON = ["--chunk", "8", "--split", "3", "--seed", "5", "--config", "tiny", "--language", "learned"]
WAIT_S = 180
#: the schedule (cosine LR over --steps) is the same in every run; runs stop early
STEPS = 5000


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return record_synthetic(tmp_path_factory.mktemp("data") / "a.hdf5", episodes=8, seed=0)


def _log_steps(out: Path) -> list[int]:
    path = out / "train_log.jsonl"
    if not path.exists():
        return []
    steps = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(ValueError, KeyError):  # a line being written
            steps.append(int(json.loads(line)["step"]))
    return steps


def _loss_steps(out: Path) -> list[int]:
    records = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    return [r["step"] for r in records if "loss" in r]


def _start(dataset: str, out: Path, steps: int = STEPS, common: list[str] = COMMON) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "csp_training.train_cli", "--dataset", dataset, *common,
           "--steps", str(steps), "--out", str(out), "--quiet", "--threads", "1"]  # fmt: skip
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)


def _wait_for_step(p: subprocess.Popen, out: Path, step: int) -> None:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline and p.poll() is None:
        if any(s >= step for s in _log_steps(out)):
            return
        time.sleep(0.01)
    p.kill()
    raise AssertionError(f"training never logged step {step}: {p.communicate()[1][-2000:]}")


def _stop(p: subprocess.Popen, sig: int) -> tuple[int, str]:
    p.send_signal(sig)
    try:
        _, err = p.communicate(timeout=WAIT_S)
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, err


def _checkpoint_step(out: Path) -> int:
    return int(json.loads((out / "checkpoint.json").read_text())["step"])


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_saves_the_step_it_stopped_at_and_resume_matches_a_straight_run(
    dataset, tmp_path, capsys, sig
):
    out = tmp_path / "run"
    p = _start(dataset, out)
    _wait_for_step(p, out, 40)  # log_every 20: two records, and no periodic checkpoint yet (every 1000)
    rc, err = _stop(p, sig)
    assert rc == 130, err
    n = _checkpoint_step(out)
    assert n >= 40  # where it stopped, not the last periodic checkpoint (none before step 1000)
    name = signal.Signals(sig).name
    assert f"interrupted ({name}): checkpoint at step {n} saved in {out}; resume with: csp-train" in err
    resume_cmd = err.split("resume with: ")[1].splitlines()[0]
    assert "--resume" in resume_cmd and str(out) in resume_cmd
    # the resume: past the stop, the log carries on without repeating a step
    total = n + 25
    assert (
        main(
            [
                "--dataset",
                dataset,
                *COMMON,
                "--steps",
                str(STEPS),
                "--stop-after",
                "25",
                "--out",
                str(out),
                "--resume",
                "--quiet",
            ]
        )
        == 0
    )
    assert _loss_steps(out) == sorted(set(_loss_steps(out))) and _loss_steps(out)[-1] == total
    # the checkpoint held the weights of step n exactly: the resumed run is the run never stopped
    straight = tmp_path / "straight"
    assert (
        main(
            [
                "--dataset",
                dataset,
                *COMMON,
                "--steps",
                str(STEPS),
                "--stop-after",
                str(total),
                "--out",
                str(straight),
                "--quiet",
            ]
        )
        == 0
    )
    a, b = load_file(str(straight / "model.safetensors")), load_file(str(out / "model.safetensors"))
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=1e-6, err_msg=k)


def test_a_signal_before_the_first_step_saves_nothing_and_says_so(dataset, tmp_path):
    out = tmp_path / "early"
    p = _start(dataset, out)
    deadline = time.monotonic() + WAIT_S
    while not (out / LOCK_FILE).exists() and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.005)
    rc, err = _stop(p, signal.SIGINT)
    assert rc == 130
    if (out / "checkpoint.json").exists():  # the signal came after the first steps after all
        assert "checkpoint at step" in err
    else:
        assert "before the first step: nothing saved" in err


def test_a_second_run_on_the_same_out_is_refused_naming_the_first(dataset, tmp_path, capsys):
    out = tmp_path / "busy"
    p = _start(dataset, out)
    try:
        _wait_for_step(p, out, 20)
        code = main(["--dataset", dataset, *COMMON, "--steps", "50", "--out", str(out), "--quiet"])
        err = capsys.readouterr().err
        assert code == 1 and f"is in use by another csp-train (pid {p.pid}" in err
    finally:
        rc, _ = _stop(p, signal.SIGTERM)
    assert rc == 130 and _checkpoint_step(out) >= 20


def test_a_stale_lock_of_a_dead_process_is_taken_over(dataset, tmp_path):
    out = tmp_path / "stale"
    out.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK_FILE).write_text(f"{dead.pid}\n")
    assert main(["--dataset", dataset, *COMMON, "--steps", "3", "--out", str(out), "--quiet"]) == 0
    assert _checkpoint_step(out) == 3


def test_the_lock_is_held_against_a_live_holder_even_with_a_stale_pid_inside(dataset, tmp_path, capsys):
    """The lock is the kernel's flock, not the pid in the file: a holder is refused whatever it says."""
    import fcntl

    out = tmp_path / "held"
    out.mkdir()
    (out / LOCK_FILE).write_text("999999999\n")
    with open(out / LOCK_FILE) as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        code = main(["--dataset", dataset, *COMMON, "--steps", "3", "--out", str(out), "--quiet"])
    assert code == 1 and "is in use by another csp-train" in capsys.readouterr().err
    assert not (out / "checkpoint.json").exists()


def test_a_resume_after_kill_9_drops_the_log_past_its_checkpoint(dataset, tmp_path):
    """kill -9 saves nothing: the resume starts at the last periodic checkpoint, and the log
    records written after it are dropped rather than repeated."""
    cfg = tmp_path / "ck20.json"
    tiny = json.loads((Path(__file__).parents[1] / "training/csp_training/configs/tiny.json").read_text())
    cfg.write_text(json.dumps({**tiny, "log_every": 5, "checkpoint_every": 20}))
    common = [*COMMON[: COMMON.index("--config")], "--config", str(cfg), "--language", "learned"]
    out = tmp_path / "k9"
    p = _start(dataset, out, common=common)
    _wait_for_step(p, out, 45)
    rc, _ = _stop(p, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    n = _checkpoint_step(out)
    assert n % 20 == 0 and max(_log_steps(out)) > n  # the log is ahead of the checkpoint
    total = max(_log_steps(out)) + 10
    assert (
        main(
            [
                "--dataset",
                dataset,
                *common,
                "--steps",
                str(STEPS),
                "--stop-after",
                str(total - n),
                "--out",
                str(out),
                "--resume",
                "--quiet",
            ]
        )
        == 0
    )
    assert total % 5 == 0 and _loss_steps(out) == list(range(5, total + 1, 5))  # each once, none lost
