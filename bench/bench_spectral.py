"""Spectral toolkit timings (medians): the per-chunk DCT work on the inference and control paths.

python bench/bench_spectral.py [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from csp_core import spectral


def median_us(fn, repeat: int = 2000) -> float:
    for _ in range(50):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(times))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = {}
    for k in (16, 64):
        a32 = np.random.default_rng(0).normal(size=(1, k, 6)).astype(np.float32)
        b8 = np.random.default_rng(0).normal(size=(8, k, 6)).astype(np.float32)
        c = spectral.dct(a32[0].astype(np.float64))
        rows[f"K={k}"] = {
            "dct_b1_f32_us": median_us(lambda a=a32: spectral.dct(a)),
            "idct_b8_f32_us": median_us(lambda b=b8: spectral.idct(b)),
            "cosine_series_1tick_us": median_us(lambda c=c: spectral.cosine_series(c, 3.5)),
        }
    if args.json:
        print(json.dumps(rows))
    else:
        for name, r in rows.items():
            print(name, "  ".join(f"{k}={v:.1f}" for k, v in r.items()))


if __name__ == "__main__":
    main()
