"""Soak: many robots on every transport for a long time, with malformed requests and restarts.

16 clients (by default) mixed over gRPC ``Infer``, Zenoh queries and the openpi WebSocket, each
at 20 Hz with its own session, 1% of requests malformed in the ways attacks used (wrong
shapes, unknown instructions, undecodable bytes), and a ``csp-server`` subprocess restarted
every ``--restart-every`` seconds (SIGTERM: graceful). Every server-side token check is on.

What it checks and reports:

* every request gets exactly one outcome: a reply with its own ``request_id`` (never another
  request's: a *mismatch*), a named refusal, or a client-visible link error; a malformed
  request is never answered with actions, a good one never with a refusal;
* p50/p99 round trip in the first and the last window (``--window``, 5 minutes by default);
* the server's RSS at the start and the end of each incarnation;
* ``/metrics`` ``csp_requests_total`` per transport against what the clients saw answered.

    .venv/bin/python bench/soak.py --minutes 30 [--clients 16] [--json]

``tests/test_soak.py`` runs a 60-second version with one restart in ``make test``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # test support: synthetic bundles

from support import FixtureConfig, build_bundle, free_port, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import make_observation, pb, to_tensor
from csp_protos.reply_auth import RequestCounter, robot_keys, root_key, sign_request, verify_reply

TOKEN = "soak-token"
LINK_ERRORS: tuple[type[BaseException], ...] = (grpc.RpcError, OSError, TimeoutError)
try:
    from websockets.exceptions import ConnectionClosed

    LINK_ERRORS += (ConnectionClosed,)
except ImportError:  # pragma: no cover - the server extra has websockets
    pass
TRANSPORTS = ("grpc", "zenoh", "openpi")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


class Server:
    """One ``csp-server`` on fixed ports, restartable; collects its RSS and request counters."""

    def __init__(self, bundle: Path, workdir: Path) -> None:
        self.bundle = bundle
        self.token_file = workdir / "token"
        self.token_file.write_text(TOKEN)
        self.ports = {"grpc": free_port(), "http": free_port(), "openpi": free_port(), "zenoh": free_port()}
        self.proc: subprocess.Popen[str] | None = None
        self.incarnations: list[dict[str, Any]] = []
        self.ready = threading.Event()

    @property
    def zenoh_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.ports['zenoh']}"

    def start(self) -> None:
        p = self.ports
        cmd = [sys.executable, "-m", "csp_server.cli", "--bundle", str(self.bundle), "--json"]
        cmd += ["--grpc", f"127.0.0.1:{p['grpc']}", "--http", f"127.0.0.1:{p['http']}"]
        cmd += ["--openpi", f"127.0.0.1:{p['openpi']}", "--zenoh-listen", self.zenoh_endpoint]
        cmd += ["--token-file", str(self.token_file), "--log-level", "error", "--intra-threads", "1"]
        t0 = time.monotonic()
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}
        )
        line = self.proc.stdout.readline() if self.proc.stdout else ""
        if not line:
            raise RuntimeError("csp-server did not start")
        self.incarnations.append(
            {"started_s": t0, "ready_after_s": time.monotonic() - t0, "rss_start_mb": rss_mb(self.proc.pid)}
        )
        self.ready.set()

    def metrics(self) -> dict[str, float]:
        req = urllib.request.Request(
            f"http://127.0.0.1:{self.ports['http']}/metrics", headers={"Authorization": f"Bearer {TOKEN}"}
        )
        with urllib.request.urlopen(req, timeout=5) as resp:
            text = resp.read().decode()
        out: dict[str, float] = {}
        for m in re.finditer(r'^csp_requests_total\{transport="(\w+)"\} ([0-9.e+]+)$', text, re.M):
            out[m.group(1)] = float(m.group(2))
        for m in re.finditer(r'^csp_errors_total\{code="(\w+)",transport="(\w+)"\} ([0-9.e+]+)$', text, re.M):
            out[f"errors.{m.group(2)}.{m.group(1)}"] = float(m.group(3))
        return out

    def stop(self) -> None:
        if self.proc is None:
            return
        inc = self.incarnations[-1]
        self.ready.clear()  # robots stop sending; let requests in flight be answered first
        time.sleep(0.5)
        inc["rss_end_mb"] = rss_mb(self.proc.pid)
        try:
            inc["metrics"] = self.metrics()
        except OSError as exc:
            inc["metrics_error"] = str(exc)
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(60)
        self.proc = None


@dataclass
class ClientStats:
    transport: str
    sent: int = 0
    answered: int = 0  # replies with actions to good requests
    refused: int = 0  # named refusals of malformed requests
    link_errors: int = 0  # no answer: the server was restarting or the link was down
    wrong: list[str] = field(default_factory=list)  # anything that must never happen
    latencies: list[tuple[float, float]] = field(default_factory=list)  # (t since start, seconds)


class Robot(threading.Thread):
    """One client at ``hz`` on one transport; 1 in ``1 / bad_share`` requests is malformed."""

    def __init__(
        self,
        idx: int,
        transport: str,
        server: Server,
        bundle: Path,
        stop: threading.Event,
        t0: float,
        hz: float,
        bad_share: float,
    ) -> None:
        super().__init__(name=f"robot-{idx}-{transport}", daemon=True)
        self.idx, self.server, self.stop_event, self.t0, self.hz, self.bad_share = (
            idx,
            server,
            stop,
            t0,
            hz,
            bad_share,
        )
        self.stats = ClientStats(transport)
        self.rng = random.Random(idx)
        state, images = sample_inputs(read_manifest(bundle), seed=idx)
        self.state, self.images = state, images
        self.session = f"robot-{idx}"
        self.keys, self.counter = robot_keys(root_key(TOKEN), self.session), RequestCounter()
        self._conn: Any = None

    # -- requests ---------------------------------------------------------------------------
    def observation(self, rid: int, bad: bool) -> tuple[pb.Observation | bytes, str]:
        msg = make_observation(
            self.state, self.images, instruction="press the C key", session_id=self.session, request_id=rid
        )
        if not bad:
            return msg, ""
        kind = self.rng.choice(["shape", "instruction", "bytes"])
        if kind == "shape":
            to_tensor(np.zeros(5, np.float32), msg.state["robot0_eef_pos"])
        elif kind == "instruction":
            msg.instruction = "make coffee"
        else:
            return b"\xff\xfe not a protobuf" + bytes([rid % 256]), kind
        return msg, kind

    def run(self) -> None:
        period = 1.0 / self.hz
        next_t = time.monotonic() + self.rng.random() * period
        rid = 0
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now < next_t:
                time.sleep(next_t - now)
            next_t += period
            if not self.server.ready.is_set():
                continue  # a restart is under way: the robot would hold still too
            rid += 1
            bad = self.rng.random() < self.bad_share
            msg, kind = self.observation(rid, bad)
            self.stats.sent += 1
            t = time.monotonic()
            try:
                outcome = getattr(self, f"_{self.stats.transport}")(msg, rid)
            except LINK_ERRORS:  # the link: a restart in progress, a connection reset
                self.stats.link_errors += 1
                self._conn = None
                continue
            except Exception as exc:
                self.stats.wrong.append(f"unexpected {type(exc).__name__}: {exc}"[:200])
                self._conn = None
                continue
            self._judge(outcome, rid, bad, kind, t)

    def _judge(self, outcome: tuple[str, Any], rid: int, bad: bool, kind: str, t: float) -> None:
        what, value = outcome
        if what == "chunk":
            reply_id, actions = value
            if reply_id != rid:
                self.stats.wrong.append(f"request {rid} answered with request {reply_id}'s chunk")
            elif bad:
                self.stats.wrong.append(f"malformed request ({kind}) answered with actions")
            elif actions.shape != (16, 7) or not np.isfinite(actions).all():
                self.stats.wrong.append(f"bad actions {actions.shape}")
            else:
                self.stats.answered += 1
                self.stats.latencies.append((t - self.t0, time.monotonic() - t))
        elif what == "refused":
            if value in ("UNAVAILABLE",):
                self.stats.link_errors += 1
            elif not bad:
                self.stats.wrong.append(f"good request refused: {value}")
            elif value != "INVALID_ARGUMENT":
                self.stats.wrong.append(f"malformed request ({kind}) refused with {value}")
            else:
                self.stats.refused += 1

    # -- transports -------------------------------------------------------------------------
    def _grpc(self, msg: pb.Observation | bytes, rid: int) -> tuple[str, Any]:
        if self._conn is None:
            channel = grpc.insecure_channel(f"127.0.0.1:{self.server.ports['grpc']}")
            self._conn = channel.unary_unary(
                "/csp.v1.PolicyService/Infer", response_deserializer=pb.ActionChunk.FromString
            )
        data = msg if isinstance(msg, bytes) else msg.SerializeToString()
        try:
            chunk = self._conn(data, timeout=2.0, metadata=[("authorization", f"Bearer {TOKEN}")])
        except grpc.RpcError as exc:
            if exc.code() in (
                grpc.StatusCode.UNAVAILABLE,
                grpc.StatusCode.DEADLINE_EXCEEDED,
                grpc.StatusCode.CANCELLED,
            ):
                raise
            return "refused", exc.code().name
        return "chunk", (
            chunk.request_id,
            np.frombuffer(chunk.actions.data, np.float32).reshape(tuple(chunk.actions.shape)),
        )

    def _zenoh(self, msg: pb.Observation | bytes, rid: int) -> tuple[str, Any]:
        import zenoh

        from csp_protos.zenoh_config import build_config

        if self._conn is None:
            self._conn = zenoh.open(build_config(connect=[self.server.zenoh_endpoint]))
        data = msg if isinstance(msg, bytes) else msg.SerializeToString()
        n = self.counter()  # the request's counter: its reply is tagged for it
        signed = sign_request(self.keys, "csp/infer", n, data)
        replies = list(self._conn.get("csp/infer", payload=data, attachment=signed, timeout=2.0))
        if not replies:
            raise TimeoutError("no zenoh reply")
        reply = replies[-1]
        if reply.ok is None:
            return "refused", pb.Error.FromString(reply.err.payload.to_bytes()).code
        payload = reply.ok.payload.to_bytes()
        tag = reply.ok.attachment.to_bytes() if reply.ok.attachment is not None else None
        if not verify_reply(self.keys, "csp/infer", n, payload, tag):
            self.stats.wrong.append("zenoh reply without a valid tag")
        chunk = pb.ActionChunk.FromString(payload)
        return "chunk", (
            chunk.request_id,
            np.frombuffer(chunk.actions.data, np.float32).reshape(tuple(chunk.actions.shape)),
        )

    def _openpi(self, msg: pb.Observation | bytes, rid: int) -> tuple[str, Any]:
        import websockets.sync.client

        from csp_server.openpi_transport import pack, unpack

        if self._conn is None:
            self._conn = websockets.sync.client.connect(  # closed by the next restart
                f"ws://127.0.0.1:{self.server.ports['openpi']}",
                compression=None,
                open_timeout=2,
                additional_headers={"Authorization": f"Api-Key {TOKEN}"},
            )
            unpack(self._conn.recv(timeout=2))
        if isinstance(msg, bytes):
            frame: bytes = msg
        else:  # openpi carries no request id: the reply on one connection is the request's own
            obs = {k: v for k, v in {**self.state, **self.images}.items()}
            if (
                "robot0_eef_pos" in msg.state
                and len(msg.state["robot0_eef_pos"].shape)
                and msg.state["robot0_eef_pos"].shape[0] != 3
            ):
                obs["robot0_eef_pos"] = np.zeros(5, np.float32)
            frame = pack({**obs, "prompt": msg.instruction})
        self._conn.send(frame)
        reply = self._conn.recv(timeout=2)
        if isinstance(reply, str):
            return "refused", reply.split(":")[1].strip()
        return "chunk", (rid, np.asarray(unpack(reply)["actions"]))


def _window(stats: list[ClientStats], lo: float, hi: float) -> dict[str, float]:
    lat = [dt for s in stats for (t, dt) in s.latencies if lo <= t < hi]
    if not lat:
        return {"requests": 0}
    return {
        "requests": len(lat),
        "p50_ms": round(statistics.median(lat) * 1e3, 2),
        "p99_ms": round(float(np.percentile(lat, 99)) * 1e3, 2),
    }


def run_soak(
    seconds: float,
    clients: int = 16,
    restart_every: float = 600.0,
    window: float = 300.0,
    hz: float = 20.0,
    bad_share: float = 0.01,
) -> dict[str, Any]:
    """Run the soak and return its report (see the module doc)."""
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        bundle = work / "bundle"
        build_bundle(bundle, FixtureConfig(hidden=64, model_version="soak"))
        server = Server(bundle, work)
        server.start()
        stop = threading.Event()
        t0 = time.monotonic()
        robots = [
            Robot(i, TRANSPORTS[i % len(TRANSPORTS)], server, bundle, stop, t0, hz, bad_share)
            for i in range(clients)
        ]
        for r in robots:
            r.start()
        restarts = 0
        next_restart = t0 + restart_every
        try:
            while (now := time.monotonic()) < t0 + seconds:
                if now >= next_restart:
                    log(f"soak: restarting the server at {now - t0:.0f} s")
                    server.stop()
                    server.start()
                    restarts += 1
                    next_restart += restart_every
                time.sleep(0.2)
        finally:
            stop.set()
            for r in robots:
                r.join(10)
            server.stop()
        stats = [r.stats for r in robots]
        elapsed = time.monotonic() - t0
        w = min(window, elapsed / 2)
        served: dict[str, float] = {}
        for inc in server.incarnations:
            for k, v in inc.get("metrics", {}).items():
                served[k] = served.get(k, 0.0) + v
        per_transport = {}
        for name in TRANSPORTS:
            mine = [s for s in stats if s.transport == name]
            counted = served.get(name, 0.0)
            seen = sum(s.answered + s.refused for s in mine)
            per_transport[name] = {
                "sent": sum(s.sent for s in mine),
                "answered": sum(s.answered for s in mine),
                "refused": sum(s.refused for s in mine),
                "link_errors": sum(s.link_errors for s in mine),
                "server_requests_total": counted,
                "server_minus_clients": counted - seen,
            }
        rss = [(inc.get("rss_start_mb"), inc.get("rss_end_mb")) for inc in server.incarnations]
        return {
            "seconds": round(elapsed, 1),
            "clients": clients,
            "restarts": restarts,
            "first_window": _window(stats, 0.0, w),
            "last_window": _window(stats, elapsed - w, elapsed + 1),
            "rss_mb": [
                {"start": round(a, 1), "end": round(b, 1), "growth": round(b - a, 1)}
                for a, b in rss
                if a and b
            ],
            "ready_after_restart_s": [round(inc["ready_after_s"], 2) for inc in server.incarnations[1:]],
            "transports": per_transport,
            "wrong": [w for s in stats for w in s.wrong][:50],
            "wrong_count": sum(len(s.wrong) for s in stats),
        }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--restart-every", type=float, default=600.0, metavar="S")
    ap.add_argument("--window", type=float, default=300.0, metavar="S", help="first/last window for p99")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    report = run_soak(args.minutes * 60.0, args.clients, args.restart_every, args.window)
    if args.json:
        print(json.dumps(report))
    else:
        print(json.dumps(report, indent=2))
    return 1 if report["wrong_count"] else 0


if __name__ == "__main__":
    sys.exit(main())
