"""Policy-server figures on loopback: transport overhead, coarse-first, batching throughput.

One run, medians, same bundle for every figure:

1. the bare fused-ONNX call (onnxruntime in this process, batch 1) vs the round trip of gRPC
   ``Infer``, gRPC ``StreamInfer`` (ping-pong on one stream) and a Zenoh query, each against a
   ``csp-server`` subprocess: the difference is the transport overhead (target p50 <= 0.5 ms);
2. coarse-first: time to the COARSE chunk vs time to the FINAL chunk of the same request, and
   vs a plain (fused) request (target <= 0.6x);
3. aggregate throughput with 1, 4, 8, 16 concurrent closed-loop clients (each its own session,
   gRPC Infer), batching on (``--max-batch 16``) vs off (``--max-batch 1``).

Without ``--bundle`` it builds :mod:`support` bundles: ``small`` (MLP 128 x 2
per stage, no image: the size of training's ``small`` preset) and ``paper`` (256 x 8 per
stage plus a 64x64 camera: where compute, not transport, dominates). The server and the
clients share the machine's cores, as they would on a robot's computer.

    .venv/bin/python bench/bench_server.py [--bundle DIR] [--seconds 2] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import onnxruntime as ort
import zenoh

from csp_core.bundle import load_language_table, read_manifest
from csp_core.onnx_sessions import open_session
from csp_protos.codec import make_observation, pb
from csp_protos.v1 import policy_pb2_grpc as pb_grpc

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # test support: synthetic bundles

from support import FixtureConfig, build_bundle, free_port, sample_inputs

from csp_protos.zenoh_config import build_config

PRESETS = {
    "small": FixtureConfig(hidden=128, layers=2, lang_dim=32, model_version="bench-small"),
    "paper": FixtureConfig(
        hidden=256, layers=8, lang_dim=64, images={"agentview_image": (64, 64)}, model_version="bench-paper"
    ),
}


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def med_ms(xs: list[float]) -> float:
    return round(statistics.median(xs) * 1000.0, 3)


def p90_ms(xs: list[float]) -> float:
    return round(float(np.percentile(xs, 90)) * 1000.0, 3)


class Server:
    """``csp-server`` in a subprocess (global thread pool, as deployed)."""

    def __init__(self, bundle: Path, max_batch: int, extra: list[str]) -> None:
        self.zenoh_ep = f"tcp/127.0.0.1:{free_port()}"
        cmd = [
            sys.executable,
            "-m",
            "csp_server.cli",
            "--bundle",
            str(bundle),
            "--json",
            "--grpc",
            "127.0.0.1:0",
        ]
        cmd += [
            "--http",
            "off",
            "--openpi",
            "off",
            "--zenoh-listen",
            self.zenoh_ep,
            "--max-batch",
            str(max_batch),
        ]
        cmd += ["--log-level", "warning", *extra]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline() if self.proc.stdout else ""
        if not line:
            raise RuntimeError("csp-server did not start")
        self.endpoints = json.loads(line)
        self.grpc = self.endpoints["grpc"].removeprefix("grpc://")

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(30)


def bare_call(bundle: Path, n: int, intra: int) -> list[float]:
    m = read_manifest(bundle)
    sess = open_session(bundle / m.graphs["fused"], intra_op_threads=intra, shared_pool=False)
    state, images = sample_inputs(m)
    feeds = {f"obs.{k}": v[None] for k, v in {**state, **images}.items()}
    feeds["lang"] = load_language_table(bundle, m)[:1]
    for _ in range(50):
        sess.run(["actions"], feeds)
    out = []
    for _ in range(n):
        t = time.perf_counter()
        sess.run(["actions"], feeds)
        out.append(time.perf_counter() - t)
    return out


def observation(bundle: Path, session: str = "bench", **kw: Any) -> pb.Observation:
    m = read_manifest(bundle)
    state, images = sample_inputs(m)
    return make_observation(state, images, instruction=m.instructions[0], session_id=session, **kw)


def grpc_unary(target: str, msg: pb.Observation, n: int) -> list[float]:
    with grpc.insecure_channel(target) as ch:
        stub = pb_grpc.PolicyServiceStub(ch)
        for _ in range(50):
            stub.Infer(msg)
        out = []
        for _ in range(n):
            t = time.perf_counter()
            stub.Infer(msg)
            out.append(time.perf_counter() - t)
    return out


def grpc_stream(
    target: str, msg: pb.Observation, n: int, coarse: bool = False
) -> tuple[list[float], list[float]]:
    """Ping-pong on one stream; returns (time to first reply, time to FINAL reply)."""
    msg = pb.Observation.FromString(msg.SerializeToString())
    msg.coarse_first = coarse

    async def run() -> tuple[list[float], list[float]]:
        async with grpc.aio.insecure_channel(target) as ch:
            call = pb_grpc.PolicyServiceStub(ch).StreamInfer()
            first, final = [], []
            for i in range(n + 50):
                t = time.perf_counter()
                await call.write(msg)
                r = await call.read()
                t1 = time.perf_counter()
                while r.chunk.stage != pb.FINAL:
                    r = await call.read()
                t2 = time.perf_counter()
                if i >= 50:
                    first.append(t1 - t)
                    final.append(t2 - t)
            await call.done_writing()
            return first, final

    return asyncio.run(run())


def zenoh_query(endpoint: str, msg: pb.Observation, n: int) -> list[float]:
    session = zenoh.open(build_config(connect=[endpoint]))
    try:
        payload = msg.SerializeToString()
        querier = session.declare_querier("csp/infer", timeout=5.0)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # wait for the route to the queryable
            if any(r.ok is not None for r in querier.get(payload=payload)):
                break
            time.sleep(0.05)
        for _ in range(50):
            list(querier.get(payload=payload))
        out = []
        for _ in range(n):
            t = time.perf_counter()
            replies = list(querier.get(payload=payload))
            out.append(time.perf_counter() - t)
            assert replies and replies[0].ok is not None
        return out
    finally:
        session.close()


def throughput(target: str, bundle: Path, clients: int, seconds: float) -> dict[str, float]:
    """Closed-loop clients (each awaits its chunk, then sends again), one session each."""
    msgs = [observation(bundle, session=f"client-{i}") for i in range(clients)]

    async def run() -> dict[str, float]:
        async with grpc.aio.insecure_channel(target) as ch:
            stub = pb_grpc.PolicyServiceStub(ch)
            count = 0
            lat: list[float] = []
            batch: list[int] = []
            stop = time.perf_counter() + seconds + 0.5
            warm_until = time.perf_counter() + 0.5

            async def client(msg: pb.Observation) -> None:
                nonlocal count
                while (now := time.perf_counter()) < stop:
                    r = await stub.Infer(msg)
                    if now > warm_until:
                        count += 1
                        lat.append(time.perf_counter() - now)
                        batch.append(r.timings.batch_size)

            await asyncio.gather(*(client(m) for m in msgs))
            return {
                "rps": round(count / seconds, 1),
                "p50_ms": med_ms(lat),
                "p90_ms": p90_ms(lat),
                "p99_ms": round(float(np.percentile(lat, 99)) * 1000.0, 3),
                "mean_batch": round(float(np.mean(batch)), 2),
            }

    return asyncio.run(run())


def bench_bundle(bundle: Path, args: argparse.Namespace, label: str) -> dict[str, Any]:
    n = args.iters
    extra = ["--intra-threads", str(args.intra_threads)]
    res: dict[str, Any] = {"bundle": label}
    log(f"[{label}] bare fused onnxruntime call ...")
    bare = bare_call(bundle, n, args.intra_threads)
    res["bare_fused_ms"] = med_ms(bare)
    msg = observation(bundle)
    server = Server(bundle, 16, extra)
    try:
        log(f"[{label}] gRPC Infer / StreamInfer / Zenoh query round trips ...")
        unary = grpc_unary(server.grpc, msg, n)
        _, stream = grpc_stream(server.grpc, msg, n)
        zq = zenoh_query(server.zenoh_ep, msg, n)
        res["round_trip_p50_ms"] = {
            "grpc_infer": med_ms(unary),
            "grpc_stream": med_ms(stream),
            "zenoh_query": med_ms(zq),
        }
        res["overhead_p50_ms"] = {
            k: round(v - res["bare_fused_ms"], 3) for k, v in res["round_trip_p50_ms"].items()
        }
        log(f"[{label}] coarse-first ...")
        ttfc, final = grpc_stream(server.grpc, msg, n, coarse=True)
        res["coarse_first"] = {
            "time_to_coarse_ms": med_ms(ttfc),
            "time_to_final_ms": med_ms(final),
            "plain_fused_request_ms": med_ms(stream),
            "ratio_vs_final": round(statistics.median(ttfc) / statistics.median(final), 3),
            "ratio_vs_plain": round(statistics.median(ttfc) / statistics.median(stream), 3),
        }
        res["throughput"] = {"batching_on": {}, "batching_off": {}}
        log(f"[{label}] throughput, batching on ...")
        for c in args.clients:
            res["throughput"]["batching_on"][str(c)] = throughput(server.grpc, bundle, c, args.seconds)
    finally:
        server.close()
    server = Server(bundle, 1, extra)
    try:
        log(f"[{label}] throughput, batching off ...")
        for c in args.clients:
            res["throughput"]["batching_off"][str(c)] = throughput(server.grpc, bundle, c, args.seconds)
    finally:
        server.close()
    on, off = res["throughput"]["batching_on"], res["throughput"]["batching_off"]
    res["batching_gain"] = {c: round(on[c]["rps"] / off[c]["rps"], 2) for c in on}
    return res


def report(r: dict[str, Any]) -> str:
    lines = [f"== {r['bundle']} ==", f"bare fused ONNX call p50: {r['bare_fused_ms']} ms"]
    for k, v in r["round_trip_p50_ms"].items():
        lines.append(f"  {k:12s} round trip p50 {v:7.3f} ms   overhead {r['overhead_p50_ms'][k]:+.3f} ms")
    c = r["coarse_first"]
    lines.append(
        f"coarse-first: coarse {c['time_to_coarse_ms']} ms, final {c['time_to_final_ms']} ms "
        f"(ratio {c['ratio_vs_final']}); plain fused request {c['plain_fused_request_ms']} ms "
        f"(ratio {c['ratio_vs_plain']})"
    )
    lines.append("clients  batching-on rps (p50 ms, mean batch)   batching-off rps (p50 ms)   gain")
    for k, on in r["throughput"]["batching_on"].items():
        off = r["throughput"]["batching_off"][k]
        lines.append(
            f"{k:>7}  {on['rps']:>8} ({on['p50_ms']:6.2f}, {on['mean_batch']:5.2f})"
            f"          {off['rps']:>8} ({off['p50_ms']:6.2f})        {r['batching_gain'][k]}x"
        )
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--bundle", type=Path, action="append", help="bundle(s) to measure (default: fixture presets)"
    )
    p.add_argument(
        "--preset", action="append", choices=sorted(PRESETS), help="fixture presets (default: all)"
    )
    p.add_argument("--iters", type=int, default=300, help="round trips per latency figure")
    p.add_argument("--seconds", type=float, default=2.0, help="measurement time per throughput point")
    p.add_argument("--clients", type=int, nargs="+", default=[1, 4, 8, 16])
    p.add_argument(
        "--intra-threads", type=int, default=1, help="onnxruntime intra-op threads (server and bare)"
    )
    p.add_argument("--json", action="store_true", help="last stdout line: all figures as JSON")
    args = p.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        targets: list[tuple[Path, str]] = [(b, str(b)) for b in args.bundle or []]
        if not targets:
            for name in args.preset or sorted(PRESETS):
                d = Path(tmp) / name
                build_bundle(d, PRESETS[name])
                targets.append((d, f"fixture:{name}"))
        for bundle, label in targets:
            r = bench_bundle(bundle, args, label)
            results.append(r)
            print(report(r), flush=True)
    info = {"cpus": os.cpu_count(), "onnxruntime": ort.__version__, "intra_threads": args.intra_threads}
    if args.json:
        print(json.dumps({"machine": info, "results": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
