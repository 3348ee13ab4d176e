"""Fleet figures: csp-server as a gateway to Triton vs the local engine, on loopback.

One run, medians, one bundle (the ``small`` synthetic preset: MLP 128 x 2 per stage, no
image), Triton processes from the ``nvidia-pytriton`` wheel serving the ``python`` repository
on CPU (one instance, one onnxruntime thread each), every server a subprocess:

1. overhead, one client, gRPC ``Infer`` p50/p99: the local engine vs the gateway with one
   Triton; plus Triton's own round trip (tritonclient straight to the fused model);
2. aggregate throughput with 1, 8 and 32 closed-loop clients (gRPC Infer, one session each):
   local engine, gateway + one Triton, gateway + two Tritons;
3. failover: a client loop against the gateway with two Tritons; one Triton is SIGKILLed
   (a crash: the connection resets) or SIGSTOPped (a hang: no answer at all) mid-run: the
   time from the fault to the next chunk, and the longest gap between chunks around it.

Everything shares the machine's cores (2 here, with other work): the gateway, the Tritons and
the clients. On a GPU host, ``--triton HOST:PORT [HOST:PORT]`` with ``--bundle`` measures
Tritons that are already running (NVIDIA's container serving the ``onnxruntime`` repository
written from that bundle): figures 1 and 2, not the failover (the script cannot kill them).

    .venv/bin/python bench/bench_triton.py [--seconds 2] [--iters 300] [--clients 1 8 32] [--json]
    .venv/bin/python bench/bench_triton.py --bundle B --triton gpu-a:8001 gpu-b:8001
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from csp_protos.codec import make_observation, pb
from csp_protos.v1 import policy_pb2_grpc as pb_grpc

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # test support: synthetic bundles

from support import FixtureConfig, build_bundle, free_port, sample_inputs

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the local-engine bench's client loop
from bench_server import throughput

from csp_core.bundle import load_language_table, read_manifest
from csp_server.triton.launcher import TritonProcess, find_install, make_stub_env
from csp_server.triton.repository import RepoOptions, write_repository

MODELS = ["csp_low", "csp_high", "csp_fused", "csp_stages"]


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def ms(x: float) -> float:
    return round(x * 1000.0, 3)


def pct(xs: list[float], q: float) -> float:
    return ms(float(np.percentile(xs, q)))


class Server:
    """``csp-server`` in a subprocess; ``engine`` None: the local onnxruntime engine."""

    def __init__(self, bundle: Path, engine: str | None) -> None:
        cmd = [sys.executable, "-m", "csp_server.cli", "--bundle", str(bundle), "--json"]
        cmd += ["--grpc", "127.0.0.1:0", "--http", "off", "--openpi", "off", "--no-zenoh"]
        cmd += ["--intra-threads", "1", "--max-batch", "16", "--log-level", "error"]
        if engine:
            cmd += ["--engine", engine]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline() if self.proc.stdout else ""
        if not line:
            raise RuntimeError("csp-server did not start")
        self.grpc = json.loads(line)["grpc"].removeprefix("grpc://")

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(30)


def observation(bundle: Path, session: str = "bench", **kw: Any) -> pb.Observation:
    m = read_manifest(bundle)
    state, images = sample_inputs(m)
    return make_observation(state, images, instruction=m.instructions[0], session_id=session, **kw)


def unary(target: str, msg: pb.Observation, n: int) -> list[float]:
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


def triton_direct(url: str, bundle: Path, n: int) -> list[float]:
    """tritonclient straight to the fused model: Triton's own round trip."""
    import tritonclient.grpc as g

    m = read_manifest(bundle)
    state, _ = sample_inputs(m)
    feeds = {f"obs.{k}": v[None] for k, v in state.items()}
    feeds["lang"] = load_language_table(bundle, m)[:1]
    client = g.InferenceServerClient(url)
    inputs = []
    for k, v in feeds.items():
        t = g.InferInput(k, list(v.shape), "FP32")
        t.set_data_from_numpy(np.ascontiguousarray(v, dtype=np.float32))
        inputs.append(t)
    out = []
    for i in range(n + 50):
        t0 = time.perf_counter()
        client.infer("csp_fused", inputs)
        if i >= 50:
            out.append(time.perf_counter() - t0)
    client.close()
    return out


