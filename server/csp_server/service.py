"""What every transport does the same way, so each wire is only framing.

Validation (through the one codec, :mod:`csp_protos.codec`), instruction -> embedding with
per-session memory, deadlines, the token check, readiness, the spec, turning engine results
into replies, and the metrics for all of it.

One pipeline: :meth:`PolicyService.handle` is the only per-observation path, whatever the
transport::

    received -> parse -> ready? -> prepare -> engine (results, finiteness) -> chunk reply
                                                     any ServeError on the way -> error reply

A transport is framing around it: it says who called and how (a :class:`Call`), what its
wire is (a :class:`Wire`: csp.v1 protobuf, :data:`CSP_V1`, or openpi's msgpack), and sends
what ``handle`` yields. The service owns the sessions (:meth:`PolicyService.forget`) and
readiness (:meth:`PolicyService.unavailable`, also for a transport's connection-level check).

Off the event loop: every transport and every robot share one loop, so a request's CPU work
there delays every other robot's reply. Two things go to a small pool
(:mod:`csp_server.decode_pool`): embedding an instruction the sentence encoder has not seen
(~10 ms of a core for MiniLM) and decoding every JPEG/PNG image, however small (what a
hostile image costs is bounded before decoding, :mod:`csp_protos.image_budget`, but the
event loop never pays even that). OpenCV, zlib and onnxruntime release the GIL, so the loop
keeps answering meanwhile. The pool is shared per robot (the observation's session, else
the connection): one robot's frames cannot hold every worker, and past its share or the
pool's backlog a request is RESOURCE_EXHAUSTED.
"""

from __future__ import annotations

import contextlib
import hmac
import logging
import math
import os
import time
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
from google.protobuf import json_format

from csp_core.contract import Stage
from csp_core.ratelimit import RateLimitedLog
from csp_protos.codec import (
    Limits,
    ObservationSchema,
    Timings,
    encode_chunk,
    encode_error,
    pb,
    spec_to_proto,
)
from csp_protos.reply_auth import root_key
from csp_server.decode_pool import DecodePool
from csp_server.engine import PolicyEngine
from csp_server.errors import ServeError, as_serve_error, cap
from csp_server.memory import MessageMemory
from csp_server.requests import ChunkResult, InferRequest

__all__ = ["CSP_V1", "Call", "Mapped", "PolicyService", "Wire"]

log = logging.getLogger("csp_server.service")


R = TypeVar("R")


@dataclass(frozen=True, slots=True)
class Call:
    """One observation as a transport received it: who sent it, when, and how to answer.

    ``session``: the session an observation without ``session_id`` belongs to (the
    connection, stream or robot). ``echo``: the ``session_id`` replies carry when the
    observation names none; ``error_echo`` the one errors carry (None: ``echo``).
    ``unary``: only the final chunk, never a coarse one. ``memory``/``size``: the message's
    bytes are held against the in-flight budget (``--max-inflight-mb``) while it is handled.
    """

    transport: str
    session: str
    arrival: float
    deadline: float | None = None
    unary: bool = False
    echo: str = ""
    error_echo: str | None = None
    memory: MessageMemory | None = None
    size: int = 0


@dataclass(frozen=True, slots=True)
class Mapped:
    """An observation as a plain ``{key: array}`` and its instruction (openpi's dicts)."""

    obs: Mapping[str, Any]
    instruction: str


Parsed = pb.Observation | Mapped


class Wire(Protocol, Generic[R]):
    """How one wire reads an observation and writes replies; the pipeline is the same."""

    def parse(self, data: bytes | str) -> Parsed:
        """The message -> an observation; a ServeError (INVALID_ARGUMENT) when it is none."""
        ...

    def chunk(self, service: PolicyService, res: ChunkResult, parsed: Parsed, call: Call) -> R: ...

    def error(self, service: PolicyService, err: ServeError, parsed: Parsed | None, call: Call) -> R: ...


class _CspV1:
    """csp.v1 protobuf: ``Observation`` bytes in; ``ActionChunk`` and ``Error`` out."""

    def parse(self, data: bytes | str) -> pb.Observation:
        msg = pb.Observation()
        try:
            if not data or not isinstance(data, bytes):
                raise ValueError("empty")
            msg.ParseFromString(data)
        except Exception:
            n = len(data or b"")
            raise ServeError(
                "INVALID_ARGUMENT", f"{n} bytes that are not a csp.v1.Observation", "payload"
            ) from None
        return msg

    def chunk(self, service: PolicyService, res: ChunkResult, parsed: Parsed, call: Call) -> pb.ActionChunk:
        assert isinstance(parsed, pb.Observation)
        return service.chunk_message(res, parsed, call.echo)

    def error(self, service: PolicyService, err: ServeError, parsed: Parsed | None, call: Call) -> pb.Error:
        msg = parsed if isinstance(parsed, pb.Observation) else None
        return service.error_message(err, msg, call.echo if call.error_echo is None else call.error_echo)


