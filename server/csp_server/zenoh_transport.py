"""Zenoh: the same protobuf payloads as gRPC, request-reply and per-robot pub/sub.

Key expressions (``<p>`` is the prefix, ``csp`` by default):

* ``<p>/infer`` queryable: payload ``Observation``; replies ``ActionChunk`` (a COARSE reply
  then the FINAL one when ``coarse_first`` is set: both on the same key, so a querier that
  wants the coarse one must query with ``consolidation=ConsolidationMode.NONE``, zenoh's
  default keeps only the latest reply per key); errors as ``reply_err`` with an ``Error``;
* ``<p>/spec`` queryable: replies ``PolicySpec``;
* ``<p>/<robot_id>/obs`` subscriber -> ``<p>/<robot_id>/actions`` publisher of ``StreamReply``
  (chunk or error), the robot id doubling as the session id.

With a token, every query and sample must carry a request tag (:mod:`csp_protos.reply_auth`:
an HMAC keyed per robot from the token, over the key, the robot id, the robot's request
counter and the payload; neither the token nor a key is ever sent), and every reply the
server sends (query replies, pub/sub chunks and errors; not query errors, which Zenoh gives
no attachment) carries a reply tag bound to the robot and to the request it answers, so
robots execute only chunks from a holder of the token. Nothing is encrypted: a peer on the
bus reads observations and chunks unless Zenoh TLS is on (``--zenoh-config``).

The session is a peer listening on loopback with multicast scouting off unless asked
otherwise, or exactly what a ``--zenoh-config`` file says.

Zenoh calls our callbacks on its own threads; they check the tag (hashing the payload
releases the GIL) and hand what verifies to the event loop (``call_soon_threadsafe``), where
validation, batching and the reply happen.

Authentication first, on Zenoh's threads: a sample or query whose tag does not verify, or
whose counter that robot already used (a replay), is dropped there, counted as an
UNAUTHENTICATED error (``csp_errors_total{transport,code}``) and logged at most once per
10 s per kind; a query gets an UNAUTHENTICATED ``reply_err``, a sample no answer (answering
on the robot's key would let anyone make the server publish there). Junk never reaches the
event loop, so it takes nothing from any robot's budget: a token-less flood on
``csp/victim/obs`` used to get 31 of 32 of the victim's real observations refused.

Admission, then, before any decoding: at most ``max_pending`` queries and samples are being
answered at once, and at most ``window`` observations of one robot (``--stream-window``, as
for a gRPC stream; with a token a robot's queries count too); past either, a sample is
answered at once with a RESOURCE_EXHAUSTED error on its robot's actions key and a query
with a RESOURCE_EXHAUSTED ``reply_err``. Without it one publisher flooding its key queued
every sample: 20000 samples in 0.4 s made 7900 answer tasks and 6900 requests queued in the
engine, seconds of delay for every other robot.

Errors echo a refused session id cut to 200 characters (``PolicyService.error_message``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import zenoh

from csp_core.ratelimit import RateLimitedLog
from csp_core.settings import option, option_meta
from csp_protos.codec import pb
from csp_protos.keys import DEFAULT_PREFIX, ZenohKeys
from csp_protos.reply_auth import (
    ReplayWindow,
    RobotKeys,
    parse_request,
    robot_keys,
    sign_reply,
    verify_request,
)
from csp_protos.zenoh_config import build_config
from csp_server.errors import ServeError, cap
from csp_server.memory import MEMORY
from csp_server.service import CSP_V1, Call, PolicyService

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


@dataclass(frozen=True)
class Caller:
    """Who sent a request that passed the token check: its robot's keys and its counter
    (the reply is bound to both); ``keys`` is None when the server has no token."""

    keys: RobotKeys | None
    counter: int = 0

    @property
    def robot(self) -> str | None:
        return None if self.keys is None else self.keys.robot


_OPEN = Caller(None)
_MAX_KEYS = 4096  # robots whose derived keys are kept


class ZenohTransport:
    def __init__(self, service: PolicyService, options: ZenohOptions | None = None) -> None:
        self.service = service
        self.options = options or ZenohOptions()
        self.keys = ZenohKeys(self.options.prefix)
        self.key_infer = self.keys.infer
        self.key_spec = self.keys.spec
        self.key_obs = self.keys.all_obs
        self._root = service.zenoh_root_key
        self._robot_keys: OrderedDict[str, RobotKeys] = OrderedDict()  # verified robots only
        self._keys_lock = threading.Lock()
        self.replays = ReplayWindow()
        self._junk_log = RateLimitedLog(log)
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

    # -- authentication (zenoh threads; see the module doc) --------------------------------------
    def authenticate(
        self, attachment: bytes | None, key_expr: str, payload: bytes, robot: str | None = None
    ) -> Caller | str:
        """The verified caller of a request on ``key_expr``, or why it is refused.

        ``robot``: the robot the key expression names (pub/sub), which the tag must be for.
        """
        if self._root is None:
            return _OPEN
        claim = parse_request(attachment)
        if claim is None:
            return "untagged"
        if robot is not None and claim.robot != robot:
            return "bad tag"
        with self._keys_lock:
            keys = self._robot_keys.get(claim.robot)
        fresh = keys is None
        if keys is None:
            keys = robot_keys(self._root, claim.robot)
        if not verify_request(keys, key_expr, payload, claim):
            return "bad tag"
        if fresh:
            with self._keys_lock:
                self._robot_keys[claim.robot] = keys
                if len(self._robot_keys) > _MAX_KEYS:
                    self._robot_keys.popitem(last=False)
        if not self.replays.accept(claim.robot, claim.counter):
            return "replayed"
        return Caller(keys, claim.counter)

    def _refused(self, transport: str, why: str, where: str) -> ServeError:
        err = ServeError("UNAUTHENTICATED", f"request {why}: sign it with the token (csp_protos.reply_auth)")
        self.service.failed(transport, err)
        self._junk_log.warning(f"{transport} {why}", "zenoh: %s request on %s dropped", why, cap(where, 80))
        return err

    # -- zenoh threads ----------------------------------------------------------------------------
    def _spawn(self, coro: Any) -> asyncio.Task[None]:
        t = asyncio.ensure_future(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)
        return t

    def _query_caller(self, query: zenoh.Query, key_expr: str, payload: bytes) -> Caller | None:
        caller = self.authenticate(_bytes(query.attachment), key_expr, payload)
        if isinstance(caller, Caller):
            return caller
        err = self._refused("zenoh", caller, key_expr)
        try:
            with query:
                self._reply_err(query, self.service.error_message(err).SerializeToString())
        except Exception:
            log.debug("zenoh refusal reply failed", exc_info=True)
        return None

    def _on_query(self, query: zenoh.Query) -> None:
        if self._loop is None:
            return
        payload = _bytes(query.payload) or b""
        MEMORY.freed(len(payload), "zenoh")  # a large payload: trim once it is handled (memory.Trimmer)
        caller = self._query_caller(query, self.key_infer, payload)
        if caller is not None:
            self._loop.call_soon_threadsafe(self._admit_query, query, payload, caller, time.perf_counter())

    def _on_spec(self, query: zenoh.Query) -> None:
        if self._loop is None:
            return
        caller = self._query_caller(query, self.key_spec, _bytes(query.payload) or b"")
        if caller is not None:
            self._loop.call_soon_threadsafe(self._spawn, self._answer_spec(query, caller))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._loop is None:
            return
        key_expr = str(sample.key_expr)
        robot = self.keys.robot_of(key_expr)
        if robot is None:
            return  # "csp/*/obs" matches only such keys; nothing to answer otherwise
        payload = _bytes(sample.payload) or b""
        MEMORY.freed(len(payload), "zenoh_pubsub")  # as in _on_query
        caller = self.authenticate(_bytes(sample.attachment), key_expr, payload, robot)
        if not isinstance(caller, Caller):
            self._refused("zenoh_pubsub", caller, robot)  # never answered: see the module doc
            return
        self._loop.call_soon_threadsafe(self._admit_sample, robot, payload, caller, time.perf_counter())

    # -- admission (event loop; see the module doc) ----------------------------------------------
    def _hold(self, robot: str | None) -> bool:
        """Take one of the robot's window slots and a pending slot, if both are free."""
        if len(self._tasks) >= self.options.max_pending:
            return False
        if robot is None:
            return True
        busy = self._robot_busy.get(robot, 0)
        if busy >= self.options.window:
            return False
        self._robot_busy[robot] = busy + 1
        return True

    def _busy(self, robot: str | None) -> ServeError:
        if robot is not None and self._robot_busy.get(robot, 0) >= self.options.window:
            n = self.options.window
            why = f"robot {robot!r} has {n} observations in flight (the window); wait for their replies"
        else:
            why = f"{len(self._tasks)} requests in progress; retry later"
        return ServeError("RESOURCE_EXHAUSTED", why)

    def _admit_query(self, query: zenoh.Query, payload: bytes, caller: Caller, arrival: float) -> None:
        robot = caller.robot
        if self._hold(robot):
            task = self._spawn(self._answer_query(query, payload, caller, arrival))
            if robot is not None:
                task.add_done_callback(lambda _t, robot=robot: self._release(robot))
            return
        err = self.service.failed("zenoh", self._busy(robot))
        try:
            with query:
                self._reply_err(query, self.service.error_message(err, None, robot or "").SerializeToString())
        except Exception:
            log.debug("zenoh busy reply failed", exc_info=True)

    def _admit_sample(self, robot: str, payload: bytes, caller: Caller, arrival: float) -> None:
        if self._hold(robot):
            self._spawn(self._answer_sample(robot, payload, caller, arrival)).add_done_callback(
                lambda _t, robot=robot: self._release(robot)
            )
            return
        err = self.service.failed("zenoh_pubsub", self._busy(robot))
        msg = pb.Observation()
        with contextlib.suppress(Exception):  # only for the request id; a bad payload is fine here
            msg.ParseFromString(payload)
        try:
            key = self.keys.actions(robot)
            self._publish(
                self._publisher(robot),
                key,
                caller,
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

    # -- event loop -------------------------------------------------------------------------------
    @staticmethod
    def _tag(caller: Caller, key_expr: str, payload: bytes) -> bytes | None:
        """The reply's attachment: its tag for the caller's request when a token is set."""
        return None if caller.keys is None else sign_reply(caller.keys, key_expr, caller.counter, payload)

    def _reply(self, query: zenoh.Query, caller: Caller, key_expr: str, payload: bytes) -> None:
        query.reply(key_expr, payload, attachment=self._tag(caller, key_expr, payload))

    @staticmethod
    def _reply_err(query: zenoh.Query, payload: bytes) -> None:
        # Zenoh's reply_err carries no attachment, so query errors are not tagged: a client
        # only counts errors and never moves the robot on one.
        query.reply_err(payload)

    def _publish(self, pub: Any, key_expr: str, caller: Caller, reply: pb.StreamReply) -> None:
        payload = reply.SerializeToString()
        pub.put(payload, attachment=self._tag(caller, key_expr, payload))

    async def _answer_query(self, query: zenoh.Query, payload: bytes, caller: Caller, arrival: float) -> None:
        call = Call("zenoh", f"zenoh-query-{id(query)}", arrival)
        try:
            with query:
                async for reply in self.service.handle(call, payload, CSP_V1):
                    if isinstance(reply, pb.ActionChunk):
                        self._reply(query, caller, self.key_infer, reply.SerializeToString())
                    else:
                        self._reply_err(query, reply.SerializeToString())
        except Exception:  # a reply to a vanished querier must not take the transport down
            log.debug("zenoh query reply failed", exc_info=True)

    async def _answer_spec(self, query: zenoh.Query, caller: Caller) -> None:
        try:
            with query:
                self._reply(query, caller, self.key_spec, self.service.spec.SerializeToString())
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

    async def _answer_sample(self, robot: str, payload: bytes, caller: Caller, arrival: float) -> None:
        call = Call("zenoh_pubsub", robot, arrival, echo=robot)  # the robot id is its session id
        key = self.keys.actions(robot)
        try:
            pub = self._publisher(robot)
            async for reply in self.service.handle(call, payload, CSP_V1):
                if isinstance(reply, pb.ActionChunk):
                    self._publish(pub, key, caller, pb.StreamReply(chunk=reply))
                else:
                    self._publish(pub, key, caller, pb.StreamReply(error=reply))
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
