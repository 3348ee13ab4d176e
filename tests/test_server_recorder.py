"""``--record``: readable after kill -9, honest counts on a full disk and on a stop under load,
a disk budget that counts every recording in the folder (issue 23, finding 9)."""

import errno
import json
import logging
import os
import signal
import subprocess
import sys
import time

import grpc
import pytest
from support import FixtureConfig, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import make_observation, pb
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server.recorder import TOPICS, Recorder

mcap_reader = pytest.importorskip("mcap.reader")
mcap_exceptions = pytest.importorskip("mcap.exceptions")


class _Req:
    """Stands for an InferRequest: the recorder only keys on it (weakly)."""


def count_messages(path, topic=None):
    """Messages readable from ``path``, finished or not (a killed server's file has no summary)."""
    n = 0
    with open(path, "rb") as f:
        try:
            for _, channel, _ in mcap_reader.NonSeekingReader(f).iter_messages(log_time_order=False):
                n += topic is None or channel.topic == topic
        except (mcap_exceptions.EndOfFile, mcap_exceptions.McapError):
            pass  # a truncated tail: what came before it is still read
    return n


def obs(i):
    return pb.Observation(session_id="s", request_id=i, tick=i)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=16))
    return d


def test_a_killed_server_leaves_its_records_readable(bundle, tmp_path):
    rec = tmp_path / "rec"
    rec.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "csp_server.cli", "--bundle", str(bundle), "--json", "--grpc", "127.0.0.1:0",
         "--http", "off", "--openpi", "off", "--no-zenoh", "--warmup-iters", "1", "--record", str(rec)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        ready = json.loads(proc.stdout.readline())
        state, _ = sample_inputs(read_manifest(bundle))
        with grpc.insecure_channel(ready["grpc"].removeprefix("grpc://")) as ch:
            stub = pb_grpc.PolicyServiceStub(ch)
            for i in range(20):
                stub.Infer(make_observation(state, instruction="press the C key", request_id=i), timeout=5)
        (path,) = rec.glob("csp-*.mcap")
        end = time.monotonic() + 15
        while count_messages(path, TOPICS["observation"]) < 20 and time.monotonic() < end:
            time.sleep(0.1)  # flushed within --record's flush interval, while it runs
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert path.stat().st_size > 0
    assert count_messages(path, TOPICS["observation"]) == 20
    assert count_messages(path, TOPICS["action"]) == 20


class FullDisk:
    """A binary file whose writes fail like a full disk's once ``room`` bytes are written:
    ``OSError(ENOSPC)`` from ``write``, as Python's buffered files raise it."""

    def __init__(self, path, mode, room):
        self._f = open(path, mode)  # noqa: SIM115 - closed by close()
        self.room = room

    def write(self, data):
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(data)
        return self._f.write(data)

    def tell(self):
        return self._f.tell()

    def flush(self):
        self._f.flush()

    def close(self):
        self._f.close()


def test_a_full_disk_is_logged_and_counted(tmp_path, caplog):
    rec = Recorder(
        tmp_path, flush_s=0.0, opener=lambda p, m: FullDisk(p, m, room=4000), max_file_mb=1, max_total_mb=8
    )
    with caplog.at_level(logging.WARNING, logger="csp_server.recorder"):
        for i in range(300):
            rec.observed(_Req(), obs(i), "grpc")
            if i % 50 == 0:
                time.sleep(0.05)  # the writer gets through some before the disk fills
        rec.close()
    s = rec.summary()
    assert s["records"] == 300
    assert s["write_failed"] > 0 and s["messages"] > 0
    assert s["messages"] + s["dropped"] + s["write_failed"] == 300
    lines = [r.getMessage() for r in caplog.records if "writing failed" in r.getMessage()]
    assert lines and "No space left on device" in lines[0]
    assert len(lines) <= 2  # rate-limited, not one per record
    written = sum(count_messages(p, TOPICS["observation"]) for p in tmp_path.glob("csp-*.mcap"))
    assert written == s["messages"]  # what the summary calls written is on disk


class SlowDisk:
    def __init__(self, path, mode):
        self._f = open(path, mode)  # noqa: SIM115 - closed by close()

    def write(self, data):
        time.sleep(0.002)
        return self._f.write(data)

    def tell(self):
        return self._f.tell()

    def flush(self):
        self._f.flush()

    def close(self):
        self._f.close()


def test_stopping_under_load_counts_every_record(tmp_path):
    rec = Recorder(tmp_path, flush_s=0.0, opener=SlowDisk, queue_size=100_000)
    for i in range(3000):
        rec.observed(_Req(), obs(i), "grpc")
    rec.close(timeout=0.3)  # far less than 3000 slow flushes take
    rec.observed(_Req(), obs(9999), "grpc")  # after close: dropped, counted
    s = rec.summary()
    assert s["records"] == 3001 and s["dropped"] > 0
    assert s["messages"] + s["dropped"] + s["write_failed"] == 3001
    (path,) = tmp_path.glob("csp-*.mcap")
    assert count_messages(path, TOPICS["observation"]) == s["messages"]


def test_the_disk_budget_counts_earlier_servers_files(tmp_path):
    old = []
    for i in range(3):  # three earlier runs, 1 MiB each, oldest first
        p = tmp_path / f"csp-20200101-00000{i}-0000.mcap"
        p.write_bytes(b"\0" * (1 << 20))
        os.utime(p, (1_000_000 + i, 1_000_000 + i))
        old.append(p)
    (tmp_path / "notes.txt").write_bytes(b"\0" * (1 << 20))  # not a recording: left alone
    rec = Recorder(tmp_path, max_file_mb=1, max_total_mb=2)
    for i in range(10):
        rec.observed(_Req(), obs(i), "grpc")
    rec.close()
    left = sorted(tmp_path.glob("csp-*.mcap"))
    assert sum(p.stat().st_size for p in left) <= 2 << 20
    assert not old[0].exists() and not old[1].exists()  # the oldest went first
    assert any(p not in old for p in left)  # this server's own file is kept
    assert (tmp_path / "notes.txt").exists()


def test_the_file_being_written_is_never_deleted_for_the_budget(tmp_path):
    # another server in the same folder writes a newer file that alone fills the budget
    other = tmp_path / "csp-29990101-000000-0000.mcap"
    other.write_bytes(b"\0" * (2 << 20))
    os.utime(other, (4_000_000_000, 4_000_000_000))
    rec = Recorder(tmp_path, max_file_mb=1, max_total_mb=2, flush_s=0.0)
    for i in range(5):
        rec.observed(_Req(), obs(i), "grpc")
    rec.close()
    mine = [p for p in tmp_path.glob("csp-*.mcap") if p != other]
    assert len(mine) == 1 and count_messages(mine[0], TOPICS["observation"]) == 5
