"""Worst ``/livez`` stall and a camera robot's worst latency while image bombs arrive (issue 23, 2).

A real ``csp-server`` subprocess on loopback (gRPC + HTTP) serving a synthetic bundle with one
64x64 camera. A prober asks ``GET /livez`` back to back and a camera robot sends genuine PNG
frames in a closed loop (its own session); meanwhile a "bomber" sends N bombs at once over
gRPC and the script waits for their answers. Per scenario it prints the worst /livez latency
and the robot's worst Infer latency during the attack, the bombs' status codes and how long
they took to be answered; medians over ``--repeats`` runs.

Bombs (tests/support/bombs.py, the same bytes the tests send):

* ``png``: a valid 64x64 IHDR whose IDAT inflates to ``--png-gib`` GiB of zeros (~1 MB/GiB);
* ``jpeg``: a 64x64 progressive JPEG with its last scan repeated up to ~``--jpeg-mib`` MiB.

``--code DIR`` runs the server from another checkout (its ``core``, ``protos``, ``server``
put first on ``PYTHONPATH``), e.g. the "before" figure from ``git worktree add /tmp/before HEAD``
(copy the generated ``protos/csp_protos/v1/*_pb2*.py`` into it).

    .venv/bin/python bench/bench_decode_bombs.py [--code DIR] [--scenarios png1,png4,jpeg1,jpeg4]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import grpc
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # test support: synthetic bundles, the bombs

from support import FixtureConfig, build_bundle, free_port, sample_inputs  # noqa: E402
from support.bombs import MIB, png, repeat_last_scan, zero_stream  # noqa: E402

from csp_core.bundle import read_manifest  # noqa: E402
from csp_protos.codec import make_observation  # noqa: E402
from csp_protos.v1 import policy_pb2_grpc as pb_grpc  # noqa: E402

SHAPE = (64, 64)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def png_bomb(gib: int) -> bytes:
    return png(SHAPE[0], SHAPE[1], zero_stream(gib * 1024 * MIB))


def jpeg_bomb(mib: float) -> bytes:
    img = np.random.default_rng(0).integers(0, 255, (*SHAPE, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert ok
    good = buf.tobytes()
    one = len(repeat_last_scan(good, 1)) - len(good)
    return repeat_last_scan(good, max(1, int((mib * MIB - len(good)) // one)))


class Server:
    """``csp-server`` as a subprocess on two free loopback ports."""

    def __init__(self, bundle: str, code: Path | None) -> None:
        self.grpc_port, self.http_port = free_port(), free_port()
        env = dict(os.environ, OMP_NUM_THREADS="1")
        if code is not None:
            paths = [str(code / p) for p in ("core", "protos", "server")]
            env["PYTHONPATH"] = os.pathsep.join([*paths, env.get("PYTHONPATH", "")])
        cmd = [sys.executable, "-m", "csp_server.cli", "--bundle", bundle]
        cmd += ["--grpc", f"127.0.0.1:{self.grpc_port}", "--http", f"127.0.0.1:{self.http_port}"]
        cmd += ["--openpi", "off", "--no-zenoh", "--warmup-iters", "1"]
        self.log = tempfile.TemporaryFile("w+")  # noqa: SIM115 - lives as long as the server
        self.proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=self.log)
        self.livez = f"http://127.0.0.1:{self.http_port}/livez"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self.log.seek(0)
                raise RuntimeError(f"csp-server exited: {self.log.read()[-2000:]}")
            try:
                if httpx.get(self.livez, timeout=1).status_code == 200:
                    with grpc.insecure_channel(f"127.0.0.1:{self.grpc_port}") as ch:
                        grpc.channel_ready_future(ch).result(timeout=30)
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError("csp-server not live after 120 s")

    def close(self) -> None:
        self.log.close()
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _probe_livez(url: str, stop: threading.Event, out: list[float]) -> None:
    with httpx.Client(timeout=600) as http:
        while not stop.is_set():
            t0 = time.perf_counter()
            http.get(url)
            out.append(time.perf_counter() - t0)
            time.sleep(0.002)


def _camera_robot(target: str, msg: Any, stop: threading.Event, out: list[float], errors: list[str]) -> None:
    with grpc.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)]) as ch:
        stub = pb_grpc.PolicyServiceStub(ch)
        tick = 0
        while not stop.is_set():
            msg.tick = tick
            t0 = time.perf_counter()
            try:
                stub.Infer(msg, timeout=600)
            except grpc.RpcError as exc:
                errors.append(exc.code().name)
            out.append(time.perf_counter() - t0)
            tick += 1
            time.sleep(0.005)


def attack(srv: Server, bundle: str, kind: str, data: bytes, n: int) -> dict[str, Any]:
    """One run: prober and camera robot running, ``n`` bombs sent at once, until all answered."""
    state, images = sample_inputs(read_manifest(bundle))
    genuine = make_observation(state, images, instruction="press the C key", image_encoding="png")
    genuine.session_id = "camera-robot"
    bomb = make_observation(state, images, instruction="press the C key", image_encoding=kind)
    bomb.session_id = "bomber"
    bomb.images["cam"].data = data
    target = f"127.0.0.1:{srv.grpc_port}"
    stop = threading.Event()
    livez: list[float] = []
    robot: list[float] = []
    robot_errors: list[str] = []
    threads = [
        threading.Thread(target=_probe_livez, args=(srv.livez, stop, livez), daemon=True),
        threading.Thread(
            target=_camera_robot, args=(target, genuine, stop, robot, robot_errors), daemon=True
        ),
    ]
    for t in threads:
        t.start()
    time.sleep(0.5)  # both running before the bombs
    n_idle_livez, n_idle_robot = len(livez), len(robot)
    codes: dict[str, int] = {}
    with grpc.insecure_channel(target, options=[("grpc.max_send_message_length", 64 * MIB)]) as ch:
        stub = pb_grpc.PolicyServiceStub(ch)
        t0 = time.perf_counter()
        futures = [stub.Infer.future(bomb, timeout=600) for _ in range(n)]
        for f in futures:
            try:
                f.result()
                code = "OK"
            except grpc.RpcError as exc:
                code = exc.code().name
            codes[code] = codes.get(code, 0) + 1
        answered_s = time.perf_counter() - t0
    time.sleep(0.3)  # what was in flight when the last bomb was answered comes back
    stop.set()
    for t in threads:
        t.join(600)
    during_livez = livez[n_idle_livez:] or [float("nan")]
    during_robot = robot[n_idle_robot:] or [float("nan")]
    return {
        "livez_worst_ms": max(during_livez) * 1e3,
        "livez_idle_p50_ms": statistics.median(livez[:n_idle_livez]) * 1e3,
        "robot_worst_ms": max(during_robot) * 1e3,
        "robot_idle_p50_ms": statistics.median(robot[:n_idle_robot]) * 1e3,
        "robot_errors": sorted(set(robot_errors)),
        "bombs_answered_s": answered_s,
        "bomb_codes": codes,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--code", type=Path, default=None, help="run csp-server from this checkout")
    ap.add_argument("--scenarios", default="png1,png4,jpeg1,jpeg4", help="KIND<N>, comma-separated")
    ap.add_argument("--png-gib", type=int, default=1, help="GiB the PNG bomb inflates to")
    ap.add_argument("--jpeg-mib", type=float, default=7.5, help="size of the JPEG bomb")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    bombs = {"png": png_bomb(args.png_gib), "jpeg": jpeg_bomb(args.jpeg_mib)}
    log(f"bombs: png {len(bombs['png'])} bytes -> {args.png_gib} GiB; jpeg {len(bombs['jpeg'])} bytes")
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        build_bundle(d, FixtureConfig(images={"cam": SHAPE}, hidden=32, model_version="bench-bombs"))
        srv = Server(d, args.code)
        try:
            for name in args.scenarios.split(","):
                kind, n = name.rstrip("0123456789"), int(name[len(name.rstrip("0123456789")) :] or 1)
                runs = [attack(srv, d, kind, bombs[kind], n) for _ in range(args.repeats)]
                med = {
                    k: statistics.median(r[k] for r in runs) for k in runs[0] if isinstance(runs[0][k], float)
                }
                med["bomb_codes"] = runs[-1]["bomb_codes"]
                med["robot_errors"] = sorted({e for r in runs for e in r["robot_errors"]})
                results[name] = med
                log(
                    f"{name:6s} livez worst {med['livez_worst_ms']:9.1f} ms (idle p50 "
                    f"{med['livez_idle_p50_ms']:.1f})  robot worst {med['robot_worst_ms']:9.1f} ms (idle p50 "
                    f"{med['robot_idle_p50_ms']:.1f})  bombs answered in {med['bombs_answered_s']:.2f} s "
                    f"{med['bomb_codes']}  robot errors {med['robot_errors']}"
                )
        finally:
            srv.close()
    if args.json:
        print(json.dumps({"code": str(args.code or ROOT), "png_gib": args.png_gib, **results}))


if __name__ == "__main__":
    main()
