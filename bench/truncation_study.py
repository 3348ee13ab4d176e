"""The paper's first finding, reproduced: precision fails while coarse motion survives.

For each precision task, records ``--episodes`` demonstrations (clean by default), then
replays them open-loop at K=16 and K=64 with the highest H coefficients of every chunk
zeroed (demos shorter than K=64 are padded with their last action, as the last partial
chunk of any demo is). Writes a markdown table (success rate and median precision error per cut) and one
PNG with all curves.

    python bench/truncation_study.py --out docs/figures [--episodes 30] [--tasks press_key,peg_insert]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from csp_sim.plots import plot_truncation
from csp_sim.record import record_dataset
from csp_sim.replay import truncation_sweep

CUTS = {16: [0, 2, 4, 6, 8, 10, 12, 14, 15], 64: [0, 8, 16, 24, 32, 40, 48, 56, 60, 63]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--tasks", default="press_key,stack_thin,peg_insert")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--noise", default="none")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    curves, table = {}, []
    for task in args.tasks.split(","):
        data = args.out / f"truncation_{task}_{args.noise}.hdf5"
        if not data.exists():
            s = record_dataset(
                task=task,
                variant=None,
                episodes=args.episodes,
                seed=2000,
                noise=args.noise,
                out=data,
                workers=args.workers,
            )
            print(f"{task}: kept {s.episodes_kept}/{s.episodes_attempted}", file=sys.stderr, flush=True)
        for k, cuts in CUTS.items():
            rows, _ = truncation_sweep(data, k=k, cuts=cuts, pad_short=True, workers=args.workers)
            result = [{**r.to_json(), "chunk": k} for r in rows]
            curves[f"{task} K={k}"] = result
            for r in result:
                table.append({"task": task, **r})
            print(
                f"{task} K={k}: " + " ".join(f"{r['cut']}:{r['success_rate']:.2f}" for r in result),
                file=sys.stderr,
                flush=True,
            )
    plot_truncation(
        curves,
        args.out / "truncation_study.png",
        title="Zeroing the highest DCT coefficients of every chunk (open-loop replay)",
    )
    (args.out / "truncation_study.json").write_text(json.dumps(table, indent=1))
    print("| task | K | removed H | success | median precision error (mm) |")
    print("|---|---|---|---|---|")
    for r in table:
        e = r["precision_error_median"]
        err = "-" if e is None else f"{1000 * e:.1f}"
        rate = f"{r['success_rate']:.2f} ({r['successes']}/{r['episodes']})"
        print(f"| {r['task']} | {r['chunk']} | {r['cut']} | {rate} | {err} |")


if __name__ == "__main__":
    main()
