"""A recorded episode says how many times the arm recovered by itself during it.

``csp-client --robot panda --record FILE``: each non-contact error that the arm recovers from
(libfranka's ``communication_constraints_violation``) is counted, and the recording's episode
attributes carry the count (``recoveries``) beside the sticky fault (``fault``, ``error``).
Here the whole command runs (``csp_client.cli.main``) on the library-free fake backend,
made by ``make_backend`` as ``--panda-backend fake`` makes it, only told which of its motions
fail. Two episodes with different counts, so a count that runs on across episodes or comes
from another counter is seen.
"""

from __future__ import annotations

import dataclasses
import json

import h5py
import numpy as np
import pytest

import csp_client.robots.panda as panda_pkg
from csp_client import cli
from csp_client.policies import fake_spec
from csp_client.robots.panda.fake import COMMUNICATION, FakePandaBackend
from csp_client.runner import run_client
from csp_client.transports.inprocess import InProcessLink

STEPS = 30
HZ = 20.0


def arm_spec():
    """The fake policy's spec without the mock robot's ``object`` key: what an arm observes."""
    spec = fake_spec(16, HZ)
    keep = tuple(f for f in spec.observation if f.key != "object")
    return dataclasses.replace(spec, observation=keep, coarse_available=False)


def still_policy(obs, tick, instruction=""):
    """The arm held where it is, the gripper open."""
    out = np.zeros((16, 7))
    out[:, 6] = -1.0
    return out


def _record(tmp_path, monkeypatch, capsys, fail_at):
    made: list[FakePandaBackend] = []

    def make_backend(kind, host, *, dynamics_factor=0.1, collision=None, allow_no_realtime=False):
        assert kind == "fake"  # what --panda-backend fake asks for, with failing motions
        be = FakePandaBackend(
            fail_at=fail_at, error=COMMUNICATION, dynamics_factor=dynamics_factor, follow=True
        )
        made.append(be)
        return be

    record = tmp_path / "run.hdf5"
    link = InProcessLink(still_policy, arm_spec())
    monkeypatch.setattr(cli, "run_client", lambda opts, **kw: run_client(opts, **kw, link=link))
    monkeypatch.setattr(panda_pkg, "make_backend", make_backend)  # the runner imports it per run
    argv = ["--robot", "panda", "--server", "fake://", "--panda-backend", "fake", "--episodes", "2",
            "--max-steps", str(STEPS), "--record", str(record), "--json"]  # fmt: skip
    code = cli.main(argv)
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    with h5py.File(record) as f:
        attrs = [dict(f["data"][f"demo_{i}"].attrs) for i in range(len(f["data"]))]
    return code, summary, attrs, made


def test_each_recorded_episode_carries_its_own_recoveries(tmp_path, monkeypatch, capsys):
    # motions are counted over the run: two fail in the first episode, one in the second
    code, summary, attrs, made = _record(tmp_path, monkeypatch, capsys, fail_at=(5, 12, STEPS + 8))
    assert code == 0 and len(made) == 1 and summary["episodes"] == 2
    assert [e["recoveries"] for e in summary["per_episode"]] == [2, 1]
    assert summary["arm_recoveries"] == 3
    assert len(attrs) == 2
    assert [a["recoveries"] for a in attrs] == [2, 1]
    assert [a["fault"] for a in attrs] == ["", ""] and [a["error"] for a in attrs] == ["", ""]
    assert all(a["steps"] == STEPS for a in attrs)


def test_an_episode_without_errors_records_none(tmp_path, monkeypatch, capsys):
    code, _summary, attrs, _ = _record(tmp_path, monkeypatch, capsys, fail_at=())
    assert code == 0 and [a["recoveries"] for a in attrs] == [0, 0]


@pytest.mark.parametrize("errors", [4])
def test_too_many_recoveries_end_the_episode_in_a_recorded_fault(tmp_path, monkeypatch, capsys, errors):
    """The fourth error within the window is a sticky ``recoveries`` fault: the recording says
    so, with the three recoveries before it, and the second episode never runs."""
    code, summary, attrs, _ = _record(tmp_path, monkeypatch, capsys, fail_at=range(3, 3 + 2 * errors, 2))
    assert code == 1 and summary["episodes"] == 1 and len(attrs) == 1
    assert attrs[0]["fault"] == "recoveries" and "4 errors within" in attrs[0]["error"]
    assert attrs[0]["recoveries"] == 3
