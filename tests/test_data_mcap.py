"""csp-server --record: every observation and reply as MCAP with the csp.v1 schemas, read
back; rotation and the disk budget; drops instead of waits; csp-data replay --compare."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import grpc
import numpy as np
import pytest
from support import FixtureConfig, ServerThread, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_core.contract import Stage
from csp_data.cli import main as data_main
from csp_data.replay import read_recording, replay
from csp_protos.codec import from_tensor, make_observation, pb
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server.config import ServerConfig
from csp_server.recorder import CAMERA_TOPIC, TOPICS, Recorder

mcap_reader = pytest.importorskip("mcap.reader")


def _chunk(stage="FINAL", k=4, a=3, v=0.5):
    return SimpleNamespace(
        stage=Stage[stage], actions=np.full((k, a), v, np.float32), coeff_low=None, coeff_high=None,
        queue_ms=0.1, infer_ms=1.0, total_ms=1.2, batch_size=1, model_version=None,
    )  # fmt: skip


class _Req:  # stands in for csp_server.engine.InferRequest (weak-referenceable, hashable)
    pass


def _obs(session="", tick=0, instruction="go"):
    m = pb.Observation(session_id=session, tick=tick, instruction=instruction)
    m.state["q"].CopyFrom(pb.Tensor(dtype=pb.FLOAT32, shape=[2], data=np.zeros(2, np.float32).tobytes()))
    return m


def test_recorder_writes_readable_mcap_with_csp_schemas(tmp_path):
    spec = pb.PolicySpec(method="csp", chunk=4, action_dim=3, model_version="m-1")
    rec = Recorder(tmp_path, spec=spec, info={"bundle": "b", "model_version": "m-1"}, image_keys={"cam"})
    r1, r2, r3 = _Req(), _Req(), _Req()
    rec.observed(r1, _obs("", 5), "grpc_stream", default_session="peer-1")
    rec.replied(r1, _chunk("COARSE", v=0.25), "m-1")
    rec.replied(r1, _chunk("FINAL"), "m-1")
    rec.observed_mapping(
        r2, {"q": np.ones(2, np.float32), "cam": np.zeros((4, 4, 3), np.uint8)}, "pi", "go", "openpi"
    )
    rec.failed(r2, SimpleNamespace(code="DEADLINE_EXCEEDED", field="", __str__=lambda s: "late"))
    rec.refused(_obs("s2", 1), SimpleNamespace(code="INVALID_ARGUMENT", field="state.q"), "")
    rec.observed(r3, _obs("s3", 2), "zenoh")
    rec.close()
    assert rec.summary()["messages"] == 8 and rec.dropped == 0
    (path,) = rec.files
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        schemas = {s.name for s in summary.schemas.values()}
        assert schemas == {
            "csp.v1.PolicySpec", "csp.v1.Observation", "csp.v1.ActionChunk", "csp.v1.Error",
            "foxglove.RawImage", "csp.plot.Observation", "csp.plot.ActionChunk",
        }  # fmt: skip
        assert {s.encoding for s in summary.schemas.values()} == {"protobuf", "jsonschema"}
        assert {c.topic for c in summary.channels.values()} == {*TOPICS.values(), CAMERA_TOPIC + "cam"}
        meta = list(reader.iter_metadata())
        assert meta[0].name == "csp" and meta[0].metadata["model_version"] == "m-1"
    records, specs = read_recording([path])
    assert specs[0].model_version == "m-1"
    rr_chunk = pytest.importorskip("rerun.chunk")  # Rerun opens it with its protobuf decoder
    entities = {str(c.entity_path) for c in rr_chunk.McapReader(str(path)).stream().to_chunks()}
    assert {"/csp/observation", "/csp/action", "/csp/error", "/csp/spec"} <= entities
    assert [r.observation.session_id for r in records] == [
        "peer-1",
        "pi",
        "s2",
        "s3",
    ]  # default session filled
    first = records[0]
    assert [c.stage for c in first.chunks] == [pb.COARSE, pb.FINAL] and first.final.model_version == "m-1"
    assert np.allclose(
        from_tensor(first.final.actions, "a"), 0.5
    ) and first.final.timings.total_ms == pytest.approx(1.2)
    assert (
        records[1].observation.images["cam"].encoding == pb.Image.RAW and "q" in records[1].observation.state
    )
    assert records[1].errors[0].code == "DEADLINE_EXCEEDED"
    assert records[2].errors[0].field == "state.q" and records[2].errors[0].session_id == "s2"
    assert records[3].chunks == [] and records[3].observation.tick == 2


def test_rotation_and_disk_budget(tmp_path):
    rec = Recorder(tmp_path, max_file_mb=0.02, max_total_mb=0.05)  # 20 KiB files, 50 KiB in all
    big = _obs("s")
    big.images["cam"].CopyFrom(
        pb.Image(
            encoding=pb.Image.RAW, data=np.random.default_rng(0).bytes(6000), height=1, width=2000, channels=3
        )
    )
    for _ in range(60):
        r = _Req()
        rec.observed(r, big, "grpc")
        rec.replied(r, _chunk(), "m")
    rec.close()
    s = rec.summary()
    assert s["deleted_files"] > 0 and len(s["files"]) >= 2
    assert s["bytes"] <= 0.05 * (1 << 20) + 0.03 * (1 << 20)  # the budget, plus the file being written
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(s["files"])  # the oldest went; the newest are kept
    records, _ = read_recording(sorted(tmp_path.iterdir()))
    assert records and all(r.final is not None for r in records)


def test_full_queue_drops_instead_of_waiting(tmp_path, monkeypatch):
    rec = Recorder(tmp_path, queue_size=10)
    gate = threading.Event()
    real = rec._write
    monkeypatch.setattr(rec, "_write", lambda item: (gate.wait(5), real(item)))
    t0 = time.perf_counter()
    for _ in range(200):
        rec.observed(_Req(), _obs("s"), "grpc")
    per_call_us = (time.perf_counter() - t0) / 200 * 1e6
    gate.set()
    rec.close()
    assert rec.dropped >= 180 and rec.messages + rec.dropped == 200
    assert per_call_us < 200  # an append, not a write


# -- end to end: a real server records, replay compares --------------------------------------------
@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=32))
    return d


@pytest.fixture(scope="module")
def recorded(bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    cfg = ServerConfig.of(bundle=str(bundle), grpc="127.0.0.1:0", http="off", openpi="off", no_zenoh=True,
                          warmup_iters=1, grace_s=5, global_threadpool=False)  # fmt: skip
    with ServerThread(cfg) as srv:
        svc = srv.app.service
        svc.recorder = rec = Recorder(
            out, spec=svc.spec, info={"model_version": svc.engine.manifest.model_version}
        )
        url = srv.endpoints["grpc"]
        channel = grpc.insecure_channel(url.removeprefix("grpc://"))
        stub = pb_grpc.PolicyServiceStub(channel)
        state, images = sample_inputs(read_manifest(bundle))
        for i in range(6):
            s = {k: v + 0.1 * i for k, v in state.items()}
            stub.Infer(
                make_observation(s, images, instruction="press the C key", session_id="robot-a", tick=i)
            )
        # the stream's first observation names the instruction, the next rely on the session
        reqs = [
            make_observation(
                state, images, tick=i, coarse_first=True, instruction="press the G key" if i == 0 else ""
            )
            for i in range(3)
        ]
        replies = list(stub.StreamInfer(iter(reqs)))
        assert len(replies) == 6  # COARSE then FINAL for each
        bad = make_observation(state, images, instruction="press the C key", session_id="robot-a", tick=9)
        del bad.state["robot0_eef_pos"]
        with pytest.raises(grpc.RpcError):
            stub.Infer(bad)
        rec.close()
        svc.recorder = None
        yield out, rec, url, srv
        channel.close()


def test_server_records_every_observation_and_reply(recorded):
    out, _, _, _ = recorded
    records, specs = read_recording(sorted(out.glob("*.mcap")))
    assert len(records) == 6 + 3 + 1 and specs
    unary, stream, bad = records[:6], records[6:9], records[9]
    assert all(r.observation.session_id == "robot-a" and len(r.chunks) == 1 for r in unary)
    assert all(len(r.chunks) == 2 and r.chunks[0].stage == pb.COARSE for r in stream)
    assert len({r.observation.session_id for r in stream}) == 1 and stream[
        0
    ].observation.session_id.startswith("ipv")
    assert bad.errors[0].code == "INVALID_ARGUMENT" and bad.chunks == []
    assert all(r.final.model_version == "fixture-1" and r.final.timings.infer_ms > 0 for r in unary)


def test_replay_same_model_matches(recorded):
    out, _, url, _ = recorded
    s = replay(sorted(out.glob("*.mcap")), url, compare=True)
    assert s["sent"] == 10 and s["compared"] == 9 and s["max_abs"] < 1e-4
    assert s["within_tolerance"] == 9 and s["errors_same"] == 1 and s["errors_new"] == {}
    assert s["model_version_recorded"] == ["fixture-1"] == [s["model_version_now"]]
    assert len(s["rmse_per_dim"]) == 7


def test_replay_reports_a_different_model(recorded, bundle, tmp_path, capsys):
    out, _, _, _ = recorded
    other = tmp_path / "other"
    build_bundle(other, FixtureConfig(hidden=32, seed=7, model_version="fixture-2"))
    cfg = ServerConfig.of(bundle=str(other), grpc="127.0.0.1:0", http="off", openpi="off", no_zenoh=True,
                          warmup_iters=1, grace_s=5, global_threadpool=False)  # fmt: skip
    with ServerThread(cfg) as srv:
        files = [str(p) for p in sorted(out.glob("*.mcap"))]
        code = data_main(["replay", *files, "--server", srv.endpoints["grpc"], "--compare", "--json"])
    assert code == 0
    import json

    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["model_version_now"] == "fixture-2" and s["max_abs"] > 1e-3 and s["within_tolerance"] < 9
    assert s["worst"]["max_abs"] == s["max_abs"]


def test_replay_errors(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not mcap")
    assert data_main(["replay", str(bad), "--server", "grpc://127.0.0.1:1"]) == 1
    assert "not a readable MCAP recording" in capsys.readouterr().err
    assert data_main(["replay", str(bad), "--server", "zenoh://tcp/127.0.0.1:7447"]) == 2
    assert data_main(["replay", str(tmp_path / "none.mcap"), "--server", "grpc://127.0.0.1:1"]) == 1


def test_server_cli_record_flags(tmp_path):
    from csp_server.config import load_config

    cfg = load_config({"bundle": "b", "record": str(tmp_path), "record_max_file_mb": 8}, {})
    rec = cfg.record
    assert rec.directory == str(tmp_path) and rec.max_file_mb == 8 and rec.max_total_mb == 4096
    from csp_core.cli import UsageError

    with pytest.raises(UsageError, match=r"--record .*: no such directory"):
        load_config({"bundle": "b", "record": str(tmp_path / "none")}, {})
    with pytest.raises(UsageError, match="--record-max-file-mb"):
        load_config(
            {"bundle": "b", "record": str(tmp_path), "record_max_file_mb": 10, "record_max_total_mb": 5}, {}
        )
    cfg = load_config({"bundle": "b"}, {"CSP_SERVER_RECORD": str(tmp_path)})
    assert cfg.record.directory == str(tmp_path)


def _camera_obs(tick, data=b"\xff\xd8\xff\xe0jpeg-bytes"):
    m = _obs("s", tick)
    m.images["cam"].CopyFrom(pb.Image(encoding=pb.Image.JPEG, data=data))
    m.images["other"].CopyFrom(pb.Image(encoding=pb.Image.PNG, data=b"png"))  # not in the spec
    return m


def test_camera_frames_are_foxglove_images_and_numbers_are_plottable(tmp_path):
    import json

    from mcap_protobuf.decoder import DecoderFactory

    rec = Recorder(tmp_path, image_keys={"cam"})
    r = _Req()
    rec.observed(r, _camera_obs(1), "grpc")
    rec.replied(r, _chunk("FINAL", v=0.5), "m")
    rec.close()
    (path,) = rec.files
    got: dict[str, list] = {}
    factory = DecoderFactory()
    with open(path, "rb") as f:
        for schema, ch, m in mcap_reader.make_reader(f).iter_messages():
            if ch.message_encoding == "json":
                got.setdefault(ch.topic, []).append((schema.name, json.loads(m.data)))
            else:  # decoded from the schema the file carries, not from our classes
                got.setdefault(ch.topic, []).append(
                    (schema.name, factory.decoder_for("protobuf", schema)(m.data))
                )
    ((name, img),) = got[CAMERA_TOPIC + "cam"]
    assert name == "foxglove.CompressedImage"
    assert img.format == "jpeg" and img.data.startswith(b"\xff\xd8") and img.frame_id == "cam"
    assert img.timestamp.seconds > 1_600_000_000
    assert CAMERA_TOPIC + "other" not in got  # a client's key never becomes a topic
    ((_, o),) = got[TOPICS["observation"]]
    assert "cam" not in o.images and "other" in o.images  # each spec frame kept once
    ((_, plot_obs),) = got[TOPICS["plot_observation"]]
    assert plot_obs["state"]["q"] == [0.0, 0.0] and plot_obs["tick"] == 1
    ((_, plot_act),) = got[TOPICS["plot_action"]]
    assert plot_act["first_action"] == [0.5, 0.5, 0.5] and len(plot_act["steps"]) == 4
    assert plot_act["total_ms"] == pytest.approx(1.2)
    records, _ = read_recording([path])  # replay puts the frame back where the robot sent it
    img = records[0].observation.images["cam"]
    assert img.encoding == pb.Image.JPEG and img.data == b"\xff\xd8\xff\xe0jpeg-bytes"


def _killed_copy(tmp_path, n=12):
    """A recording as a killed server leaves it: the flushed chunks, no summary, and half a
    record at the end."""
    (tmp_path / "run").mkdir()
    rec = Recorder(tmp_path / "run", flush_s=0.0, image_keys={"cam"})
    for i in range(n):
        r = _Req()
        rec.observed(r, _camera_obs(i), "grpc")
        rec.replied(r, _chunk("FINAL"), "m")
    deadline = time.monotonic() + 5
    while rec.messages < 2 * n and time.monotonic() < deadline:
        time.sleep(0.01)
    (path,) = rec.files
    running = path.read_bytes()
    rec.close()
    finished = path.read_bytes()
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(running + finished[len(running) : len(running) + 21])
    return killed


def test_replay_and_view_read_a_killed_servers_file(tmp_path, capsys):
    killed = _killed_copy(tmp_path)
    import struct

    from mcap.exceptions import McapError

    with open(killed, "rb") as f, pytest.raises((McapError, struct.error)):
        mcap_reader.make_reader(f).get_summary()  # what the seeking reader does with it
    records, _ = read_recording([killed])
    assert len(records) == 12 and all(r.final is not None for r in records)
    assert all(r.observation.images["cam"].data.startswith(b"\xff\xd8") for r in records)
    from csp_data.view import view

    rr_chunk = pytest.importorskip("rerun.chunk")
    out = view(killed, str(tmp_path / "k.rrd"))
    assert out["recovered_messages"] >= 12 * 2
    entities = {str(c.entity_path) for c in rr_chunk.RrdReader(str(tmp_path / "k.rrd")).stream().to_chunks()}
    assert {"/csp/observation", "/csp/action", CAMERA_TOPIC + "cam"} <= entities


def test_the_foxglove_types_have_the_published_field_numbers():
    """github.com/foxglove/schemas schemas/proto/foxglove/{CompressedImage,RawImage}.proto:
    tools with the published classes (foxglove-schemas-protobuf) read our frames."""
    from csp_server.foxglove import CompressedImage, RawImage

    def numbers(cls):
        return {f.name: f.number for f in cls.DESCRIPTOR.fields}

    assert CompressedImage.DESCRIPTOR.full_name == "foxglove.CompressedImage"
    assert numbers(CompressedImage) == {"timestamp": 1, "frame_id": 4, "data": 2, "format": 3}
    assert numbers(RawImage) == {
        "timestamp": 1, "frame_id": 7, "width": 2, "height": 3, "encoding": 4, "step": 5, "data": 6,
    }  # fmt: skip
    assert (
        RawImage.DESCRIPTOR.fields_by_name["width"].type
        == RawImage.DESCRIPTOR.fields_by_name["width"].TYPE_FIXED32
    )
