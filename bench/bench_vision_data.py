"""Camera data: recording speed with cameras, and the HDF5 filter for image datasets.

Three parts (one run, medians):

* ``render``: milliseconds per control step to render both cameras, the MSAA renderer the
  sim had before against the 2x2 supersampling it uses now, interleaved frame by frame.
* ``record``: ``csp-sim record`` throughput with both cameras (demos per minute, per worker
  count and image size) against no cameras, on the same seeds.
* ``filters``: one set of recorded camera demos rewritten with each candidate filter of the
  writer (``csp_core.dataset.IMAGE_FILTERS``; chunks of one frame each), then measured the
  way training reads: the size on disk, the write time, loading every frame (what
  ``csp-train`` does at start) and random access, batches of 64 frames drawn uniformly
  over all demos and both cameras with a fresh file handle and a cold chunk cache (what a
  lazy loader worker does on a dataset that does not fit in memory).

Usage::

    .venv/bin/python bench/bench_vision_data.py filters --dataset data/peg_cam.hdf5 --demos 50
    .venv/bin/python bench/bench_vision_data.py record --task peg_insert --episodes 20
    .venv/bin/python bench/bench_vision_data.py render --sizes 64,96
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from csp_core.dataset import IMAGE_FILTERS, DatasetFile, DatasetWriter


def _images(path: str, demos: int) -> list[dict[str, np.ndarray]]:
    out = []
    with DatasetFile(path) as f:
        for name in f.demo_names[:demos]:
            keys = [k for k in f.obs_keys(name) if k.endswith("_image")]
            out.append(f.load(name, keys).obs)
    if not out or not out[0]:
        raise SystemExit(f"{path}: no camera observations (record with --cameras)")
    return out


def _random_read(path: Path, n_batches: int, batch: int, seed: int) -> float:
    """Frames per second for random (demo, camera, t) reads, one chunk per frame."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "r", rdcc_nbytes=0) as f:  # no chunk cache: every read decodes
        data = f["data"]
        sets = [data[d]["obs"][k] for d in data for k in data[d]["obs"]]
        lengths = np.array([s.shape[0] for s in sets])
        t0 = time.perf_counter()
        for _ in range(n_batches):
            which = rng.integers(0, len(sets), batch)
            for w in which:
                sets[w][int(rng.integers(0, lengths[w]))]
        dt = time.perf_counter() - t0
    return n_batches * batch / dt


def bench_filters(args: argparse.Namespace) -> dict:
    demos = _images(args.dataset, args.demos)
    frames = sum(v.shape[0] for d in demos for v in d.values())
    raw = sum(v.nbytes for d in demos for v in d.values())
    shape = next(iter(demos[0].values())).shape[1:]
    rows = []
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        for name in IMAGE_FILTERS:
            path = Path(tmp) / f"{name}.hdf5"
            writes, loads, reads = [], [], []
            for rep in range(args.repeats):
                path.unlink(missing_ok=True)
                t0 = time.perf_counter()
                with DatasetWriter(path, env_args={}, problem_info={}, image_filter=name) as w:
                    for d in demos:
                        t = next(iter(d.values())).shape[0]
                        w.add(actions=np.zeros((t, 7)), states=None, obs=d)
                    w.commit()
                writes.append(time.perf_counter() - t0)
                os.sync()
                t0 = time.perf_counter()
                with DatasetFile(path) as f:
                    for n in f.demo_names:
                        f.load(n, None)
                loads.append(time.perf_counter() - t0)
                reads.append(_random_read(path, args.batches, 64, rep))
            row = {
                "filter": name,
                "mb": path.stat().st_size / 2**20,
                "ratio": raw / path.stat().st_size,
                "write_s": float(np.median(writes)),
                "load_all_s": float(np.median(loads)),
                "load_all_frames_per_s": frames / float(np.median(loads)),
                "random_frames_per_s": float(np.median(reads)),
            }
            rows.append(row)
            print(
                f"{name:>6}: {row['mb']:7.1f} MB (x{row['ratio']:.2f})  write {row['write_s']:.2f} s"
                f"  load all {row['load_all_frames_per_s']:8.0f} frames/s"
                f"  random {row['random_frames_per_s']:8.0f} frames/s",
                file=sys.stderr,
            )
    return {
        "dataset": args.dataset,
        "demos": len(demos),
        "frames": frames,
        "frame_shape": list(shape),
        "raw_mb": raw / 2**20,
        "filters": rows,
    }


