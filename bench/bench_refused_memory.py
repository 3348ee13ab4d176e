"""RSS of a server that refuses large messages (issue 23, finding 4).

Starts ``csp-server`` (gRPC only), then ``--callers`` threads send ``--mb`` MiB observations
that the server refuses (a state tensor whose bytes do not match its shape) for
``--seconds``; prints one JSON line with the server's RSS (``VmRSS``) before, at the end of
the run, and ``--settle-s`` after it, plus how many were refused.

    python bench/bench_refused_memory.py --callers 4 --mb 24 --seconds 14
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import grpc

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from support import FixtureConfig, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import make_observation


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--callers", type=int, default=4)
    ap.add_argument("--mb", type=float, default=24.0)
    ap.add_argument("--seconds", type=float, default=14.0)
    ap.add_argument("--settle-s", type=float, default=3.0)
    ap.add_argument("--server-args", default="")
    args = ap.parse_args()
    bundle = Path(tempfile.mkdtemp(prefix="csp-mem-")) / "bundle"
    bundle.mkdir()
    build_bundle(bundle, FixtureConfig(hidden=16))
    proc = subprocess.Popen(
        [sys.executable, "-m", "csp_server.cli", "--bundle", str(bundle), "--json", "--grpc", "127.0.0.1:0",
         "--http", "off", "--openpi", "off", "--no-zenoh", "--warmup-iters", "1", "--grace-s", "1",
         *args.server_args.split()],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    refused = 0
    lock = threading.Lock()
    try:
        ready = json.loads(proc.stdout.readline())
        target = ready["grpc"].removeprefix("grpc://")
        state, _ = sample_inputs(read_manifest(bundle))
        msg = make_observation(state, instruction="press the C key")
        key = next(iter(msg.state))
        msg.state[key].data = b"\x01" * int(args.mb * (1 << 20))
        payload = msg.SerializeToString()
        before = rss_mb(proc.pid)
        end = time.monotonic() + args.seconds
        opts = [("grpc.max_send_message_length", len(payload) + 1024)]

        def caller() -> None:
            nonlocal refused
            with grpc.insecure_channel(target, options=opts) as ch:
                call = ch.unary_unary("/csp.v1.PolicyService/Infer")
                while time.monotonic() < end:
                    try:
                        call(payload, timeout=10)
                    except grpc.RpcError:
                        with lock:
                            refused += 1

        threads = [threading.Thread(target=caller) for _ in range(args.callers)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        at_end = rss_mb(proc.pid)
        time.sleep(args.settle_s)
        settled = rss_mb(proc.pid)
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
    print(
        json.dumps(
            {
                "callers": args.callers,
                "message_mb": args.mb,
                "seconds": args.seconds,
                "refused": refused,
                "rss_mb_before": round(before, 1),
                "rss_mb_at_end": round(at_end, 1),
                "rss_mb_settled": round(settled, 1),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
