"""The image path's CPU work per frame, one run, medians (microseconds per frame).

At the sizes a policy uses (64, 96, 128, 224 px, JPEG quality 90), on the sim's ``agentview``
camera rendered at that size (a synthetic smooth image with noise where csp_sim is absent):

* server decode, JPEG -> (H, W, 3) RGB: the old path (``cv2.imdecode`` to BGR, then
  ``cv2.cvtColor`` to RGB: one extra full-frame copy), OpenCV straight to RGB
  (``IMREAD_COLOR_RGB``), simplejpeg (libjpeg-turbo straight to RGB), and the codec's
  ``decode_image`` as the server calls it (header checks included) with each backend;
  PNG through ``decode_image`` for reference;
* client encode, RGB -> JPEG: the old path (``cvtColor`` to BGR, then ``cv2.imencode``),
  simplejpeg (takes RGB), and ``encode_image`` with each backend;
* client resize: ``fit_to`` from a 640x480 and a 320x240 webcam frame (centre crop +
  ``INTER_AREA``; it runs on each camera's capture thread, not the control loop's).

Every candidate of a row runs in interleaved batches (round robin, so the shared machine's
load falls on all of them alike); the figure is the median over batches of the per-frame
mean. One thread (``cv2.setNumThreads(1)``), as on the server's request path.

    MUJOCO_GL=egl .venv/bin/python bench/bench_image_path.py [--quick] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable

import cv2
import numpy as np

from csp_client.cameras import fit_to
from csp_protos.codec import decode_image, encode_image

cv2.setNumThreads(1)

SIZES = (64, 96, 128, 224)
QUALITY = 90


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def frames(sizes: tuple[int, ...]) -> tuple[dict[int, np.ndarray], str]:
    """One RGB frame per size: the sim's agentview camera, or a synthetic stand-in."""
    try:
        from csp_sim.env import PandaEnv
    except ImportError:
        PandaEnv = None
    out: dict[int, np.ndarray] = {}
    if PandaEnv is not None:
        try:
            for s in sizes:
                env = PandaEnv("peg_insert", cameras=("agentview",), image_size=s)
                out[s] = np.ascontiguousarray(env.reset(0)["agentview_image"])
                env.close()
            return out, "sim agentview (peg_insert, seed 0)"
        except Exception as exc:  # no GL on this machine
            log(f"sim rendering unavailable ({exc}); synthetic frames")
    rng = np.random.default_rng(0)
    for s in sizes:
        base = cv2.resize(rng.integers(0, 255, (s // 8, s // 8, 3), dtype=np.uint8), (s, s))
        noise = rng.integers(-6, 7, (s, s, 3))
        out[s] = np.clip(base.astype(int) + noise, 0, 255).astype(np.uint8)
    return out, "synthetic (smooth + noise)"


def measure(cands: dict[str, Callable[[], object]], seconds: float, batch: int) -> dict[str, float]:
    """Median per-call microseconds of each candidate, batches interleaved round robin."""
    for fn in cands.values():  # warm-up: imports, first allocations
        for _ in range(5):
            fn()
    per: dict[str, list[float]] = {k: [] for k in cands}
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or min(len(v) for v in per.values()) < 5:
        for name, fn in cands.items():
            t = time.perf_counter()
            for _ in range(batch):
                fn()
            per[name].append((time.perf_counter() - t) / batch * 1e6)
    return {k: statistics.median(v) for k, v in per.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="short measurement windows (a smoke run)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON instead of tables")
    args = p.parse_args(argv)
    seconds = 0.2 if args.quick else 1.5
    try:
        import simplejpeg
    except ImportError:
        simplejpeg = None
        log("simplejpeg not installed: OpenCV only")
    imgs, what = frames(SIZES)
    webcam = cv2.resize(imgs[max(SIZES)], (640, 480), interpolation=cv2.INTER_LINEAR)
    webcam_small = cv2.resize(webcam, (320, 240), interpolation=cv2.INTER_AREA)
    rows = []
    for s in SIZES:
        rgb = imgs[s]
        jpg = encode_image(rgb, "jpeg", QUALITY, backend="opencv")
        png = encode_image(rgb, "png")
        data = jpg.data
        buf = np.frombuffer(data, np.uint8)
        shape = (s, s, 3)
        batch = max(5, int(20000 / (s * s) * 10))
        dec: dict[str, Callable[[], object]] = {
            "cv2 BGR+cvtColor (old)": lambda buf=buf: cv2.cvtColor(
                cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
            ),
            "cv2 IMREAD_COLOR_RGB": lambda buf=buf: cv2.imdecode(
                buf, cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION
            ),
            "decode_image opencv": lambda m=jpg, sh=shape: decode_image(
                m, "images.cam", sh, backend="opencv"
            ),
            "decode_image png": lambda m=png, sh=shape: decode_image(m, "images.cam", sh),
        }
        enc: dict[str, Callable[[], object]] = {
            "cv2 cvtColor+imencode (old)": lambda a=rgb: cv2.imencode(
                ".jpg", cv2.cvtColor(a, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, QUALITY]
            ),
            "encode_image opencv": lambda a=rgb: encode_image(a, "jpeg", QUALITY, backend="opencv"),
        }
        if simplejpeg is not None:
            dec["simplejpeg"] = lambda d=data: simplejpeg.decode_jpeg(d, "RGB")
            dec["decode_image simplejpeg"] = lambda m=jpg, sh=shape: decode_image(
                m, "images.cam", sh, backend="simplejpeg"
            )
            enc["simplejpeg"] = lambda a=rgb: simplejpeg.encode_jpeg(a, QUALITY, "RGB", "420")
            enc["encode_image simplejpeg"] = lambda a=rgb: encode_image(
                a, "jpeg", QUALITY, backend="simplejpeg"
            )
            a = decode_image(jpg, "images.cam", shape, backend="opencv")
            b = decode_image(jpg, "images.cam", shape, backend="simplejpeg")
            same = int(np.abs(a.astype(int) - b.astype(int)).max())
        else:
            same = None
        log(f"{s} px: decode")
        d = measure(dec, seconds, batch)
        log(f"{s} px: encode")
        e = measure(enc, seconds, batch)
        r = measure(
            {
                "fit_to 640x480": lambda s=s: fit_to(webcam, (s, s)),
                "fit_to 320x240": lambda s=s: fit_to(webcam_small, (s, s)),
            },
            seconds / 2,
            max(2, batch // 10),
        )
        sj_bytes = len(simplejpeg.encode_jpeg(rgb, QUALITY, "RGB", "420")) if simplejpeg else None
        rows.append(
            {
                "size": s,
                "jpeg_bytes_opencv": len(data),
                "jpeg_bytes_simplejpeg": sj_bytes,
                "png_bytes": len(png.data),
                "decode_us": d,
                "encode_us": e,
                "resize_us": r,
                "decoders_max_abs_diff": same,
            }
        )
    if args.json:
        print(json.dumps({"frames": what, "quality": QUALITY, "rows": rows}, indent=2))
        return 0
    print(f"frames: {what}; JPEG quality {QUALITY}; medians, microseconds per frame, 1 thread\n")
    print_table(rows, "decode_us", "server decode -> (H, W, 3) RGB")
    print_table(rows, "encode_us", "client encode RGB -> JPEG")
    print_table(rows, "resize_us", "client resize (capture thread)")
    print("| px | JPEG bytes (OpenCV / simplejpeg) | PNG bytes | decoders' max abs pixel diff |")
    print("|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['size']} | {r['jpeg_bytes_opencv']} / {r['jpeg_bytes_simplejpeg']} | {r['png_bytes']} "
            f"| {r['decoders_max_abs_diff']} |"
        )
    return 0


def print_table(rows: list[dict], key: str, title: str) -> None:
    names = list(rows[0][key])
    print(f"{title}\n")
    print("| px | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for r in rows:
        print(f"| {r['size']} | " + " | ".join(f"{r[key][n]:.1f}" for n in names) + " |")
    print()


if __name__ == "__main__":
    raise SystemExit(main())
