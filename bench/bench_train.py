"""Training throughput and fused-graph latency on this machine (one run, medians).

* training samples/s for the ``tiny``, ``small`` and ``paper`` configs (CSP, K=16): the
  median time of one optimisation step (forward, loss, backward, AdamW) after warm-up;
* fused ONNX latency (onnxruntime, one process-wide thread pool) p50/p99 at batch 1 and 8
  for ``small`` and ``paper``, against torch eager on the same weights.

Data: scripted point-reach demos (the low-dim observation of the sim: eef pos/quat,
gripper, object). Usage::

    .venv/bin/python bench/bench_train.py [--configs tiny,small,paper] [--out bench_train.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from csp_core.runtime import BundleRuntime
from csp_training.checkpoint import save_checkpoint
from csp_training.config import load_config
from csp_training.export import _example_inputs, _Graph, export_bundle
from csp_training.synthetic import record_synthetic
from csp_training.trainer import TrainRequest, _Batches, _take, _tensors, prepare

STEPS = {"tiny": (10, 60), "small": (5, 25), "paper": (2, 8)}  # (warm-up, timed) optimisation steps


def train_rate(data: str, name: str, out: Path, chunk: int) -> tuple[dict, object]:
    cfg = load_config(name)
    req = TrainRequest([data], "csp", chunk, out, config=name, language="learned", show_progress=False)
    torch.manual_seed(0)
    prep = prepare(req, cfg)
    policy = prep.new_policy().train()
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr)
    t = _tensors(prep.train, prep.train_targets, torch.device("cpu"))
    batches = _Batches(len(prep.train), cfg.batch_size, 0)
    warm, timed = STEPS.get(name, (3, 10))
    times = []
    for step in range(warm + timed):
        t0 = time.perf_counter()
        state, images, lang_id, tgt = _take(t, batches(step))
        loss, _ = policy.loss(policy(state, images, policy.language(lang_id)), tgt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        opt.step()
        if step >= warm:
            times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    n_params = sum(p.numel() for p in policy.parameters())
    save_checkpoint(out, policy, None, step=warm + timed, seed=0, norm=prep.norm, info={})
    res = {
        "config": name,
        "batch": batches.batch,
        "params": n_params,
        "step_ms_p50": med * 1e3,
        "samples_per_s": batches.batch / med,
        "steps_timed": timed,
    }
    return res, policy


def percentiles(times: list[float]) -> dict[str, float]:
    a = np.asarray(times) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


@torch.no_grad()
def latency(policy, bundle: Path, iters: int) -> dict:
    policy.eval()
    graph = _Graph(policy, "fused").eval()
    onnx = BundleRuntime(bundle, "fused")
    out = {}
    rng = np.random.default_rng(0)
    for b in (1, 8):
        xs = _example_inputs(policy, b, rng)
        obs = {o.key: x.numpy() for o, x in zip(policy.meta.obs_keys, xs[:-1], strict=True)}
        text = policy.meta.instructions[0]
        t_torch, t_ort = [], []
        for i in range(iters + 10):
            t0 = time.perf_counter()
            graph(*xs)
            t1 = time.perf_counter()
            onnx(obs, [text] * b)
            t2 = time.perf_counter()
            if i >= 10:
                t_torch.append(t1 - t0)
                t_ort.append(t2 - t1)
        out[f"batch{b}"] = {"onnxruntime": percentiles(t_ort), "torch_eager": percentiles(t_torch)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="tiny,small,paper")
    ap.add_argument("--latency-configs", default="small,paper")
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--iters", type=int, default=200, help="latency samples per batch size")
    ap.add_argument("--threads", default="1,2", help="torch thread counts to time training with")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args()
    results: dict = {
        "machine": {
            "torch": torch.__version__,
            "cores": os.cpu_count(),
            "load_avg_1m_at_start": os.getloadavg()[0],
        },
        "train": [],
        "latency": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        data = record_synthetic(root / "reach.hdf5", episodes=60, seed=0)
        threads = [int(t) for t in args.threads.split(",")]
        for name in args.configs.split(","):
            policy = None
            for n_threads in threads:
                torch.set_num_threads(n_threads)
                res, policy = train_rate(data, name, root / f"ck_{name}", args.chunk)
                res["threads"] = n_threads
                results["train"].append(res)
                print(
                    f"train {name:6s} threads {n_threads} batch {res['batch']:4d}"
                    f"  {res['params'] / 1e6:6.2f} M params  step {res['step_ms_p50']:8.1f} ms"
                    f"  {res['samples_per_s']:8.0f} samples/s",
                    file=sys.stderr,
                )
            if name in args.latency_configs.split(","):
                torch.set_num_threads(max(threads))
                ex = export_bundle(root / f"ck_{name}", root / f"b_{name}")
                lat = latency(policy, root / f"b_{name}", args.iters)
                lat["parity_max_abs_err"] = ex.parity_max_abs_err
                results["latency"][name] = lat
                for b in ("batch1", "batch8"):
                    o, t = lat[b]["onnxruntime"], lat[b]["torch_eager"]
                    print(
                        f"fused {name:6s} {b}: onnxruntime p50 {o['p50_ms']:.3f} p99 {o['p99_ms']:.3f} ms |"
                        f" torch eager p50 {t['p50_ms']:.3f} p99 {t['p99_ms']:.3f} ms",
                        file=sys.stderr,
                    )
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
