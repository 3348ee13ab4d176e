"""Zenoh transport: the same protobuf payloads as gRPC (CONTRACTS §5).

Two ways to talk to the server's key expressions (``<p>`` = prefix, ``csp`` by default):

* ``pubsub`` (default): observations are put on ``<p>/<robot_id>/obs`` and ``StreamReply``
  messages (COARSE/FINAL chunks, errors) arrive on ``<p>/<robot_id>/actions``: the lowest
  overhead, one publisher and one subscriber for the whole run;
* ``query``: each observation is a ``get`` on the ``<p>/infer`` queryable whose replies are
  ``ActionChunk`` (or ``Error`` as a reply error), consolidation off so COARSE and FINAL both
  arrive.

The spec comes from the ``<p>/spec`` queryable. The session is a peer that connects to the
given endpoint only (multicast scouting off); Zenoh re-establishes the link by itself after
an outage, and since the robot id (= session id) and key expressions do not change, the
session resumes as soon as it is back. Link state is the presence of a connected peer or
router (``session.info``), checked every 100 ms by a watcher thread. Zenoh delivers replies
on its own threads, which only decode and queue them.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time

import zenoh

from csp_protos.codec import pb

from ..messages import PolicySpec
from ..transport import BackgroundTransport, Request, TransportError
from .wire import chunk_from_proto, encode_request, error_from_proto, spec_from_proto

__all__ = ["ZenohTransport"]


def _config(endpoint: str) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("listen/endpoints", json.dumps([]))
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


class ZenohTransport(BackgroundTransport):
    """See the module doc. ``robot_id`` names the pub/sub keys and the server session."""

    def __init__(
        self,
        endpoint: str,
        *,
        robot_id: str = "robot0",
        prefix: str = "csp",
        mode: str = "pubsub",
        token: str | None = None,
        image_encoding: str = "jpeg",
        query_timeout_s: float = 5.0,
    ) -> None:
        if mode not in ("pubsub", "query"):
            raise ValueError(f"zenoh mode must be pubsub or query, got {mode!r}")
        if not robot_id or "/" in robot_id or "*" in robot_id:
            raise ValueError(f"robot id {robot_id!r} must be a single key-expression chunk")
        super().__init__(session_id=robot_id)
        self.endpoint = endpoint
        self.prefix = prefix.strip("/")
        self.mode = mode
        self.image_encoding = image_encoding
        self.query_timeout_s = query_timeout_s
        self._attachment = f"Bearer {token}".encode() if token else None
        self._session: zenoh.Session | None = None
        self._pub = None
        self._sub = None
        self._watch: threading.Thread | None = None

    # ------------------------------------------------------------------ plumbing
    def _linked(self) -> bool:
        s = self._session
        if s is None:
            return False
        try:
            info = s.info
            return bool(list(info.peers_zid()) or list(info.routers_zid()))
        except Exception:
            return False

    def _open(self, timeout_s: float) -> PolicySpec:
        try:
            self._session = zenoh.open(_config(self.endpoint))
        except Exception as exc:
            raise TransportError(f"zenoh {self.endpoint}: cannot open a session ({exc})") from None
        deadline = time.monotonic() + timeout_s
        last_err = "no reply"
        while time.monotonic() < deadline:
            try:
                for reply in self._session.get(
                    f"{self.prefix}/spec", attachment=self._attachment, timeout=min(2.0, timeout_s)
                ):
                    if reply.ok is not None:
                        spec = spec_from_proto(pb.PolicySpec.FromString(reply.ok.payload.to_bytes()))
                        self._declare()
                        return spec
                    err = pb.Error.FromString(reply.err.payload.to_bytes())
                    last_err = f"{err.code}: {err.message}"
                    if err.code == "UNAUTHENTICATED":
                        raise TransportError(f"zenoh {self.endpoint}: {last_err}")
            except TransportError:
                raise
            except Exception as exc:
                last_err = str(exc)
            time.sleep(0.05)
        raise TransportError(f"zenoh {self.endpoint}: no policy spec on {self.prefix}/spec ({last_err})")

    def _declare(self) -> None:
        s = self._session
        assert s is not None
        if self.mode == "pubsub":
            self._pub = s.declare_publisher(f"{self.prefix}/{self.session_id}/obs")
            self._sub = s.declare_subscriber(f"{self.prefix}/{self.session_id}/actions", self._on_sample)
        self._watch = threading.Thread(target=self._watch_link, name="ZenohTransport-link", daemon=True)
        self._watch.start()

    def _watch_link(self) -> None:
        while not self._closed.wait(0.1):
            if self._linked():
                self._on_link_up()
            else:
                self._on_link_down()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            reply = pb.StreamReply.FromString(sample.payload.to_bytes())
        except Exception:
            return
        kind = reply.WhichOneof("body")
        if kind == "chunk":
            self._deliver(chunk_from_proto(reply.chunk))
        elif kind == "error":
            self._deliver(error_from_proto(reply.error))

    def _on_reply(self, reply: zenoh.Reply) -> None:
        try:
            if reply.ok is not None:
                self._deliver(chunk_from_proto(pb.ActionChunk.FromString(reply.ok.payload.to_bytes())))
            else:
                self._deliver(error_from_proto(pb.Error.FromString(reply.err.payload.to_bytes())))
        except Exception:
            return

    def _send(self, req: Request) -> None:
        if self._session is None or self.spec is None:
            raise TransportError("zenoh session is not open")
        payload = encode_request(req, self.spec, self.session_id, image_encoding=self.image_encoding)
        data = payload.SerializeToString()
        if self.mode == "pubsub":
            assert self._pub is not None
            self._pub.put(data, attachment=self._attachment)
        else:
            self._session.get(
                f"{self.prefix}/infer",
                self._on_reply,
                payload=data,
                attachment=self._attachment,
                timeout=self.query_timeout_s,
                consolidation=zenoh.ConsolidationMode.NONE,
            )

    def _close(self) -> None:
        for d in (self._sub, self._pub):
            if d is not None:
                with contextlib.suppress(Exception):
                    d.undeclare()
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
            self._session = None
