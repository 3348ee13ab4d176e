"""``csp-server --record DIR``: every observation and reply as MCAP with the csp.v1 schemas.

Foxglove and Rerun open the files as they are (protobuf schemas embedded, zstd chunks);
``csp-data replay`` re-sends the observations to a server and compares its actions with the
recorded ones.

Channels (csp.v1 schemas as in ``protos/csp/v1/policy.proto``):

=========================  ============================  ======================================
topic                      schema                        one message per
=========================  ============================  ======================================
``/csp/spec``              ``csp.v1.PolicySpec``         file (its first message)
``/csp/observation``       ``csp.v1.Observation``        observation that reached the model or
                                                         was refused (without the frames below)
``/csp/action``            ``csp.v1.ActionChunk``        chunk sent back (COARSE and FINAL), with
                                                         timings and the model's version
``/csp/error``             ``csp.v1.Error``              observation refused or failed
``/csp/camera/<key>``      ``foxglove.CompressedImage``  frame of a spec image key (JPEG/PNG as
                           or ``foxglove.RawImage``      sent; RAW and openpi arrays as RawImage)
``/csp/plot/observation``  JSON (``csp.plot.*``)         observation: its state as float arrays
``/csp/plot/action``       JSON (``csp.plot.*``)         chunk: ``first_action``, ``steps``, timings
=========================  ============================  ======================================

Each camera frame is kept once, on its camera topic (``csp-data replay`` puts it back into
its observation by the sequence number); the JSON channels are what Foxglove's Plot panel
reads by path (``/csp/plot/action.first_action[0]``).

An observation and its replies share the MCAP ``sequence`` number, which is how replay pairs
them. ``log_time`` is when the server received the observation / produced the reply (Unix
ns). An observation with an empty ``session_id`` is recorded with the session the server
used for it (gRPC streams: the peer plus a counter), so replay keeps sessions apart. openpi
observations (msgpack dicts) are recorded as ``Observation`` with RAW images. Each file also
carries an MCAP metadata record ``csp`` (bundle, model version, server start, file number).

**Never slows the reply**: the request path only appends a reference to a bounded deque
(no serialisation, no lock, no I/O); a writer thread serialises, compresses and writes. If
the writer falls behind by ``queue_size`` items or ``queue_mb`` of observations, new items
are dropped and counted (``dropped`` in :meth:`Recorder.summary`), never waited for; a
refused observation over 1 MiB is recorded as its error only (a flood of large refused
messages kept them all in memory). **Bounded disk**: a file is closed at ``max_file_mb``
and the next one started (``csp-<start>-<n>.mcap``); the oldest ``csp-*.mcap`` files in the
folder, earlier servers' included, are deleted while the total passes ``max_total_mb``; with
``max_file_s`` a file is also closed after that many seconds.

**A full disk never takes the server down**: the recorder refuses to start (a
:class:`RecorderError`, which ``csp-server`` turns into one ``error:`` line before any port is
bound) when the folder is not writable or has less than ``min_free_mb`` free; while running,
free space under the margin (checked at each flush) finishes the file and stops recording,
and a write that fails with ``ENOSPC``/``EDQUOT`` stops it too (no file after file on a full
disk). Either way one ERROR line says why, ``stopped`` in the summary and
``csp_recorder_recording 0`` show it, records offered afterwards count as ``dropped``, and
the server goes on serving.

**Every record is accounted for**: ``records`` offered = ``messages`` written +
``dropped`` + ``write_failed``. The file on disk is readable while the server runs and after it
is killed (``kill -9``): the MCAP header is written at once and the chunk in progress is
flushed every ``flush_s`` (1 s), off the request path; only the summary section at the end
is missing then (read such a file with ``mcap.reader.NonSeekingReader``). A write error
(a full disk: ``ENOSPC``) is logged (at most once per 10 s, with the count), the records it
lost are counted as ``write_failed``, and the next record starts a new file. Stopping writes
what is queued; past the stop timeout what is left is counted as ``dropped``, never lost
silently.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import itertools
import json
import logging
import os
import shutil
import threading
import time
import weakref
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from csp_core.ratelimit import RateLimitedLog
from csp_protos.codec import from_tensor, pb, to_tensor
from csp_server import foxglove
from csp_server.metrics import RecorderStats

__all__ = ["CAMERA_TOPIC", "TOPICS", "Recorder", "RecorderError"]

log = logging.getLogger("csp_server.recorder")

TOPICS = {
    "spec": "/csp/spec",
    "observation": "/csp/observation",
    "action": "/csp/action",
    "error": "/csp/error",
    "plot_observation": "/csp/plot/observation",  # JSON: state as float arrays
    "plot_action": "/csp/plot/action",  # JSON: the chunk's actions as float arrays
}
#: + the observation key: one camera's frames as foxglove.CompressedImage (or RawImage)
CAMERA_TOPIC = "/csp/camera/"
#: Write errors that mean the disk (or the quota) is full: recording stops, the server goes on.
_FULL = (errno.ENOSPC, errno.EDQUOT)
_MB = 1 << 20
#: A refused observation larger than this is recorded as its error record only.
MAX_REFUSED_BYTES = 1 << 20


class RecorderError(Exception):
    """The recording cannot start (folder missing or not writable, too little free space)."""


class _ProtoMcap:
    """mcap-protobuf's writer (schemas registered per topic) with the MCAP writer's public
    ``flush()``, which mcap-protobuf's ``Writer`` does not expose: finishing the chunk in
    progress is what makes a running or killed recording readable."""

    def __init__(self, fh: Any, chunk_size: int) -> None:
        self._w = McapWriter(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(library="csp-server")
        self._channels: dict[str, int] = {}

    def write(self, topic: str, msg: Any, t: int, seq: int = 0) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            schema = register_schema(self._w, type(msg))
            channel = self._w.register_channel(topic, MessageEncoding.Protobuf, schema)
            self._channels[topic] = channel
        self._w.add_message(channel, log_time=t, data=msg.SerializeToString(), publish_time=t, sequence=seq)

    def write_json(self, topic: str, schema: dict[str, Any], obj: dict[str, Any], t: int, seq: int) -> None:
        """A JSON message with a JSON schema (what Foxglove's Plot panel reads by path)."""
        channel = self._channels.get(topic)
        if channel is None:
            sid = self._w.register_schema(str(schema["title"]), "jsonschema", json.dumps(schema).encode())
            channel = self._w.register_channel(topic, "json", sid)
            self._channels[topic] = channel
        data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        self._w.add_message(channel, log_time=t, data=data, publish_time=t, sequence=seq)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)

    def flush(self) -> None:
        self._w.flush()

    def finish(self) -> None:
        self._w.finish()


