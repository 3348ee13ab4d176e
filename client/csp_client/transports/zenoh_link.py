"""Zenoh link: the same protobuf payloads as gRPC (docs/interfaces.md §5).

Two ways to talk to the server's key expressions (:class:`csp_protos.keys.ZenohKeys`, the
one place they are defined; prefix ``csp`` by default):

* ``pubsub`` (default): observations are put on ``keys.obs(robot_id)`` and ``StreamReply``
  messages (COARSE/FINAL chunks, errors) arrive on ``keys.actions(robot_id)``: the lowest
  overhead, one publisher and one subscriber for the whole run;
* ``query``: each observation is a ``get`` on the ``keys.infer`` queryable whose replies are
  ``ActionChunk`` (or ``Error`` as a reply error), consolidation off so COARSE and FINAL both
  arrive.

The spec comes from the ``keys.spec`` queryable. The session is a peer that connects to the
given endpoint only (multicast scouting off, reconnection retried every 100 to 250 ms), or
what a ``--zenoh-config`` file says (Zenoh's own JSON5: TLS, mutual TLS, access control),
with the URL's endpoint as its connect endpoint. Zenoh re-establishes the link by itself
after an outage, and since the robot id (= session id) and key expressions do not change,
the session resumes as soon as it is back.

**Authentication without the token on the wire.** With a token this link derives the
robot's own request and reply keys from it and the robot id (:mod:`csp_protos.reply_auth`)
and sends neither the token nor a key: every observation, query and spec probe carries a tag
over its key, the robot id, a counter that increases with every request, and the payload,
which the server checks (a replayed request is dropped there). Every reply must carry the
server's tag for this robot and for a request this link sent, and name that request's id;
anything else (a chunk published on ``<prefix>/<robot>/actions`` by another peer, a recorded
reply replayed or moved from another robot, an answer to our query from a rogue queryable)
is dropped and reported through ``events.unverified`` (the mailbox counts it). Query errors
cannot carry a tag (Zenoh's ``reply_err`` has no attachment): they are delivered as
untrusted :class:`~csp_client.messages.ReplyError`s, which never move the robot and never
complete a request. Without a token nothing can be verified. A listener still reads
observations and chunks: confidentiality needs Zenoh TLS (``--zenoh-config``).

**Link state** is "a peer or router is connected and the server was heard from within the
link timeout" (:class:`~csp_client.link.Liveness`): every verified reply counts, and when
the server is quiet a probe (a query on ``keys.spec``, verified too) goes out every
0.25 s, so a killed, hung or impersonated server is reported down within the link timeout.
Zenoh delivers replies on its own threads, which only verify and decode them and hand them
to the link's events.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import threading
import time
from collections import OrderedDict

import zenoh

from csp_protos.codec import CodecError, pb, spec_from_proto
from csp_protos.keys import DEFAULT_PREFIX, ZenohKeys, check_robot_id
from csp_protos.reply_auth import (
    RequestCounter,
    reply_counter,
    robot_keys,
    root_key,
    sign_request,
    verify_reply,
)
from csp_protos.zenoh_config import build_config

from ..link import LinkError, LinkEvents, Liveness, same_policy_shape
from ..messages import PolicySpec, ReplyError, Request
from ..threads import start_thread
from .wire import encode_request, reply_from_chunk, reply_from_error, reply_from_stream

__all__ = ["ZenohLink", "session_config"]

log = logging.getLogger("csp_client.zenoh")

#: Reconnection to the configured endpoint after an outage (Zenoh's default starts at 1 s).
RETRY = {"period_init_ms": 100, "period_max_ms": 250, "period_increase_factor": 1.5}


def session_config(endpoint: str, config_file: str | None = None) -> zenoh.Config:
    """The client's session: a peer connected to ``endpoint`` only, or ``config_file`` with
    ``endpoint`` as its connect endpoint (the file brings TLS, access control, the mode)."""
    if config_file:
        cfg = build_config(config_file=config_file)
    else:
        cfg = build_config(connect=[endpoint])
        cfg.insert_json5("connect/retry", json.dumps(RETRY))
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return cfg


def _bytes(z: object) -> bytes | None:
    return None if z is None else z.to_bytes()  # type: ignore[attr-defined]


class ZenohLink:
    """See the module doc. ``robot_id`` names the pub/sub keys and the server session.

    Args:
        endpoint: Zenoh endpoint of the server (or of a router), e.g. ``tcp/127.0.0.1:7447``.
        robot_id: robot / session id (one key-expression chunk).
        prefix: the server's key-expression prefix (``--zenoh-prefix``).
        mode: ``pubsub`` or ``query``.
        token: shared token: the root of this robot's request and reply keys (never sent).
        config_file: Zenoh's own JSON5 configuration (``--zenoh-config``).
        silence_s: the server is down after this long without a verified message (0: off).
    """

    def __init__(
        self,
        endpoint: str,
        *,
        robot_id: str = "robot0",
        prefix: str = DEFAULT_PREFIX,
        mode: str = "pubsub",
        token: str | None = None,
        image_encoding: str = "jpeg",
        jpeg_quality: int = 90,
        query_timeout_s: float = 5.0,
        config_file: str | None = None,
        silence_s: float = 1.0,
    ) -> None:
        if mode not in ("pubsub", "query"):
            raise ValueError(f"zenoh mode must be pubsub or query, got {mode!r}")
        self.robot_id = check_robot_id(robot_id)
        self.keys = ZenohKeys(prefix)
        self.endpoint = endpoint
        self.mode = mode
        self.image_encoding = image_encoding
        self.jpeg_quality = jpeg_quality
        self.query_timeout_s = query_timeout_s
        self.config_file = config_file
        self.spec: PolicySpec | None = None
        self._keys = robot_keys(root_key(token), self.robot_id) if token else None
        self._counter = RequestCounter()
        self._sent: OrderedDict[int, int] = OrderedDict()  # pub/sub: request counter -> request id
        self._sent_lock = threading.Lock()
        self._actions_key = self.keys.actions(self.robot_id)
        self.liveness = Liveness(silence_s)
        self._events: LinkEvents | None = None
        self._closed = threading.Event()
        self._session: zenoh.Session | None = None
        self._pub = None
        self._sub = None
        self._watch: threading.Thread | None = None
        self._up = True

    # -------------------------------------------------------------------- Link
    def open(self, events: LinkEvents, timeout_s: float) -> PolicySpec:
        self._events = events
        self._closed.clear()
        try:
            self._session = zenoh.open(session_config(self.endpoint, self.config_file))
        except ValueError as exc:  # an unreadable --zenoh-config
            raise LinkError(str(exc)) from None
        except Exception as exc:
            raise LinkError(f"zenoh {self.endpoint}: cannot open a session ({exc})") from None
        try:
            self.spec = self._get_spec(timeout_s)
        except LinkError:
            self.close()
            raise
        if self.mode == "pubsub":
            self._pub = self._session.declare_publisher(self.keys.obs(self.robot_id))
            self._sub = self._session.declare_subscriber(self._actions_key, self._on_sample)
        self.liveness.restart()
        self._up = True
        self._watch = start_thread(self._watch_link, name="ZenohLink-watch")  # off real-time
        return self.spec

    def send(self, request: Request) -> None:
        session, spec = self._session, self.spec
        if session is None or spec is None:
            raise LinkError("zenoh session is not open")
        data = encode_request(
            request, spec, self.robot_id, image_encoding=self.image_encoding, jpeg_quality=self.jpeg_quality
        ).SerializeToString()
        rid = request.request_id
        try:
            if self.mode == "pubsub":
                assert self._pub is not None
                counter, attachment = self._sign(self.keys.obs(self.robot_id), data)
                with self._sent_lock:
                    self._sent[counter] = rid
                    while len(self._sent) > self.MAX_SENT:
                        self._sent.popitem(last=False)
                self._pub.put(data, attachment=attachment)
            else:
                counter, attachment = self._sign(self.keys.infer, data)
                session.get(
                    self.keys.infer,
                    functools.partial(self._on_reply, counter, rid),
                    payload=data,
                    attachment=attachment,
                    timeout=self.query_timeout_s,
                    consolidation=zenoh.ConsolidationMode.NONE,
                )
        except Exception as exc:
            raise LinkError(f"zenoh {self.endpoint}: {exc}") from None

    def close(self) -> None:
        self._closed.set()
        for d in (self._sub, self._pub):
            if d is not None:
                with contextlib.suppress(Exception):
                    d.undeclare()
        self._sub = self._pub = None
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
            self._session = None
        if self._watch is not None and self._watch is not threading.current_thread():
            self._watch.join(timeout=2.0)

    # ------------------------------------------------------------ verification
    #: pub/sub requests whose replies are still accepted (the mailbox keeps 256 pending)
    MAX_SENT = 1024

    def _sign(self, key_expr: str, payload: bytes) -> tuple[int, bytes | None]:
        """A new request counter and the request's attachment (None without a token)."""
        counter = self._counter()
        if self._keys is None:
            return counter, None
        return counter, sign_request(self._keys, key_expr, counter, payload)

    def _verified(self, key_expr: str, counter: int, payload: bytes, attachment: bytes | None) -> bool:
        """Without a token everything passes (nothing can be checked); with one, only replies
        the server tagged for this robot and the request with ``counter``."""
        return self._keys is None or verify_reply(self._keys, key_expr, counter, payload, attachment)

    def _refuse(self, where: str) -> None:
        if self._events is not None:
            self._events.unverified(f"zenoh {where}: reply without a valid tag (not from the server)")

    # ---------------------------------------------------------------- plumbing
    def _get_spec(self, timeout_s: float) -> PolicySpec:
        assert self._session is not None
        deadline = time.monotonic() + timeout_s
        last_err = "no reply"
        while time.monotonic() < deadline and not self._closed.is_set():
            try:
                counter, attachment = self._sign(self.keys.spec, b"")
                for reply in self._session.get(
                    self.keys.spec, attachment=attachment, timeout=min(2.0, timeout_s)
                ):
                    if reply.ok is not None:
                        payload = reply.ok.payload.to_bytes()
                        if not self._verified(self.keys.spec, counter, payload, _bytes(reply.ok.attachment)):
                            self._refuse(self.keys.spec)
                            last_err = "only unauthenticated answers"
                            continue
                        return spec_from_proto(pb.PolicySpec.FromString(payload))
                    err = pb.Error.FromString(reply.err.payload.to_bytes())
                    last_err = f"{err.code}: {err.message}"
                    if err.code == "UNAUTHENTICATED":
                        raise LinkError(f"zenoh {self.endpoint}: {last_err}")
            except LinkError:
                raise
            except CodecError as exc:
                raise LinkError(f"zenoh {self.endpoint}: unusable policy spec: {exc}") from None
            except Exception as exc:
                last_err = str(exc)
            time.sleep(0.05)
        raise LinkError(f"zenoh {self.endpoint}: no policy spec on {self.keys.spec} ({last_err})")

    def _linked(self) -> bool:
        s = self._session
        if s is None:
            return False
        try:
            info = s.info
            return bool(list(info.peers_zid()) or list(info.routers_zid()))
        except Exception:
            return False

    def _probe(self) -> None:
        """Ask for the spec without waiting: a verified answer is the server's sign of life."""
        session = self._session
        if session is None:
            return
        with contextlib.suppress(Exception):
            counter, attachment = self._sign(self.keys.spec, b"")
            session.get(
                self.keys.spec,
                functools.partial(self._on_probe, counter),
                attachment=attachment,
                timeout=max(0.05, self.liveness.silence_s),
            )

    def _on_probe(self, counter: int, reply: zenoh.Reply) -> None:
        try:
            if reply.ok is None:
                return
            payload = reply.ok.payload.to_bytes()
            if not self._verified(self.keys.spec, counter, payload, _bytes(reply.ok.attachment)):
                self._refuse(self.keys.spec)
                return
            spec = spec_from_proto(pb.PolicySpec.FromString(payload))
        except Exception:
            return
        if self.spec is not None and not same_policy_shape(self.spec, spec):
            log.warning("zenoh %s: the server now serves a different policy shape; link down", self.endpoint)
            return
        self.liveness.heard()

    def _watch_link(self) -> None:
        events = self._events
        assert events is not None
        while not self._closed.wait(0.025):
            now = time.monotonic()
            if self.liveness.probe_due(now):
                self._probe()
            up = self._linked() and not self.liveness.silent(now)
            if up != self._up:
                self._up = up
                if up:
                    events.link_up()
                else:
                    events.link_down()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        attachment = _bytes(sample.attachment)
        rid: int | None = None
        if self._keys is not None:
            counter = reply_counter(attachment)
            with self._sent_lock:
                rid = None if counter is None else self._sent.get(counter)
            if (
                counter is None
                or rid is None
                or not self._verified(self._actions_key, counter, payload, attachment)
            ):
                self._refuse(self._actions_key)
                return
        try:
            reply = reply_from_stream(pb.StreamReply.FromString(payload))
        except Exception:  # not a StreamReply: not for us
            return
        if reply is not None and rid is not None and reply.request_id != rid:
            self._refuse(f"{self._actions_key} (a reply for another request)")
            return
        self.liveness.heard()
        if reply is not None and self._events is not None:
            self._events.deliver(reply)

    def _on_reply(self, counter: int, rid: int, reply: zenoh.Reply) -> None:
        try:
            if reply.ok is not None:
                payload = reply.ok.payload.to_bytes()
                if not self._verified(self.keys.infer, counter, payload, _bytes(reply.ok.attachment)):
                    self._refuse(self.keys.infer)
                    return
                out = reply_from_chunk(pb.ActionChunk.FromString(payload))
                if self._keys is not None and out.request_id != rid:
                    self._refuse(f"{self.keys.infer} (a reply for another request)")
                    return
                self.liveness.heard()
            else:
                out = reply_from_error(pb.Error.FromString(reply.err.payload.to_bytes()))
                if self._keys is not None:  # reply_err carries no tag: an error we cannot trust
                    out = ReplyError(out.code, out.message, out.request_id, out.field, trusted=False)
        except Exception:  # undecodable: nothing to say about which request it was
            return
        if self._events is not None:
            self._events.deliver(out)
