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
5. Recovery (issue 10 defect 10, issue 11 failover), ``--parts recovery``: a ``csp-server``
   over gRPC killed (SIGKILL, restarted after 2 s) and hung (SIGSTOP for 2 s, SIGCONT)
   mid-episode, the robot moving at about 0.2 m/s (a synthetic bundle whose chunks carry a
   0.2 m/s drift), and two servers with the first killed (failover). Per event: time to the
   link reported down, to the first decelerating tick and to zero twist, the largest
   change of velocity per tick against the acceleration limit, and the time from the
   server being ready again (its ``ready`` line; SIGCONT for the hang) to the first chunk
   merged; for the failover, the kill to the first chunk merged from the second server.
6. The image path (issue 9), ``--parts images``: two cameras at the trained size (64 and 96
   px, synthetic bundles with two camera inputs, served by ``csp-server`` over gRPC) against
   a state-only bundle. Per camera (interleaved batches, median of per-frame means): capture
   (a 640x480 mp4v file source: decode + RGB) and the sim's render, the resize to the
   bundle's size, the JPEG encode (q90), its bytes, the server's decode; per request: the
   observation's bytes on the wire, the server's model and total time (unary ``Infer``),
   and the round trip p50/p99 through the client's own mailbox and gRPC link, encoding
   included, interleaved over the three servers (goal: image p99 at most twice the state
   request's). Then the control loop at 20 Hz on the mock arm with its image keys from two
   file cameras: its per-tick work p50/p99 (snapshot, encode on request ticks), chunk
   latency, starvation and stale ticks.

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


# ------------------------------------------------------------------- 5. recovery
def _drift_bundle(speed: float = 0.2) -> str | None:
    """A synthetic bundle whose every chunk moves at about ``speed`` m/s along x, y and z.

    The fixture's actions are small random numbers; the recovery figures need a robot in
    motion, so the DC coefficient of the linear dims is raised in the manifest's
    normalisation (the staged path) and in the fused graph's baked copy of it.
    """
    try:
        import onnx
        from onnx import numpy_helper
        from support import FixtureConfig, build_bundle
    except ImportError:
        return None
    d = tempfile.mkdtemp(prefix="bench_client_drift_")
    build_bundle(d, FixtureConfig(hidden=16))
    dc = speed * math.sqrt(K) / math.sqrt(3.0)  # orthonormal DCT: constant a -> DC a*sqrt(K)
    path = os.path.join(d, "manifest.json")
    with open(path) as f:
        manifest = json.load(f)
    for i in range(3):
        manifest["normalization"]["coeff_mean"][0][i] = dc
    with open(path, "w") as f:
        json.dump(manifest, f)
    graph = onnx.load(os.path.join(d, "policy.onnx"))
    for init in graph.graph.initializer:
        if init.name == "dec.mean":
            mean = numpy_helper.to_array(init).copy()
            mean[0, :3] = dc
            init.CopyFrom(numpy_helper.from_array(mean, init.name))
    onnx.save(graph, os.path.join(d, "policy.onnx"))
    return d


class _Server:
    """``csp-server --json`` on a fixed port; ``ready`` holds the time of each ready line."""

    def __init__(self, bundle_dir: str, port: int) -> None:
        exe = shutil.which("csp-server", path=os.path.dirname(sys.executable))
        if exe is None:
            raise FileNotFoundError("csp-server is not installed")
        self.cmd = [exe, "--bundle", bundle_dir, "--grpc", f"127.0.0.1:{port}", "--http", "off",
                    "--openpi", "off", "--no-zenoh", "--warmup-iters", "1", "--json"]  # fmt: skip
        self.target = f"127.0.0.1:{port}"
        self.ready: list[float] = []
        self.procs: list[subprocess.Popen] = []

    def start(self) -> None:
        import threading

        self.log = tempfile.NamedTemporaryFile(  # noqa: SIM115 - open as long as the server runs
            "w+", prefix="bench_client_server_", suffix=".log", delete=False
        )
        p = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=self.log, text=True)
        self.procs.append(p)

        def watch() -> None:
            for line in p.stdout:  # type: ignore[union-attr]
                if '"ready"' in line:
                    self.ready.append(time.monotonic())

        threading.Thread(target=watch, daemon=True).start()

    def wait_ready(self, n: int, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while len(self.ready) < n and time.monotonic() < deadline:
            if self.procs[-1].poll() is not None:
                self.log.seek(0)
                raise RuntimeError(f"csp-server exited: {self.log.read()[-2000:]}")
            time.sleep(0.02)
        if len(self.ready) < n:
            raise RuntimeError(f"csp-server not ready after {timeout:g} s")

    def signal(self, sig: int) -> None:
        self.procs[-1].send_signal(sig)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
            p.wait(10)


class _TimedMailbox(Mailbox):
    """A mailbox that notes when its link went down and came back up."""

    def __init__(self, link) -> None:
        super().__init__(link)
        self.downs: list[float] = []
        self.ups: list[float] = []

    def link_down(self) -> None:
        if self.connected:
            self.downs.append(time.monotonic())
        super().link_down()

    def link_up(self) -> None:
        if not self.connected:
            self.ups.append(time.monotonic())
        super().link_up()


def _event_episode(mb: _TimedMailbox, event, resume, resumed_at, *, resume_after_s=2.0, event_tick=30):
    """One episode: ``event()`` at ``event_tick``, ``resume()`` ``resume_after_s`` later; the figures."""
    from csp_client.messages import Chunk
    from csp_client.subscribers import Subscriber

    spec = mb.spec
    robot = MockRobot(spec.control_hz, max_steps=2000, tolerance=0.0, observation=spec.observation)
    loop = ControlLoop(robot, mb, spec, LoopConfig(max_steps=2000, instruction=spec.instructions[0],
                                                   first_chunk_timeout_s=30.0))  # fmt: skip
    ev: dict = {"ticks": []}

    class Merged(Subscriber):
        def on_reply(self, reply, tick, verdict):
            fresh = "resume" in ev and "chunk" not in ev
            if fresh and isinstance(reply, Chunk) and verdict and reply.received_at >= resumed_at(ev):
                ev["chunk"] = reply.received_at
                ev["chunk_version"] = reply.model_version

    def hook(t):
        if t.index == event_tick:
            ev["speed"] = float(np.linalg.norm(t.cmd[:3]))
            event()
            ev["event"] = time.monotonic()
        if "event" not in ev:
            return
        ev["ticks"].append((t.now, t.cmd[:3].copy(), t.starved))
        if "resume" not in ev and time.monotonic() - ev["event"] >= resume_after_s:
            resume()
            ev["resume"] = time.monotonic()
        if "chunk" in ev and t.now > ev["chunk"] + 0.5:
            loop.stop.set()
        if time.monotonic() - ev["event"] > resume_after_s + 20:
            loop.stop.set()  # never came back: give up

    loop.subscribers += [OnTick(hook), Merged()]
    loop.run_episode(0)
    e = ev["event"]
    after = [(now, cmd, starved) for now, cmd, starved in ev["ticks"] if now >= e]
    decel = next((now for now, _, starved in after if starved), math.nan)
    zero = next((now for now, cmd, _ in after if not cmd.any()), math.nan)
    # the ramp: from the tick before the first decelerating one to the first zero-twist tick
    ramp = np.asarray([cmd for now, cmd, _ in ev["ticks"] if decel - 1.5 * spec.dt <= now <= zero])
    dv = float(np.abs(np.diff(ramp, axis=0)).max()) if len(ramp) > 1 and math.isfinite(zero) else math.nan
    downs = [d for d in mb.downs if d >= e - 0.05]
    r = resumed_at(ev)
    return {
        "speed_m_s": ev["speed"],
        "link_down_ms": 1000 * (downs[0] - e) if downs else math.nan,
        "first_decel_tick_ms": 1000 * (decel - e),
        "zero_twist_ms": 1000 * (zero - e),
        "ramp_max_dv_per_tick": dv,
        "dv_limit_per_tick": float(loop.safety.config.max_accel[0] * spec.dt),
        "ready_to_first_chunk_ms": 1000 * (ev.get("chunk", math.nan) - r) if math.isfinite(r) else math.nan,
        "chunk_version": ev.get("chunk_version"),
    }


def part_recovery(quick: bool) -> dict:
    b = _drift_bundle()
    if b is None:
        return {}
    from support import free_port

    from csp_client.failover import FailoverLink
    from csp_client.transports.grpc_link import GrpcLink

    reps = 1 if quick else 3
    out: dict = {"kill": [], "hang": [], "failover": []}
    for _ in range(reps):
        for kind in ("kill", "hang"):
            srv = _Server(b, free_port())
            try:
                srv.start()
                srv.wait_ready(1)
                mb = _TimedMailbox(GrpcLink(srv.target, session_id=f"bench-{kind}"))
                with mb:
                    mb.connect(60.0)
                    if kind == "kill":
                        fig = _event_episode(
                            mb, lambda s=srv: s.signal(signal.SIGKILL), srv.start,
                            lambda ev, s=srv: s.ready[1] if len(s.ready) > 1 else math.inf,
                        )  # fmt: skip
                    else:
                        fig = _event_episode(
                            mb,
                            lambda s=srv: s.signal(signal.SIGSTOP),
                            lambda s=srv: s.signal(signal.SIGCONT),
                            lambda ev: ev.get("resume", math.inf),
                        )
                out[kind].append(fig)
                print(f"  {kind}: {fig}", file=sys.stderr, flush=True)
            finally:
                srv.close()
        a, c = _Server(b, free_port()), _Server(b, free_port())
        try:
            a.start()
            c.start()
            a.wait_ready(1)
            c.wait_ready(1)
            link = FailoverLink(
                [GrpcLink(a.target, session_id="bench-fo"), GrpcLink(c.target, session_id="bench-fo")]
            )
            mb = _TimedMailbox(link)
            with mb:
                mb.connect(60.0)
                fig = _event_episode(
                    mb,
                    lambda s=a: s.signal(signal.SIGKILL),
                    lambda: None,
                    lambda ev: ev.get("event", math.inf),
                    resume_after_s=0.0,
                )
                fig["kill_to_chunk_from_next_ms"] = fig.pop("ready_to_first_chunk_ms")
                fig["switch_down_ms"] = 1000 * link.switches[0].down_s if link.switches else math.nan
                fig["failovers"] = link.failovers
            out["failover"].append(fig)
            print(f"  failover: {fig}", file=sys.stderr, flush=True)
        finally:
            a.close()
            c.close()
    return out


def report_recovery(rec: dict) -> None:
    def med(rows, key):
        vals = [r[key] for r in rows if r.get(key) is not None and math.isfinite(r[key])]
        return statistics.median(vals) if vals else math.nan

    print("\nRecovery, csp-server over gRPC, robot at ~0.2 m/s (medians; ms from the event)")
    print(f"  {'event':9s} {'link down':>9s} {'decel tick':>10s} {'zero twist':>10s} {'ramp dv/tick':>12s}"
          f" {'ready->chunk':>12s}")  # fmt: skip
    for kind in ("kill", "hang", "failover"):
        rows = rec.get(kind) or []
        if not rows:
            continue
        back = "kill_to_chunk_from_next_ms" if kind == "failover" else "ready_to_first_chunk_ms"
        limit = rows[0]["dv_limit_per_tick"]
        print(
            f"  {kind:9s} {med(rows, 'link_down_ms'):9.0f} {med(rows, 'first_decel_tick_ms'):10.0f}"
            f" {med(rows, 'zero_twist_ms'):10.0f} {med(rows, 'ramp_max_dv_per_tick'):5.3f} <= {limit:.3f}"
            f" {med(rows, back):12.0f}"
        )
    fo = rec.get("failover") or []
    if fo:
        down, nxt = med(fo, "switch_down_ms"), med(fo, "kill_to_chunk_from_next_ms")
        print(
            f"  failover: link down for {down:.0f} ms;"
            f" next chunk from the second server {nxt:.0f} ms after the kill"
        )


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


# ------------------------------------------------------------------------ 6. the image path
IMAGE_SIZES = (64, 96)
CAMERA_KEYS = ("agentview_image", "robot0_eye_in_hand_image")


def _webcam_clip(path: str, frames: int = 30, size: tuple[int, int] = (480, 640)) -> str:
    """A 640x480 clip at 30 fps with texture and motion (what a UVC webcam hands over)."""
    import cv2

    h, w = size
    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (h // 16, w // 16, 3), dtype=np.uint8), (w + 64, h))
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
    for i in range(frames):
        vw.write(np.ascontiguousarray(base[:, 2 * i : 2 * i + w]))
    vw.release()
    return path


def _interleaved(fns: dict, batches: int, per: int) -> dict:
    """Median over batches of each fn's per-call mean (ms); round robin so load hits all alike."""
    out: dict = {k: [] for k in fns}
    for _ in range(batches):
        for k, fn in fns.items():
            t = time.perf_counter()
            for _ in range(per):
                fn()
            out[k].append(1000.0 * (time.perf_counter() - t) / per)
    return {k: statistics.median(v) for k, v in out.items()}


def _stage_costs(clip: str, quick: bool) -> dict:
    """Client and server CPU per frame, per size: capture, resize, encode, bytes, decode."""
    import cv2

    from csp_client.cameras import fit_to
    from csp_protos.codec import decode_image, encode_image, jpeg_backend

    cv2.setNumThreads(1)
    cap = cv2.VideoCapture(clip, cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])

    def grab():  # what FileSource does per frame before the resize: decode, BGR -> RGB
        ok, bgr = cap.read()
        if not ok:
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, bgr = cap.read()
        cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=bgr)
        return bgr

    frame = grab()
    batches, per = (5, 20) if quick else (15, 40)
    out: dict = {"jpeg_backend": jpeg_backend(), "capture_file_640x480_ms": None, "sizes": {}}
    fns: dict = {"capture": grab}
    small: dict[int, np.ndarray] = {}
    enc: dict[int, object] = {}
    for s in IMAGE_SIZES:
        small[s] = fit_to(frame, (s, s))
        enc[s] = encode_image(small[s], "jpeg", 90)
        fns[f"resize_{s}"] = lambda s=s: fit_to(frame, (s, s))
        fns[f"encode_{s}"] = lambda s=s: encode_image(small[s], "jpeg", 90)
        fns[f"decode_{s}"] = lambda s=s: decode_image(enc[s], "images.cam", (s, s, 3))
    try:
        from csp_sim.env import PandaEnv

        envs = {
            s: PandaEnv("peg_insert", cameras=("agentview", "eye_in_hand"), image_size=s) for s in IMAGE_SIZES
        }
        for s, env in envs.items():
            env.reset(0)
            fns[f"render_{s}"] = lambda env=env: env.render("agentview")
    except Exception:  # no sim or no GL: file capture only
        envs = {}
    t = _interleaved(fns, batches, per)
    cap.release()
    for env in envs.values():
        env.close()
    out["capture_file_640x480_ms"] = t["capture"]
    for s in IMAGE_SIZES:
        out["sizes"][s] = {
            "resize_from_640x480_ms": t[f"resize_{s}"],
            "encode_ms": t[f"encode_{s}"],
            "jpeg_bytes": len(enc[s].data),
            "server_decode_ms": t[f"decode_{s}"],
            "sim_render_ms": t.get(f"render_{s}"),
        }
    return out