class Recorder:
    """Record what one server receives and sends, off the request path."""

    def __init__(
        self,
        directory: str | os.PathLike[str],
        *,
        spec: pb.PolicySpec | None = None,
        info: Mapping[str, str] | None = None,
        image_keys: set[str] | None = None,
        max_file_mb: float = 256.0,
        max_total_mb: float = 4096.0,
        queue_size: int = 8192,
        queue_mb: float = 256.0,
        flush_s: float = 1.0,
        max_file_s: float = 0.0,
        min_free_mb: float = 0.0,
        opener: Any = open,
        free_bytes: Callable[[Path], int] | None = None,
    ) -> None:
        self.dir = Path(directory)
        if not self.dir.is_dir():
            raise RecorderError(f"--record {directory}: no such directory")
        if max_file_mb <= 0 or max_total_mb < max_file_mb:
            raise ValueError("record limits: need 0 < max_file_mb <= max_total_mb")
        if max_file_s < 0 or min_free_mb < 0:
            raise ValueError("record limits: max_file_s and min_free_mb must be >= 0")
        self.max_file_s = float(max_file_s)  # 0: files rotate by size only
        self.min_free = int(min_free_mb * _MB)
        self._opener = opener  # how files are opened (tests: one whose writes fail like a full disk)
        self._free_bytes = free_bytes or (lambda d: shutil.disk_usage(d).free)
        self._check_writable()
        self._check_free("cannot start recording")
        self.spec = spec
        self.info = {k: str(v) for k, v in (info or {}).items()}
        self.image_keys = set(image_keys or ())
        self.max_file = int(max_file_mb * _MB)
        self.max_total = int(max_total_mb * _MB)
        self.queue_size = int(queue_size)
        self.queue_bytes = int(queue_mb * _MB)
        self.flush_s = float(flush_s)
        # (bytes, item); bytes counted in by the request path, out by the writer thread, so
        # each counter has one writer and no lock is needed
        self._q: collections.deque[tuple[int, tuple[Any, ...]]] = collections.deque()
        self._bytes_in = 0
        self._bytes_out = 0
        self._seq = itertools.count(1)
        self._req_seq: weakref.WeakKeyDictionary[Any, int] = weakref.WeakKeyDictionary()
        self._stamp = time.strftime("%Y%m%d-%H%M%S")
        self._files: list[Path] = []
        self._file_no = 0
        self._fh: Any = None
        self._writer: _ProtoMcap | None = None
        self.records = 0  # offered by the request path
        self.messages = 0  # written and flushed to the file
        self._dropped_full = 0  # refused by a full queue or after close (request path)
        self._dropped_stop = 0  # still queued when the stop timeout passed (writer thread)
        self.write_failed = 0  # lost to a write error
        self._unflushed = 0  # handed to the MCAP writer since the last flush
        self._flushed_at = time.monotonic()
        self._closed = False
        self._opened_at = time.monotonic()
        self._dropped_halted = 0  # offered or queued after the recording stopped (writer thread)
        self.stopped: str | None = None  # why recording stopped before close() (a full disk)
        self._fail_log = RateLimitedLog(log)
        self.deleted = 0
        self.bytes_closed = 0
        self._stop = threading.Event()
        self._abandon = threading.Event()
        self._thread = threading.Thread(target=self._run, name="csp-recorder", daemon=True)
        self._thread.start()

    def _check_writable(self) -> None:
        """A probe file is created and removed: a read-only folder (or mount) fails here, at
        start, not on the first record."""
        probe = self.dir / f".csp-write-probe-{os.getpid()}"
        try:
            fh = self._opener(probe, "wb")
            try:
                fh.write(b"csp")
                fh.flush()
            finally:
                fh.close()
        except OSError as exc:
            raise RecorderError(f"--record {self.dir}: not writable ({exc.strerror or exc})") from None
        finally:
            with contextlib.suppress(OSError):
                probe.unlink()

    def free_mb(self) -> float:
        """Free space where the recordings go, MiB (-1 when it cannot be read)."""
        try:
            return self._free_bytes(self.dir) / _MB
        except OSError:
            return -1.0

    def _short_of_space(self) -> str | None:
        """Why there is too little free space to record on (None: enough, or no margin set)."""
        if not self.min_free:
            return None
        free = self.free_mb() * _MB
        if 0 <= free < self.min_free:
            return f"{free / _MB:.0f} MiB free, less than --record-min-free-mb {self.min_free / _MB:g}"
        return None

    def _check_free(self, what: str) -> None:
        why = self._short_of_space()
        if why is not None:
            raise RecorderError(f"--record {self.dir}: {what}: {why}")

    # -- request path (cheap: an append) -------------------------------------------------------
    @property
    def dropped(self) -> int:
        return self._dropped_full + self._dropped_stop + self._dropped_halted

    @property
    def recording(self) -> bool:
        """False once recording stopped (a full disk) or was closed."""
        return self.stopped is None and not self._closed

    def _put(self, item: tuple[Any, ...], nbytes: int = 0) -> None:
        self.records += 1
        if self.stopped is not None:
            self._dropped_halted += 1
            return
        if (
            self._closed
            or len(self._q) >= self.queue_size
            or self._bytes_in - self._bytes_out + nbytes > self.queue_bytes
        ):
            self._dropped_full += 1
            return
        self._bytes_in += nbytes
        self._q.append((nbytes, item))

    def observed(self, req: Any, msg: pb.Observation, transport: str, default_session: str = "") -> None:
        """An observation that passed validation and goes to the model as ``req``."""
        seq = next(self._seq)
        self._req_seq[req] = seq
        self._put(("obs", seq, time.time_ns(), msg, default_session, transport), msg.ByteSize())

    def observed_mapping(
        self, req: Any, obs: Mapping[str, Any], session_id: str, instruction: str, transport: str
    ) -> None:
        """An openpi observation (a dict of arrays): recorded as an ``Observation``."""
        seq = next(self._seq)
        self._req_seq[req] = seq
        nbytes = sum(np.asarray(v).nbytes for v in obs.values())
        self._put(("map", seq, time.time_ns(), dict(obs), session_id, instruction), nbytes)

    def refused(self, msg: pb.Observation | None, err: Any, default_session: str = "") -> None:
        """An observation refused before it reached the model (``err``: a ServeError)."""
        seq = next(self._seq)
        now = time.time_ns()
        if msg is not None:
            size = msg.ByteSize()
            if size <= MAX_REFUSED_BYTES:
                self._put(("obs", seq, now, msg, default_session, ""), size)
            else:  # the error keeps its ids; the message itself is not kept in memory
                ids = pb.Observation(request_id=msg.request_id, session_id=msg.session_id[:256])
                msg = ids
        self._put(("err", seq, now, err, msg, default_session))

    def replied(self, req: Any, res: Any, model_version: str) -> None:
        """A chunk (``ChunkResult``) computed for ``req``."""
        seq = self._req_seq.get(req, 0)
        self._put(("act", seq, time.time_ns(), res, model_version))

    def failed(self, req: Any, err: Any) -> None:
        """``req`` failed after validation (deadline, shutdown, model error)."""
        seq = self._req_seq.get(req, 0)
        self._put(("err", seq, time.time_ns(), err, None, ""))

    # -- writer thread ---------------------------------------------------------------------------
    def _open(self) -> None:
        path = self.dir / f"csp-{self._stamp}-{self._file_no:04d}.mcap"
        self._file_no += 1
        self._fh = self._opener(path, "wb")
        self._files.append(path)
        # chunks are flushed as they fill: small enough that the file size tracks what was written
        self._writer = _ProtoMcap(self._fh, chunk_size=max(4096, min(1 << 20, self.max_file // 8)))
        self._writer.add_metadata("csp", {**self.info, "file_index": str(self._file_no - 1)})
        if self.spec is not None:
            self._writer.write(TOPICS["spec"], self.spec, time.time_ns())
        self._writer.flush()  # the header is on disk at once: a new file is never 0 bytes
        self._flushed_at = self._opened_at = time.monotonic()

    def _flush(self) -> None:
        """Finish the chunk in progress and hand it to the OS (a killed server's file keeps it);
        then, with the disk's free space under ``min_free``, stop recording with the file
        finished (readable by any MCAP reader) rather than wait for the disk to be full."""
        if self._writer is not None and self._unflushed:
            self._writer.flush()
            self.messages += self._unflushed
            self._unflushed = 0
        self._flushed_at = time.monotonic()
        if self._writer is not None and (why := self._short_of_space()) is not None:
            self._close()
            self._halt(why)

    def _close(self) -> None:
        if self._writer is not None:
            writer, fh = self._writer, self._fh
            self._writer = None
            self._fh = None
            try:
                writer.finish()
                fh.close()
            except OSError as exc:
                self._lost(exc)
                with contextlib.suppress(OSError):
                    fh.close()
                return
            self.messages += self._unflushed
            self._unflushed = 0
            with contextlib.suppress(OSError):
                self.bytes_closed += self._files[-1].stat().st_size

    def _lost(self, exc: OSError, also: int = 0) -> None:
        """A write failed: what the writer held since its last flush is lost with ``also``
        more; counted, logged (rate-limited), and the file is given up (the next record opens
        a new one). A full disk (``ENOSPC``, ``EDQUOT``) stops the recording instead: opening
        file after file on a full disk would lose every record and fill the log."""
        self.write_failed += self._unflushed + also
        self._unflushed = 0
        fh, self._writer, self._fh = self._fh, None, None
        if fh is not None:
            with contextlib.suppress(OSError):
                fh.close()
        if exc.errno in _FULL:
            self._halt(f"{exc.strerror or exc} ({self.free_mb():.0f} MiB free)")
            return
        self._fail_log.warning(
            "write",
            "recorder: writing failed in %s: %s (%d records lost so far)",
            self.dir,
            exc,
            self.write_failed,
        )

    def _halt(self, why: str) -> None:
        """Stop recording for good (the server goes on serving); said once, at ERROR."""
        if self.stopped is not None:
            return
        self.stopped = why
        log.error(
            "recorder: recording into %s stopped: %s; %d records written, %d lost to write errors;"
            " the server goes on without recording (free space, then restart to record again)",
            self.dir,
            why,
            self.messages,
            self.write_failed,
        )

    def _enforce_disk(self) -> None:
        """Delete the oldest recordings in the folder, any server's, while they pass the budget
        (this recorder's newest file, being written or just finished, is never deleted)."""
        current = self._files[-1] if self._files else None
        found = []
        for p in self.dir.glob("csp-*.mcap"):
            with contextlib.suppress(OSError):
                st = p.stat()
                found.append((st.st_mtime, p.name, p, st.st_size))
        found.sort()
        total = sum(f[3] for f in found)
        for _, name, path, size in found:
            if total <= self.max_total:
                break
            if path == current:
                continue
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                log.warning("recorder: cannot delete %s: %s", name, exc)
                continue
            total -= size
            self.deleted += 1
            log.info("recorder: deleted %s (over the %d MiB budget)", name, self.max_total // _MB)

    def _message(self, item: tuple[Any, ...]) -> tuple[str, Any, int, int]:
        """The csp.v1 record of ``item``: ``(topic, message, seq, log_time)``."""
        kind, seq, t = item[0], item[1], item[2]
        if kind == "obs":
            msg, default_session = item[3], item[4]
            if not msg.session_id and default_session:
                copy = pb.Observation()
                copy.CopyFrom(msg)
                copy.session_id = default_session
                msg = copy
            return TOPICS["observation"], msg, seq, t
        if kind == "map":
            obs, session, instruction = item[3], item[4], item[5]
            msg = pb.Observation(session_id=session, instruction=instruction)
            for key, value in obs.items():
                arr = np.asarray(value)
                if key in self.image_keys and arr.dtype == np.uint8 and arr.ndim == 3:
                    h, w, c = arr.shape
                    msg.images[key].CopyFrom(
                        pb.Image(encoding=pb.Image.RAW, data=arr.tobytes(), height=h, width=w, channels=c)
                    )
                elif arr.dtype.kind in "biuf":
                    to_tensor(arr, msg.state[key])
            return TOPICS["observation"], msg, seq, t
        if kind == "act":
            res, model_version = item[3], item[4]
            out = pb.ActionChunk(
                stage=int(res.stage),
                model_version=getattr(res, "model_version", None) or model_version,
            )
            to_tensor(np.asarray(res.actions, dtype=np.float32), out.actions)
            if res.coeff_low is not None:
                to_tensor(np.asarray(res.coeff_low, dtype=np.float32), out.coeff_low)
            if res.coeff_high is not None:
                to_tensor(np.asarray(res.coeff_high, dtype=np.float32), out.coeff_high)
            out.timings.queue_ms = res.queue_ms
            out.timings.infer_ms = res.infer_ms
            out.timings.total_ms = res.total_ms
            out.timings.batch_size = res.batch_size
            return TOPICS["action"], out, seq, t
        err, msg, default_session = item[3], item[4], item[5]
        e = pb.Error(
            code=str(getattr(err, "code", "INTERNAL")), message=str(err), field=getattr(err, "field", "")
        )
        if msg is not None:
            e.request_id = msg.request_id
            e.session_id = msg.session_id or default_session
        return TOPICS["error"], e, seq, t

    def _cameras(self, msg: pb.Observation, t: int) -> tuple[pb.Observation, list[tuple[str, Any]]]:
        """The spec's camera frames of ``msg`` as Foxglove image messages, and ``msg`` without
        them (each frame is kept once: ``csp-data replay`` puts it back by the sequence number).
        Keys the spec does not name stay in the observation (a client's keys never become
        topics)."""
        keys = [k for k in msg.images if k in self.image_keys]
        if not keys:
            return msg, []
        frames: list[tuple[str, Any]] = []
        for key in keys:
            img = msg.images[key]
            if img.encoding == pb.Image.RAW:
                c = img.channels or 3
                fm = foxglove.RawImage(
                    frame_id=key,
                    width=img.width,
                    height=img.height,
                    encoding={1: "mono8", 3: "rgb8", 4: "rgba8"}.get(c, f"8UC{c}"),
                    step=img.width * c,
                    data=img.data,
                )
            else:
                fmt = "png" if img.encoding == pb.Image.PNG else "jpeg"
                fm = foxglove.CompressedImage(frame_id=key, data=img.data, format=fmt)
            foxglove.timestamp(fm, t)
            frames.append((CAMERA_TOPIC + key, fm))
        rest = pb.Observation()
        rest.CopyFrom(msg)
        for key in keys:
            del rest.images[key]
        return rest, frames

    @staticmethod
    def _floats(tensor: Any) -> list[float] | None:
        """A tensor's values as a flat list of finite floats; None when it cannot be plotted."""
        try:
            arr = from_tensor(tensor, "state").astype(np.float64).ravel()
        except Exception:  # a refused observation's tensor may be anything
            return None
        if arr.size > 4096 or not np.isfinite(arr).all():
            return None
        return arr.tolist()

    def _plot(self, topic: str, msg: Any) -> dict[str, Any] | None:
        """The plottable JSON of a csp.v1 record (None for records with nothing to plot)."""
        if topic == TOPICS["observation"]:
            state = {k: v for k, v in ((k, self._floats(t)) for k, t in msg.state.items()) if v is not None}
            return {
                "session_id": msg.session_id,
                "request_id": msg.request_id,
                "tick": msg.tick,
                "state": state,
            }
        if topic == TOPICS["action"]:
            a = from_tensor(msg.actions, "actions").astype(np.float64)
            a = a.reshape(a.shape[0], -1) if a.ndim else a.reshape(1, 1)
            if not np.isfinite(a).all():
                return None
            tm = msg.timings
            return {
                "stage": "COARSE" if msg.stage == pb.COARSE else "FINAL",
                "first_action": a[0].tolist() if len(a) else [],
                "steps": [{"action": row} for row in a.tolist()],
                "queue_ms": tm.queue_ms,
                "infer_ms": tm.infer_ms,
                "total_ms": tm.total_ms,
                "batch_size": tm.batch_size,
            }
        return None

    def _write(self, item: tuple[Any, ...]) -> None:
        try:
            topic, msg, seq, t = self._message(item)
            frames: list[tuple[str, Any]] = []
            if topic == TOPICS["observation"]:
                msg, frames = self._cameras(msg, t)
            plot = self._plot(topic, msg)
        except Exception:  # a bad item must not end the recording
            self.write_failed += 1
            log.exception("recorder: cannot write a %s record", item[0])
            return
        try:
            if self._writer is None:
                self._open()
            assert self._writer is not None
            self._writer.write(topic, msg, t, seq)
            for frame_topic, frame in frames:
                self._writer.write(frame_topic, frame, t, seq)
            if plot is not None:
                schema = (
                    foxglove.OBSERVATION_PLOT_SCHEMA
                    if topic == TOPICS["observation"]
                    else foxglove.ACTION_PLOT_SCHEMA
                )
                plot_topic = TOPICS["plot_observation" if topic == TOPICS["observation"] else "plot_action"]
                self._writer.write_json(plot_topic, schema, plot, t, seq)
            self._unflushed += 1
            if self._fh.tell() >= self.max_file or (
                self.max_file_s and time.monotonic() - self._opened_at >= self.max_file_s
            ):
                self._close()
                self._enforce_disk()
                if (why := self._short_of_space()) is not None:  # no next file on a full disk
                    self._halt(why)
        except OSError as exc:
            self._lost(exc, also=1)

    def _run(self) -> None:
        self._enforce_disk()  # earlier servers' files count against the budget from the start
        try:
            self._open()
        except OSError as exc:
            self._lost(exc)
        while True:
            if self._abandon.is_set():  # the stop timeout passed: count, do not write, the rest
                self._dropped_stop += len(self._q)
                self._q.clear()
                break
            try:
                nbytes, item = self._q.popleft()
            except IndexError:
                if self._stop.is_set():
                    break
                if self._unflushed and time.monotonic() - self._flushed_at >= self.flush_s:
                    self._flush_safely()
                time.sleep(0.002)
                continue
            self._bytes_out += nbytes
            if self.stopped is not None:  # queued before recording stopped: counted, not written
                self._dropped_halted += 1
                continue
            self._write(item)
            if self._unflushed and time.monotonic() - self._flushed_at >= self.flush_s:
                self._flush_safely()
        self._close()
        self._enforce_disk()

    def _flush_safely(self) -> None:
        try:
            self._flush()
        except OSError as exc:
            self._lost(exc)

    # -- lifecycle -------------------------------------------------------------------------------
    def close(self, timeout: float = 10.0) -> None:
        """Write what is queued (for up to ``timeout``; what is left then is counted as
        dropped), finish the file, stop the thread. Records offered afterwards are dropped."""
        self._closed = True
        self._stop.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            self._abandon.set()
            self._thread.join(timeout)
        self._dropped_stop += len(self._q)  # appended while the writer was finishing
        self._q.clear()

    @property
    def files(self) -> list[Path]:
        return [p for p in self._files if p.exists()]

    def stats(self) -> RecorderStats:
        """The counts ``/metrics`` shows (read at scrape time; nothing on the request path)."""
        free = self.free_mb()
        return RecorderStats(
            records=self.records,
            written=self.messages,
            dropped=self.dropped,
            write_failed=self.write_failed,
            recording=self.recording,
            queued=len(self._q),
            files_deleted=self.deleted,
            free_bytes=free * _MB if free >= 0 else -1.0,
        )

    def summary(self) -> dict[str, Any]:
        return {
            "dir": str(self.dir),
            "files": [p.name for p in self.files],
            "records": self.records,
            "messages": self.messages,
            "dropped": self.dropped,
            "write_failed": self.write_failed,
            "stopped": self.stopped,
            "deleted_files": self.deleted,
            "bytes": sum(p.stat().st_size for p in self.files),
        }
