"""Zenoh: the same protobuf payloads as gRPC, request-reply and per-robot pub/sub.

Key expressions (``<p>`` is the prefix, ``csp`` by default):

* ``<p>/infer`` queryable: payload ``Observation``; replies ``ActionChunk`` (a COARSE reply
  then the FINAL one when ``coarse_first`` is set: both on the same key, so a querier that
  wants the coarse one must query with ``consolidation=ConsolidationMode.NONE``, zenoh's
  default keeps only the latest reply per key); errors as ``reply_err`` with an ``Error``;
* ``<p>/spec`` queryable: replies ``PolicySpec``;
* ``<p>/<robot_id>/obs`` subscriber -> ``<p>/<robot_id>/actions`` publisher of ``StreamReply``
  (chunk or error), the robot id doubling as the session id.

With a token, the query or sample must carry the attachment ``Bearer <token>``. The session
is a peer listening on loopback with multicast scouting off unless asked otherwise.

Zenoh calls our callbacks on its own threads; they only hand the message to the event loop
(``call_soon_threadsafe``), where validation, batching and the reply happen.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from csp_protos.codec import pb
from csp_server.errors import ServeError
from csp_server.service import PolicyService

__all__ = ["ZenohOptions", "ZenohTransport", "zenoh_config"]

log = logging.getLogger("csp_server.zenoh")


@dataclass
class ZenohOptions:
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = field(default_factory=list)
    scout: bool = False  # multicast scouting
    mode: str = "peer"
    prefix: str = "csp"


def zenoh_config(
    listen: Sequence[str], connect: Sequence[str], scout: bool, mode: str = "peer"
) -> zenoh.Config:
    """A zenoh Config with exactly these endpoints; multicast scouting only when asked."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(scout)))
    return cfg


def _bytes(z: Any) -> bytes | None:
    return None if z is None else z.to_bytes()


class ZenohTransport:
    def __init__(self, service: PolicyService, options: ZenohOptions | None = None) -> None:
        self.service = service
        self.options = options or ZenohOptions()
        p = self.options.prefix.strip("/")
        self.key_infer = f"{p}/infer"
        self.key_spec = f"{p}/spec"
        self.key_obs = f"{p}/*/obs"
        self._robot_index = len(p.split("/"))
        self._session: zenoh.Session | None = None
        self._decls: list[Any] = []
        self._publishers: OrderedDict[str, Any] = OrderedDict()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        o = self.options
        cfg = zenoh_config(o.listen, o.connect, o.scout, o.mode)
        self._session = await self._loop.run_in_executor(None, zenoh.open, cfg)
        s = self._session
        self._decls = [
            s.declare_queryable(self.key_infer, self._on_query),
            s.declare_queryable(self.key_spec, self._on_spec),
            s.declare_subscriber(self.key_obs, self._on_sample),
        ]

    # -- zenoh threads ----------------------------------------------------------------------------
    def _spawn(self, coro: Any) -> None:
        t = asyncio.ensure_future(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)

    def _on_query(self, query: zenoh.Query) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._spawn, self._answer_query(query, time.perf_counter()))

    def _on_spec(self, query: zenoh.Query) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._spawn, self._answer_spec(query))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._spawn, self._answer_sample(sample, time.perf_counter()))

    # -- event loop -------------------------------------------------------------------------------
    def _auth(self, attachment: Any) -> None:
        if not self.service.authorized(_bytes(attachment)):
            raise ServeError("UNAUTHENTICATED", "missing or wrong token (attachment 'Bearer <token>')")

    def _parse(self, payload: bytes | None) -> pb.Observation:
        if not payload:
            raise ServeError("INVALID_ARGUMENT", "empty payload (expected a csp.v1.Observation)", "payload")
        msg = pb.Observation()
        try:
            msg.ParseFromString(payload)
        except Exception:
            raise ServeError("INVALID_ARGUMENT", "not a csp.v1.Observation", "payload") from None
        return msg

    async def _answer_query(self, query: zenoh.Query, arrival: float) -> None:
        msg: pb.Observation | None = None
        try:
            with query:
                try:
                    self._auth(query.attachment)
                    msg = self._parse(_bytes(query.payload))
                    if not self.service.engine.ready:
                        raise ServeError("UNAVAILABLE", "model is not loaded yet")
                    req = self.service.prepare(msg, "zenoh", f"zenoh-query-{id(query)}", arrival=arrival)
                    async for res in self.service.results(req, "zenoh"):
                        query.reply(self.key_infer, self.service.chunk_message(res, msg).SerializeToString())
                except ServeError as exc:
                    err = self.service.failed("zenoh", exc)
                    query.reply_err(self.service.error_message(err, msg).SerializeToString())
        except Exception:  # a reply to a vanished querier must not take the transport down
            log.debug("zenoh query reply failed", exc_info=True)

    async def _answer_spec(self, query: zenoh.Query) -> None:
        try:
            with query:
                try:
                    self._auth(query.attachment)
                    query.reply(self.key_spec, self.service.spec.SerializeToString())
                except ServeError as exc:
                    err = self.service.failed("zenoh", exc)
                    query.reply_err(self.service.error_message(err).SerializeToString())
        except Exception:
            log.debug("zenoh spec reply failed", exc_info=True)

    def _publisher(self, robot: str) -> Any:
        pub = self._publishers.get(robot)
        if pub is None:
            assert self._session is not None
            pub = self._session.declare_publisher(f"{self.options.prefix.strip('/')}/{robot}/actions")
            self._publishers[robot] = pub
            if len(self._publishers) > 1024:
                _, old = self._publishers.popitem(last=False)
                with contextlib.suppress(Exception):
                    old.undeclare()
        else:
            self._publishers.move_to_end(robot)
        return pub

    async def _answer_sample(self, sample: zenoh.Sample, arrival: float) -> None:
        robot = str(sample.key_expr).split("/")[self._robot_index]
        msg: pb.Observation | None = None
        try:
            pub = self._publisher(robot)
            try:
                self._auth(sample.attachment)
                msg = self._parse(_bytes(sample.payload))
                if not self.service.engine.ready:
                    raise ServeError("UNAVAILABLE", "model is not loaded yet")
                if not msg.session_id:
                    msg.session_id = robot
                req = self.service.prepare(msg, "zenoh_pubsub", robot, arrival=arrival)
                async for res in self.service.results(req, "zenoh_pubsub"):
                    pub.put(pb.StreamReply(chunk=self.service.chunk_message(res, msg)).SerializeToString())
            except ServeError as exc:
                err = self.service.failed("zenoh_pubsub", exc)
                pub.put(pb.StreamReply(error=self.service.error_message(err, msg, robot)).SerializeToString())
        except Exception:
            log.warning("zenoh pub/sub answer for %r failed", robot, exc_info=True)

    async def stop(self, grace_s: float = 10.0) -> None:
        """Undeclare (no new work), let in-flight answers go out, then close the session."""
        for d in self._decls:
            with contextlib.suppress(Exception):
                d.undeclare()
        self._decls = []
        if self._tasks:
            await asyncio.wait(list(self._tasks), timeout=grace_s)
        for pub in self._publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._publishers.clear()
        if self._session is not None and self._loop is not None:
            session, self._session = self._session, None
            await self._loop.run_in_executor(None, session.close)
