"""Merge strategies with a *trained* policy behind a real server (complements bench_client.py).

Starts ``csp-server`` on a bundle (default: ``demo_out/bundle``, what ``make demo`` trains),
then runs ``csp-client --robot sim`` for each merge and injected latency, and reports
success, starvation ticks and chunk latency per cell.

    python bench/bench_merge_policy.py [--bundle demo_out/bundle] [--task peg_insert] [--episodes 10]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # test support: synthetic bundles

from support import free_port

MERGES = ("replace", "crossfade", "ensemble", "spectral")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", default="demo_out/bundle")
    p.add_argument("--task", default="peg_insert")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--latencies", default="0,100,300", help="injected one-way latency, ms")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    bindir = Path(sys.executable).parent
    server_exe = shutil.which("csp-server", path=str(bindir)) or "csp-server"
    client_exe = shutil.which("csp-client", path=str(bindir)) or "csp-client"
    gport, hport = free_port(), free_port()
    server_cmd = [server_exe, "--bundle", args.bundle, "--grpc", f"127.0.0.1:{gport}"]
    server_cmd += ["--http", f"127.0.0.1:{hport}", "--openpi", "off", "--no-zenoh"]
    server = subprocess.Popen(
        server_cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    rows = []
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if urllib.request.urlopen(f"http://127.0.0.1:{hport}/readyz", timeout=1).status == 200:
                    break
            except OSError:
                pass
            if time.monotonic() > deadline or server.poll() is not None:
                raise SystemExit("csp-server did not become ready")
            time.sleep(0.2)
        for latency in (int(x) for x in args.latencies.split(",")):
            for merge in MERGES:
                cmd = [
                    client_exe,
                    "--robot",
                    "sim",
                    "--server",
                    f"grpc://127.0.0.1:{gport}",
                    "--task",
                    args.task,
                ]
                cmd += ["--episodes", str(args.episodes), "--seed", "700", "--merge", merge, "--json"]
                cmd += ["--inject-latency-ms", str(latency)]
                out = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, env=os.environ)
                if out.returncode != 0:
                    raise SystemExit(f"csp-client failed: {out.stderr.strip().splitlines()[-1:]}")
                s = json.loads(out.stdout.strip().splitlines()[-1])
                row = {
                    "latency_ms": latency,
                    "merge": merge,
                    **{
                        k: s.get(k)
                        for k in (
                            "episodes",
                            "success_rate",
                            "starvation_ticks",
                            "chunk_latency_ms_p50",
                            "chunk_latency_ms_p99",
                        )
                    },
                }
                rows.append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
    finally:
        server.terminate()
        server.wait(30)
    if args.json:
        print(json.dumps(rows))
        return
    print("| injected latency | merge | success | starvation ticks | chunk latency p50 / p99 (ms) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['latency_ms']} ms | {r['merge']} | {r['success_rate']:.2f} ({r['episodes']} ep) "
            f"| {r['starvation_ticks']} | {r['chunk_latency_ms_p50']:.1f} / {r['chunk_latency_ms_p99']:.1f} |"
        )


if __name__ == "__main__":
    main()
