"""One real SIGINT while homing stops it (issue 22 finding 4), through the CLI's own signal handling.

The other homing tests set the run's stop event (what the CLI's first SIGINT sets); this one
sends the signal itself: ``csp-client`` (its ``main``, on the fake arms of
``panda_sigint_child.py``) homes slowly, the test sends ``SIGINT`` once, and the client must
stop the homing (the arm stands short of home), send no motion after it but stops (franky:
the homing's ``JointStopMotion``, then the loop's zero-velocity stops), start no episode, and
exit 130.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_client_panda_contact import FAR_HOME

CHILD = Path(__file__).resolve().parent / "panda_sigint_child.py"


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["franky", "panda_py"])
def test_one_sigint_while_homing_stops_it_and_the_client_exits_130(kind, tmp_path):
    out = tmp_path / "arm.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, str(CHILD), kind, str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = proc.stdout.readline()  # HOMING, once the fake arm has its homing motion
        assert line.strip() == "HOMING", (line, proc.stderr.read() if proc.poll() is not None else "")
        time.sleep(0.5)  # well into a homing of several seconds
        t_signal = time.monotonic()  # CLOCK_MONOTONIC: the child's fake logs on the same clock
        os.kill(proc.pid, signal.SIGINT)  # once
        stdout, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err[-2000:]
    seen = json.loads(out.read_text())
    after = [e for e in seen["log"] if e[0] > t_signal]
    if kind == "franky":
        moves = [what for _, event, what in after if event == "move"]
        assert moves[:1] == ["JointStopMotion"], after  # the homing's stop first
        assert all(m.endswith("StopMotion") for m in moves), after  # then only stops, nothing moving
        assert "CartesianVelocityMotion" not in seen["motions"]  # no episode motion ever
    else:
        assert not [e for e in after if e[1] == "start_controller"], after
        assert seen["controllers"] == ["RecordingJointPosition"]  # the homing's; no episode's
    q_end, q_later = np.asarray(seen["q_end"]), np.asarray(seen["q_later"])
    assert float(np.max(np.abs(q_end - np.asarray(FAR_HOME)))) > 0.05  # stopped short of home
    np.testing.assert_allclose(q_later, q_end, atol=1e-3)  # and it stands there
    summary = json.loads(stdout.strip().splitlines()[-1])  # --json: the run is still summarised
    assert summary["interrupted"] is True and summary["episodes"] == 0, summary  # none ran
