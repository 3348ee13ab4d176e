"""csp-sim record keeps every finished episode: Ctrl-C, SIGTERM, kill -9, a full disk (issue 25).

Every fault here is the real one sent to a real ``csp-sim record`` process: a signal from
``os.kill``, a file-size limit (``RLIMIT_FSIZE`` with SIGXFSZ ignored, so writes fail with
EFBIG as on any quota; unprivileged) and, where this user may mount one, a 1 MiB tmpfs (a
real ENOSPC, on which HDF5 used to segfault). Progress is read from the journal on disk,
never guessed from sleeps.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

pytest.importorskip("csp_sim.env", reason="the sim (csp_sim + mujoco) is not available")

from csp_core.dataset import DatasetFile
from csp_sim.cli import main
from csp_sim.journal import EpisodeJournal, journal_path

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
WAIT_S = 120


def _record_cmd(out: Path, episodes: int, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "csp_sim.cli", "record", "--task", "press_key", "--episodes", str(episodes),
        "--out", str(out), "--quiet", "--json", *extra,
    ]  # fmt: skip


def _journal_count(out: Path) -> int:
    j = journal_path(out)
    return len(list(j.glob("ep_*.npz"))) if j.is_dir() else 0


def _interrupt_after(
    out: Path, k: int, sig: int, *extra: str, episodes: int = 400
) -> tuple[int, dict, str, int]:
    """Start a recording, send ``sig`` once the journal holds ``k`` episodes; (rc, json, stderr, seen)."""
    p = subprocess.Popen(
        _record_cmd(out, episodes, *extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV
    )
    try:
        deadline = time.monotonic() + WAIT_S
        seen = 0
        while time.monotonic() < deadline and p.poll() is None:
            seen = _journal_count(out)
            if seen >= k:
                break
            time.sleep(0.005)
        assert seen >= k, f"the recording never reached {k} episodes"
        p.send_signal(sig)
        o, e = p.communicate(timeout=WAIT_S)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    lines = o.strip().splitlines()
    return p.returncode, (json.loads(lines[-1]) if lines else {}), e, seen


def _demos(path: Path) -> list[dict[str, np.ndarray]]:
    with DatasetFile(path) as f:
        return [
            {"actions": d.actions, "states": d.states, "seed": np.asarray(d.attrs["seed"]), **d.obs}
            for d in f
        ]


def _same(a: list[dict[str, np.ndarray]], b: list[dict[str, np.ndarray]]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for key in x:
            np.testing.assert_array_equal(x[key], y[key], err_msg=key)


def _no_temp_files(folder: Path) -> list[str]:
    return sorted(
        str(p) for p in folder.rglob("*") if p.name.endswith(".tmp") or p.name.startswith("assembled")
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_after_k_episodes_keeps_them_and_resume_finishes_the_same_file(tmp_path, capsys, sig):
    out = tmp_path / "press.hdf5"
    rc, s, err, seen = _interrupt_after(out, 3, sig)
    assert rc == 130, err
    kept = s["episodes_kept"]
    assert s["interrupted"] is True and kept >= seen >= 3 and s["episodes_attempted"] == kept
    assert len(_demos(out)) == kept  # the demos are in the file itself, not only the journal
    assert "continue with: csp-sim record" in err and "--resume" in err and str(out) in err
    total = kept + 2
    # the resume continues at the first episode not attempted: the result is the run never stopped
    assert main(["record", "--task", "press_key", "--episodes", str(total), "--out", str(out),
                 "--quiet", "--resume", "--json"]) == 0  # fmt: skip
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes_resumed"] == kept and summary["episodes_attempted"] == total
    assert not journal_path(out).exists()  # a finished run leaves no journal
    straight = tmp_path / "straight.hdf5"
    assert (
        main(["record", "--task", "press_key", "--episodes", str(total), "--out", str(straight), "--quiet"])
        == 0
    )
    _same(_demos(out), _demos(straight))
    with h5py.File(out) as f:
        assert int(f["data"].attrs["episodes_attempted"]) == total


def test_two_workers_are_interrupted_cleanly_and_keep_their_episodes(tmp_path):
    out = tmp_path / "w2.hdf5"
    rc, s, err, seen = _interrupt_after(out, 4, signal.SIGINT, "--workers", "2")
    assert rc == 130, err
    # Two workers finish episodes out of order: the file holds the episodes before the first
    # one still running (under load 3 of 4 journalled), never fewer than one, never a gap.
    assert seen >= 4 and 1 <= s["episodes_kept"] <= seen and len(_demos(out)) == s["episodes_kept"]
    assert "Traceback" not in err  # the workers ignore Ctrl-C; the parent ends them


def test_kill_9_keeps_the_journal_and_resume_uses_it(tmp_path, capsys):
    out = tmp_path / "k9.hdf5"
    rc, _, _, seen = _interrupt_after(out, 3, signal.SIGKILL)
    assert rc == -signal.SIGKILL and not out.exists()
    n = _journal_count(out)
    assert n >= seen
    # without --resume the journal is not silently thrown away
    assert main(["record", "--task", "press_key", "--episodes", "5", "--out", str(out), "--quiet"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert _journal_count(out) == n
    assert main(["record", "--task", "press_key", "--episodes", str(n + 1), "--out", str(out), "--quiet",
                 "--resume"]) == 0  # fmt: skip
    assert len(_demos(out)) == n + 1 and not journal_path(out).exists()


def test_resume_with_other_settings_is_refused_naming_the_flag(tmp_path, capsys):
    out = tmp_path / "mm.hdf5"
    rc, _, _, _ = _interrupt_after(out, 2, signal.SIGINT)
    assert rc == 130
    code = main(["record", "--task", "press_key", "--episodes", "9", "--out", str(out), "--quiet",
                 "--resume", "--noise", "low", "--seed", "3"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "--noise: journal 'none', now 'low'" in err and "--seed: journal 0, now 3" in err
    assert journal_path(out).is_dir()  # the refused resume touched nothing


def test_resume_without_a_journal_is_a_usage_error(tmp_path, capsys):
    out = tmp_path / "none.hdf5"
    assert (
        main(["record", "--task", "press_key", "--episodes", "2", "--out", str(out), "--quiet", "--resume"])
        == 2
    )
    assert "nothing to resume" in capsys.readouterr().err


def _limited(cmd: list[str], fsize: int) -> list[str]:
    """``cmd`` under RLIMIT_FSIZE with SIGXFSZ ignored: a write past ``fsize`` fails with EFBIG."""
    pre = (
        "import resource, signal, sys, os;"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN);"
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({fsize}, {fsize}));"
        "os.execv(sys.argv[1], sys.argv[1:])"
    )
    return [sys.executable, "-c", pre, *cmd]


def test_a_file_size_limit_is_one_error_line_with_no_temp_file(tmp_path):
    out = tmp_path / "full.hdf5"
    # each episode's journal file (~35 KB) fits; the assembled dataset (~150 KB per demo) does not
    p = subprocess.run(
        _limited(_record_cmd(out, 4), 300_000), capture_output=True, text=True, env=ENV, timeout=WAIT_S
    )
    assert p.returncode == 1, p.stderr
    err = p.stderr.strip().splitlines()
    assert err[-1].startswith(f"error: {out}: File too large (") and "MiB free on" in err[-1]
    assert "--resume" in err[-1] and "Traceback" not in p.stderr
    assert not out.exists() and _no_temp_files(tmp_path) == []
    assert sorted(p.name for p in journal_path(out).iterdir()) == [f"ep_{i:06d}.npz" for i in range(4)] + [
        "settings.json"
    ]
    # with room again the same command, resumed, finishes from the journal without recording anew
    done = subprocess.run(
        _record_cmd(out, 4, "--resume"), capture_output=True, text=True, env=ENV, timeout=WAIT_S
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1])["episodes_resumed"] == 4
    assert len(_demos(out)) == 4


@pytest.fixture
def tiny_tmpfs(tmp_path):
    """A real 1 MiB file system (root only; skipped elsewhere)."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.parametrize("episodes", [4, 12], ids=["assembly-full", "journal-full"])