def _round_trips(mailboxes: dict, inputs: dict, n: int) -> dict:
    """Round trips through the client's own mailbox and gRPC link, interleaved over the
    conditions: encode (on this thread, as the loop does) -> send -> server -> chunk back."""
    from csp_client.cameras import FrameEncoder

    lat: dict = {k: [] for k in mailboxes}
    encoders = {
        k: FrameEncoder(inp["shapes"], where="loop") if inp["frames"] else None for k, inp in inputs.items()
    }
    for i in range(n):
        for k, mb in mailboxes.items():
            inp = inputs[k]
            t0 = time.monotonic()
            images = encoders[k].for_request(inp["frames"]) if encoders[k] else None
            mb.request(inp["state"], i, instruction=inp["instruction"], images=images)
            deadline = t0 + 10.0
            while time.monotonic() < deadline:
                r = mb.poll()
                if r is not None:
                    if getattr(r, "stage", None) is not None and int(r.stage) == 2:
                        lat[k].append(1000.0 * (r.received_at - t0))
                        break
                else:
                    time.sleep(0.0002)
    return {
        k: {"round_trip_ms_p50": pct(v, 50), "round_trip_ms_p99": pct(v, 99), "n": len(v)}
        for k, v in lat.items()
    }


def _server_timings(port: int, inputs: dict, n: int) -> dict:
    """The server's own timings of a unary Infer (queue, model, total) and the wire size."""
    import grpc

    from csp_protos.codec import encode_image, make_observation
    from csp_protos.v1 import policy_pb2_grpc as pb_grpc

    ch = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = pb_grpc.PolicyServiceStub(ch)
    images = {k: encode_image(v, "jpeg", 90) for k, v in inputs["frames"].items()}
    state = {k: np.asarray(v, np.float32) for k, v in inputs["state"].items() if k in inputs["state_keys"]}
    msg = make_observation(state, images, instruction=inputs["instruction"], session_id="bench-timing")
    infer, total = [], []
    for i in range(n):
        msg.tick = i
        rep = stub.Infer(msg, timeout=10)
        infer.append(rep.timings.infer_ms)
        total.append(rep.timings.total_ms)
    ch.close()
    return {
        "observation_bytes": len(msg.SerializeToString()),
        "server_model_ms_p50": pct(infer, 50),
        "server_total_ms_p50": pct(total, 50),
        "server_total_ms_p99": pct(total, 99),
    }