def failover(target: str, bundle: Path, victim: TritonProcess, how: str) -> dict[str, float]:
    """One client loop (timeout 1 s a request); ``victim`` gets SIGKILL or SIGSTOP mid-run."""
    msg = observation(bundle, session="robot", timeout_ms=1000)
    done: list[float] = []
    errors = 0
    fault_at: list[float] = []
    stop = threading.Event()

    def fault() -> None:
        time.sleep(0.6)
        assert victim.proc is not None
        fault_at.append(time.perf_counter())
        if how == "kill":
            victim.kill()
        else:
            os.kill(victim.proc.pid, signal.SIGSTOP)
        time.sleep(1.0)
        stop.set()

    with grpc.insecure_channel(target) as ch:
        stub = pb_grpc.PolicyServiceStub(ch)
        for _ in range(20):
            stub.Infer(msg)
        th = threading.Thread(target=fault)
        th.start()
        while not stop.is_set():
            try:
                stub.Infer(msg, timeout=2.0)
                done.append(time.perf_counter())
            except grpc.RpcError:
                errors += 1
        th.join()
    t = fault_at[0]
    after = [d for d in done if d > t]
    gaps = np.diff(done)
    before = [g for d, g in zip(done[1:], gaps, strict=True) if d < t]
    around = [g for d, g in zip(done[1:], gaps, strict=True) if t <= d <= t + 0.5]
    return {
        "fault_to_next_chunk_ms": ms(after[0] - t) if after else float("nan"),
        "max_gap_ms": ms(max(around)) if around else float("nan"),
        "normal_gap_ms": ms(statistics.median(before)),
        "errors": errors,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iters", type=int, default=300, help="round trips per latency figure")
    p.add_argument("--seconds", type=float, default=2.0, help="measurement time per throughput point")
    p.add_argument("--clients", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--json", action="store_true", help="last stdout line: all figures as JSON")
    p.add_argument("--triton", nargs="+", metavar="HOST:PORT", help="running Tritons (needs --bundle)")
    p.add_argument("--bundle", type=Path, help="the bundle the running Tritons' repository came from")
    args = p.parse_args()
    if args.triton:
        if not args.bundle:
            p.error("--triton needs --bundle")
        return external(args)

    install, why = find_install()
    if install is None:
        log(f"bench_triton: {why}")
        return 1
    from importlib.metadata import version

    py = f"{sys.version_info.major}.{sys.version_info.minor}"
    env = make_stub_env(
        os.environ.get("CSP_TRITON_STUB_ENV")
        or Path.home() / ".cache" / "csp-triton" / f"stub-env-py{py}-ort{version('onnxruntime')}"
    )
    results: dict[str, Any] = {"cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        bundle = Path(tmp) / "bundle"
        build_bundle(bundle, FixtureConfig(hidden=128, layers=2, lang_dim=32, model_version="bench-small"))
        repo = Path(tmp) / "repo"
        write_repository(
            bundle,
            repo,
            RepoOptions(kind="python", gpus=[], threads=1, execution_env=str(env), max_queue_delay_us=0),
        )
        tritons = [TritonProcess(repo, grpc_port=free_port(), install=install).start() for _ in range(2)]
        try:
            for t in tritons:
                t.wait_ready(MODELS, timeout=180)
            one = f"triton://{tritons[0].url}"
            two = f"triton://{tritons[0].url},triton://{tritons[1].url}"
            msg = observation(bundle)
            log("bench_triton: Triton's own round trip")
            direct = triton_direct(tritons[0].url, bundle, args.iters)
            results["triton_direct"] = {"p50_ms": pct(direct, 50), "p99_ms": pct(direct, 99)}
            for label, engine in (("local", None), ("gateway_1_triton", one), ("gateway_2_tritons", two)):
                log(f"bench_triton: {label}")
                server = Server(bundle, engine)
                try:
                    lat = unary(server.grpc, msg, args.iters)
                    r: dict[str, Any] = {"infer_p50_ms": pct(lat, 50), "infer_p99_ms": pct(lat, 99)}
                    for c in args.clients:
                        r[f"clients_{c}"] = throughput(server.grpc, bundle, c, args.seconds)
                    if label == "gateway_2_tritons":
                        for how in ("kill", "stop"):
                            log(f"bench_triton: failover ({how})")
                            r[f"failover_{how}"] = failover(server.grpc, bundle, tritons[0], how)
                            assert tritons[0].proc is not None
                            if how == "stop":
                                os.kill(tritons[0].proc.pid, signal.SIGCONT)
                            tritons[0].stop()
                            tritons[0] = TritonProcess(repo, grpc_port=tritons[0].grpc_port, install=install)
                            tritons[0].start().wait_ready(MODELS, timeout=180)
                            time.sleep(1.5)  # the gateway's probe half-opens it; a request closes it
                    results[label] = r
                finally:
                    server.close()
        finally:
            for t in tritons:
                if t.proc is not None and t.alive:
                    os.kill(t.proc.pid, signal.SIGCONT)
                t.stop()
    local, g1 = results["local"], results["gateway_1_triton"]
    results["gateway_overhead_ms"] = {
        "p50": round(g1["infer_p50_ms"] - local["infer_p50_ms"], 3),
        "p99": round(g1["infer_p99_ms"] - local["infer_p99_ms"], 3),
    }
    print(report(results, args.clients))
    if args.json:
        print(json.dumps(results))
    return 0


def external(args: argparse.Namespace) -> int:
    """Figures 1 and 2 against Tritons already running (a GPU host)."""
    results: dict[str, Any] = {"cpus": os.cpu_count(), "tritons": args.triton}
    msg = observation(args.bundle)
    direct = triton_direct(args.triton[0], args.bundle, args.iters)
    results["triton_direct"] = {"p50_ms": pct(direct, 50), "p99_ms": pct(direct, 99)}
    engines: list[tuple[str, str | None]] = [
        ("local", None),
        ("gateway_1_triton", f"triton://{args.triton[0]}"),
    ]
    if len(args.triton) > 1:
        engines.append(("gateway_2_tritons", ",".join(f"triton://{t}" for t in args.triton[:2])))
    for label, engine in engines:
        log(f"bench_triton: {label}")
        server = Server(args.bundle, engine)
        try:
            lat = unary(server.grpc, msg, args.iters)
            r: dict[str, Any] = {"infer_p50_ms": pct(lat, 50), "infer_p99_ms": pct(lat, 99)}
            for c in args.clients:
                r[f"clients_{c}"] = throughput(server.grpc, args.bundle, c, args.seconds)
            results[label] = r
        finally:
            server.close()
    print(json.dumps(results, indent=None if args.json else 2))
    return 0


def report(r: dict[str, Any], clients: list[int]) -> str:
    lines = [
        f"gRPC Infer, one client (p50 / p99 ms); {r['cpus']} CPU cores shared by everything",
        f"  local engine           {r['local']['infer_p50_ms']:8.3f} / {r['local']['infer_p99_ms']:.3f}",
        f"  gateway -> 1 Triton    {r['gateway_1_triton']['infer_p50_ms']:8.3f} / "
        f"{r['gateway_1_triton']['infer_p99_ms']:.3f}",
        f"  gateway overhead       {r['gateway_overhead_ms']['p50']:8.3f} / "
        f"{r['gateway_overhead_ms']['p99']:.3f}",
        f"  Triton alone (fused)   {r['triton_direct']['p50_ms']:8.3f} / {r['triton_direct']['p99_ms']:.3f}",
        "throughput, closed-loop clients (requests/s; p50 / p99 ms; mean batch)",
    ]
    for c in clients:
        row = [f"  {c:3d} clients"]
        for label in ("local", "gateway_1_triton", "gateway_2_tritons"):
            x = r[label][f"clients_{c}"]
            row.append(
                f"{label}: {x['rps']:7.1f} ({x['p50_ms']:.1f} / {x['p99_ms']:.1f}; {x['mean_batch']:.1f})"
            )
        lines.append("  ".join(row))
    for how, what in (("kill", "SIGKILL (crash)"), ("stop", "SIGSTOP (hang)")):
        f = r["gateway_2_tritons"][f"failover_{how}"]
        lines.append(
            f"failover, {what}: fault -> next chunk {f['fault_to_next_chunk_ms']:.1f} ms, longest gap "
            f"{f['max_gap_ms']:.1f} ms (normal {f['normal_gap_ms']:.2f} ms), failed requests {f['errors']}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
