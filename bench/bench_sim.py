"""Benchmark the MuJoCo Panda simulation (csp_sim).

Prints medians of:
  * control steps per second per task (physics + controller + task checks, no rendering, no expert),
    timed by replaying a recorded expert episode's actions;
  * render milliseconds per frame for each camera at 96x96 and 128x128;
  * clean expert success per task over N seeds (default 100), mean episode length, median
    precision error, fraction of steps flagged critical;
  * optionally (--noise SIGMA) the perturbation self-check: zero-mean AR(1) noise (rho 0.9, stationary
    std SIGMA x action limit, clipped to +-0.5 x limit) added to the expert's twist on non-critical steps,
    scaled by (1 - progress).

Usage: python bench/bench_sim.py [--seeds 100] [--noise 0.4] [--tasks reach dart] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from csp_sim.env import PandaEnv, list_tasks


def expert_episode(env: PandaEnv, seed: int, noise: float = 0.0, rho: float = 0.9) -> dict:
    env.reset(seed)
    rng = np.random.default_rng(10_000 + seed)
    ar = np.zeros(6)
    actions, critical = [], 0
    info: dict = {}
    for _ in range(env.max_steps):
        exp = env.expert_action()
        act = exp.action.copy()
        ar = rho * ar + np.sqrt(1.0 - rho**2) * rng.standard_normal(6)
        if noise > 0.0 and not exp.critical:
            act[:6] += np.clip(noise * ar, -0.5, 0.5) * env.action_high[:6] * (1.0 - exp.progress)
        critical += exp.critical
        actions.append(act)
        _, _, done, info = env.step(act)
        if done:
            break
    return {
        "success": bool(info["success"]),
        "failure": bool(info["failure"]),
        "steps": info["t"],
        "precision_error": float(info["precision_error"]),
        "critical": critical / max(info["t"], 1),
        "actions": actions,
    }


def steps_per_second(env: PandaEnv, repeats: int) -> float:
    actions = expert_episode(env, 0)["actions"]
    rates = []
    for _ in range(repeats):
        env.reset(0)
        start = time.perf_counter()
        for act in actions:
            env.step(act)
        rates.append(len(actions) / (time.perf_counter() - start))
    return statistics.median(rates)


def render_ms(task: str, size: int, frames: int) -> dict[str, float]:
    env = PandaEnv(task, image_size=size)
    env.reset(0)
    out = {}
    for cam in ("agentview", "eye_in_hand"):
        env.render(cam)  # warm-up (creates the GL context)
        times = []
        for _ in range(frames):
            env.step(env.expert_action().action)
            start = time.perf_counter()
            env.render(cam)
            times.append(1000.0 * (time.perf_counter() - start))
        out[cam] = statistics.median(times)
    env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=100, help="expert episodes per task")
    parser.add_argument("--noise", type=float, default=0.0, help="AR(1) perturbation std (x action limit)")
    parser.add_argument("--tasks", nargs="*", default=None)
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats (median)")
    parser.add_argument("--frames", type=int, default=20, help="frames per render timing")
    parser.add_argument("--no-render", action="store_true")
    parser.add_argument("--json", action="store_true", help="emit one JSON object on stdout")
    args = parser.parse_args()
    tasks = args.tasks or [t.name for t in list_tasks()]
    report: dict = {"steps_per_s": {}, "render_ms": {}, "expert": {}, "noisy_expert": {}}

    for task in tasks:
        env = PandaEnv(task)
        report["steps_per_s"][task] = round(steps_per_second(env, args.repeats), 1)
        for key, noise in (("expert", 0.0), ("noisy_expert", args.noise)):
            if key == "noisy_expert" and noise <= 0.0:
                continue
            eps = [expert_episode(env, seed, noise) for seed in range(args.seeds)]
            ok = [e for e in eps if e["success"]]
            report[key][task] = {
                "success_rate": len(ok) / len(eps),
                "failures": sum(e["failure"] for e in eps),
                "mean_steps": round(float(np.mean([e["steps"] for e in eps])), 1),
                "max_steps": int(max(e["steps"] for e in eps)),
                "median_precision_error_m": (
                    float(np.median([e["precision_error"] for e in ok])) if ok else None
                ),
                "critical_fraction": round(float(np.mean([e["critical"] for e in eps])), 3),
                "noise": noise,
            }
        env.close()
        if not args.json:
            print(
                f"{task:12s} steps/s {report['steps_per_s'][task]:8.1f}  expert {report['expert'][task]}",
                flush=True,
            )
            if task in report["noisy_expert"]:
                print(f"{'':12s} noisy  {report['noisy_expert'][task]}", flush=True)

    if not args.no_render:
        for size in (96, 128):
            timings = render_ms(tasks[0], size, args.frames)
            report["render_ms"][str(size)] = {k: round(v, 2) for k, v in timings.items()}
            if not args.json:
                print(f"render {size}x{size} ms/frame: {report['render_ms'][str(size)]}", flush=True)

    if args.json:
        print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
