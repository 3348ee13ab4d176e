"""The client's requests and replies <-> ``csp.v1`` messages, through the one codec.

All (de)serialisation is :mod:`csp_protos.codec` (shared with the server), including the
spec (``spec_from_proto``) and the typed chunk (``decode_chunk``); this module only maps a
:class:`~csp_client.messages.Request` to an ``Observation`` (exactly the spec's keys, cast
to the spec's dtypes) and a decoded reply to a :class:`Chunk` / :class:`ReplyError`. A
reply the codec refuses (NaN actions, a tensor whose size disagrees with its shape) becomes
a ``DATA_LOSS`` :class:`ReplyError` for its request: one bad message never takes the link down.
"""

from __future__ import annotations

import math

import numpy as np

from csp_protos.codec import CodecError, decode_chunk, make_observation, pb

from ..messages import Chunk, PolicySpec, Reply, ReplyError, Request

__all__ = ["encode_request", "reply_from_chunk", "reply_from_error", "reply_from_stream"]


def encode_request(
    req: Request, spec: PolicySpec, session_id: str, *, image_encoding: str = "jpeg"
) -> pb.Observation:
    """One request -> ``Observation`` with exactly the spec's keys, in the spec's dtypes.

    A key the robot does not provide is left out: the server names it in its error reply.
    """
    state: dict[str, np.ndarray] = {}
    images: dict[str, np.ndarray] = {}
    obs = req.obs
    for f in spec.observation:
        value = obs.get(f.key)
        if value is not None:
            (images if f.is_image else state)[f.key] = np.asarray(value, dtype=f.np_dtype)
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


def reply_from_chunk(msg: pb.ActionChunk) -> Reply:
    """``ActionChunk`` -> :class:`Chunk` whose actions view the message's bytes (no copy)."""
    try:
        c = decode_chunk(msg)
    except CodecError as exc:
        return ReplyError("DATA_LOSS", f"unusable chunk: {exc}", int(msg.request_id), exc.field)
    total = c.timings.total_ms
    return Chunk(
        start_tick=c.start_tick,
        actions=c.actions,
        stage=c.stage,
        request_id=c.request_id,
        server_total_ms=total if total > 0 else math.nan,
        model_version=c.model_version,
    )


def reply_from_error(msg: pb.Error) -> ReplyError:
    return ReplyError(code=msg.code, message=msg.message, request_id=int(msg.request_id), field=msg.field)


def reply_from_stream(msg: pb.StreamReply) -> Reply | None:
    """One ``StreamReply`` (gRPC stream, Zenoh pub/sub) -> a reply; None for an unknown body."""
    kind = msg.WhichOneof("body")
    if kind == "chunk":
        return reply_from_chunk(msg.chunk)
    if kind == "error":
        return reply_from_error(msg.error)
    return None