def bench_record(args: argparse.Namespace) -> dict:
    from csp_sim.record import record_dataset

    rows = []
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        cases = [((), 0, 1)] + [
            (("agentview", "eye_in_hand"), size, w)
            for size in (int(s) for s in args.sizes.split(","))
            for w in (int(x) for x in args.workers.split(","))
        ]
        for cams, size, workers in cases:
            s = record_dataset(
                task=args.task,
                variant=None,
                episodes=args.episodes,
                seed=0,
                noise="low",
                out=Path(tmp) / "r.hdf5",
                cameras=cams,
                image_size=size or 96,
                workers=workers,
            )
            row = {
                "cameras": list(cams),
                "image_size": size or None,
                "workers": workers,
                "episodes": args.episodes,
                "seconds": s.seconds,
                "demos_per_minute": 60.0 * args.episodes / s.seconds,
                "mb": (Path(tmp) / "r.hdf5").stat().st_size / 2**20,
            }
            rows.append(row)
            print(
                f"record {args.task} cameras={','.join(cams) or '-'} size={size or '-'} workers={workers}:"
                f" {row['demos_per_minute']:.0f} demos/min ({row['mb']:.1f} MB)",
                file=sys.stderr,
            )
    return {"task": args.task, "load_avg_1m_at_start": os.getloadavg()[0], "record": rows}


_RENDER_CHILD = """
import sys, time, numpy as np
from csp_sim.env import PandaEnv
task, size, ss, frames = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
env = PandaEnv(task, cameras=("agentview", "eye_in_hand"), image_size=size, render_supersample=ss)
env.reset(0)
env.observe()
t = []
for _ in range(frames):
    t0 = time.perf_counter()
    env.render("agentview")
    env.render("eye_in_hand")
    t.append(time.perf_counter() - t0)
print(1e3 * float(np.median(t)))
"""


def bench_render(args: argparse.Namespace) -> dict:
    """Both cameras per control step: the renderer before (4x MSAA, llvmpipe's rasteriser
    threads on) against now (2x2 supersampling, threads off for small frames).

    ``LP_NUM_THREADS`` is read once per process, so each variant runs in its own process;
    the variants alternate for ``--rounds`` rounds so load from other jobs hits them alike.
    """
    import subprocess

    variants = {
        "msaa4, llvmpipe threads (before)": (1, str(os.cpu_count() or 1)),
        "supersample2, no threads (now)": (2, "0"),
    }
    rows = []
    for size in (int(s) for s in args.sizes.split(",")):
        times: dict[str, list[float]] = {n: [] for n in variants}
        for _ in range(args.rounds):
            for name, (ss, lp) in variants.items():
                env = {**os.environ, "LP_NUM_THREADS": lp, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
                cmd = [sys.executable, "-c", _RENDER_CHILD, args.task, str(size), str(ss), str(args.frames)]
                out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
                times[name].append(float(out.stdout.strip().splitlines()[-1]))
        for name, t in times.items():
            rows.append(
                {"variant": name, "image_size": size, "ms_per_step_both_cameras": float(np.median(t))}
            )
            print(
                f"{size:4d} px {name:>34s}: {rows[-1]['ms_per_step_both_cameras']:.2f} ms / step",
                file=sys.stderr,
            )
    return {"task": args.task, "load_avg_1m_at_start": os.getloadavg()[0], "render": rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="part", required=True)
    f = sub.add_parser("filters")
    f.add_argument("--dataset", required=True, help="a dataset recorded with cameras")
    f.add_argument("--demos", type=int, default=50)
    f.add_argument("--batches", type=int, default=40, help="random-access batches of 64 frames")
    f.add_argument("--repeats", type=int, default=3)
    f.add_argument("--tmp", default=None, help="where to write the copies (default: the system temp)")
    r = sub.add_parser("record")
    r.add_argument("--task", default="peg_insert")
    r.add_argument("--episodes", type=int, default=20)
    r.add_argument("--sizes", default="64,96")
    r.add_argument("--workers", default="1,2")
    r.add_argument("--tmp", default=None)
    g = sub.add_parser("render")
    g.add_argument("--task", default="peg_insert")
    g.add_argument("--sizes", default="64,96")
    g.add_argument("--frames", type=int, default=200)
    g.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args()
    parts = {"filters": bench_filters, "record": bench_record, "render": bench_render}
    res = parts[args.part](args)
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
