"""Meta-World's scripted experts through our adapter and recorder: success per development task.

Why: metaworld 3.1.2 declares mujoco 3.3.0 and runs here on 4.0.1; its experts' success on that
build, through :class:`csp_sim.suites.metaworld.MetaWorldEnv` and :func:`csp_sim.record.record_episode`
(the path ``csp-sim record --suite metaworld`` takes, the teleoperation noise on the executed
actions), is what says the demonstrations are worth recording. Episode ``i`` uses sim seed
``seed + i`` and the noise stream ``noise_seed(seed, i)``, as ``csp-sim record --seed`` does.

    python bench/bench_metaworld_experts.py --episodes 20 --noise none,low --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from csp_sim.record import noise_seed, record_episode
from csp_sim.suites import make_env
from csp_sim.suites.metaworld_names import DEV_TASKS


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default=",".join(DEV_TASKS))
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", default="none,low")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    rows = []
    for task in args.tasks.split(","):
        env = make_env("metaworld", task)
        row: dict[str, object] = {"task": task}
        for noise in args.noise.split(","):
            t0 = time.perf_counter()
            recs = [
                record_episode(env, args.seed + i, noise, noise_seed(args.seed, i))
                for i in range(args.episodes)
            ]
            ok = [r for r in recs if r.success]
            row[noise] = len(ok)
            row[f"{noise}_mean_steps"] = float(np.mean([len(r.actions) for r in ok])) if ok else None
            row[f"{noise}_failed_seeds"] = [r.seed for r in recs if not r.success]
            row[f"{noise}_seconds"] = time.perf_counter() - t0
        env.close()
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"episodes": args.episodes, "seed": args.seed, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
