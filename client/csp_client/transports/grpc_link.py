"""gRPC link: one long-lived ``StreamInfer`` stream, reconnected with backoff.

``send`` encodes the observation and hands it to the current stream's queue, which gRPC's
own thread drains through the stream's request iterator; a receive thread reads the
replies (COARSE then FINAL chunks, per-observation errors).

**A dead server** (killed: the TCP reset arrives at once) ends the stream with an error.
**A hung one** (stopped, deadlocked, its host frozen) keeps the connection open and says
nothing, and keepalive cannot find it quickly: servers refuse pings more often than every
5 s (``GOAWAY too_many_pings``). So the link keeps its own :class:`~csp_client.link.Liveness`:
every reply counts as hearing from the server, and when the server has been quiet for
0.25 s a watcher thread sends it a probe, the standard ``grpc.health.v1.Health/Check``
(no token needed, answered by the server's event loop even while a model computes). Any
answer counts; nothing heard for ``silence_s`` (the client's link timeout, 1 s by default)
and the stream is cancelled as hung.

Either way the link reports itself down, and the receive thread reconnects: it re-reads the
spec (refusing a server whose chunk length or action layout changed under us), opens a new
stream under the same session id (so the server's per-session state resumes) and reports
itself up again. Reconnection is quick by design: GetSpec waits for the channel
(``wait_for_ready``), whose own reconnect backoff is capped at 250 ms, and the attempts are
at most 250 ms apart (backoff reset each time the link comes back), so the link is up
again within about 0.3 s of a restarted server being ready. What was queued on a broken
stream is lost; the mailbox holds back (or drops as stale) what came meanwhile.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Iterator

import grpc

from csp_protos.codec import CodecError, pb, spec_from_proto
from csp_protos.v1 import policy_pb2_grpc as pb_grpc

from ..link import Backoff, LinkError, LinkEvents, Liveness, same_policy_shape
from ..messages import PolicySpec, Request
from ..threads import start_thread
from .wire import encode_request, reply_from_stream

__all__ = ["GrpcLink"]

#: The standard health check, called with raw bytes (an empty HealthCheckRequest), so the
#: client needs no grpc-health package; any answer at all shows the server is alive.
HEALTH_CHECK = "/grpc.health.v1.Health/Check"
#: Probe answers that do not prove the server is alive (the call never reached it).
_NOT_HEARD = (grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED)


class GrpcLink:
    """Client side of ``csp.v1.PolicyService`` over gRPC (see module doc).

    Args:
        target: ``HOST:PORT``.
        session_id: robot/session id the server keeps state under.
        token: bearer token (``--token-file``), or None.
        image_encoding: ``jpeg``, ``png`` or ``raw`` for raw camera frames (frames the
            client's cameras encoded already go out as they are).
        jpeg_quality: JPEG quality of raw frames encoded here.
        keepalive_ms: HTTP/2 keepalive ping period (servers refuse less than 5 s).
        silence_s: the server is hung after this long without a reply or a probe answer (0: off).
    """

    def __init__(
        self,
        target: str,
        *,
        session_id: str = "csp-client",
        token: str | None = None,
        image_encoding: str = "jpeg",
        jpeg_quality: int = 90,
        keepalive_ms: int = 10_000,
        silence_s: float = 1.0,
    ) -> None:
        if keepalive_ms < 5_000:
            raise ValueError("keepalive_ms must be >= 5000 (servers refuse more frequent pings)")
        self.target = target
        self.session_id = session_id
        self.image_encoding = image_encoding
        self.jpeg_quality = jpeg_quality
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self._options = [
            # Keepalive only keeps NATs and proxies from dropping us; hangs are found by the probes.
            ("grpc.keepalive_time_ms", keepalive_ms),
            ("grpc.keepalive_timeout_ms", min(keepalive_ms, 5_000)),
            ("grpc.keepalive_permit_without_calls", 0),
            ("grpc.initial_reconnect_backoff_ms", 50),
            ("grpc.min_reconnect_backoff_ms", 50),
            ("grpc.max_reconnect_backoff_ms", 250),
            ("grpc.max_receive_message_length", 32 << 20),
            ("grpc.max_send_message_length", 32 << 20),
        ]
        self.spec: PolicySpec | None = None
        self.liveness = Liveness(silence_s)
        #: Streams cancelled because the server went silent (hangs found).
        self.hangs = 0
        self._events: LinkEvents | None = None
        self._closed = threading.Event()
        self._channel: grpc.Channel | None = None
        self._stub: pb_grpc.PolicyServiceStub | None = None
        self._health = None
        self._call = None
        self._outq: queue.SimpleQueue[pb.Observation] | None = None
        self._gen = 0
        self._up = False
        self._threads: list[threading.Thread] = []

    # -------------------------------------------------------------------- Link
    def open(self, events: LinkEvents, timeout_s: float) -> PolicySpec:
        self._join()
        self._events = events
        self._closed.clear()
        if self._channel is not None:
            self._channel.close()
        self._channel = grpc.insecure_channel(self.target, options=self._options)
        self._stub = pb_grpc.PolicyServiceStub(self._channel)
        self._health = self._channel.unary_unary(HEALTH_CHECK)
        try:
            self.spec = self._get_spec(timeout_s)
        except LinkError:
            self._channel.close()
            self._channel = None
            raise
        self._start_stream()  # before returning, so the first send has a stream to go to
        self._up = True
        self._threads = [  # off real-time even when opened from the arm's control thread
            start_thread(self._recv_loop, name="GrpcLink-recv"),
            start_thread(self._watch_loop, name="GrpcLink-watch"),
        ]
        return self.spec

    def send(self, request: Request) -> None:
        q, spec = self._outq, self.spec
        if q is None or spec is None:
            raise LinkError(f"gRPC {self.target}: no stream")
        q.put(
            encode_request(
                request,
                spec,
                self.session_id,
                image_encoding=self.image_encoding,
                jpeg_quality=self.jpeg_quality,
            )
        )

    def close(self) -> None:
        self._closed.set()
        call = self._call
        if call is not None:
            call.cancel()
        if self._channel is not None:
            self._channel.close()
        self._join()

    def _join(self) -> None:
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads = []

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
                if code == "DEADLINE_EXCEEDED":  # connected (csp_core.reach checked), never answered
                    raise LinkError(
                        f"gRPC {self.target}: no answer to GetSpec within {timeout_s:g} s"
                        " (DEADLINE_EXCEEDED): is a csp-server listening there, and ready?"
                        " (--connect-timeout S waits longer for one still loading its model)"
                    ) from None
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
        self.liveness.restart()

    def _requests(self, q: queue.SimpleQueue[pb.Observation], gen: int) -> Iterator[pb.Observation]:
        """The stream's request iterator (pulled by gRPC's thread), until the stream is replaced."""
        while not self._closed.is_set() and gen == self._gen:
            try:
                yield q.get(timeout=0.2)
            except queue.Empty:
                continue

    def _report(self, up: bool) -> None:
        """Tell the events about a change of state (only changes)."""
        if up == self._up or self._events is None:
            return
        self._up = up
        if up:
            self._events.link_up()
        else:
            self._events.link_down()

    def _recv_loop(self) -> None:
        events = self._events
        assert events is not None
        backoff = Backoff(initial_s=0.05, max_s=0.25)
        while not self._closed.is_set():
            try:
                for msg in self._call:
                    self.liveness.heard()
                    self._report(True)
                    reply = reply_from_stream(msg)
                    if reply is not None:
                        events.deliver(reply)
                if self._closed.is_set():
                    return
            except Exception:  # grpc.RpcError (a broken or cancelled stream), or a broken channel
                if self._closed.is_set():
                    return
            # the stream ended (the server shut down), broke, or was cancelled as hung:
            # down until a new one is up
            self._outq = None
            self._gen += 1  # retire this stream's request iterator
            self._report(False)
            backoff.reset()
            while not self._closed.wait(backoff.next()):
                try:
                    self._resume()
                except Exception:  # LinkError: not back yet (or a different policy: closed)
                    continue
                backoff.reset()  # back: a later outage starts again from the shortest wait
                self._report(True)
                break

    def _watch_loop(self) -> None:
        """Probe a quiet server; cancel the stream of a silent (hung) one."""
        while not self._closed.wait(0.025):
            if self._outq is None:
                continue  # no stream: the receive thread is reconnecting
            now = time.monotonic()
            if self.liveness.silent(now):
                self.hangs += 1
                call = self._call
                if call is not None:
                    call.cancel()  # the receive thread sees it end, reports down, reconnects
                self.liveness.restart()
                continue
            if self.liveness.probe_due(now):
                self._probe()

    def _probe(self) -> None:
        health = self._health
        if health is None:
            return
        with contextlib.suppress(Exception):  # a closing channel
            fut = health.future(b"", timeout=max(0.05, self.liveness.silence_s))
            fut.add_done_callback(self._probe_done)

    def _probe_done(self, fut: grpc.Future) -> None:
        try:
            exc = fut.exception()
        except Exception:  # cancelled
            return
        if exc is None or getattr(exc, "code", lambda: None)() not in _NOT_HEARD:
            self.liveness.heard()  # an answer, even an error status, comes from a live server

    def _resume(self) -> None:
        """Re-read the spec (still the same policy shape?) and open a new stream, same session id."""
        old = self.spec
        spec = self._get_spec(timeout_s=1.0)
        if old is not None and not same_policy_shape(old, spec):
            self._closed.set()
            raise LinkError(
                f"the server now serves chunk {spec.chunk} / {spec.action_dim}-D at {spec.control_hz} Hz, "
                f"not chunk {old.chunk} / {old.action_dim}-D at {old.control_hz} Hz"
            )
        self.spec = spec
        self._start_stream()
