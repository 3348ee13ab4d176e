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

from csp_protos.codec import CodecError, decode_chunk, encode_image, make_observation, pb

from ..messages import Chunk, PolicySpec, Reply, ReplyError, Request

__all__ = ["encode_request", "reply_from_chunk", "reply_from_error", "reply_from_stream"]


def encode_request(
    req: Request,
    spec: PolicySpec,
    session_id: str,
    *,
    image_encoding: str = "jpeg",
    jpeg_quality: int = 90,
) -> pb.Observation:
    """One request -> ``Observation`` with exactly the spec's keys, in the spec's dtypes.

    Camera images: the request's already encoded ``csp.v1.Image`` messages go out as they
    are, never decoded or re-encoded (``req.images``, or one called here, on the sender
    thread, when the loop left the encoding to it); a raw frame in ``req.obs`` (a robot that
    renders its own images, no camera rig) is encoded here with ``image_encoding`` at
    ``jpeg_quality``. A key the robot does not provide is left out: the server names it in
    its error reply.
    """
    encoded = req.images() if callable(req.images) else (req.images or {})
    state: dict[str, np.ndarray] = {}
    images: dict[str, np.ndarray | pb.Image] = {}
    obs = req.obs
    for f in spec.observation:
        if f.is_image:
            img = encoded.get(f.key)
            if img is None:
                img = obs.get(f.key)
            if isinstance(img, pb.Image):
                images[f.key] = img
            elif img is not None:
                images[f.key] = encode_image(np.asarray(img, dtype=np.uint8), image_encoding, jpeg_quality)
            continue
        value = obs.get(f.key)
        if value is not None:
            state[f.key] = np.asarray(value, dtype=f.np_dtype)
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
