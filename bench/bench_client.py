"""Robot-client figures, one run, medians (``python bench/bench_client.py [--quick]``).

1. Control-loop period error (|period - 50 ms|) p50/p99 at 20 Hz with the sim Panda, against
   (a) the in-process oracle policy and (b) a live ``csp-server`` over gRPC (synthetic
   bundle from support) when the server side is installed; plus the machine's
   own ``time.sleep`` overshoot as the floor, and the loop's per-tick work time.
2. Starvation ticks and closed-loop quality per merge with injected latency 0 / 100 / 300 ms
   and with 10 % round-trip loss, K = 16 at 20 Hz, sim ``press_key`` with the in-process
   oracle (the scripted expert rolled forward K steps from the exact sim state; a stand-in
   for a trained policy, so success measures the *client*, not a model). Quality: success
   rate, median |Δ command| per tick (jerk proxy) and the largest step at chunk junctions.
3. Time from a server kill (SIGKILL of a ``csp-server`` process; and an in-process kill)
   to the first zero-twist command.
4. Allocation per tick of the control loop (tracemalloc over a mock run).

Everything is loopback; the machine is shared, so timing figures carry its load.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc

import numpy as np

from csp_client.faults import FaultyLink
from csp_client.loop import ControlLoop, LoopConfig
from csp_client.mailbox import Mailbox
from csp_client.merges import MERGES
from csp_client.policies import GoalPolicy, SimExpertPolicy, fake_spec
from csp_client.robots.mock import MockRobot
from csp_client.subscribers import OnTick
from csp_client.transports.inprocess import InProcessLink

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))  # test support

HZ = 20.0
K = 16
#: Per-chunk velocity offset of the oracle (m/s): chunks disagree like a learned policy's.
CHUNK_NOISE = 0.02


def pct(values, q):
    v = np.asarray(list(values), dtype=np.float64)
    return float(np.percentile(v, q)) if v.size else math.nan


def sleep_floor(n: int = 200, period: float = 0.05) -> tuple[float, float]:
    """Overshoot of time.sleep on this machine right now (ms), the floor of any loop jitter."""
    errs = []
    for _ in range(n):
        t = time.monotonic()
        time.sleep(period / 5)
        errs.append(1000 * (time.monotonic() - t - period / 5))
    return pct(errs, 50), pct(errs, 99)


def oracle(task: str, chunk_noise: float = 0.0, seed: int = 0):
    from csp_sim.env import PandaEnv

    probe = PandaEnv(task, control_hz=HZ)
    obj = int(probe.reset(0)["object"].shape[0])
    probe.close()
    spec = fake_spec(K, HZ, object_dim=obj)
    return SimExpertPolicy(task, None, spec, chunk_noise=chunk_noise, seed=seed), spec


def sim_episodes(
    task, merge, *, latency=0.0, loss=0.0, episodes=2, seed=0, max_steps=None, chunk_noise=0.0, fault_seed=3
):
    from csp_client.robots.sim import SimRobot

    policy, spec = oracle(task, chunk_noise, seed)
    # fault_seed 3: 2 of its first 20 draws are below 0.1, i.e. ~10 % loss even over episode sets as
    # short as these (seed 0 has none in its first 26); the report prints the actual lost/requests.
    link = InProcessLink(policy, spec)
    if latency or loss:
        link = FaultyLink(link, latency_s=latency, loss=loss, seed=fault_seed)
    tr = Mailbox(link)
    spec = tr.connect(10.0)
    out = []
    with tr, SimRobot(task, control_hz=HZ, expose_state=True, max_steps=max_steps) as robot:
        cmds = []
        loop = ControlLoop(
            robot,
            tr,
            spec,
            LoopConfig(merge=merge, max_steps=max_steps),
            subscribers=[OnTick(lambda t: cmds.append(t.cmd.copy()))],
        )
        fault_stats = getattr(link, "fault_stats", None)
        for ep in range(episodes):
            cmds.clear()
            dropped0 = fault_stats.dropped_requests if fault_stats is not None else 0
            res = loop.run_episode(seed + ep)
            c = np.asarray(cmds)
            d = np.abs(np.diff(c[:, :6], axis=0)) if len(c) > 1 else np.zeros((1, 6))
            out.append(
                {
                    "success": res.success,
                    "starvation": res.starvation_ticks,
                    "steps": res.steps,
                    "jerk": float(np.median(np.linalg.norm(d[:, :3], axis=1))),
                    "max_step": float(np.linalg.norm(d[:, :3], axis=1).max()),
                    "period_err": np.abs(res.period_error_ms),
                    "work": res.work_ms,
                    "lat": res.latencies_ms,
                    "dropped": (fault_stats.dropped_requests if fault_stats is not None else 0) - dropped0,
                    "requests": res.requests,
                }
            )
    return out


def part_loop_timing(quick: bool) -> dict:
    ticks = 100 if quick else 200
    floor50, floor99 = sleep_floor()
    res = sim_episodes("reach", "spectral", episodes=1 if quick else 2, max_steps=ticks)
    # reach finishes early when it succeeds: top up with press_key for enough ticks
    res += sim_episodes("press_key", "spectral", episodes=1)
    pe = np.concatenate([r["period_err"] for r in res])
    work = np.concatenate([r["work"] for r in res])
    out = {
        "sleep_overshoot_ms_p50": floor50,
        "sleep_overshoot_ms_p99": floor99,
        "sim_inprocess": {
            "ticks": int(pe.size),
            "period_err_ms_p50": pct(pe, 50),
            "period_err_ms_p99": pct(pe, 99),
            "work_ms_p50": pct(work, 50),
            "work_ms_p99": pct(work, 99),
        },
    }
    grpc = sim_against_server(ticks)
    if grpc is not None:
        out["sim_grpc_server"] = grpc
    return out


def _server(bundle: str, port: int) -> subprocess.Popen | None:
    exe = shutil.which("csp-server", path=os.path.dirname(sys.executable))
    if exe is None:
        return None
    cmd = [exe, "--bundle", bundle, "--grpc", f"127.0.0.1:{port}", "--http", "off", "--openpi", "off"]
    cmd += ["--no-zenoh", "--warmup-iters", "2"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _bundle() -> str | None:
    try:
        from support import FixtureConfig, build_bundle
    except ImportError:
        return None
    d = tempfile.mkdtemp(prefix="bench_client_bundle_")
    build_bundle(d, FixtureConfig(hidden=64))
    return d


_BUNDLE: list[str | None] = []


def bundle() -> str | None:
    if not _BUNDLE:
        try:
            _BUNDLE.append(_bundle())
        except Exception:
            _BUNDLE.append(None)
    return _BUNDLE[0]


def sim_against_server(ticks: int) -> dict | None:
    """The sim driven by the synthetic bundle over gRPC (random weights: timing only)."""
    b = bundle()
    if b is None:
        return None
    from support import free_port

    from csp_client.robots.sim import SimRobot
    from csp_client.transports.grpc_link import GrpcLink

    port = free_port()
    proc = _server(b, port)
    if proc is None:
        return None
    try:
        tr = Mailbox(GrpcLink(f"127.0.0.1:{port}", session_id="bench"))
        with tr:
            spec = tr.connect(60.0)
            with SimRobot("reach", control_hz=spec.control_hz, max_steps=ticks) as robot:
                robot.max_steps = ticks
                loop = ControlLoop(
                    robot, tr, spec, LoopConfig(max_steps=ticks, instruction=spec.instructions[0])
                )
                res = loop.run_episode(0)
        pe = np.abs(res.period_error_ms)
        return {
            "ticks": int(pe.size),
            "period_err_ms_p50": pct(pe, 50),
            "period_err_ms_p99": pct(pe, 99),
            "work_ms_p50": pct(res.work_ms, 50),
            "work_ms_p99": pct(res.work_ms, 99),
            "chunk_latency_ms_p50": pct(res.latencies_ms, 50),
            "chunk_latency_ms_p99": pct(res.latencies_ms, 99),
            "starvation_ticks": res.starvation_ticks,
        }
    finally:
        proc.kill()
        proc.wait(10)


def part_merges(quick: bool, only: set[str] | None = None) -> list[dict]:
    conditions = [
        ("0 ms", 0.0, 0.0),
        ("100 ms", 0.1, 0.0),
        ("300 ms", 0.3, 0.0),
        ("10% loss", 0.0, 0.1),
        ("600 ms", 0.6, 0.0),
        ("300+10%", 0.3, 0.1),
    ]
    rows = []
    episodes = 2 if quick else 3
    for merge in MERGES:
        for name, lat, loss in conditions:
            if only and name not in only:
                continue
            eps = sim_episodes(
                "press_key", merge, latency=lat, loss=loss, episodes=episodes, seed=0, chunk_noise=CHUNK_NOISE
            )
            rows.append(
                {
                    "merge": merge,
                    "condition": name,
                    "episodes": len(eps),
                    "starvation_ticks_median": statistics.median(e["starvation"] for e in eps),
                    "success_rate": sum(e["success"] for e in eps) / len(eps),
                    "jerk_median": statistics.median(e["jerk"] for e in eps),
                    "max_step_median": statistics.median(e["max_step"] for e in eps),
                    "steps_median": statistics.median(e["steps"] for e in eps),
                    "requests": sum(e["requests"] for e in eps),
                    "dropped_requests": sum(e["dropped"] for e in eps),
                }
            )
            print(f"  {merge:9s} {name:8s} {rows[-1]}", file=sys.stderr, flush=True)
    return rows


def _time_to_zero(kill, loop: ControlLoop, kill_tick: int = 30) -> tuple[float, float, float]:
    """(kill -> plan dropped, kill -> zero twist) in ms, and the speed at the kill (m/s)."""
    events: dict[str, float] = {}

    def hook(t):
        tick, now, cmd = t.index, t.now, t.cmd
        if tick == kill_tick:
            kill()
            events["kill"] = time.monotonic()
            events["speed"] = float(np.linalg.norm(cmd[:3]))
        if "kill" in events and "starve" not in events and loop.safety.starving:
            events["starve"] = now
        if "kill" in events and "zero" not in events and np.all(cmd[:6] == 0.0):
            events["zero"] = time.monotonic()
            loop.stop.set()

    loop.subscribers.append(OnTick(hook))
    loop.stop.clear()
    loop.run_episode(0)
    k = events.get("kill", math.nan)
    return (
        1000 * (events.get("starve", math.nan) - k),
        1000 * (events.get("zero", math.nan) - k),
        events.get("speed", math.nan),
    )


def _kill_stats(samples: list[tuple[float, float, float]]) -> dict:
    return {
        "median": statistics.median(s[1] for s in samples),
        "all": [s[1] for s in samples],
        "detect_ms_median": statistics.median(s[0] for s in samples),
        "speed_at_kill_m_s_median": statistics.median(s[2] for s in samples),
    }


def part_kill(quick: bool) -> dict:
    reps = 3 if quick else 5
    out: dict = {}
    inproc = []
    for _ in range(reps):
        spec = fake_spec(K, HZ)
        link = InProcessLink(GoalPolicy(spec, max_speed=0.2), spec)
        tr = Mailbox(link)
        spec = tr.connect()
        robot = MockRobot(HZ, max_steps=400, tolerance=0.0, goal=(0.9, 0.3, 0.1))
        with tr:
            inproc.append(_time_to_zero(link.kill, ControlLoop(robot, tr, spec, LoopConfig(max_steps=400))))
    out["inprocess_kill_to_zero_ms"] = _kill_stats(inproc)
    b = bundle()
    if b is not None:
        from support import free_port

        from csp_client.transports.grpc_link import GrpcLink

        times = []
        for _ in range(reps):
            port = free_port()
            proc = _server(b, port)
            if proc is None:
                break
            tr = Mailbox(GrpcLink(f"127.0.0.1:{port}", session_id="bench-kill"))
            try:
                spec = tr.connect(60.0)
                robot = MockRobot(spec.control_hz, max_steps=400, tolerance=0.0)
                loop = ControlLoop(
                    robot, tr, spec, LoopConfig(max_steps=400, instruction=spec.instructions[0])
                )
                times.append(_time_to_zero(lambda p=proc: p.send_signal(signal.SIGKILL), loop))
            finally:
                tr.close()
                proc.kill()
                proc.wait(10)
        if times:
            out["grpc_server_sigkill_to_zero_ms"] = _kill_stats(times)
    return out


def part_alloc() -> dict:
    spec = fake_spec(K, HZ * 5)
    tr = Mailbox(InProcessLink(GoalPolicy(spec), spec))
    spec = tr.connect()
    robot = MockRobot(spec.control_hz, max_steps=300, tolerance=0.0)
    loop = ControlLoop(robot, tr, spec, LoopConfig(max_steps=300))
    with tr:
        loop.run_episode(0)  # warm-up (caches, first allocations)
        tracemalloc.start()
        snap0 = tracemalloc.take_snapshot()
        res = loop.run_episode(1)
        snap1 = tracemalloc.take_snapshot()
        tracemalloc.stop()
    filt = [tracemalloc.Filter(True, "*csp_client*")]
    diff = snap1.filter_traces(filt).compare_to(snap0.filter_traces(filt), "filename")
    net = sum(d.size_diff for d in diff)
    allocs = sum(max(0, d.count_diff) for d in diff)
    return {
        "ticks": res.steps,
        "net_bytes_per_tick_client_code": net / max(1, res.steps),
        "live_blocks_added_per_tick": allocs / max(1, res.steps),
        "work_ms_p50": pct(res.work_ms, 50),
        "work_ms_p99": pct(res.work_ms, 99),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer episodes (a smoke run)")
    ap.add_argument("--out", help="also write the JSON results here")
    ap.add_argument("--parts", default="timing,merges,kill,alloc", help="comma-separated subset to run")
    ap.add_argument("--conditions", help="comma-separated merge-table conditions to run (default all)")
    args = ap.parse_args()
    try:
        import csp_sim.env  # noqa: F401
    except ImportError:
        print("error: the sim (csp_sim + mujoco) is needed for this benchmark", file=sys.stderr)
        return 1
    t0 = time.monotonic()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    parts = set(args.parts.split(","))
    only = set(args.conditions.split(",")) if args.conditions else None
    empty: dict = {}
    print("1/4 loop timing", file=sys.stderr, flush=True)
    timing = part_loop_timing(args.quick) if "timing" in parts else empty
    print("2/4 merges x latency/loss", file=sys.stderr, flush=True)
    merges = part_merges(args.quick, only) if "merges" in parts else []
    print("3/4 server kill", file=sys.stderr, flush=True)
    kill = part_kill(args.quick) if "kill" in parts else empty
    print("4/4 allocation", file=sys.stderr, flush=True)
    alloc = part_alloc() if "alloc" in parts else empty
    results = {
        "machine": {"cpus": os.cpu_count(), "loadavg_1min_at_start": load},
        "timing": timing,
        "merges": merges,
        "kill": kill,
        "alloc": alloc,
        "wall_s": time.monotonic() - t0,
    }

    if timing:
        report_timing(timing, load)
    if merges:
        report_merges(merges)
    if kill:
        report_kill(kill)
    if alloc:
        report_alloc(alloc)
    text = json.dumps(results, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    print(text)
    return 0


def _ms(d: dict, key: str) -> str:
    return f"p50 {d[key + '_p50']:.2f} ms  p99 {d[key + '_p99']:.2f} ms"


def report_timing(timing: dict, load: float) -> None:
    ms = _ms
    s = timing["sim_inprocess"]
    print(f"\nControl loop at {HZ:g} Hz, sim (load avg {load:.1f} on {os.cpu_count()} CPUs)")
    print(f"  time.sleep overshoot (floor): {ms(timing, 'sleep_overshoot_ms')}")
    print(f"  in-process oracle: period error {ms(s, 'period_err_ms')}; tick work {ms(s, 'work_ms')}")
    g = timing.get("sim_grpc_server")
    if g:
        print(f"  csp-server (gRPC): period error {ms(g, 'period_err_ms')}; tick work {ms(g, 'work_ms')}")
        print(f"                     chunk latency {ms(g, 'chunk_latency_ms')}")


def report_merges(merges: list[dict]) -> None:
    print(f"\nStarvation ticks (median per episode) and quality, K={K}, {HZ:g} Hz, press_key, oracle")
    print(
        f"  {'merge':10s} {'condition':9s} {'starved':>7s} {'success':>7s} {'|da| med':>9s} {'max step':>9s}"
        f" {'lost/req':>9s}"
    )
    for r in merges:
        cells = (r["starvation_ticks_median"], r["success_rate"], r["jerk_median"], r["max_step_median"])
        print(
            f"  {r['merge']:10s} {r['condition']:9s} {cells[0]:7.1f} {cells[1]:7.2f}"
            f" {cells[2]:9.4f} {cells[3]:9.4f} {r['dropped_requests']:4d}/{r['requests']:<4d}"
        )


def report_kill(kill: dict) -> None:
    print("\nServer kill -> zero-twist command")
    for k, v in kill.items():
        print(
            f"  {k}: median {v['median']:.0f} ms (all: {', '.join(f'{x:.0f}' for x in v['all'])}); "
            f"plan dropped after {v['detect_ms_median']:.0f} ms; "
            f"speed at kill {v['speed_at_kill_m_s_median']:.2f} m/s"
        )


def report_alloc(a: dict) -> None:
    print(
        f"\nAllocation (mock, 100 Hz): {a['net_bytes_per_tick_client_code']:.1f} net bytes/tick"
        " kept by client code"
    )
    print(f"  tick work p50 {a['work_ms_p50']:.3f} ms  p99 {a['work_ms_p99']:.3f} ms")


if __name__ == "__main__":
    sys.exit(main())
