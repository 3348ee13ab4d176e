"""Re-send recorded server traffic (``csp-server --record``) and compare the new actions.

Regression testing of a new bundle against real traffic: every recorded observation goes
to ``--server`` again, in recorded order and with its recorded session, through gRPC
``Infer`` (the final chunk); with ``--compare`` the reply is set against the recorded
FINAL chunk of the same observation (paired by the MCAP ``sequence`` number, see
:mod:`csp_server.recorder`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.cli import CliError, UsageError
from csp_data.mcap_read import iter_messages

__all__ = ["Record", "read_recording", "replay"]

TOPIC_OBS = "/csp/observation"
TOPIC_ACTION = "/csp/action"
TOPIC_ERROR = "/csp/error"
TOPIC_SPEC = "/csp/spec"


@dataclass
class Record:
    """One recorded observation and what the server answered."""

    seq: int
    log_time_ns: int
    observation: Any  # csp.v1.Observation
    chunks: list[Any] = field(default_factory=list)  # csp.v1.ActionChunk (COARSE, FINAL)
    errors: list[Any] = field(default_factory=list)  # csp.v1.Error

    @property
    def final(self) -> Any | None:
        from csp_protos.codec import pb

        for c in reversed(self.chunks):
            if c.stage == pb.FINAL:
                return c
        return None


TOPIC_CAMERA = "/csp/camera/"  # + key: foxglove.CompressedImage / RawImage, same sequence as its observation


def _image_from_foxglove(schema_name: str, m: Any) -> Any:
    """A recorded camera frame back as the csp.v1 Image the robot sent."""
    from csp_protos.codec import pb

    if schema_name == "foxglove.CompressedImage":
        enc = pb.Image.PNG if m.format == "png" else pb.Image.JPEG
        return pb.Image(encoding=enc, data=m.data)
    channels = {"mono8": 1, "rgb8": 3, "rgba8": 4}.get(m.encoding, m.step // max(1, m.width))
    return pb.Image(encoding=pb.Image.RAW, data=m.data, height=m.height, width=m.width, channels=channels)


def _messages(path: Path) -> Iterator[tuple[str, int, int, Any]]:
    from google.protobuf.message import DecodeError
    from mcap.exceptions import McapError
    from mcap_protobuf.decoder import DecoderFactory

    from csp_protos.codec import pb

    # parsed with our own csp.v1 classes (the embedded schemas are the same .proto); the
    # Foxglove images with the schema the file carries
    classes = {f"csp.v1.{n}": getattr(pb, n) for n in ("Observation", "ActionChunk", "Error", "PolicySpec")}
    images = ("foxglove.CompressedImage", "foxglove.RawImage")
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    try:
        with open(path, "rb") as f:
            for schema, channel, message in iter_messages(f):
                name = schema.name if schema is not None else ""
                if name in images and channel.topic.startswith(TOPIC_CAMERA):
                    if schema.id not in decoders:
                        decoders[schema.id] = factory.decoder_for(channel.message_encoding, schema)
                    decode = decoders[schema.id]
                    if decode is None:  # not protobuf-encoded: not a frame this reader wrote
                        continue
                    frame = _image_from_foxglove(name, decode(message.data))
                    yield channel.topic, message.sequence, message.log_time, frame
                    continue
                cls = classes.get(name)
                if cls is None:
                    continue
                yield channel.topic, message.sequence, message.log_time, cls.FromString(message.data)
    except (McapError, DecodeError, OSError, ValueError, EOFError) as exc:
        raise CliError(f"{path}: not a readable MCAP recording ({exc})") from None


def read_recording(paths: Sequence[str | os.PathLike[str]]) -> tuple[list[Record], list[Any]]:
    """The observations of one or more recording files (their order), and the specs seen;
    camera frames recorded on their own topics are put back into their observations."""
    records: dict[int, Record] = {}
    specs: list[Any] = []
    order: list[int] = []
    for p in paths:
        path = Path(p)
        if not path.is_file():
            raise CliError(f"{path}: no such recording")
        for topic, seq, t, msg in _messages(path):
            if topic == TOPIC_SPEC:
                specs.append(msg)
            elif topic == TOPIC_OBS:
                if seq not in records:
                    order.append(seq)
                    records[seq] = Record(seq, t, msg)
                else:  # the refused-observation record comes with its error on the same sequence
                    records[seq].observation = msg
            elif topic.startswith(TOPIC_CAMERA) and seq in records:
                records[seq].observation.images[topic.removeprefix(TOPIC_CAMERA)].CopyFrom(msg)
            elif topic == TOPIC_ACTION and seq in records:
                records[seq].chunks.append(msg)
            elif topic == TOPIC_ERROR and seq in records:
                records[seq].errors.append(msg)
    out = sorted((records[s] for s in order), key=lambda r: (r.log_time_ns, r.seq))
    return out, specs


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def replay(
    paths: Sequence[str | os.PathLike[str]],
    server: str,
    *,
    compare: bool = False,
    token: str | None = None,
    limit: int | None = None,
    tolerance: float = 1e-4,
    timeout_s: float = 10.0,
) -> dict[str, Any]:
    """Send every recorded observation to ``server`` (``grpc://HOST:PORT``); a summary."""
    import grpc

    from csp_core.hostport import parse_hostport
    from csp_protos.codec import from_tensor, pb
    from csp_protos.v1 import policy_pb2_grpc as pb_grpc

    if not server.startswith("grpc://"):
        raise UsageError(f"--server {server!r}: replay speaks gRPC, give grpc://HOST:PORT")
    try:
        host, port = parse_hostport(server.removeprefix("grpc://"), "--server")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    records, _ = read_recording(paths)
    if limit is not None:
        records = records[:limit]
    if not records:
        raise CliError(f"{', '.join(map(str, paths))}: no observations recorded")
    metadata = [("authorization", f"Bearer {token}")] if token else None
    channel = grpc.insecure_channel(f"{host}:{port}", options=[("grpc.max_receive_message_length", 64 << 20)])
    stub = pb_grpc.PolicyServiceStub(channel)
    try:
        spec = stub.GetSpec(pb.GetSpecRequest(), timeout=timeout_s, metadata=metadata)
    except grpc.RpcError as exc:
        channel.close()
        raise CliError(f"{server}: cannot reach the server ({exc.code().name}: {exc.details()})") from None
    lat: list[float] = []
    max_abs: list[float] = []
    sq_sum: np.ndarray | None = None
    abs_sum: np.ndarray | None = None
    n_actions = 0
    within = 0
    compared = 0
    sent = 0
    errors_new: dict[str, int] = {}
    errors_same = 0
    errors_changed = 0
    shape_mismatch = 0
    recorded_versions: set[str] = set()
    worst: dict[str, Any] | None = None
    try:
        for rec in records:
            msg = pb.Observation()
            msg.CopyFrom(rec.observation)
            msg.coarse_first = False
            msg.timeout_ms = 0
            t0 = time.perf_counter()
            try:
                reply = stub.Infer(msg, timeout=timeout_s, metadata=metadata)
                err_code = None
            except grpc.RpcError as exc:
                if exc.code() in (grpc.StatusCode.UNAVAILABLE,) and "connect" in str(exc.details()).lower():
                    raise CliError(f"{server}: connection lost ({exc.details()})") from None
                reply, err_code = None, exc.code().name
            lat.append((time.perf_counter() - t0) * 1000.0)
            sent += 1
            old_final = rec.final
            if old_final is not None:
                recorded_versions.add(old_final.model_version)
            if err_code is not None:
                if rec.errors and rec.errors[-1].code == err_code:
                    errors_same += 1
                else:
                    errors_new[err_code] = errors_new.get(err_code, 0) + 1
                continue
            if rec.errors and old_final is None:
                errors_changed += 1  # it failed when recorded and succeeds now
                continue
            if not compare or old_final is None:
                continue
            new = from_tensor(reply.actions, "actions").astype(np.float64)
            old = from_tensor(old_final.actions, "actions").astype(np.float64)
            if new.shape != old.shape:
                shape_mismatch += 1
                continue
            d = new - old
            m = float(np.abs(d).max()) if d.size else 0.0
            max_abs.append(m)
            sq, ab = (d**2).sum(axis=0), np.abs(d).sum(axis=0)
            sq_sum = sq if sq_sum is None else sq_sum + sq
            abs_sum = ab if abs_sum is None else abs_sum + ab
            n_actions += d.shape[0]
            compared += 1
            within += m <= tolerance
            if worst is None or m > worst["max_abs"]:
                worst = {
                    "seq": rec.seq,
                    "session_id": rec.observation.session_id,
                    "tick": rec.observation.tick,
                    "max_abs": m,
                }
    finally:
        channel.close()
    out: dict[str, Any] = {
        "files": [str(p) for p in paths],
        "server": server,
        "observations": len(records),
        "sent": sent,
        "model_version_recorded": sorted(v for v in recorded_versions if v),
        "model_version_now": spec.model_version,
        "latency_ms_p50": _pct(lat, 50),
        "latency_ms_p99": _pct(lat, 99),
        "errors_new": errors_new,
        "errors_same": errors_same,
        "errors_fixed": errors_changed,
    }
    if compare:
        rmse = np.sqrt(sq_sum / n_actions).tolist() if sq_sum is not None else []
        mae = (abs_sum / n_actions).tolist() if abs_sum is not None else []
        out.update(
            {
                "compared": compared,
                "shape_mismatch": shape_mismatch,
                "tolerance": tolerance,
                "within_tolerance": within,
                "max_abs": max(max_abs) if max_abs else None,
                "max_abs_p50": _pct(max_abs, 50),
                "max_abs_p99": _pct(max_abs, 99),
                "rmse_per_dim": rmse,
                "mean_abs_per_dim": mae,
                "action_names": list(spec.action_names),
                "worst": worst,
            }
        )
    return out