def test_a_full_disk_is_one_error_line_naming_the_file_and_free_space(tiny_tmpfs, episodes):
    out = tiny_tmpfs / "cam.hdf5"
    cmd = _record_cmd(out, episodes, "--cameras", "agentview")
    p = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=WAIT_S)
    assert p.returncode == 1, p.stderr  # not 139: HDF5 crashing is the writer child's, not ours
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "No space left on device" in last and "MiB free on" in last
    assert str(out) in last and "Traceback" not in p.stderr
    assert not out.exists() and _no_temp_files(tiny_tmpfs) == []
    kept = EpisodeJournal(out).indices()
    assert kept and f"the {len(kept)} finished episode(s) are kept" in last


def test_a_lerobot_recording_is_kept_on_ctrl_c_and_replaced_whole_on_resume(tmp_path):
    from csp_core.formats.convert import open_dataset

    out = tmp_path / "lr"
    rc, s, err, _ = _interrupt_after(out, 2, signal.SIGINT, "--format", "lerobot")
    assert rc == 130, err
    kept = s["episodes_kept"]
    with open_dataset(out) as f:
        assert len(f) == kept
    p = subprocess.run(
        _record_cmd(out, kept + 1, "--format", "lerobot", "--resume"), capture_output=True, text=True, env=ENV
    )
    assert p.returncode == 0, p.stderr
    with open_dataset(out) as f:
        assert len(f) == kept + 1
    assert not journal_path(out).exists() and _no_temp_files(tmp_path) == []
