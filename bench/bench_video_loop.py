"""Control-loop work p99 of the sim client with and without an episode video (``--video``).

Why: H.264 encoding on the control thread pushed loop work p99 past the 50 ms tick (issue 25);
the encoder now has its own thread behind a bounded queue (:mod:`csp_client.video_sink`).
Each run is one in-process sim client (the oracle policy, ``press_key``, 20 Hz, 256 px video
as ``csp-client``'s default) for ``--ticks`` ticks; the figure is the median over ``--runs``
runs of each run's work p99 (and period error p99), video off and on interleaved.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python bench/bench_video_loop.py --runs 3
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

HZ = 20.0


def one_run(video: Path | None, ticks: int, size: int) -> dict[str, float]:
    from csp_client.loop import ControlLoop, LoopConfig
    from csp_client.mailbox import Mailbox
    from csp_client.policies import SimExpertPolicy, fake_spec
    from csp_client.robots.sim import SimRobot
    from csp_client.transports.inprocess import InProcessLink
    from csp_sim.env import PandaEnv

    task = "press_key"
    probe = PandaEnv(task, control_hz=HZ)
    obj = int(probe.reset(0)["object"].shape[0])
    probe.close()
    spec = fake_spec(16, HZ, object_dim=obj)
    tr = Mailbox(InProcessLink(SimExpertPolicy(task, None, spec), spec))
    spec = tr.connect(10.0)
    work: list[np.ndarray] = []
    period: list[np.ndarray] = []
    robot = SimRobot(task, control_hz=HZ, expose_state=True, max_steps=ticks, video=video, video_size=size)
    with tr, robot:
        loop = ControlLoop(robot, tr, spec, LoopConfig(max_steps=ticks))
        seed = 0
        while sum(w.size for w in work) < ticks:
            res = loop.run_episode(seed)
            work.append(res.work_ms)
            period.append(np.abs(res.period_error_ms))
            seed += 1
    w, p = np.concatenate(work), np.concatenate(period)
    return {"work_ms_p99": float(np.percentile(w, 99)), "period_err_ms_p99": float(np.percentile(p, 99))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--size", type=int, default=256, help="video side in pixels")
    args = ap.parse_args(argv)
    runs: dict[str, list[dict[str, float]]] = {"off": [], "on": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            runs["off"].append(one_run(None, args.ticks, args.size))
            runs["on"].append(one_run(Path(tmp) / f"r{i}_{{episode}}.mp4", args.ticks, args.size))
    out = {
        k: {m: statistics.median(r[m] for r in v) for m in ("work_ms_p99", "period_err_ms_p99")} | {"runs": v}
        for k, v in runs.items()
    }
    print(json.dumps(out))
    for k in ("off", "on"):
        print(
            f"video {k}: loop work p99 {out[k]['work_ms_p99']:.1f} ms, period error p99"
            f" {out[k]['period_err_ms_p99']:.1f} ms (median of {args.runs})",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