#: The csp.v1 wire (gRPC, Zenoh).
CSP_V1: Wire[Any] = _CspV1()


class PolicyService:
    """The transport-independent request path over one :class:`PolicyEngine`."""

    def __init__(
        self,
        engine: PolicyEngine,
        token: str | None = None,
        limits: Limits | None = None,
        *,
        workers: int = 0,
        max_offloaded: int = 256,
        per_robot: int = 8,
    ) -> None:
        self.engine = engine
        self.metrics = engine.metrics
        self.limits = limits or Limits()
        self.policy = engine.spec  # csp_core.contract.PolicySpec: the one description
        self.schema = ObservationSchema(self.policy.observation)
        self.spec = spec_to_proto(self.policy)
        self.spec_dict: dict[str, Any] = json_format.MessageToDict(
            self.spec, always_print_fields_with_no_presence=True, preserving_proto_field_name=True
        )
        self._token = token.encode() if token else None
        # Zenoh's per-robot request and reply keys derive from this (csp_protos.reply_auth).
        self.zenoh_root_key = root_key(token) if token else None
        self._bad_input_log = RateLimitedLog(log)
        self.recorder: Any = None  # csp_server.recorder.Recorder under --record DIR (set by the CLI)
        # the pool for decoding and embedding off the loop (0 workers: up to 4, one per core)
        self.pool = DecodePool(
            workers or min(4, os.cpu_count() or 1), max_pending=max_offloaded, per_robot=per_robot
        )

    # -- auth -----------------------------------------------------------------------------------
    @property
    def auth_required(self) -> bool:
        return self._token is not None

    def authorized(self, header: str | bytes | None, scheme: str = "Bearer") -> bool:
        """``header`` is the whole ``Authorization`` value, e.g. ``"Bearer <token>"``.

        Constant-time comparison (hmac.compare_digest) so the check leaks nothing through timing.
        """
        if self._token is None:
            return True
        if header is None:
            return False
        raw = header.encode() if isinstance(header, str) else header
        prefix = scheme.encode() + b" "
        if raw[: len(prefix)].lower() != prefix.lower():
            return False
        return hmac.compare_digest(raw[len(prefix) :].strip(), self._token)

    # -- readiness and sessions -------------------------------------------------------------------
    def unavailable(self) -> ServeError | None:
        """Why no observation can be served now (UNAVAILABLE), or None when ready. ``handle``
        asks it of every observation; a transport may ask it once per connection too."""
        engine = self.engine
        if engine.ready:
            return None
        return ServeError("UNAVAILABLE", engine.not_ready_reason)

    @property
    def providers(self) -> list[str]:
        """The execution providers the model actually runs on (``/v1/spec``)."""
        return self.engine.providers

    def forget(self, session: str) -> None:
        """A connection's or stream's default session is over: its state goes now."""
        self.engine.sessions.forget(session)

    # -- the pipeline ---------------------------------------------------------------------------
    async def handle(self, call: Call, data: bytes | str, wire: Wire[R]) -> AsyncIterator[R]:
        """The one per-observation path (module doc): yields each reply in ``wire``'s form,
        the coarse chunk (when asked and available), then the final one, or one error."""
        self.metrics.requests.labels(call.transport).inc()  # whatever becomes of it
        parsed: Parsed | None = None
        try:
            with contextlib.nullcontext() if call.memory is None else call.memory.held(call.size):
                parsed = wire.parse(data)
                if (err := self.unavailable()) is not None:
                    raise err
                if isinstance(parsed, Mapped):
                    req = await self.prepare_mapping_async(
                        parsed.obs, call.transport, call.session, parsed.instruction, call.arrival
                    )
                else:
                    req = await self.prepare_async(
                        parsed, call.transport, call.session, call.deadline, call.arrival
                    )
                if call.unary:
                    req.want_coarse = False
                async for res in self._results(req, call.transport):
                    yield wire.chunk(self, res, parsed, call)
        except ServeError as exc:  # not kept: its traceback holds this frame, which holds data
            yield wire.error(self, self.failed(call.transport, exc), parsed, call)

    @staticmethod
    def deadline(timeout_s: float | None, timeout_ms: int = 0) -> float | None:
        """Absolute ``time.monotonic()`` deadline from a call timeout and a per-message budget."""
        now = time.monotonic()
        d = math.inf
        if timeout_s is not None:
            d = now + max(0.0, timeout_s)
        if timeout_ms:
            d = min(d, now + timeout_ms / 1000.0)
        return None if d == math.inf else d

    def prepare(
        self,
        msg: pb.Observation,
        transport: str,
        default_session: str,
        deadline: float | None = None,
        arrival: float | None = None,
        obs: dict[str, np.ndarray] | None = None,
    ) -> InferRequest:
        """Validate an ``Observation`` -> a request for the engine; raises ServeError (field named).

        On the calling thread; ``obs`` is the observation already decoded (by the pool).
        """
        try:
            if obs is None:
                obs = self.schema.decode(msg, self.limits)
            _, lang = self.engine.sessions.touch(msg.session_id or default_session, msg.instruction, msg.tick)
        except Exception as exc:
            raise self._refused(exc, msg, default_session) from None
        if msg.timeout_ms:
            budget = time.monotonic() + msg.timeout_ms / 1000.0
            deadline = budget if deadline is None else min(deadline, budget)
        req = InferRequest(
            obs,
            lang,
            want_coarse=msg.coarse_first,
            deadline=deadline,
            arrival=time.perf_counter() if arrival is None else arrival,
        )
        if self.recorder is not None:
            self.recorder.observed(req, msg, transport, default_session)
        return req

    def prepare_mapping(
        self,
        obs: Mapping[str, Any],
        transport: str,
        session_id: str,
        instruction: str,
        arrival: float | None = None,
    ) -> InferRequest:
        """Validate a plain ``{key: array}`` (openpi) -> a request; dtypes are cast when lossless enough."""
        try:
            arrays = self.schema.check_mapping(obs, cast=True)
            _, lang = self.engine.sessions.touch(session_id, instruction, 0)
        except Exception as exc:
            raise self._refused(exc, None, session_id) from None
        req = InferRequest(arrays, lang, arrival=time.perf_counter() if arrival is None else arrival)
        if self.recorder is not None:
            self.recorder.observed_mapping(req, obs, session_id, instruction, transport)
        return req

    async def prepare_async(
        self,
        msg: pb.Observation,
        transport: str,
        default_session: str,
        deadline: float | None = None,
        arrival: float | None = None,
    ) -> InferRequest:
        """:meth:`prepare`, with a new instruction's embedding and large compressed images
        decoded in the pool (module doc); the same checks, errors and recording either way."""
        obs = None
        robot = msg.session_id or default_session
        try:
            text = msg.tick >= 0 and self._new_text(robot, msg.instruction)
            images = any(img.encoding != pb.Image.RAW for img in msg.images.values())
            if text or images:
                obs = await self.pool.run(robot, self._decode_and_embed, msg, images, text)
        except Exception as exc:
            raise self._refused(exc, msg, default_session) from None
        return self.prepare(msg, transport, default_session, deadline, arrival, obs=obs)

    async def prepare_mapping_async(
        self,
        obs: Mapping[str, Any],
        transport: str,
        session_id: str,
        instruction: str,
        arrival: float | None = None,
    ) -> InferRequest:
        """:meth:`prepare_mapping`, with a new instruction embedded in the pool."""
        try:
            if self._new_text(session_id, instruction):
                await self.pool.run(session_id, self._embed, instruction)
        except Exception as exc:
            raise self._refused(exc, None, session_id) from None
        return self.prepare_mapping(obs, transport, session_id, instruction, arrival)

    def _refused(self, exc: Exception, msg: pb.Observation | None, session_id: str) -> ServeError:
        """``exc`` as the ServeError to raise, recorded (under ``--record``) as a refusal."""
        err = as_serve_error(exc)
        if self.recorder is not None:
            self.recorder.refused(msg, err, session_id)
        return err

    def _new_text(self, session_id: str, instruction: str) -> bool:
        """Takes the new-text budget's token when this request would run the sentence encoder."""
        sessions = self.engine.sessions
        if not sessions.would_embed(session_id, instruction):
            return False
        sessions.take_new_text_token()  # RESOURCE_EXHAUSTED when spent: refused before any work
        return True

    @property
    def max_offloaded(self) -> int:
        """Jobs the pool holds at most, over all robots (RESOURCE_EXHAUSTED past it)."""
        return self.pool.max_pending

    @max_offloaded.setter
    def max_offloaded(self, n: int) -> None:
        self.pool.max_pending = n

    def _decode_and_embed(
        self, msg: pb.Observation, images: bool, text: bool
    ) -> dict[str, np.ndarray] | None:
        # decode first: a bad image is reported before a bad instruction, as in prepare()
        obs = self.schema.decode(msg, self.limits) if images else None
        if text:
            self._embed(msg.instruction)
        return obs

    def _embed(self, instruction: str) -> None:
        self.engine.sessions.language.embed(instruction)  # fills the encoder's cache for touch()

    def close(self) -> None:
        """Stop the pool without waiting on the loop (the transports, stopped first, have
        nothing left in it); its threads end after their current item."""
        self.pool.close()

    async def _results(self, req: InferRequest, transport: str) -> AsyncIterator[ChunkResult]:
        """Submit, then yield the coarse chunk (when asked and available) and the final one."""
        rec = self.recorder
        try:
            self.engine.submit(req)
        except Exception as exc:
            err = as_serve_error(exc)
            if rec is not None:
                rec.failed(req, err)
            raise err from None
        assert req.final is not None
        try:
            if req.coarse is not None:
                try:
                    coarse = await req.coarse
                except ServeError:
                    coarse = None  # the final future carries the same error
                if coarse is not None:
                    self.metrics.latency.labels(transport, Stage.COARSE.name).observe(
                        coarse.total_ms / 1000.0
                    )
                    if rec is not None:
                        rec.replied(req, coarse, self.engine.manifest.model_version)
                    yield coarse
            final = await req.final
        except BaseException as exc:
            req.final.cancel()  # the client is gone or the call was cancelled: drop the work
            if isinstance(exc, Exception):
                err = as_serve_error(exc)
                if rec is not None:
                    rec.failed(req, err)
                raise err from None
            raise
        self.metrics.latency.labels(transport, Stage.FINAL.name).observe(final.total_ms / 1000.0)
        if rec is not None:
            rec.replied(req, final, self.engine.manifest.model_version)
        yield final

    def failed(self, transport: str, exc: BaseException) -> ServeError:
        """Count an error and return its ServeError form (unexpected ones are logged)."""
        err = as_serve_error(exc)
        if err.code == "INTERNAL":
            # an INTERNAL is a bug or a broken model, never a bad request: keep the traceback
            log.error("%s: internal error: %s", transport, err, exc_info=exc if exc.__traceback__ else None)
        elif err.code == "INVALID_ARGUMENT":
            self._bad_input_log.warning(transport, "%s: refused a malformed request: %s", transport, err)
        self.metrics.errors.labels(transport, err.code).inc()
        return err

    # -- replies --------------------------------------------------------------------------------
    def chunk_message(
        self, res: ChunkResult, msg: pb.Observation | None = None, session_id: str = ""
    ) -> pb.ActionChunk:
        """A result as ``ActionChunk``, echoing the observation's ids (``session_id`` when it
        names no session); coefficients when the observation asked for them."""
        coeffs = msg is not None and msg.return_coefficients
        return encode_chunk(
            res.actions,
            stage=res.stage,
            timings=Timings(res.queue_ms, res.infer_ms, res.total_ms, res.batch_size),
            start_tick=msg.tick if msg is not None else 0,
            model_version=res.model_version or self.engine.manifest.model_version,
            session_id=msg.session_id if msg is not None and msg.session_id else session_id,
            request_id=msg.request_id if msg is not None else 0,
            coeff_low=res.coeff_low if coeffs else None,
            coeff_high=res.coeff_high if coeffs else None,
        )

    @staticmethod
    def error_message(err: ServeError, msg: pb.Observation | None = None, session_id: str = "") -> pb.Error:
        return encode_error(
            err.code,
            str(err),
            err.field,
            msg.request_id if msg is not None else 0,
            # capped: a refused 1 MiB session_id must not come back whole (errors quote <= 200 chars)
            cap(msg.session_id if msg is not None and msg.session_id else session_id),
        )

    def openpi_reply(self, res: ChunkResult) -> dict[str, Any]:
        """The dict an openpi client gets back: ``actions`` (K, A) plus timing like openpi's server."""
        return {
            "actions": np.ascontiguousarray(res.actions, dtype=np.float32),
            "stage": res.stage.name,
            "model_version": res.model_version or self.engine.manifest.model_version,
            "server_timing": {"infer_ms": res.infer_ms, "queue_ms": res.queue_ms, "total_ms": res.total_ms},
            "policy_timing": {"infer_ms": res.infer_ms, "batch_size": res.batch_size},
        }
