"""Zenoh: the same protobuf payloads as gRPC, request-reply and per-robot pub/sub.

Key expressions (``<p>`` is the prefix, ``csp`` by default):

* ``<p>/infer`` queryable: payload ``Observation``; replies ``ActionChunk`` (a COARSE reply
  then the FINAL one when ``coarse_first`` is set: both on the same key, so a querier that
  wants the coarse one must query with ``consolidation=ConsolidationMode.NONE``, zenoh's
  default keeps only the latest reply per key); errors as ``reply_err`` with an ``Error``;
* ``<p>/spec`` queryable: replies ``PolicySpec``;
* ``<p>/<robot_id>/obs`` subscriber -> ``<p>/<robot_id>/actions`` publisher of ``StreamReply``
  (chunk or error), the robot id doubling as the session id.

With a token, the query or sample must carry the attachment ``Bearer <token>``, and every
reply the server sends (query replies, pub/sub chunks and errors; not query errors, which
Zenoh gives no attachment) carries an HMAC tag as
its attachment (:mod:`csp_protos.reply_auth`) so robots execute only chunks from a holder of
the token; the token does not encrypt anything (use Zenoh TLS through ``--zenoh-config``).
The session is a peer listening on loopback with multicast scouting off unless asked
otherwise, or exactly what a ``--zenoh-config`` file says.

Zenoh calls our callbacks on its own threads; they only hand the message to the event loop
(``call_soon_threadsafe``), where validation, batching and the reply happen.

Admission, before any decoding: at most ``max_pending`` queries and samples are being answered
at once, and at most ``window`` observations of one robot (``--stream-window``, as for a gRPC
stream); past either, a sample is answered at once with a RESOURCE_EXHAUSTED error on its
robot's actions key (after the token check: unauthenticated samples are never answered) and a
query with a RESOURCE_EXHAUSTED ``reply_err``. Without it one publisher flooding its key
queued every sample: 20000 samples in 0.4 s made 7900 answer tasks and 6900 requests queued in
the engine, seconds of delay for every other robot.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import zenoh

from csp_core.ratelimit import RateLimitedLog
from csp_core.settings import option, option_meta
from csp_protos.codec import pb
from csp_protos.keys import DEFAULT_PREFIX, ZenohKeys
from csp_protos.reply_auth import sign_reply
from csp_protos.zenoh_config import build_config
from csp_server.errors import ServeError
from csp_server.service import PolicyService

__all__ = ["ZenohOptions", "ZenohTransport"]

log = logging.getLogger("csp_server.zenoh")


@dataclass
class ZenohOptions:
    """The session and the key prefix: ``csp-server``'s ``--zenoh-*`` flags (its ``zenoh`` section)."""

    listen: list[str] = field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        metadata=option_meta("Zenoh listen endpoint, repeatable", flag="--zenoh-listen", metavar="EP"),
    )
    connect: list[str] = field(
        default_factory=list,
        metadata=option_meta(
            "Zenoh endpoint to connect to (a router), repeatable", flag="--zenoh-connect", metavar="EP"
        ),
    )
    scout: bool = option(False, flag="--zenoh-scout", help="enable Zenoh multicast scouting (off by default)")
    mode: str = option(
        "peer", flag="--zenoh-mode", choices=("peer", "client", "router"), help="Zenoh session mode"
    )
    prefix: str = option(DEFAULT_PREFIX, flag="--zenoh-prefix", metavar="KEY", help="key expression prefix")
    # Zenoh's own JSON5 config; replaces the four above
    config_file: str | None = option(
        None,
        flag="--zenoh-config",
        metavar="FILE",
        help="Zenoh's own JSON5 config, used as is instead of the --zenoh-listen/-connect/-scout/-mode"
        " flags: how to turn on Zenoh TLS, mutual TLS and access control (the token alone encrypts"
        " nothing)",
    )
    max_pending: int = option(
        1024,
        flag="--zenoh-max-pending",
        minimum=1,
        metavar="N",
        help="queries and samples answered at once; past it they are refused (RESOURCE_EXHAUSTED)",
    )
    window: int = 8  # per robot; csp-server: from --stream-window


def _bytes(z: Any) -> bytes | None:
    return None if z is None else z.to_bytes()


