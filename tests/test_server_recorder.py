"""``--record``: readable after kill -9, honest counts on a full disk and on a stop under load,
a disk budget that counts every recording in the folder (issue 23, finding 9)."""

import errno
import json
import logging
import os
import signal
import struct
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
        except (mcap_exceptions.EndOfFile, mcap_exceptions.McapError, struct.error):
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
    lines = [r.getMessage() for r in caplog.records if r.name == "csp_server.recorder"]
    assert len(lines) == 1 and "stopped: No space left on device" in lines[0]  # once, not per record
    assert s["stopped"].startswith("No space left on device")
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


def test_a_full_disk_stops_recording_and_the_rest_is_counted_not_written(tmp_path, caplog):
    rooms = [100, 6000]  # the start's write probe, then the first file; then the disk stays full

    def opener(p, m):
        return FullDisk(p, m, room=rooms.pop(0) if rooms else 0)

    with caplog.at_level(logging.WARNING, logger="csp_server.recorder"):
        rec = Recorder(tmp_path, flush_s=0.0, opener=opener, max_file_mb=1, max_total_mb=8)
        for i in range(200):
            rec.observed(_Req(), obs(i), "grpc")
            if i % 20 == 0:
                time.sleep(0.02)
        deadline = time.monotonic() + 5
        while rec.recording and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not rec.recording
        before = rec.dropped
        rec.observed(_Req(), obs(999), "grpc")  # after the stop: counted as dropped at once, not queued
        assert rec.dropped == before + 1 and rec.stats().queued == 0
        rec.close()
    s = rec.summary()
    assert s["stopped"] and "No space left on device" in s["stopped"]
    assert s["records"] == 201 and s["messages"] + s["dropped"] + s["write_failed"] == 201
    assert s["dropped"] >= 1 and s["write_failed"] >= 1
    errors = [r for r in caplog.records if r.levelno == logging.ERROR]
    assert len(errors) == 1 and "recording into" in errors[0].getMessage()
    assert len(list(tmp_path.glob("csp-*.mcap"))) == 1  # no file after file on the full disk


def test_recording_refuses_to_start_on_a_read_only_folder_or_a_full_disk(tmp_path):
    from csp_server.recorder import RecorderError

    def read_only(p, m):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(p))

    with pytest.raises(RecorderError, match=r"--record .*: not writable \(Permission denied\)"):
        Recorder(tmp_path, opener=read_only)
    with pytest.raises(
        RecorderError,
        match=r"--record .*: cannot start recording: 50 MiB free, less than --record-min-free-mb 100",
    ):
        Recorder(tmp_path, min_free_mb=100, free_bytes=lambda d: 50 << 20)
    with pytest.raises(RecorderError, match="no such directory"):
        Recorder(tmp_path / "none")
    assert not list(tmp_path.iterdir())  # the probe file is gone, nothing was created
    Recorder(tmp_path, min_free_mb=100, free_bytes=lambda d: 100 << 20).close()  # exactly the margin: starts


def test_the_free_space_margin_mid_run_stops_with_a_finished_file(tmp_path):
    free = {"bytes": 500 << 20}
    rec = Recorder(tmp_path, flush_s=0.0, min_free_mb=100, free_bytes=lambda d: free["bytes"])
    for i in range(20):
        rec.observed(_Req(), obs(i), "grpc")
    deadline = time.monotonic() + 5
    while rec.messages < 20 and time.monotonic() < deadline:
        time.sleep(0.01)
    free["bytes"] = 99 << 20
    rec.observed(_Req(), obs(20), "grpc")
    while rec.recording and time.monotonic() < deadline:
        time.sleep(0.01)
    rec.observed(_Req(), obs(21), "grpc")
    rec.close()
    s = rec.summary()
    assert "99 MiB free, less than --record-min-free-mb 100" in s["stopped"]
    assert s["messages"] + s["dropped"] + s["write_failed"] == 22 and s["write_failed"] == 0
    (path,) = tmp_path.glob("csp-*.mcap")
    with open(path, "rb") as f:  # finished before the disk filled: a summary, any reader opens it
        summary = mcap_reader.make_reader(f).get_summary()
    assert summary is not None and summary.statistics.channel_message_counts
    assert count_messages(path, TOPICS["observation"]) == s["messages"]


def test_rotation_by_size_keeps_every_record_across_files(tmp_path):
    rec = Recorder(tmp_path, flush_s=0.0, max_file_mb=0.02, max_total_mb=64)
    big = [pb.Observation(session_id="s", request_id=i, instruction="x" * 300) for i in range(400)]
    for m in big:
        rec.observed(_Req(), m, "grpc")
        time.sleep(0.0005)
    rec.close()
    s = rec.summary()
    assert len(s["files"]) >= 3 and s["dropped"] == 0
    ids = []
    for p in sorted(tmp_path.glob("csp-*.mcap")):
        with open(p, "rb") as f:
            for _, ch, m in mcap_reader.make_reader(f).iter_messages():
                if ch.topic == TOPICS["observation"]:
                    ids.append(pb.Observation.FromString(m.data).request_id)
    assert ids == list(range(400)) and s["messages"] == 400


def test_rotation_by_time_starts_a_new_file_after_max_file_s(tmp_path):
    rec = Recorder(tmp_path, flush_s=0.0, max_file_s=0.1)
    for i in range(6):
        rec.observed(_Req(), obs(i), "grpc")
        time.sleep(0.06)
    rec.close()
    files = sorted(tmp_path.glob("csp-*.mcap"))
    assert len(files) >= 2
    assert sum(count_messages(p, TOPICS["observation"]) for p in files) == 6 == rec.summary()["messages"]
