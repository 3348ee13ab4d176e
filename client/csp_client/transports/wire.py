"""Glue between the client's dataclasses and ``csp.v1`` messages, through the one codec.

All tensor and image (de)serialisation is :mod:`csp_protos.codec` (shared with the
server); this module only maps fields: spec -> :class:`PolicySpec`, an observation dict ->
``Observation`` (cast to the dtypes the spec asks for, images encoded as configured),
``ActionChunk`` / ``Error`` -> :class:`Chunk` / :class:`ReplyError`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from csp_protos.codec import decode_chunk, dtype_from_proto, make_observation, pb

from ..messages import Chunk, ObsField, PolicySpec, ReplyError, Stage
from ..transport import Request

__all__ = ["chunk_from_proto", "encode_request", "error_from_proto", "spec_from_proto"]


def spec_from_proto(msg: pb.PolicySpec) -> PolicySpec:
    fields = tuple(
        ObsField(
            key=f.key,
            shape=tuple(int(s) for s in f.shape),
            dtype=dtype_from_proto(f.dtype, f.key).name,
            is_image=bool(f.is_image),
        )
        for f in msg.observation
    )
    return PolicySpec(
        chunk=int(msg.chunk),
        control_hz=float(msg.control_hz),
        action_dim=int(msg.action_dim),
        split=int(msg.split),
        spectral_dims=tuple(int(d) for d in msg.spectral_dims),
        gripper_dims=tuple(int(d) for d in msg.gripper_dims),
        observation=fields,
        instructions=tuple(msg.instructions),
        method=msg.method,
        model_version=msg.model_version,
        coarse_available=bool(msg.coarse_available),
        max_batch=int(msg.max_batch),
    )


def encode_request(
    req: Request, spec: PolicySpec, session_id: str, *, image_encoding: str = "jpeg"
) -> pb.Observation:
    """One request -> ``Observation`` with exactly the spec's keys, in the spec's dtypes."""
    state: dict[str, np.ndarray] = {}
    images: dict[str, np.ndarray] = {}
    obs: Mapping[str, np.ndarray] = req.obs
    for f in spec.observation:
        value = obs.get(f.key)
        if value is None:
            continue  # the server names the missing key in its error reply
        if f.is_image:
            images[f.key] = np.asarray(value, dtype=np.uint8)
        else:
            state[f.key] = np.asarray(value, dtype=f.dtype)
    return make_observation(
        state,
        images,
        instruction=req.instruction,
        session_id=session_id,
        tick=req.tick,
        coarse_first=req.coarse_first,
        request_id=req.request_id,
        image_encoding=image_encoding,
    )


def chunk_from_proto(msg: pb.ActionChunk) -> Chunk:
    d = decode_chunk(msg)
    total = float(d["timings"]["total_ms"])
    return Chunk(
        start_tick=int(d["start_tick"]),
        actions=np.array(d["actions"], dtype=np.float64),  # a copy: the view is read-only
        stage=Stage[d["stage"]] if d["stage"] in Stage.__members__ else Stage.FINAL,
        request_id=int(d["request_id"]),
        server_total_ms=total if total > 0 else math.nan,
        model_version=str(d["model_version"]),
    )


def error_from_proto(msg: pb.Error) -> ReplyError:
    return ReplyError(code=msg.code, message=msg.message, request_id=int(msg.request_id), field=msg.field)