def _loop_with_cameras(mb: Mailbox, spec, clip: str | None, ticks: int) -> dict:
    """The control loop at 20 Hz on the mock arm, its image keys from two file cameras."""
    from csp_client.cameras import CameraRig

    shapes = {f.key: f.shape for f in spec.observation if f.is_image}
    rig = None
    if shapes:
        rig = CameraRig.from_args([f"{k}=file:{clip}" for k in shapes], sizes=shapes, max_frame_age_ms=200)
        rig.start(wait_s=10.0)
    robot = MockRobot(spec.control_hz, max_steps=ticks, tolerance=0.0, observation=spec.observation,
                      instruction=None)  # fmt: skip
    try:
        loop = ControlLoop(robot, mb, spec, LoopConfig(max_steps=ticks), cameras=rig)
        res = loop.run_episode(0)
        enc = loop.encoder.summary() if loop.encoder is not None else {}
        cams = rig.stats() if rig is not None else {}
    finally:
        if rig is not None:
            rig.close()
    pe = np.abs(res.period_error_ms)
    return {
        "ticks": res.steps,
        "work_ms_p50": pct(res.work_ms, 50),
        "work_ms_p99": pct(res.work_ms, 99),
        "period_err_ms_p99": pct(pe, 99),
        "chunk_latency_ms_p50": pct(res.latencies_ms, 50),
        "chunk_latency_ms_p99": pct(res.latencies_ms, 99),
        "starvation_ticks": res.starvation_ticks,
        "stale_ticks": res.stale_ticks,
        "requests_held": res.requests_held,
        "image_bytes_per_request": enc.get("bytes_per_request_mean"),
        "encode_ms_p50": enc.get("encode_ms_p50"),
        "encode_ms_p99": enc.get("encode_ms_p99"),
        "encoded_on": enc.get("encoded_on"),
        "camera_frames": {k: v["frames"] for k, v in cams.items()},
        "camera_stale": {k: v["stale"] for k, v in cams.items()},
    }


