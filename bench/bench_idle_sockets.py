"""Idle token-less sockets against a server at a low descriptor limit (issue 23, finding 5).

Starts ``csp-server`` (HTTP and gRPC; openpi, Zenoh off) with ``RLIMIT_NOFILE`` set to
``--ulimit`` (soft and hard, so the server cannot raise it), opens ``--sockets`` idle TCP
connections split over HTTP and gRPC (non-blocking connects that send nothing), waits
``--hold-s``, then tries ``--robots`` new robots on each transport (HTTP ``GET /livez`` and a
gRPC ``Infer``, each with a ``--robot-timeout-s`` deadline) while the sockets are still held.
Prints one JSON line: robots served per transport, the server's descriptor count, and how
many ``out of system resource`` lines it logged.

    python bench/bench_idle_sockets.py --ulimit 1024 --sockets 1100
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc
import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from support import FixtureConfig, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import make_observation
from csp_protos.v1 import policy_pb2_grpc as pb_grpc


def hostport(url: str) -> tuple[str, int]:
    host, port = url.split("//", 1)[1].rsplit(":", 1)
    return host, int(port)


def open_idle(addr: tuple[str, int], n: int) -> list[socket.socket]:
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        s.connect_ex(addr)
        socks.append(s)
    return socks


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ulimit", type=int, default=1024)
    ap.add_argument("--sockets", type=int, default=1100)
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--hold-s", type=float, default=3.0)
    ap.add_argument("--robot-timeout-s", type=float, default=15.0)
    ap.add_argument("--server-args", default="", help="extra csp-server flags")
    args = ap.parse_args()

    bundle = Path(tempfile.mkdtemp(prefix="csp-idle-")) / "bundle"
    bundle.mkdir()
    build_bundle(bundle, FixtureConfig(hidden=16))

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (args.ulimit, args.ulimit))

    log = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 - read after the server exits
    proc = subprocess.Popen(
        [sys.executable, "-m", "csp_server.cli", "--bundle", str(bundle), "--json", "--grpc", "127.0.0.1:0",
         "--http", "127.0.0.1:0", "--openpi", "off", "--no-zenoh", "--warmup-iters", "1", "--grace-s", "1",
         *args.server_args.split()],
        stdout=subprocess.PIPE, stderr=log, text=True, preexec_fn=limit,
    )  # fmt: skip
    held: list[socket.socket] = []
    served = {"http": 0, "grpc": 0}
    try:
        ready = json.loads(proc.stdout.readline())
        http_addr, grpc_addr = hostport(ready["http"]), hostport(ready["grpc"])
        held += open_idle(http_addr, args.sockets // 2)
        held += open_idle(grpc_addr, args.sockets - args.sockets // 2)
        time.sleep(args.hold_s)
        fds = len(os.listdir(f"/proc/{proc.pid}/fd"))
        state, _ = sample_inputs(read_manifest(bundle))
        for _ in range(args.robots):
            try:
                with httpx.Client(base_url=ready["http"], timeout=args.robot_timeout_s) as http:
                    served["http"] += http.get("/livez").status_code == 200
            except httpx.HTTPError:
                pass
            try:
                with grpc.insecure_channel(f"{grpc_addr[0]}:{grpc_addr[1]}") as ch:
                    pb_grpc.PolicyServiceStub(ch).Infer(
                        make_observation(state, instruction="press the C key"),
                        timeout=args.robot_timeout_s,
                        wait_for_ready=True,
                    )
                    served["grpc"] += 1
            except grpc.RpcError:
                pass
    finally:
        for s in held:
            s.close()
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    log.seek(0)
    text = log.read()
    print(
        json.dumps(
            {
                "ulimit": args.ulimit,
                "idle_sockets": args.sockets,
                "robots_tried_per_transport": args.robots,
                "robots_served": served,
                "server_fds_while_held": fds,
                "accept_error_lines": text.count("out of system resource"),
                "log_bytes": len(text),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
