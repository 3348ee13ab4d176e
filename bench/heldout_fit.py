"""How well a policy bundle predicts the demonstrator on demos it never saw, per action dim.

Closed-loop success says *that* a policy fails; this says *which part of the action* it has
not learned. For every ``--stride``-th step of every demo in ``--dataset`` (record held-out
demos with a seed the training set did not use), the bundle's chunk is compared with the
demo's next ``--ticks`` actions; the script prints per action dim the RMSE, the demos' std
and R^2 = 1 - MSE / variance. An R^2 near 1 on the training file and near 0 on held-out
demos is memorisation; near 0 on both is a feature the network cannot read from its input.

It found stack_thin's problem: the yaw-rate command (dim 5) had held-out R^2 0.05 while
translation was above 0.9 (README, "stack_thin: why nothing learned it").

    csp-sim record --task stack_thin --episodes 30 --noise low --seed 777 --out held.hdf5
    python bench/heldout_fit.py --bundle BUNDLE --dataset held.hdf5 [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

os.environ.setdefault("CSP_ORT_THREADS", "1")

from csp_core.runtime import BundleRuntime
from csp_training.data import load_demos


def heldout_fit(bundle: str, dataset: str, *, stride: int = 4, ticks: int = 1, demos: int = 0) -> dict:
    """Per-dim RMSE, std and R^2 of the bundle's first ``ticks`` actions against the demos'."""
    policy = BundleRuntime(bundle)
    keys = [o.key for o in policy.manifest.observation]
    episodes = load_demos([dataset], keys).episodes
    if demos > 0:
        episodes = episodes[:demos]
    err, target = [], []
    for ep in episodes:
        for t in range(0, len(ep) - ticks + 1, stride):
            chunk = policy({k: ep.obs[k][t] for k in keys}, ep.instruction)
            err.append(chunk[:ticks] - ep.actions[t : t + ticks])
            target.append(ep.actions[t : t + ticks])
    if not err:
        raise SystemExit(f"error: {dataset} has no step with {ticks} actions ahead")
    e = np.concatenate(err).astype(np.float64)
    y = np.concatenate(target).astype(np.float64)
    var = y.var(axis=0)
    r2 = np.where(var > 0, 1.0 - (e**2).mean(axis=0) / np.where(var > 0, var, 1.0), np.nan)
    return {
        "bundle": bundle,
        "dataset": dataset,
        "episodes": len(episodes),
        "samples": int(e.shape[0]),
        "rmse": np.sqrt((e**2).mean(axis=0)).tolist(),
        "std": np.sqrt(var).tolist(),
        "r2": r2.tolist(),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", required=True)
    p.add_argument("--dataset", required=True)
    p.add_argument("--stride", type=int, default=4, help="every N-th step of each demo")
    p.add_argument("--ticks", type=int, default=1, help="compare the first N actions of each chunk")
    p.add_argument("--demos", type=int, default=0, help="use only the first N demos (0: all)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON line")
    a = p.parse_args()
    if a.stride < 1 or a.ticks < 1:
        p.error("--stride and --ticks must be >= 1")
    res = heldout_fit(a.bundle, a.dataset, stride=a.stride, ticks=a.ticks, demos=a.demos)
    if a.json:
        print(json.dumps(res))
        return 0
    print(f"{res['samples']} samples from {res['episodes']} demos of {a.dataset}")
    print("dim   rmse     std      R^2")
    for d, (r, s, q) in enumerate(zip(res["rmse"], res["std"], res["r2"], strict=True)):
        print(f"{d:>3}  {r:7.4f}  {s:7.4f}  {q:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
