"""What a ``kill -9`` leaves in ``csp-server --record`` (issue 25: recordings that survive).

Starts a real ``csp-server`` subprocess with ``--record DIR`` (gRPC only), drives it with
``--robots`` robots at ``--hz`` each (one gRPC ``Infer`` per tick, its own session per robot)
for ``--seconds``, then sends ``SIGKILL`` while they are still sending. The recording is then
read with mcap's sequential reader (a killed server's file has no summary; a half-written
tail is skipped), as an independent reader would. Prints one JSON line: observations the
robots got an answer for, observation and action records kept, and the share kept.

    python bench/bench_record_kill.py --robots 16 --hz 20 --seconds 10
    # the server from another checkout (e.g. a worktree of an older commit):
    python bench/bench_record_kill.py \
        --server-pythonpath /tmp/before/server:/tmp/before/core:/tmp/before/protos
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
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
from csp_protos.v1 import policy_pb2_grpc as pb_grpc


def count(paths: list[Path]) -> dict[str, int]:
    """Records per topic readable from ``paths`` without their summaries."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    out: dict[str, int] = {}
    for p in paths:
        with open(p, "rb") as f:
            try:
                for _, ch, _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                    out[ch.topic] = out.get(ch.topic, 0) + 1
            except (McapError, struct.error):
                pass  # the half-written tail (or an empty file)
    return out


def robot(
    stub: pb_grpc.PolicyServiceStub, i: int, state: dict, hz: float, stop: threading.Event, acked: list[int]
) -> None:
    period = 1.0 / hz
    nxt = time.perf_counter()
    tick = 0
    while not stop.is_set():
        msg = make_observation(state, instruction="press the C key", request_id=tick, session_id=f"robot-{i}")
        try:
            stub.Infer(msg, timeout=2)
            acked[i] += 1
        except grpc.RpcError:
            return  # the server is gone
        tick += 1
        nxt += period
        time.sleep(max(0.0, nxt - time.perf_counter()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", type=int, default=16)
    ap.add_argument("--hz", type=float, default=20.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--server-pythonpath", default="", help="PYTHONPATH of the server process")
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="csp-recordkill-"))
    bundle, rec = work / "bundle", work / "rec"
    bundle.mkdir()
    rec.mkdir()
    build_bundle(bundle, FixtureConfig(hidden=16))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if args.server_pythonpath:
        env["PYTHONPATH"] = args.server_pythonpath
    proc = subprocess.Popen(
        [sys.executable, "-m", "csp_server.cli", "--bundle", str(bundle), "--json", "--grpc", "127.0.0.1:0",
         "--http", "off", "--openpi", "off", "--no-zenoh", "--warmup-iters", "1", "--record", str(rec)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
    )  # fmt: skip
    acked = [0] * args.robots
    stop = threading.Event()
    try:
        ready = json.loads(proc.stdout.readline())
        state, _ = sample_inputs(read_manifest(bundle))
        channel = grpc.insecure_channel(ready["grpc"].removeprefix("grpc://"))
        stub = pb_grpc.PolicyServiceStub(channel)
        threads = [
            threading.Thread(target=robot, args=(stub, i, state, args.hz, stop, acked), daemon=True)
            for i in range(args.robots)
        ]
        for t in threads:
            t.start()
        time.sleep(args.seconds)
        answered = sum(acked)  # answered before the kill (a reply in flight may still land)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        stop.set()
        for t in threads:
            t.join(5)
        channel.close()
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    files = sorted(rec.glob("csp-*.mcap"))
    kept = count(files)
    obs = kept.get("/csp/observation", 0)
    print(
        json.dumps(
            {
                "robots": args.robots,
                "hz": args.hz,
                "seconds": args.seconds,
                "answered_before_kill": answered,
                "answered_total": sum(acked),
                "files": len(files),
                "bytes": sum(p.stat().st_size for p in files),
                "observations_kept": obs,
                "actions_kept": kept.get("/csp/action", 0),
                "kept_share": round(obs / answered, 4) if answered else None,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
