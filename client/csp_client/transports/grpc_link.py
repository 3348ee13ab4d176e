"""gRPC transport: one long-lived ``StreamInfer`` stream, reconnected with backoff.

Observations go out through the stream's request iterator, which gRPC's own thread pulls
from the single-slot outbox; replies (COARSE then FINAL chunks, per-observation errors) are
read by a receive thread. When the stream breaks (server killed: the TCP reset arrives at
once; a silent network: the control loop's link timeout, and keepalive pings every 10 s) the link is
reported down, and the receive thread reconnects with exponential backoff, re-reads the
spec (refusing a server whose chunk length or action layout changed under us) and opens a
new stream under the same session id, so the server's per-session state (instruction, last
tick) resumes. Requests that were queued while the link was down and are older than
``stale_s`` are dropped rather than sent late.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import grpc

from csp_protos.codec import pb
from csp_protos.v1 import policy_pb2_grpc as pb_grpc

from ..messages import PolicySpec
from ..transport import BackgroundTransport, Backoff, TransportError
from .wire import chunk_from_proto, encode_request, error_from_proto, spec_from_proto

__all__ = ["GrpcTransport"]


class GrpcTransport(BackgroundTransport):
    """Client side of ``csp.v1.PolicyService`` over gRPC (see module doc).

    Args:
        target: ``HOST:PORT``.
        session_id: robot/session id the server keeps state under.
        token: bearer token (``--token-file``), or None.
        image_encoding: ``jpeg``, ``png`` or ``raw`` for camera frames.
        stale_s: queued requests older than this are not sent after a reconnect.
    """

    USES_SEND_LOOP = False

    def __init__(
        self,
        target: str,
        *,
        session_id: str = "csp-client",
        token: str | None = None,
        image_encoding: str = "jpeg",
        stale_s: float = 0.5,
        keepalive_ms: int = 10_000,
    ) -> None:
        super().__init__(session_id=session_id)
        self.target = target
        self.image_encoding = image_encoding
        self.stale_s = stale_s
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
        self._channel: grpc.Channel | None = None
        self._stub: pb_grpc.PolicyServiceStub | None = None
        self._call = None
        self._gen = 0
        self._recv: threading.Thread | None = None
        self.model_version = ""

    # ------------------------------------------------------------------ plumbing
    def _new_channel(self) -> None:
        if self._channel is not None:
            self._channel.close()
        self._channel = grpc.insecure_channel(self.target, options=self._options)
        self._stub = pb_grpc.PolicyServiceStub(self._channel)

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
                raise TransportError(f"gRPC {self.target}: GetSpec failed: {code}: {detail}") from None
        self.model_version = msg.model_version
        return spec_from_proto(msg)

    def _open(self, timeout_s: float) -> PolicySpec:
        self._new_channel()
        spec = self._get_spec(timeout_s)
        self.spec = spec
        self._recv = threading.Thread(target=self._recv_loop, name="GrpcTransport-recv", daemon=True)
        self._recv.start()
        return spec

    def _close(self) -> None:
        call = self._call
        if call is not None:
            call.cancel()
        if self._channel is not None:
            self._channel.close()
        if self._recv is not None and self._recv is not threading.current_thread():
            self._recv.join(timeout=2.0)

    def _requests(self, gen: int) -> Iterator[pb.Observation]:
        """The stream's request iterator (pulled by gRPC's thread), until the stream is replaced."""
        spec = self.spec
        assert spec is not None
        while not self._closed.is_set() and gen == self._gen:
            req = self._take(0.2)
            if req is None:
                continue
            if time.monotonic() - req.sent_at > self.stale_s:
                continue
            self._stats.sent += 1
            yield encode_request(req, spec, self.session_id, image_encoding=self.image_encoding)

    def _recv_loop(self) -> None:
        backoff = Backoff()
        first = True
        while not self._closed.is_set():
            if not first:
                try:
                    self._resume()
                except TransportError:
                    self._closed.wait(backoff.next())
                    continue
            first = False
            self._gen += 1
            assert self._stub is not None
            call = self._stub.StreamInfer(self._requests(self._gen), metadata=self._metadata)
            self._call = call
            try:
                for reply in call:
                    self._on_link_up()
                    backoff.reset()
                    kind = reply.WhichOneof("body")
                    if kind == "chunk":
                        self._deliver(chunk_from_proto(reply.chunk))
                    elif kind == "error":
                        self._deliver(error_from_proto(reply.error))
                if not self._closed.is_set():  # the server ended the stream (shutting down)
                    self._on_link_down()
            except grpc.RpcError:
                if self._closed.is_set():
                    return
                self._on_link_down()
            except Exception:
                if self._closed.is_set():
                    return
                self._on_link_down()
            finally:
                self._gen += 1  # retire this stream's request iterator
            self._closed.wait(backoff.next())

    def _resume(self) -> None:
        """Reconnect and check it is still the same policy shape; the session id is kept."""
        old = self.spec
        spec = self._get_spec(timeout_s=1.0)
        if old is not None and (spec.chunk, spec.action_dim, spec.control_hz) != (
            old.chunk,
            old.action_dim,
            old.control_hz,
        ):
            self._closed.set()
            raise TransportError(
                f"the server now serves chunk {spec.chunk} / {spec.action_dim}-D at {spec.control_hz} Hz, "
                f"not chunk {old.chunk} / {old.action_dim}-D at {old.control_hz} Hz"
            )
        self.spec = spec
        self._on_link_up()
