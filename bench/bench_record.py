"""Expert success and recording throughput per task and noise regime.

For every task: ``--episodes`` seeds (default 100) recorded with noise none / low / high;
reports the kept fraction (= expert success under that noise) and demonstrations recorded
per minute (one worker, no cameras, wall clock on this machine).

    python bench/bench_record.py [--episodes 100] [--tasks reach,press_key] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from csp_sim.env import list_tasks
from csp_sim.record import record_dataset


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--tasks", default=None, help="comma-separated (default: all)")
    p.add_argument("--noise", default="none,low,high")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    tasks = args.tasks.split(",") if args.tasks else [t.name for t in list_tasks()]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for task in tasks:
            for noise in args.noise.split(","):
                try:
                    s = record_dataset(
                        task=task,
                        variant=None,
                        episodes=args.episodes,
                        seed=1000,
                        noise=noise,
                        out=Path(tmp) / f"{task}_{noise}.hdf5",
                        workers=args.workers,
                    ).to_json()
                except RuntimeError as exc:  # the expert kept nothing
                    s = {
                        "task": task,
                        "noise": noise,
                        "episodes_attempted": args.episodes,
                        "episodes_kept": 0,
                        "expert_success_rate": 0.0,
                        "demos_per_minute": None,
                        "error": str(exc),
                    }
                rows.append(
                    {
                        k: s.get(k)
                        for k in (
                            "task",
                            "noise",
                            "episodes_attempted",
                            "episodes_kept",
                            "expert_success_rate",
                            "demos_per_minute",
                            "mean_length",
                            "precision_error_median",
                        )
                    }
                )
                r = rows[-1]
                print(
                    f"{task:<12} {noise:<5} kept {r['episodes_kept']:>3}/{r['episodes_attempted']:<3} "
                    f"demos/min {r['demos_per_minute'] or 0:6.1f}  mean length {r['mean_length'] or 0:6.1f}",
                    file=sys.stderr,
                    flush=True,
                )
    if args.json:
        print(json.dumps(rows))
    else:
        print("| task | noise | kept / attempted | demos per minute | mean length (steps) |")
        print("|---|---|---|---|---|")
        for r in rows:
            print(
                f"| {r['task']} | {r['noise']} | {r['episodes_kept']}/{r['episodes_attempted']} "
                f"| {r['demos_per_minute'] or 0:.1f} | {r['mean_length'] or 0:.0f} |"
            )


if __name__ == "__main__":
    main()