class ZenohTransport:
    def __init__(self, service: PolicyService, options: ZenohOptions | None = None) -> None:
        self.service = service
        self.options = options or ZenohOptions()
        self.keys = ZenohKeys(self.options.prefix)
        self.key_infer = self.keys.infer
        self.key_spec = self.keys.spec
        self.key_obs = self.keys.all_obs
        self._reply_key = service.reply_key
        self._bad_sample_log = RateLimitedLog(log)
        self._session: zenoh.Session | None = None
        self._decls: list[Any] = []
        self._publishers: OrderedDict[str, Any] = OrderedDict()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._robot_busy: dict[str, int] = {}  # observations in flight per robot (none: absent)

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        o = self.options
        cfg = build_config(
            listen=o.listen, connect=o.connect, scout=o.scout, mode=o.mode, config_file=o.config_file
        )
        self._session = await self._loop.run_in_executor(None, zenoh.open, cfg)
        s = self._session
        self._decls = [
            s.declare_queryable(self.key_infer, self._on_query),
            s.declare_queryable(self.key_spec, self._on_spec),
            s.declare_subscriber(self.key_obs, self._on_sample),
        ]

    # -- zenoh threads ----------------------------------------------------------------------------
    def _spawn(self, coro: Any) -> asyncio.Task[None]:
        t = asyncio.ensure_future(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)
        return t

    def _on_query(self, query: zenoh.Query) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._admit_query, query, time.perf_counter())

    def _on_spec(self, query: zenoh.Query) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._spawn, self._answer_spec(query))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._admit_sample, sample, time.perf_counter())

    # -- admission (event loop; see the module doc) ----------------------------------------------
    def _admit_query(self, query: zenoh.Query, arrival: float) -> None:
        if len(self._tasks) < self.options.max_pending:
            self._spawn(self._answer_query(query, arrival))
            return
        err = self.service.failed(
            "zenoh", ServeError("RESOURCE_EXHAUSTED", f"{len(self._tasks)} requests in progress; retry later")
        )
        try:
            with query:
                self._reply_err(query, self.service.error_message(err).SerializeToString())
        except Exception:
            log.debug("zenoh busy reply failed", exc_info=True)

    def _admit_sample(self, sample: zenoh.Sample, arrival: float) -> None:
        robot = self.keys.robot_of(str(sample.key_expr))
        if robot is None:
            return  # "csp/*/obs" matches only such keys; nothing to answer otherwise
        busy = self._robot_busy.get(robot, 0)
        if busy < self.options.window and len(self._tasks) < self.options.max_pending:
            self._robot_busy[robot] = busy + 1
            self._spawn(self._answer_sample(sample, arrival)).add_done_callback(
                lambda _t, robot=robot: self._release(robot)
            )
            return
        if not self._authorized_sample(sample, robot):
            return
        why = (
            f"robot {robot!r} has {busy} observations in flight (the window); wait for their replies"
            if busy >= self.options.window
            else f"{len(self._tasks)} requests in progress; retry later"
        )
        err = self.service.failed("zenoh_pubsub", ServeError("RESOURCE_EXHAUSTED", why))
        msg = pb.Observation()
        with contextlib.suppress(Exception):  # only for the request id; a bad payload is fine here
            msg.ParseFromString(_bytes(sample.payload) or b"")
        try:
            self._publish(
                self._publisher(robot),
                self.keys.actions(robot),
                pb.StreamReply(error=self.service.error_message(err, msg, robot)),
            )
        except Exception:
            log.debug("zenoh busy reply for %r failed", robot, exc_info=True)

    def _release(self, robot: str) -> None:
        n = self._robot_busy.get(robot, 0) - 1
        if n > 0:
            self._robot_busy[robot] = n
        else:
            self._robot_busy.pop(robot, None)

    def _authorized_sample(self, sample: zenoh.Sample, robot: str) -> bool:
        """The token check of a sample; an unauthenticated one is counted, logged (rate-limited)
        and never answered: answering on the robot's key would let anyone make the server
        publish there."""
        try:
            self._auth(sample.attachment)
        except ServeError as exc:
            self.service.failed("zenoh_pubsub", exc)
            self._bad_sample_log.warning("auth", "zenoh: unauthenticated sample on %s ignored", robot)
            return False
        return True

    # -- event loop -------------------------------------------------------------------------------
    def _tag(self, key_expr: str, payload: bytes) -> bytes | None:
        """The reply's attachment: its HMAC tag when a token is set (see the module doc)."""
        return None if self._reply_key is None else sign_reply(self._reply_key, key_expr, payload)

    def _reply(self, query: zenoh.Query, key_expr: str, payload: bytes) -> None:
        query.reply(key_expr, payload, attachment=self._tag(key_expr, payload))

    @staticmethod
    def _reply_err(query: zenoh.Query, payload: bytes) -> None:
        # Zenoh's reply_err carries no attachment, so query errors are not tagged: a client
        # only counts errors and never moves the robot on one.
        query.reply_err(payload)

    def _publish(self, pub: Any, key_expr: str, reply: pb.StreamReply) -> None:
        payload = reply.SerializeToString()
        pub.put(payload, attachment=self._tag(key_expr, payload))

    def _auth(self, attachment: Any) -> None:
        if not self.service.authorized(_bytes(attachment)):
            raise ServeError("UNAUTHENTICATED", "missing or wrong token (attachment 'Bearer <token>')")

    async def _answer_query(self, query: zenoh.Query, arrival: float) -> None:
        msg: pb.Observation | None = None
        try:
            with query:
                try:
                    self._auth(query.attachment)
                    self.service.received("zenoh")
                    msg = self.service.parse(_bytes(query.payload), "zenoh")
                    if not self.service.engine.ready:
                        raise ServeError("UNAVAILABLE", self.service.engine.not_ready_reason)
                    req = await self.service.prepare_async(
                        msg, "zenoh", f"zenoh-query-{id(query)}", arrival=arrival
                    )
                    async for res in self.service.results(req, "zenoh"):
                        self._reply(
                            query, self.key_infer, self.service.chunk_message(res, msg).SerializeToString()
                        )
                except ServeError as exc:
                    err = self.service.failed("zenoh", exc)
                    self._reply_err(query, self.service.error_message(err, msg).SerializeToString())
        except Exception:  # a reply to a vanished querier must not take the transport down
            log.debug("zenoh query reply failed", exc_info=True)

    async def _answer_spec(self, query: zenoh.Query) -> None:
        try:
            with query:
                try:
                    self._auth(query.attachment)
                    self._reply(query, self.key_spec, self.service.spec.SerializeToString())
                except ServeError as exc:
                    err = self.service.failed("zenoh", exc)
                    self._reply_err(query, self.service.error_message(err).SerializeToString())
        except Exception:
            log.debug("zenoh spec reply failed", exc_info=True)

    def _publisher(self, robot: str) -> Any:
        pub = self._publishers.get(robot)
        if pub is None:
            assert self._session is not None
            pub = self._session.declare_publisher(self.keys.actions(robot))
            self._publishers[robot] = pub
            if len(self._publishers) > 1024:
                _, old = self._publishers.popitem(last=False)
                with contextlib.suppress(Exception):
                    old.undeclare()
        else:
            self._publishers.move_to_end(robot)
        return pub

    async def _answer_sample(self, sample: zenoh.Sample, arrival: float) -> None:
        robot = self.keys.robot_of(str(sample.key_expr))
        if robot is None or not self._authorized_sample(sample, robot):
            return
        self.service.received("zenoh_pubsub")
        msg: pb.Observation | None = None
        key = self.keys.actions(robot)
        try:
            pub = self._publisher(robot)
            try:
                msg = self.service.parse(_bytes(sample.payload), "zenoh_pubsub")
                if not self.service.engine.ready:
                    raise ServeError("UNAVAILABLE", self.service.engine.not_ready_reason)
                if not msg.session_id:
                    msg.session_id = robot
                req = await self.service.prepare_async(msg, "zenoh_pubsub", robot, arrival=arrival)
                async for res in self.service.results(req, "zenoh_pubsub"):
                    self._publish(pub, key, pb.StreamReply(chunk=self.service.chunk_message(res, msg)))
            except ServeError as exc:
                err = self.service.failed("zenoh_pubsub", exc)
                self._publish(pub, key, pb.StreamReply(error=self.service.error_message(err, msg, robot)))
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
