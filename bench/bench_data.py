"""Issue 12's figures, side by side in one run (medians / percentiles, this machine).

    python bench/bench_data.py convert DATASET.hdf5        # frames/s and size: HDF5 vs LeRobot v3
    python bench/bench_data.py load DATASET.hdf5           # loader samples/s with images: HDF5 vs v3
    python bench/bench_data.py jitter                      # control-loop jitter with / without Rerun
    python bench/bench_data.py server                      # server p50/p99 with / without --record

``DATASET.hdf5`` should have cameras (``csp-sim record --cameras agentview,eye_in_hand``).
Every sub-command prints one JSON line. Threads: 1 everywhere (the 2-core CI machine).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numpy as np


def _pct(x, q):
    return round(float(np.percentile(x, q)), 3)


def convert(args):
    from csp_core.formats.convert import hdf5_to_lerobot, lerobot_to_hdf5

    with tempfile.TemporaryDirectory() as d:
        out = {}
        for codec in args.codecs.split(","):
            s = hdf5_to_lerobot([args.dataset], Path(d) / f"v3_{codec}", codec=codec, threads=1)
            b = lerobot_to_hdf5(Path(d) / f"v3_{codec}", Path(d) / f"back_{codec}.hdf5")
            out[codec] = {
                "to_v3_frames_per_s": s["frames_per_s"],
                "to_hdf5_frames_per_s": b["frames_per_s"],
                "hdf5_mb": round(s["bytes_in"] / 1e6, 3),
                "v3_mb": round(s["bytes_out"] / 1e6, 3),
                "v3_videos_mb": round(
                    sum(p.stat().st_size for p in (Path(d) / f"v3_{codec}" / "videos").rglob("*.mp4")) / 1e6,
                    3,
                ),
                "frames": s["frames"],
            }
    print(json.dumps({"bench": "convert", "dataset": args.dataset, **out}))


def load(args):
    """Random (demo, frame) samples with every camera: what a training loader reads per sample."""
    import h5py

    from csp_core.formats.convert import LeRobotDemoFile, hdf5_to_lerobot

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as d, h5py.File(args.dataset) as h:
        names = sorted(h["data"], key=lambda n: int(n.split("_")[1]))
        cams = [k for k in h[f"data/{names[0]}/obs"] if k.endswith("_image")]
        lengths = [h[f"data/{n}/actions"].shape[0] for n in names]
        picks = [(int(i), int(rng.integers(lengths[i]))) for i in rng.integers(len(names), size=args.samples)]
        t0 = time.perf_counter()
        for i, t in picks:
            for c in cams:
                h[f"data/{names[i]}/obs/{c}"][t]
            h[f"data/{names[i]}/actions"][t : t + 16]
        hdf5_s = time.perf_counter() - t0
        hdf5_to_lerobot([args.dataset], Path(d) / "v3")
        f = LeRobotDemoFile(Path(d) / "v3")
        f.ds.frames(0)  # parquet file cached once, as a worker would
        t0 = time.perf_counter()
        for i, t in picks:
            for c in cams:
                f.frames(names[i], c, [t])
        v3_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for n in names:
            f.load(n)
        v3_full = time.perf_counter() - t0
        t0 = time.perf_counter()
        for n in names:
            for c in cams:
                h[f"data/{n}/obs/{c}"][()]
        hdf5_full = time.perf_counter() - t0
    frames = sum(lengths)
    print(
        json.dumps(
            {
                "bench": "load",
                "cameras": cams,
                "samples": args.samples,
                "random_samples_per_s": {
                    "hdf5": round(args.samples / hdf5_s, 1),
                    "v3": round(args.samples / v3_s, 1),
                },
                "whole_demos_frames_per_s": {
                    "hdf5": round(frames / hdf5_full, 1),
                    "v3": round(frames / v3_full, 1),
                },
            }
        )
    )


def jitter(args):
    """A control loop at ``--hz`` that logs each tick (actions, one 96x96 camera, a chunk every
    8 ticks) to Rerun (.rrd) or not: p50/p99 of |tick start - schedule|."""
    from csp_core.formats.rerun_log import RerunLog

    img = (np.random.default_rng(0).random((96, 96, 3)) * 255).astype(np.uint8)
    res = {}
    with tempfile.TemporaryDirectory() as d:
        for mode in ("off", "rerun"):
            log = RerunLog(str(Path(d) / "j.rrd")) if mode == "rerun" else None
            period = 1.0 / args.hz
            late, work = [], []
            start = time.perf_counter()
            for k in range(args.ticks):
                target = start + k * period
                while (now := time.perf_counter()) < target:
                    time.sleep(max(0.0, min(0.0005, target - now)))
                late.append((now - target) * 1000)
                w0 = time.perf_counter()
                a = np.sin(np.arange(7) + k / 10)
                if log is not None:
                    log.tick(k, commanded=a, planned=a, images={"agentview": img}, ee_pos=a[:3])
                    if k % 8 == 0:
                        log.chunk(k, k + 1, np.tile(a, (16, 1)), latency_ms=4.0)
                work.append((time.perf_counter() - w0) * 1000)
            if log is not None:
                log.close()
            res[mode] = {
                "jitter_ms_p50": _pct(late, 50),
                "jitter_ms_p99": _pct(late, 99),
                "log_call_ms_p99": _pct(work, 99),
                "dropped": log.dropped if log else 0,
            }
    print(json.dumps({"bench": "jitter", "hz": args.hz, "ticks": args.ticks, **res}))


def server(args):
    """Sequential gRPC Infer with a 96x96 camera, the recorder attached or not (same server)."""
    import grpc
    from support import FixtureConfig, ServerThread, build_bundle, sample_inputs

    from csp_core.bundle import read_manifest
    from csp_protos.codec import make_observation
    from csp_protos.v1 import policy_pb2_grpc as pb_grpc
    from csp_server.config import ServerConfig
    from csp_server.recorder import Recorder

    with tempfile.TemporaryDirectory() as d:
        bundle = Path(d) / "b"
        build_bundle(bundle, FixtureConfig(images={"cam": (96, 96)}, hidden=64))
        cfg = ServerConfig.of(bundle=str(bundle), grpc="127.0.0.1:0", http="off", openpi="off", no_zenoh=True,
                              warmup_iters=2, intra_threads=1, global_threadpool=False)  # fmt: skip
        res = {}
        with ServerThread(cfg) as srv:
            ch = grpc.insecure_channel(srv.endpoints["grpc"].removeprefix("grpc://"))
            stub = pb_grpc.PolicyServiceStub(ch)
            state, images = sample_inputs(read_manifest(bundle))
            msg = make_observation(
                state, images, instruction="press the C key", session_id="b", image_encoding="jpeg"
            )
            for _ in range(50):
                stub.Infer(msg)
            rounds = {"off": [], "record": []}
            rec = None
            for r in range(args.rounds):  # interleaved, so drift hits both alike
                for mode in ("off", "record"):
                    if mode == "record":
                        rec = Recorder(Path(d), spec=srv.app.service.spec)
                        srv.app.service.recorder = rec
                    lat = []
                    for i in range(args.requests):
                        msg.tick = r * args.requests + i
                        t0 = time.perf_counter()
                        stub.Infer(msg)
                        lat.append((time.perf_counter() - t0) * 1000)
                    if rec is not None:
                        srv.app.service.recorder = None
                        rec.close()
                        rounds.setdefault("record_messages", []).append(rec.messages)
                        rounds.setdefault("record_dropped", []).append(rec.dropped)
                        rec = None
                    rounds[mode] += lat
            ch.close()
        for mode in ("off", "record"):
            res[mode] = {
                "p50_ms": _pct(rounds[mode], 50),
                "p99_ms": _pct(rounds[mode], 99),
                "n": len(rounds[mode]),
            }
        res["record"]["messages"] = int(sum(rounds["record_messages"]))
        res["record"]["dropped"] = int(sum(rounds["record_dropped"]))
        res["record"]["mcap_mb"] = round(sum(p.stat().st_size for p in Path(d).glob("*.mcap")) / 1e6, 3)
    print(json.dumps({"bench": "server", **res}))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("convert")
    c.add_argument("dataset")
    c.add_argument("--codecs", default="h264,av1")
    c.set_defaults(fn=convert)
    lo = sub.add_parser("load")
    lo.add_argument("dataset")
    lo.add_argument("--samples", type=int, default=300)
    lo.set_defaults(fn=load)
    j = sub.add_parser("jitter")
    j.add_argument("--hz", type=float, default=100.0)
    j.add_argument("--ticks", type=int, default=1000)
    j.set_defaults(fn=jitter)
    s = sub.add_parser("server")
    s.add_argument("--requests", type=int, default=200)
    s.add_argument("--rounds", type=int, default=3)
    s.set_defaults(fn=server)
    args = p.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