def part_images(quick: bool) -> dict:
    """Issue 9's image-path figures: two cameras at 64 and at 96 px against state only."""
    try:
        from support import FixtureConfig, build_bundle, free_port
    except ImportError:
        return {}
    from csp_client.transports.grpc_link import GrpcLink

    tmp = tempfile.mkdtemp(prefix="bench_client_images_")
    clip = _webcam_clip(os.path.join(tmp, "webcam.mp4"))
    bundles = {"state": os.path.join(tmp, "state")}
    build_bundle(bundles["state"], FixtureConfig(hidden=64))
    for s in IMAGE_SIZES:
        bundles[s] = os.path.join(tmp, f"img{s}")
        build_bundle(bundles[s], FixtureConfig(hidden=64, images={k: (s, s) for k in CAMERA_KEYS}))
    out: dict = {"stages": _stage_costs(clip, quick)}
    ports = {k: free_port() for k in bundles}
    procs = {k: _server(b, ports[k]) for k, b in bundles.items()}
    if any(p is None for p in procs.values()):
        return out
    try:
        mbs = {k: Mailbox(GrpcLink(f"127.0.0.1:{ports[k]}", session_id=f"bench-img-{k}")) for k in bundles}
        specs = {k: mb.connect(90.0) for k, mb in mbs.items()}
        import cv2

        cap = cv2.VideoCapture(clip)
        _, bgr = cap.read()
        cap.release()
        from csp_client.cameras import fit_to

        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        inputs = {}
        for k, spec in specs.items():
            shapes = {f.key: f.shape for f in spec.observation if f.is_image}
            robot = MockRobot(spec.control_hz, observation=spec.observation)
            state = robot.reset(0)
            inputs[k] = {
                "state": {f.key: state[f.key] for f in spec.observation if not f.is_image},
                "state_keys": [f.key for f in spec.observation if not f.is_image],
                "frames": {key: fit_to(rgb, shp[:2]) for key, shp in shapes.items()},
                "shapes": shapes,
                "instruction": spec.instructions[0] if spec.instructions else "",
            }
        n = 60 if quick else 300
        _round_trips(mbs, inputs, 10)  # warm-up
        out["round_trip"] = _round_trips(mbs, inputs, n)
        out["server"] = {k: _server_timings(ports[k], inputs[k], 20 if quick else 100) for k in bundles}
        ticks = 100 if quick else 300
        out["loop"] = {}
        for k in bundles:
            out["loop"][k] = _loop_with_cameras(mbs[k], specs[k], clip, ticks)
        for mb in mbs.values():
            mb.close()
    finally:
        for p in procs.values():
            p.kill()
            p.wait(10)
        shutil.rmtree(tmp, ignore_errors=True)
    rt = out["round_trip"]
    state99 = rt["state"]["round_trip_ms_p99"]
    out["goal_p99_at_most_twice_state"] = {
        s: {"ratio": rt[s]["round_trip_ms_p99"] / state99, "met": rt[s]["round_trip_ms_p99"] <= 2 * state99}
        for s in IMAGE_SIZES
    }
    return out


