"""Foxglove's own message types for what a recording shows: camera frames and plottable numbers.

Foxglove opens the ``csp.v1`` records of a recording, but their tensors are raw bytes (nothing
to plot) and their images are not image messages. So :mod:`csp_server.recorder` also writes
each camera frame as ``foxglove.CompressedImage`` (JPEG/PNG as sent) or ``foxglove.RawImage``
(RAW and openpi arrays), and each observation's state and each chunk as a JSON message whose
numbers are arrays of floats (JSON schema encoding), which Foxglove's Plot panel reads by path
(``/csp/plot/action.first_action[0]``).

The two protobuf types are built here from their published field numbers
(github.com/foxglove/schemas, ``schemas/proto/foxglove/{CompressedImage,RawImage}.proto``) in a
private descriptor pool, so no extra package is needed and nothing clashes with
``foxglove-schemas-protobuf`` if a process imports it too.
"""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

__all__ = ["ACTION_PLOT_SCHEMA", "OBSERVATION_PLOT_SCHEMA", "CompressedImage", "RawImage", "timestamp"]

_F = descriptor_pb2.FieldDescriptorProto


def _file() -> descriptor_pb2.FileDescriptorProto:
    f = descriptor_pb2.FileDescriptorProto(
        name="foxglove/images.proto",
        package="foxglove",
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )
    ts = dict(type=_F.TYPE_MESSAGE, type_name=".google.protobuf.Timestamp", label=_F.LABEL_OPTIONAL)
    opt = _F.LABEL_OPTIONAL
    c = f.message_type.add(name="CompressedImage")
    c.field.add(name="timestamp", number=1, **ts)
    c.field.add(name="frame_id", number=4, type=_F.TYPE_STRING, label=opt)
    c.field.add(name="data", number=2, type=_F.TYPE_BYTES, label=opt)
    c.field.add(name="format", number=3, type=_F.TYPE_STRING, label=opt)
    r = f.message_type.add(name="RawImage")
    r.field.add(name="timestamp", number=1, **ts)
    r.field.add(name="frame_id", number=7, type=_F.TYPE_STRING, label=opt)
    r.field.add(name="width", number=2, type=_F.TYPE_FIXED32, label=opt)
    r.field.add(name="height", number=3, type=_F.TYPE_FIXED32, label=opt)
    r.field.add(name="encoding", number=4, type=_F.TYPE_STRING, label=opt)
    r.field.add(name="step", number=5, type=_F.TYPE_FIXED32, label=opt)
    r.field.add(name="data", number=6, type=_F.TYPE_BYTES, label=opt)
    return f


_pool = descriptor_pool.DescriptorPool()
_ts_file = descriptor_pb2.FileDescriptorProto()
timestamp_pb2.DESCRIPTOR.CopyToProto(_ts_file)
_pool.Add(_ts_file)
_pool.Add(_file())
CompressedImage: Any = message_factory.GetMessageClass(
    _pool.FindMessageTypeByName("foxglove.CompressedImage")
)
RawImage: Any = message_factory.GetMessageClass(_pool.FindMessageTypeByName("foxglove.RawImage"))


def timestamp(msg: Any, t_ns: int) -> None:
    """Set ``msg.timestamp`` (a google.protobuf.Timestamp) from Unix nanoseconds."""
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)


_NUMBERS = {"type": "array", "items": {"type": "number"}}
OBSERVATION_PLOT_SCHEMA: dict[str, Any] = {
    "title": "csp.plot.Observation",
    "description": "An observation's low-dim state as float arrays (csp-server --record)",
    "type": "object",
    "properties": {
        "session_id": {"type": "string"},
        "request_id": {"type": "integer"},
        "tick": {"type": "integer"},
        "state": {"type": "object", "additionalProperties": _NUMBERS},
    },
}
ACTION_PLOT_SCHEMA: dict[str, Any] = {
    "title": "csp.plot.ActionChunk",
    "description": "A chunk sent back: the action applied first, every step, and the timings",
    "type": "object",
    "properties": {
        "stage": {"type": "string"},
        "first_action": _NUMBERS,
        "steps": {"type": "array", "items": {"type": "object", "properties": {"action": _NUMBERS}}},
        "queue_ms": {"type": "number"},
        "infer_ms": {"type": "number"},
        "total_ms": {"type": "number"},
        "batch_size": {"type": "integer"},
    },
}
