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
given endpoint only (multicast scouting off); Zenoh re-establishes the link by itself after
an outage, and since the robot id (= session id) and key expressions do not change, the
session resumes as soon as it is back. Link state is the presence of a connected peer or
router (``session.info``), checked every 100 ms by a watcher thread. Zenoh delivers replies
on its own threads, which only decode them and hand them to the link's events.
"""

from __future__ import annotations

import contextlib
import threading
import time

import zenoh

from csp_protos.codec import CodecError, pb, spec_from_proto
from csp_protos.keys import DEFAULT_PREFIX, ZenohKeys, check_robot_id
from csp_protos.zenoh_config import build_config

from ..link import LinkError, LinkEvents
from ..messages import PolicySpec, Request
from .wire import encode_request, reply_from_chunk, reply_from_error, reply_from_stream

__all__ = ["ZenohLink"]


class ZenohLink:
    """See the module doc. ``robot_id`` names the pub/sub keys and the server session."""

    def __init__(
        self,
        endpoint: str,
        *,
        robot_id: str = "robot0",
        prefix: str = DEFAULT_PREFIX,
        mode: str = "pubsub",
        token: str | None = None,
        image_encoding: str = "jpeg",
        query_timeout_s: float = 5.0,
    ) -> None:
        if mode not in ("pubsub", "query"):
            raise ValueError(f"zenoh mode must be pubsub or query, got {mode!r}")
        self.robot_id = check_robot_id(robot_id)
        self.keys = ZenohKeys(prefix)
        self.endpoint = endpoint
        self.mode = mode
        self.image_encoding = image_encoding
        self.query_timeout_s = query_timeout_s
        self.spec: PolicySpec | None = None
        self._attachment = f"Bearer {token}".encode() if token else None
        self._events: LinkEvents | None = None
        self._closed = threading.Event()
        self._session: zenoh.Session | None = None
        self._pub = None
        self._sub = None
        self._watch: threading.Thread | None = None

    # -------------------------------------------------------------------- Link
    def open(self, events: LinkEvents, timeout_s: float) -> PolicySpec:
        self._events = events
        try:
            self._session = zenoh.open(build_config(connect=[self.endpoint]))
        except Exception as exc:
            raise LinkError(f"zenoh {self.endpoint}: cannot open a session ({exc})") from None
        self.spec = self._get_spec(timeout_s)
        if self.mode == "pubsub":
            self._pub = self._session.declare_publisher(self.keys.obs(self.robot_id))
            self._sub = self._session.declare_subscriber(self.keys.actions(self.robot_id), self._on_sample)
        self._watch = threading.Thread(target=self._watch_link, name="ZenohLink-watch", daemon=True)
        self._watch.start()
        return self.spec

    def send(self, request: Request) -> None:
        session, spec = self._session, self.spec
        if session is None or spec is None:
            raise LinkError("zenoh session is not open")
        data = encode_request(
            request, spec, self.robot_id, image_encoding=self.image_encoding
        ).SerializeToString()
        try:
            if self.mode == "pubsub":
                assert self._pub is not None
                self._pub.put(data, attachment=self._attachment)
            else:
                session.get(
                    self.keys.infer,
                    self._on_reply,
                    payload=data,
                    attachment=self._attachment,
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
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
            self._session = None
        if self._watch is not None and self._watch is not threading.current_thread():
            self._watch.join(timeout=2.0)

    # ---------------------------------------------------------------- plumbing
    def _get_spec(self, timeout_s: float) -> PolicySpec:
        assert self._session is not None
        deadline = time.monotonic() + timeout_s
        last_err = "no reply"
        while time.monotonic() < deadline:
            try:
                for reply in self._session.get(
                    self.keys.spec, attachment=self._attachment, timeout=min(2.0, timeout_s)
                ):
                    if reply.ok is not None:
                        return spec_from_proto(pb.PolicySpec.FromString(reply.ok.payload.to_bytes()))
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

    def _watch_link(self) -> None:
        events = self._events
        assert events is not None
        while not self._closed.wait(0.1):
            if self._linked():
                events.link_up()
            else:
                events.link_down()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            reply = reply_from_stream(pb.StreamReply.FromString(sample.payload.to_bytes()))
        except Exception:  # not a StreamReply: not for us
            return
        if reply is not None and self._events is not None:
            self._events.deliver(reply)

    def _on_reply(self, reply: zenoh.Reply) -> None:
        try:
            if reply.ok is not None:
                out = reply_from_chunk(pb.ActionChunk.FromString(reply.ok.payload.to_bytes()))
            else:
                out = reply_from_error(pb.Error.FromString(reply.err.payload.to_bytes()))
        except Exception:  # undecodable: nothing to say about which request it was
            return
        if self._events is not None:
            self._events.deliver(out)
