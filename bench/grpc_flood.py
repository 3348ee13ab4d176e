"""gRPC flood: how long another robot waits while one connection holds many unary calls open.

An attacker (or a runaway client) opens one connection and fires ``--flood`` concurrent
``Infer`` calls; 0.3 s later a robot on its own connection sends one call and times it. Run
once per ``--limits`` value of ``--grpc-max-streams`` (HTTP/2 MAX_CONCURRENT_STREAMS per
connection), the values alternating over ``--repeats`` rounds so that load on the machine
falls on all alike, and reported as the median robot latency per limit, with the flood's
outcome counts (calls past the limit are refused as UNAVAILABLE).

    .venv/bin/python bench/grpc_flood.py [--flood 1000] [--limits 1000000,100] [--repeats 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("CSP_ORT_THREADS", "1")

import grpc

from csp_core.bundle import read_manifest
from csp_protos.codec import make_observation
from csp_protos.v1 import policy_pb2_grpc as pb_grpc

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # test support: synthetic bundles

from support import FixtureConfig, ServerThread, build_bundle, loopback_config, sample_inputs

OWN_CONNECTION = [("grpc.use_local_subchannel_pool", 1)]  # not the global pool's shared one


def one_round(bundle: Path, limit: int, flood: int) -> dict[str, Any]:
    """One flood against a fresh server with ``grpc_max_streams=limit``."""
    state, images = sample_inputs(read_manifest(bundle))
    msg = make_observation(state, images, instruction="press the C key", image_encoding="png")
    robot_msg = make_observation(
        state, images, instruction="press the C key", image_encoding="png", session_id="robot"
    )
    with ServerThread(loopback_config(bundle, http="off", grpc_max_streams=limit)) as srv:
        target = srv.endpoints["grpc"].removeprefix("grpc://")
        attacker = grpc.insecure_channel(target, options=OWN_CONNECTION)
        robot = grpc.insecure_channel(target, options=OWN_CONNECTION)
        try:
            stub = pb_grpc.PolicyServiceStub(attacker)
            stub.Infer(msg, timeout=10)  # connected and warm
            pb_grpc.PolicyServiceStub(robot).Infer(robot_msg, timeout=10)
            calls = [stub.Infer.future(msg, timeout=60) for _ in range(flood)]
            time.sleep(0.3)
            t0 = time.perf_counter()
            try:
                pb_grpc.PolicyServiceStub(robot).Infer(robot_msg, timeout=30)
                robot_code = "OK"
            except grpc.RpcError as exc:
                robot_code = exc.code().name
            robot_ms = 1000.0 * (time.perf_counter() - t0)
            outcomes: Counter[str] = Counter()
            for call in calls:
                try:
                    call.result()
                    outcomes["OK"] += 1
                except grpc.RpcError as exc:
                    outcomes[exc.code().name] += 1
        finally:
            attacker.close()
            robot.close()
    return {"robot_ms": robot_ms, "robot_code": robot_code, "flood": dict(outcomes)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flood", type=int, default=1000, help="concurrent calls on the attacker's connection")
    p.add_argument("--limits", default="1000000,100", help="--grpc-max-streams values to compare")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    limits = [int(v) for v in args.limits.split(",")]
    rounds: dict[int, list[dict[str, Any]]] = {limit: [] for limit in limits}
    with tempfile.TemporaryDirectory() as tmp:
        bundle = Path(tmp)
        build_bundle(bundle, FixtureConfig(images={"cam": (24, 24)}, hidden=32))
        for r in range(args.repeats):
            for limit in limits:
                rounds[limit].append(one_round(bundle, limit, args.flood))
                print(f"round {r + 1}/{args.repeats} limit {limit}: {rounds[limit][-1]}", file=sys.stderr)
    summary = {}
    for limit, rs in rounds.items():
        flood: Counter[str] = Counter()
        for x in rs:
            flood.update(x["flood"])
        summary[str(limit)] = {
            "robot_ms_median": statistics.median(x["robot_ms"] for x in rs),
            "robot_ms": [round(x["robot_ms"], 1) for x in rs],
            "robot_codes": dict(Counter(x["robot_code"] for x in rs)),
            "flood_outcomes": dict(flood),
        }
    first, last = str(limits[0]), str(limits[-1])
    ratio = summary[first]["robot_ms_median"] / max(summary[last]["robot_ms_median"], 1e-9)
    if args.json:
        print(json.dumps({"flood": args.flood, "repeats": args.repeats, "limits": summary, "ratio": ratio}))
    else:
        print(
            f"{args.flood} calls on one connection, {args.repeats} rounds; a robot's call on its own"
            " connection:"
        )
        for limit, s in summary.items():
            print(
                f"  --grpc-max-streams {limit}: median {s['robot_ms_median']:.0f} ms {s['robot_ms']}"
                f" robot {s['robot_codes']}; flood {s['flood_outcomes']}"
            )
        print(f"  ratio (limit {first} / limit {last}): {ratio:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
