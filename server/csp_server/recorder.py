"""``csp-server --record DIR``: every observation and reply as MCAP with the csp.v1 schemas.

Foxglove and Rerun open the files as they are (protobuf schemas embedded, zstd chunks);
``csp-data replay`` re-sends the observations to a server and compares its actions with the
recorded ones.

Channels (protobuf, schema names as in ``protos/csp/v1/policy.proto``):

===================  =======================  ============================================
topic                schema                   one message per
===================  =======================  ============================================
``/csp/spec``        ``csp.v1.PolicySpec``    file (its first message)
``/csp/observation`` ``csp.v1.Observation``   observation that reached the model or was
                                              refused
``/csp/action``      ``csp.v1.ActionChunk``   chunk sent back (COARSE and FINAL), with
                                              timings and the computing model's version
``/csp/error``       ``csp.v1.Error``         observation refused or failed
===================  =======================  ============================================

An observation and its replies share the MCAP ``sequence`` number, which is how replay pairs
them. ``log_time`` is when the server received the observation / produced the reply (Unix
ns). An observation with an empty ``session_id`` is recorded with the session the server
used for it (gRPC streams: the peer plus a counter), so replay keeps sessions apart. openpi
observations (msgpack dicts) are recorded as ``Observation`` with RAW images. Each file also
carries an MCAP metadata record ``csp`` (bundle, model version, server start, file number).

**Never slows the reply**: the request path only appends a reference to a bounded deque
(no serialisation, no lock, no I/O); a writer thread serialises, compresses and writes. If
the writer falls behind by ``queue_size`` items, new items are dropped and counted
(``dropped`` in :meth:`Recorder.summary`), never waited for. **Bounded disk**: a file is
closed at ``max_file_mb`` and the next one started (``csp-<start>-<n>.mcap``); the oldest
files of this recorder are deleted while the total passes ``max_total_mb``.
"""

from __future__ import annotations

import collections
import itertools
import logging
import os
import threading
import time
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from mcap_protobuf.writer import Writer

from csp_protos.codec import pb, to_tensor

__all__ = ["TOPICS", "Recorder"]

log = logging.getLogger("csp_server.recorder")

TOPICS = {
    "spec": "/csp/spec",
    "observation": "/csp/observation",
    "action": "/csp/action",
    "error": "/csp/error",
}
_MB = 1 << 20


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
    ) -> None:
        self.dir = Path(directory)
        if not self.dir.is_dir():
            raise NotADirectoryError(f"--record {directory}: no such directory")
        if max_file_mb <= 0 or max_total_mb < max_file_mb:
            raise ValueError("record limits: need 0 < max_file_mb <= max_total_mb")
        self.spec = spec
        self.info = {k: str(v) for k, v in (info or {}).items()}
        self.image_keys = set(image_keys or ())
        self.max_file = int(max_file_mb * _MB)
        self.max_total = int(max_total_mb * _MB)
        self.queue_size = int(queue_size)
        self._q: collections.deque[tuple[Any, ...]] = collections.deque()
        self._seq = itertools.count(1)
        self._req_seq: weakref.WeakKeyDictionary[Any, int] = weakref.WeakKeyDictionary()
        self._stamp = time.strftime("%Y%m%d-%H%M%S")
        self._files: list[Path] = []
        self._file_no = 0
        self._fh: Any = None
        self._writer: Writer | None = None
        self.messages = 0
        self.dropped = 0
        self.deleted = 0
        self.bytes_closed = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="csp-recorder", daemon=True)
        self._thread.start()

    # -- request path (cheap: an append) -------------------------------------------------------
    def _put(self, item: tuple[Any, ...]) -> None:
        if len(self._q) >= self.queue_size:
            self.dropped += 1
            return
        self._q.append(item)

    def observed(self, req: Any, msg: pb.Observation, transport: str, default_session: str = "") -> None:
        """An observation that passed validation and goes to the model as ``req``."""
        seq = next(self._seq)
        self._req_seq[req] = seq
        self._put(("obs", seq, time.time_ns(), msg, default_session, transport))

    def observed_mapping(
        self, req: Any, obs: Mapping[str, Any], session_id: str, instruction: str, transport: str
    ) -> None:
        """An openpi observation (a dict of arrays): recorded as an ``Observation``."""
        seq = next(self._seq)
        self._req_seq[req] = seq
        self._put(("map", seq, time.time_ns(), dict(obs), session_id, instruction))

    def refused(self, msg: pb.Observation | None, err: Any, default_session: str = "") -> None:
        """An observation refused before it reached the model (``err``: a ServeError)."""
        seq = next(self._seq)
        now = time.time_ns()
        if msg is not None:
            self._put(("obs", seq, now, msg, default_session, ""))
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
        self._fh = open(path, "wb")  # noqa: SIM115 - closed in _close
        # chunks are flushed as they fill: small enough that the file size tracks what was written
        self._writer = Writer(self._fh, chunk_size=max(4096, min(1 << 20, self.max_file // 8)))
        self._files.append(path)
        self._writer.add_metadata("csp", {**self.info, "file_index": str(self._file_no - 1)})
        if self.spec is not None:
            now = time.time_ns()
            self._writer.write_message(TOPICS["spec"], self.spec, log_time=now, publish_time=now)

    def _close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._fh.close()
            self.bytes_closed += self._files[-1].stat().st_size
            self._writer = None
            self._fh = None

    def _enforce_disk(self) -> None:
        total = sum(p.stat().st_size for p in self._files if p.exists())
        while len(self._files) > 1 and total > self.max_total:
            old = self._files.pop(0)
            size = old.stat().st_size if old.exists() else 0
            old.unlink(missing_ok=True)
            total -= size
            self.deleted += 1
            log.info("recorder: deleted %s (over the %d MiB budget)", old.name, self.max_total // _MB)

    def _message(self, item: tuple[Any, ...]) -> tuple[str, Any, int, int]:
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
                stage=pb.COARSE if res.stage == "COARSE" else pb.FINAL,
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

    def _write(self, item: tuple[Any, ...]) -> None:
        topic, msg, seq, t = self._message(item)
        if self._writer is None:
            self._open()
        assert self._writer is not None
        self._writer.write_message(topic, msg, log_time=t, publish_time=t, sequence=seq)
        self.messages += 1
        if self._fh.tell() >= self.max_file:
            self._close()
            self._enforce_disk()

    def _run(self) -> None:
        try:
            self._open()
        except Exception:
            log.exception("recorder: cannot open a file in %s", self.dir)
        while True:
            try:
                item = self._q.popleft()
            except IndexError:
                if self._stop.is_set():
                    break
                time.sleep(0.002)
                continue
            try:
                self._write(item)
            except Exception:  # a bad item must not end the recording
                log.exception("recorder: cannot write a %s record", item[0])
        self._close()
        self._enforce_disk()

    # -- lifecycle -------------------------------------------------------------------------------
    def close(self, timeout: float = 10.0) -> None:
        """Write what is queued, finish the file, stop the thread."""
        self._stop.set()
        self._thread.join(timeout)

    @property
    def files(self) -> list[Path]:
        return [p for p in self._files if p.exists()]

    def summary(self) -> dict[str, Any]:
        return {
            "dir": str(self.dir),
            "files": [p.name for p in self.files],
            "messages": self.messages,
            "dropped": self.dropped,
            "deleted_files": self.deleted,
            "bytes": sum(p.stat().st_size for p in self.files),
        }