def report_images(img: dict) -> None:
    st = img["stages"]
    print(f"\nImage path, two cameras per request, JPEG q90 ({st['jpeg_backend']}), one run, medians")
    print(f"  capture, file source (640x480 mp4v decode + RGB): {st['capture_file_640x480_ms']:.3f} ms/frame")
    print(f"  {'':24s}" + "".join(f"{f'{s} px':>12s}" for s in IMAGE_SIZES))

    def row(name, vals, fmt="{:.3f}"):
        print(f"  {name:24s}" + "".join(f"{('-' if v is None else fmt.format(v)):>12s}" for v in vals))

    sz = st["sizes"]
    row("sim render ms/camera", [sz[s]["sim_render_ms"] for s in IMAGE_SIZES])
    row("resize ms/camera", [sz[s]["resize_from_640x480_ms"] for s in IMAGE_SIZES])
    row("encode ms/camera", [sz[s]["encode_ms"] for s in IMAGE_SIZES])
    row("JPEG bytes/camera", [sz[s]["jpeg_bytes"] for s in IMAGE_SIZES], "{:d}")
    row("server decode ms/camera", [sz[s]["server_decode_ms"] for s in IMAGE_SIZES])
    if "server" not in img:
        return
    sv, rt, lp = img["server"], img["round_trip"], img["loop"]
    conds = ["state", *IMAGE_SIZES]
    print(f"  {'':24s}" + "".join(f"{('state' if c == 'state' else f'{c} px x2'):>12s}" for c in conds))
    row("observation bytes", [sv[c]["observation_bytes"] for c in conds], "{:d}")
    row("server model ms", [sv[c]["server_model_ms_p50"] for c in conds], "{:.2f}")
    row("server total ms", [sv[c]["server_total_ms_p50"] for c in conds], "{:.2f}")
    row("round trip p50 ms", [rt[c]["round_trip_ms_p50"] for c in conds], "{:.2f}")
    row("round trip p99 ms", [rt[c]["round_trip_ms_p99"] for c in conds], "{:.2f}")
    row("loop work p50 ms", [lp[c]["work_ms_p50"] for c in conds], "{:.3f}")
    row("loop work p99 ms", [lp[c]["work_ms_p99"] for c in conds], "{:.3f}")
    row("loop chunk lat p99 ms", [lp[c]["chunk_latency_ms_p99"] for c in conds], "{:.2f}")
    row("loop encode p50 ms", [lp[c]["encode_ms_p50"] for c in conds], "{:.3f}")
    for c in conds:
        print(
            f"    {c}: {lp[c]['starvation_ticks']} starved and {lp[c]['stale_ticks']} stale"
            f" of {lp[c]['ticks']} ticks"
        )
    for s, g in img["goal_p99_at_most_twice_state"].items():
        print(
            f"  goal p99 <= 2 x state ({s} px): ratio {g['ratio']:.2f} -> {'met' if g['met'] else 'NOT met'}"
        )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer episodes (a smoke run)")
    ap.add_argument("--out", help="also write the JSON results here")
    ap.add_argument(
        "--parts", default="timing,merges,kill,alloc,recovery,images", help="comma-separated subset to run"
    )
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
    print("1/6 loop timing", file=sys.stderr, flush=True)
    timing = part_loop_timing(args.quick) if "timing" in parts else empty
    print("2/6 merges x latency/loss", file=sys.stderr, flush=True)
    merges = part_merges(args.quick, only) if "merges" in parts else []
    print("3/6 server kill", file=sys.stderr, flush=True)
    kill = part_kill(args.quick) if "kill" in parts else empty
    print("4/6 allocation", file=sys.stderr, flush=True)
    alloc = part_alloc() if "alloc" in parts else empty
    print("5/6 recovery (kill, hang, failover)", file=sys.stderr, flush=True)
    recovery = part_recovery(args.quick) if "recovery" in parts else empty
    print("6/6 image path (two cameras at 64 and 96 px against state only)", file=sys.stderr, flush=True)
    images = part_images(args.quick) if "images" in parts else empty
    results = {
        "machine": {"cpus": os.cpu_count(), "loadavg_1min_at_start": load},
        "timing": timing,
        "merges": merges,
        "kill": kill,
        "alloc": alloc,
        "recovery": recovery,
        "images": images,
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
    if recovery:
        report_recovery(recovery)
    if images:
        report_images(images)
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
