"""Training from pixels: samples/s and the share of step time spent waiting for data.

Runs ``csp_training.trainer.train`` (the path ``csp-train`` takes) for a few hundred steps
on camera demos, once per loader-worker count, and reports what the trainer measures:
samples/s over the optimisation steps and ``data_wait_share``, the fraction of that time
the training process was blocked on the next batch (gather, random shift, hand-over).
With ``--loader-workers 0`` the batch is built in the training process, so the share is
the whole cost of data loading; with workers it is what the workers did not hide.

Usage (a dataset recorded with both cameras, e.g. ``csp-sim record --cameras
agentview,eye_in_hand --image-size 64``)::

    .venv/bin/python bench/bench_vision_train.py --dataset data/peg_cam.hdf5 --steps 200
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import torch

from csp_training.data import obs_preset
from csp_training.trainer import TrainRequest, train


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--config", default="table_cpu_vision")
    ap.add_argument("--methods", default="csp,time_chunk")
    ap.add_argument("--workers", default="0,1", help="loader worker counts to compare")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the training process")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for method in args.methods.split(","):
            for w in (int(x) for x in args.workers.split(",")):
                req = TrainRequest(
                    [args.dataset],
                    method,
                    args.chunk,
                    Path(tmp) / f"{method}_{w}",
                    config=args.config,
                    steps=args.steps,
                    obs_keys=obs_preset("vision"),
                    language="learned",
                    show_progress=False,
                    overrides={"loader_workers": w, "val_every": 10**9, "checkpoint_every": 10**9},
                )
                res = train(req)
                row = {
                    "method": method,
                    "loader_workers": w,
                    "steps": args.steps,
                    "samples_per_s": res.samples_per_s,
                    "data_wait_share": res.data_wait_share,
                }
                rows.append(row)
                print(
                    f"{method:10s} workers {w}: {row['samples_per_s']:6.0f} samples/s,"
                    f" {100 * row['data_wait_share']:5.1f}% waiting for data",
                    file=sys.stderr,
                )
    out = {
        "dataset": args.dataset,
        "config": args.config,
        "threads": args.threads,
        "cores": os.cpu_count(),
        "load_avg_1m_at_end": os.getloadavg()[0],
        "runs": rows,
    }
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
