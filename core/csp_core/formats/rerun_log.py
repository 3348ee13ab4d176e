"""Rerun logging for the client, ``csp-eval``, ``csp-sim`` and ``csp-data view``.

``--rerun [ADDR|FILE.rrd]`` everywhere means one :class:`RerunLog`:

* ``FILE.rrd`` (any target ending in ``.rrd``): write a recording file (a headless machine;
  open it later with ``rerun FILE.rrd``);
* ``ADDR``: stream to a running viewer (``rerun+http://HOST:PORT/proxy``, or ``HOST:PORT``
  for the viewer's default gRPC proxy path);
* empty / ``spawn``: start a local viewer and stream to it.

**An optional sink never fails the run.** With a ``fallback`` file (what :class:`RerunLog`
and :func:`open_rerun` always give), an address whose TCP port does not answer within
:data:`PROBE_TIMEOUT_S` (rerun-sdk's own ``connect_grpc`` would only fail, asynchronously,
seconds later at flush) and a spawn on a machine with no display (or one that fails) write the
``.rrd`` file instead, with one ``warning:`` line naming it. A viewer that goes away later
makes flush/close fail inside rerun-sdk (``RuntimeError``): that is one warning too, never an
exception for the caller.

**The control loop never waits on logging.** Each call only appends a tuple to a bounded
deque (no array copy beyond what the caller hands over, no encoding, no I/O); a daemon
thread turns them into Rerun archetypes (JPEG-compressing camera frames) and sends them. If
it falls behind by ``queue_size`` items, new items are dropped and counted (``dropped``).

Entities and timelines (``tick``: control tick; ``time``: seconds since the first tick):

=================================  ==========================================================
``camera/<key>``                   camera frames (JPEG)
``action/commanded/<dim>``         what was sent to the robot after safety
``action/planned/<dim>``           the merged plan before safety
``action/executed/<dim>``          what the robot reports it executed (when known)
``plan/<COARSE|FINAL>/<dim>``      every received chunk, drawn over the ticks it covers
``events``                         chunk arrivals, merge seams, starvation, clamps (text)
``timing/chunk_latency_ms``        round trip of each chunk
``timing/starved``, ``safety/clamped``  0/1 per tick
``world/ee``, ``world/ee_path``,   the end effector, its path, and targets in 3D (metres)
``world/target``
=================================  ==========================================================
"""

from __future__ import annotations

import collections
import os
import re
import socket
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

import numpy as np

__all__ = [
    "PROBE_TIMEOUT_S",
    "RerunLog",
    "RerunTarget",
    "connect",
    "fallback_name",
    "has_display",
    "open_rerun",
    "resolve_target",
]

#: How long an address may take to accept a TCP connection before the ``.rrd`` fallback.
PROBE_TIMEOUT_S = 0.5
#: The viewer's default gRPC port (``rerun`` listens on it; ``HOST`` alone means this port).
DEFAULT_VIEWER_PORT = 9876


def _dims(names: Sequence[str] | None, n: int) -> list[str]:
    if names is not None and len(names) == n:
        return [str(x) for x in names]
    return [f"a{i}" for i in range(n)]


def has_display() -> bool:
    """Whether a spawned viewer has somewhere to open its window."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform == "darwin"


def _url(target: str) -> str:
    return target if "://" in target else f"rerun+http://{target}/proxy"


def _host_port(url: str) -> tuple[str, int]:
    parts = urlsplit(url.removeprefix("rerun+"))
    default = 443 if parts.scheme == "https" else DEFAULT_VIEWER_PORT
    try:
        port = parts.port or default
    except ValueError:  # "host:notaport"
        port = default
    return parts.hostname or "127.0.0.1", port


def _reachable(url: str, timeout: float) -> str | None:
    """None when ``url``'s host accepts a TCP connection within ``timeout``, else why not."""
    host, port = _host_port(url)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or type(exc).__name__)
        return f"{host}:{port} {reason.lower()} within {timeout:g} s"


