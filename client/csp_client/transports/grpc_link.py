"""gRPC link: one long-lived ``StreamInfer`` stream, reconnected with backoff.

``send`` encodes the observation and hands it to the current stream's queue, which gRPC's
own thread drains through the stream's request iterator; a receive thread reads the
replies (COARSE then FINAL chunks, per-observation errors). When the stream breaks (server
killed: the TCP reset arrives at once; a silent network: the control loop's link timeout,
and keepalive pings every 10 s) the link reports itself down, and the receive thread
reconnects with exponential backoff, re-reads the spec (refusing a server whose chunk
length or action layout changed under us), opens a new stream under the same session id
(so the server's per-session state resumes) and reports itself up again. What was queued
on a broken stream is lost; the mailbox holds back (or drops as stale) what came meanwhile.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator

import grpc

from csp_protos.codec import CodecError, pb, spec_from_proto
from csp_protos.v1 import policy_pb2_grpc as pb_grpc

from ..link import Backoff, LinkError, LinkEvents
from ..messages import PolicySpec, Request
from .wire import encode_request, reply_from_stream

__all__ = ["GrpcLink"]


class GrpcLink:
    """Client side of ``csp.v1.PolicyService`` over gRPC (see module doc).

    Args:
        target: ``HOST:PORT``.
        session_id: robot/session id the server keeps state under.
        token: bearer token (``--token-file``), or None.
        image_encoding: ``jpeg``, ``png`` or ``raw`` for camera frames.
    """

    def __init__(
        self,
        target: str,
        *,
        session_id: str = "csp-client",
        token: str | None = None,
        image_encoding: str = "jpeg",
        keepalive_ms: int = 10_000,
    ) -> None:
        self.target = target
        self.session_id = session_id
        self.image_encoding = image_encoding
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self._options = [
            # Servers refuse pings more often than every 5 s (csp-server: GOAWAY too_many_pings);
            # a dead server is seen at once through the TCP reset, a silent link by the loop's
            # link timeout, so keepalive only has to keep NATs and proxies from dropping us.
            ("grpc.keepalive_time_ms", keepalive_ms),
            ("grpc.keepalive_timeout_ms", min(keepalive_ms, 5_000)),
            ("grpc.keepalive_permit_without_calls", 0),
            ("grpc.initial_reconnect_backoff_ms", 50),
            ("grpc.max_reconnect_backoff_ms", 1000),
            ("grpc.max_receive_message_length", 32 << 20),
            ("grpc.max_send_message_length", 32 << 20),
        ]
        self.spec: PolicySpec | None = None
        self._events: LinkEvents | None = None
        self._closed = threading.Event()
        self._channel: grpc.Channel | None = None
        self._stub: pb_grpc.PolicyServiceStub | None = None
        self._call = None
        self._outq: queue.SimpleQueue[pb.Observation] | None = None
        self._gen = 0
        self._recv: threading.Thread | None = None

    # -------------------------------------------------------------------- Link
    def open(self, events: LinkEvents, timeout_s: float) -> PolicySpec:
        self._events = events
        if self._channel is not None:
            self._channel.close()
        self._channel = grpc.insecure_channel(self.target, options=self._options)
        self._stub = pb_grpc.PolicyServiceStub(self._channel)
        self.spec = self._get_spec(timeout_s)
        self._start_stream()  # before returning, so the first send has a stream to go to
        self._recv = threading.Thread(target=self._recv_loop, name="GrpcLink-recv", daemon=True)
        self._recv.start()
        return self.spec

    def send(self, request: Request) -> None:
        q, spec = self._outq, self.spec
        if q is None or spec is None:
            raise LinkError(f"gRPC {self.target}: no stream")
        q.put(encode_request(request, spec, self.session_id, image_encoding=self.image_encoding))

    def close(self) -> None:
        self._closed.set()
        call = self._call
        if call is not None:
            call.cancel()
        if self._channel is not None:
            self._channel.close()
        if self._recv is not None and self._recv is not threading.current_thread():
            self._recv.join(timeout=2.0)

    # ---------------------------------------------------------------- plumbing
    def _get_spec(self, timeout_s: float) -> PolicySpec:
        """GetSpec, waiting for the channel and for a server that is still loading its model."""
        assert self._stub is not None
        deadline = time.monotonic() + timeout_s
        while True:
            left = max(0.05, deadline - time.monotonic())
            try:
                msg = self._stub.GetSpec(
                    pb.GetSpecRequest(), timeout=left, metadata=self._metadata, wait_for_ready=True
                )
                break
            except grpc.RpcError as exc:
                code = exc.code().name if hasattr(exc, "code") else "UNKNOWN"
                detail = exc.details() if hasattr(exc, "details") else str(exc)
                if code == "UNAVAILABLE" and time.monotonic() + 0.1 < deadline and not self._closed.is_set():
                    time.sleep(0.1)  # up but not ready (model loading / warming up)
                    continue
                raise LinkError(f"gRPC {self.target}: GetSpec failed: {code}: {detail}") from None
        try:
            return spec_from_proto(msg)
        except CodecError as exc:
            raise LinkError(f"gRPC {self.target}: unusable policy spec: {exc}") from None

    def _start_stream(self) -> None:
        assert self._stub is not None
        self._gen += 1
        q: queue.SimpleQueue[pb.Observation] = queue.SimpleQueue()
        self._call = self._stub.StreamInfer(self._requests(q, self._gen), metadata=self._metadata)
        self._outq = q

    def _requests(self, q: queue.SimpleQueue[pb.Observation], gen: int) -> Iterator[pb.Observation]:
        """The stream's request iterator (pulled by gRPC's thread), until the stream is replaced."""
        while not self._closed.is_set() and gen == self._gen:
            try:
                yield q.get(timeout=0.2)
            except queue.Empty:
                continue

    def _recv_loop(self) -> None:
        events = self._events
        assert events is not None
        backoff = Backoff()
        while not self._closed.is_set():
            try:
                for msg in self._call:
                    events.link_up()
                    backoff.reset()
                    reply = reply_from_stream(msg)
                    if reply is not None:
                        events.deliver(reply)
                if self._closed.is_set():
                    return
            except Exception:  # grpc.RpcError, or a broken channel
                if self._closed.is_set():
                    return
            # the stream ended (the server shut down) or broke: down until a new one is up
            self._outq = None
            self._gen += 1  # retire this stream's request iterator
            events.link_down()
            while not self._closed.wait(backoff.next()):
                try:
                    self._resume()
                except Exception:  # LinkError: not back yet (or a different policy: closed)
                    continue
                events.link_up()
                break

    def _resume(self) -> None:
        """Re-read the spec (still the same policy shape?) and open a new stream, same session id."""
        old = self.spec
        spec = self._get_spec(timeout_s=1.0)
        if old is not None and (spec.chunk, spec.action_dim, spec.control_hz) != (
            old.chunk,
            old.action_dim,
            old.control_hz,
        ):
            self._closed.set()
            raise LinkError(
                f"the server now serves chunk {spec.chunk} / {spec.action_dim}-D at {spec.control_hz} Hz, "
                f"not chunk {old.chunk} / {old.action_dim}-D at {old.control_hz} Hz"
            )
        self.spec = spec
        self._start_stream()