def fallback_name(name: str) -> str:
    """``<name>.rrd`` in the working directory, ``name`` reduced to a safe file name."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "csp"
    return f"{stem}.rrd"


@dataclass(frozen=True)
class RerunTarget:
    """Where a recording really goes: ``kind`` ``file`` / ``viewer`` / ``spawn``; ``note``
    says why it is not what was asked for (None when it is)."""

    requested: str
    target: str
    kind: str
    note: str | None = None


def resolve_target(
    target: str | None, *, fallback: str | None = None, probe_timeout: float = PROBE_TIMEOUT_S
) -> RerunTarget:
    """What ``--rerun target`` will do here, before anything is sent (see the module doc)."""
    t = (target or "").strip()
    if t.endswith(".rrd"):
        return RerunTarget(t, t, "file")
    if t in ("", "spawn"):
        if fallback is not None and not has_display():
            return RerunTarget(t, fallback, "file", "no display to open a viewer on (DISPLAY is not set)")
        return RerunTarget(t, t, "spawn")
    url = _url(t)
    if fallback is not None:
        why = _reachable(url, probe_timeout)
        if why is not None:
            return RerunTarget(t, fallback, "file", f"no Rerun viewer at {url} ({why})")
    return RerunTarget(t, url, "viewer")


def _warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr, flush=True)


def connect(
    target: str | None,
    *,
    app_id: str = "csp",
    recording_name: str | None = None,
    fallback: str | None = None,
) -> Any:
    """A ``rerun.RecordingStream`` sending to ``target`` (``FILE.rrd``, an address, or spawn).

    With ``fallback`` (a ``.rrd`` path) an unreachable viewer or a failed spawn writes that
    file instead, with one warning; without, they fail as rerun-sdk fails.
    """
    return _connect(resolve_target(target, fallback=fallback), app_id, recording_name, fallback)[0]


def _connect(
    where: RerunTarget, app_id: str, recording_name: str | None, fallback: str | None
) -> tuple[Any, RerunTarget]:
    import rerun as rr

    rec = rr.RecordingStream(app_id)
    if recording_name:
        rec.send_recording_name(recording_name)
    if where.kind == "spawn":
        try:
            rec.spawn()
        except Exception as exc:  # no viewer binary, nowhere to show it: not the run's problem
            if fallback is None:
                raise
            where = RerunTarget(where.requested, fallback, "file", f"the viewer did not start ({exc})")
    if where.note is not None:
        _warn(f"--rerun {where.requested or '(spawn)'}: {where.note}; writing {where.target} instead"
              f" (open it with: rerun {where.target})")  # fmt: skip
    if where.kind == "file":
        rec.save(where.target)
    elif where.kind == "viewer":
        rec.connect_grpc(where.target)
    return rec, where


class RerunLog:
    """One Rerun recording, fed from any thread without blocking it.

    Args:
        target: ``FILE.rrd``, an address, or ``""``/``"spawn"`` (see the module doc).
        app_id: Rerun application id (the viewer groups recordings by it).
        action_names: names of the action dimensions (entity names under ``action/``).
        fallback: the ``.rrd`` written when the viewer is unreachable or cannot be spawned
            (default ``<recording_name or app_id>.rrd`` in the working directory).
        queue_size: items that may wait for the logging thread before new ones are dropped.
        jpeg_quality: camera frames are sent JPEG-compressed at this quality (None: raw).
    """

    def __init__(
        self,
        target: str | None = "",
        *,
        app_id: str = "csp",
        recording_name: str | None = None,
        action_names: Sequence[str] | None = None,
        fallback: str | None = None,
        queue_size: int = 4096,
        jpeg_quality: int | None = 85,
    ) -> None:
        import rerun as rr

        self._rr = rr
        fallback = fallback or fallback_name(recording_name or app_id)
        self.rec, self.where = _connect(
            resolve_target(target, fallback=fallback), app_id, recording_name, fallback
        )
        self.target = self.where.target
        self.error: str | None = None
        self.action_names = list(action_names) if action_names is not None else None
        self.jpeg_quality = jpeg_quality
        self.queue_size = int(queue_size)
        self._q: collections.deque[tuple[Any, ...]] = collections.deque()
        self.logged = 0
        self.dropped = 0
        self._t0: float | None = None
        self._path: list[np.ndarray] = []
        self._stop = threading.Event()
        self._idle = threading.Event()
        self._thread = threading.Thread(target=self._run, name="csp-rerun", daemon=True)
        self._thread.start()

    # -- the caller's side: appends only ---------------------------------------------------------
    def _put(self, item: tuple[Any, ...]) -> None:
        if len(self._q) >= self.queue_size:
            self.dropped += 1
            return
        self._q.append(item)

    def tick(
        self,
        tick: int,
        *,
        t: float | None = None,
        commanded: np.ndarray | None = None,
        planned: np.ndarray | None = None,
        executed: np.ndarray | None = None,
        images: Mapping[str, np.ndarray] | None = None,
        starved: bool | None = None,
        clamped: bool | None = None,
        ee_pos: np.ndarray | None = None,
        target: np.ndarray | None = None,
        scalars: Mapping[str, float] | None = None,
    ) -> None:
        """One control tick: whatever of it the caller has (every argument is optional)."""
        self._put(
            ("tick", tick, time.perf_counter() if t is None else t, commanded, planned, executed,
             images, starved, clamped, ee_pos, target, scalars)
        )  # fmt: skip

    def chunk(
        self,
        tick: int,
        start_tick: int,
        actions: np.ndarray,
        *,
        stage: str = "FINAL",
        latency_ms: float | None = None,
        request_id: int = 0,
        accepted: bool = True,
    ) -> None:
        """A chunk ``actions`` (K, A) for ticks ``start_tick ..`` arrived at ``tick``."""
        self._put(("chunk", tick, start_tick, actions, stage, latency_ms, request_id, accepted))

    def seam(self, tick: int, text: str = "merge seam") -> None:
        """Where a new chunk was merged into the running plan."""
        self._put(("event", tick, text, "DEBUG"))

    def event(self, tick: int, text: str, level: str = "INFO") -> None:
        """Anything else worth a line on the timeline (watchdog, link down, episode end)."""
        self._put(("event", tick, text, level))

    # -- the logging thread ----------------------------------------------------------------------
    def _time(self, tick: int, t: float | None = None) -> None:
        self.rec.set_time("tick", sequence=int(tick))
        if t is not None:
            if self._t0 is None:
                self._t0 = t
            self.rec.set_time("time", duration=float(t - self._t0))

    def _scalars(self, prefix: str, values: np.ndarray) -> None:
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        for name, x in zip(_dims(self.action_names, v.size), v, strict=True):
            if np.isfinite(x):
                self.rec.log(f"{prefix}/{name}", self._rr.Scalars([float(x)]))

    def _image(self, arr: np.ndarray) -> Any:
        img = self._rr.Image(np.ascontiguousarray(arr))
        return img.compress(jpeg_quality=self.jpeg_quality) if self.jpeg_quality else img

    def _handle(self, item: tuple[Any, ...]) -> None:
        rr = self._rr
        kind = item[0]
        if kind == "tick":
            _, tick, t, commanded, planned, executed, images, starved, clamped, ee, target, scalars = item
            self._time(tick, t)
            for prefix, v in (
                ("action/commanded", commanded),
                ("action/planned", planned),
                ("action/executed", executed),
            ):
                if v is not None:
                    self._scalars(prefix, v)
            for key, img in (images or {}).items():
                self.rec.log(f"camera/{key}", self._image(img))
            if starved is not None:
                self.rec.log("timing/starved", rr.Scalars([float(bool(starved))]))
                if starved:
                    self.rec.log("events", rr.TextLog(f"tick {tick}: starved (no plan)", level="WARN"))
            if clamped is not None:
                self.rec.log("safety/clamped", rr.Scalars([float(bool(clamped))]))
                if clamped:
                    self.rec.log("events", rr.TextLog(f"tick {tick}: safety clamp", level="WARN"))
            if ee is not None:
                p = np.asarray(ee, dtype=np.float32).reshape(3)
                self._path.append(p)
                self.rec.log("world/ee", rr.Points3D([p], radii=0.01))
                if len(self._path) % 5 == 1:
                    self.rec.log("world/ee_path", rr.LineStrips3D([np.stack(self._path)]))
            if target is not None:
                self.rec.log(
                    "world/target", rr.Points3D(np.asarray(target, np.float32).reshape(-1, 3), radii=0.015)
                )
            for name, x in (scalars or {}).items():
                self.rec.log(name, rr.Scalars([float(x)]))
        elif kind == "chunk":
            _, tick, start, actions, stage, latency_ms, request_id, accepted = item
            a = np.asarray(actions, dtype=np.float64)
            self._time(tick)
            what = "accepted" if accepted else "rejected"
            lat = f", {latency_ms:.1f} ms" if latency_ms is not None else ""
            self.rec.log(
                "events", rr.TextLog(f"chunk {request_id} {stage} for tick {start} {what}{lat}", level="INFO")
            )
            if latency_ms is not None:
                self.rec.log("timing/chunk_latency_ms", rr.Scalars([float(latency_ms)]))
            ticks = rr.TimeColumn("tick", sequence=np.arange(start, start + a.shape[0]))
            for j, name in enumerate(_dims(self.action_names, a.shape[1])):
                self.rec.send_columns(
                    f"plan/{stage}/{name}", indexes=[ticks], columns=rr.Scalars.columns(scalars=a[:, j])
                )
        else:
            _, tick, text, level = item
            self._time(tick)
            self.rec.log("events", rr.TextLog(text, level=level))
        self.logged += 1

    def _run(self) -> None:
        while True:
            try:
                item = self._q.popleft()
            except IndexError:
                self._idle.set()
                if self._stop.is_set():
                    break
                time.sleep(0.002)
                continue
            self._idle.clear()
            try:
                self._handle(item)
            except Exception:  # one malformed item must not stop the logging
                self.dropped += 1

    def _sink_failed(self, exc: Exception) -> None:
        """A viewer that went away: one warning, then the recording is simply incomplete."""
        if self.error is None:
            self.error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            _warn(f"--rerun {self.target}: {self.error}; the recording there is incomplete")

    def flush(self, timeout: float = 10.0) -> None:
        """Wait until what was queued so far has been handed to Rerun (not for the loop)."""
        end = time.monotonic() + timeout
        while (self._q or not self._idle.is_set()) and time.monotonic() < end:
            time.sleep(0.005)
        try:
            self.rec.flush(timeout_sec=max(0.1, end - time.monotonic()))
        except RuntimeError as exc:  # rerun-sdk: "Flush timed out - not all log messages were sent"
            self._sink_failed(exc)

    def close(self, timeout: float = 10.0) -> None:
        """Log what is queued, then finish the recording (an ``.rrd`` is complete after this)."""
        self._stop.set()
        self._thread.join(timeout)
        try:
            self.rec.flush(timeout_sec=timeout)
            self.rec.disconnect()
        except RuntimeError as exc:
            self._sink_failed(exc)

    def summary(self) -> dict[str, Any]:
        out = {"target": self.target, "logged": self.logged, "dropped": self.dropped}
        if self.where.note is not None:
            out.update(requested=self.where.requested, fallback=self.where.note)
        if self.error is not None:
            out["error"] = self.error
        return out

    def __enter__(self) -> RerunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_rerun(target: str | None, **kwargs: Any) -> RerunLog | None:
    """``--rerun`` as given on a command line: None (flag absent) -> None, else a RerunLog.

    Raises :class:`csp_core.cli.UsageError` when rerun-sdk is not installed.
    """
    if target is None:
        return None
    try:
        import rerun  # noqa: F401
    except ImportError:
        from csp_core.cli import UsageError

        raise UsageError("--rerun needs rerun-sdk: pip install 'causal-spectral-policy[viz]'") from None
    return RerunLog(target, **kwargs)
