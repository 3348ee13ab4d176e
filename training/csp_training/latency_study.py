"""The latency study: success and boundary jerk against inference latency, mode by mode, on sim time.

    python -m csp_training.latency_study --out DIR --tasks intercept,conveyor_pick \\
        --latencies 0,100,200,300 --jitter-ms 30 --modes sync,naive,replace,spectral \\
        --seeds 0,1,2 --episodes 50 --json

One cell = task x mode x latency x seed: ``--episodes`` episodes run by
:func:`csp_training.latency_sim.run_episode` (latency in control ticks of sim time; the
client's real scheduler and merges).  Episode ``i`` of seed ``s`` starts from the same sim seed
and meets the same delay stream for every mode and latency, so differences are paired by episode
(:mod:`csp_training.paired_stats`, as in ``paper_table``; here a "seed" is a set of episodes and
delay streams, or, with a bundle trained per seed, a training seed).

Jitter: with ``--jitter-ms J > 0`` every latency above 0 is jittered (lognormal, mean the latency,
standard deviation J, plus spikes and losses: :class:`csp_training.latency_sim.DelayProfile`);
0 ms stays the no-latency reference.

Resumable: each finished cell is ``DIR/results/<cell>.json``; a cell already there is skipped.
After every cell ``DIR/table.md``, ``DIR/results.jsonl`` and ``DIR/latency.png`` (success and jerk
against latency, one line per mode, one column per task) are rewritten from every cell in DIR.
The policy is the chunked scripted expert (``--policy oracle``, the default; no training) or an
exported bundle (``--policy DIR``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.cli import CliError, UsageError, add_common_flags, emit, parser, run

__all__ = ["cell_name", "collect", "main", "markdown_table", "report", "run_cell", "summary_cells"]

REFERENCE_MODE = "sync"


def cell_name(policy: str, task: str, mode: str, latency_ms: int, jitter_ms: float, seed: int) -> str:
    j = f"_j{jitter_ms:g}" if jitter_ms > 0 and latency_ms > 0 else ""
    return f"{policy}_{task}_{mode}_{latency_ms}ms{j}_s{seed}"


def _policy_tag(policy: str) -> str:
    return "oracle" if policy == "oracle" else Path(policy).resolve().name


def make_policy(policy: str, chunk: int) -> Any:
    from csp_training.latency_sim import BundlePolicy, OraclePolicy

    return OraclePolicy(chunk) if policy == "oracle" else BundlePolicy(policy)


def run_cell(
    env: Any,
    policy: Any,
    task: str,
    mode_name: str,
    latency_ms: int,
    jitter_ms: float,
    seed: int,
    episodes: int,
    eval_seed: int,
    horizon: int,
    policy_tag: str,
) -> dict[str, Any]:
    """One cell's record: per-episode outcomes and metrics, and their summary."""
    from csp_training.latency_sim import DelayProfile, delay_stream, episode_seeds, get_mode, run_episode

    mode = get_mode(mode_name)
    profile = DelayProfile(float(latency_ms), float(jitter_ms) if latency_ms > 0 else 0.0)
    outs = []
    for i, sim_seed in enumerate(episode_seeds(eval_seed, seed, episodes)):
        rng = delay_stream(seed, i, latency_ms, profile.jitter_ms)
        outs.append(run_episode(env, policy, mode, profile, sim_seed, rng, horizon=horizon))
    jerks = [o.jerk for o in outs if math.isfinite(o.jerk)]
    jumps = [o.vel_jump for o in outs if math.isfinite(o.vel_jump)]
    delays = [d for o in outs for d in o.delays]
    return {
        "policy": policy_tag,
        "task": task,
        "mode": mode_name,
        "latency_ms": int(latency_ms),
        "jitter_ms": profile.jitter_ms,
        "seed": int(seed),
        "episodes": episodes,
        "eval_seed": eval_seed,
        "horizon": horizon,
        "chunk": policy.chunk,
        "control_hz": float(env.control_hz),
        "outcomes": [int(o.success) for o in outs],
        "successes": sum(o.success for o in outs),
        "success_rate": sum(o.success for o in outs) / episodes if episodes else 0.0,
        "jerk": float(np.mean(jerks)) if jerks else None,
        "vel_jump": float(np.mean(jumps)) if jumps else None,
        "held_ticks_mean": float(np.mean([o.held_ticks for o in outs])) if outs else 0.0,
        "delay_ticks_mean": float(np.mean(delays)) if delays else None,
        "lost": sum(o.lost for o in outs),
        "per_episode": [o.to_json() for o in outs],
    }


# ===================================================================== report
def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def collect(out: Path) -> list[dict[str, Any]]:
    """Every finished cell under ``OUT/results/``, in (policy, task, mode, latency, seed) order."""
    records = []
    for path in sorted((out / "results").glob("*.json")):
        try:
            rec = json.loads(path.read_text())
            key = (rec["policy"], rec["task"], rec["mode"], rec["latency_ms"], rec["jitter_ms"], rec["seed"])
        except (ValueError, KeyError, TypeError) as exc:
            raise CliError(
                f"{path}: not a latency-study record ({exc}); delete it to rerun that cell"
            ) from exc
        records.append((key, rec))
    return [rec for _, rec in sorted(records, key=lambda kr: kr[0])]


Group = tuple[str, str, str, int, float]  # policy, task, mode, latency, jitter


def _groups(results: Sequence[dict[str, Any]]) -> dict[Group, list[dict[str, Any]]]:
    per: dict[Group, list[dict[str, Any]]] = {}
    for r in sorted(results, key=lambda r: r["seed"]):
        key = (r["policy"], r["task"], r["mode"], r["latency_ms"], r["jitter_ms"])
        per.setdefault(key, []).append(r)
    return per


def _paired(a: list[dict[str, Any]], b: list[dict[str, Any]] | None) -> Any:
    """``a - b`` paired by episode over the seeds both have, or None."""
    from csp_training.paired_stats import paired_difference, record_outcomes

    if not b:
        return None
    seeds = sorted({r["seed"] for r in a} & {r["seed"] for r in b})
    if not seeds:
        return None

    def pick(records: list[dict[str, Any]]) -> list[list[int]]:
        return [record_outcomes(r) for r in records if r["seed"] in seeds]

    try:
        return paired_difference(pick(a), pick(b))
    except ValueError:
        return None


def summary_cells(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (policy, task, mode, latency): ``{task, mode, latency_ms, success, ci95, jerk}``
    and the paired differences from the same mode at 0 ms and from sync at the same latency."""
    from csp_training.paired_stats import cell_stats, record_outcomes

    groups = _groups(results)
    rows = []
    for (pol, task, mode, lat, jit), recs in groups.items():
        c = cell_stats([record_outcomes(r) for r in recs])
        jerks = [e["jerk"] for r in recs for e in r["per_episode"] if e["jerk"] is not None]
        jumps = [e["vel_jump"] for r in recs for e in r["per_episode"] if e["vel_jump"] is not None]
        zero = next((v for k, v in groups.items() if k[:3] == (pol, task, mode) and k[3] == 0), None)
        sync = groups.get((pol, task, REFERENCE_MODE, lat, jit))
        d0 = _paired(recs, zero) if lat != 0 else None
        ds = _paired(recs, sync) if mode != REFERENCE_MODE else None
        rows.append(
            {
                "policy": pol,
                "task": task,
                "mode": mode,
                "latency_ms": lat,
                "jitter_ms": jit,
                "success": c.mean,
                "ci95": [c.lo, c.hi],
                "jerk": float(np.mean(jerks)) if jerks else None,
                "vel_jump": float(np.mean(jumps)) if jumps else None,
                "seeds": c.seeds,
                "episodes": c.episodes,
                "vs_0ms": None if d0 is None else {"mean": d0.mean, "ci95": [d0.lo, d0.hi]},
                "vs_sync": None if ds is None else {"mean": ds.mean, "ci95": [ds.lo, ds.hi]},
            }
        )
    return rows


def _diff(d: dict[str, Any] | None) -> str:
    if d is None:
        return "–"
    lo, hi = d["ci95"]
    mark = "*" if lo > 0 or hi < 0 else ""
    return f"{100 * d['mean']:+.0f}{mark} [{100 * lo:+.0f}, {100 * hi:+.0f}]"


def markdown_table(results: Sequence[dict[str, Any]]) -> str:
    """Per policy and task: success % [95% interval], boundary jerk, and the paired differences."""
    rows = summary_cells(results)
    lines = [
        "# Latency study (sim time)",
        "",
        "Success % (mean over seeds, 95% bootstrap interval); jerk: boundary jerk, m/s^3 (mean over chunk",
        "switches, then episodes; csp_training.latency_sim); Δ0: minus the same mode at 0 ms, Δsync: minus",
        "sync at the same latency, points, paired by episode; * = interval excludes 0.",
        "",
    ]
    for pol, task in dict.fromkeys((r["policy"], r["task"]) for r in rows):
        lines += [f"## {task} ({pol})", ""]
        lines += ["| mode | latency | success | jerk | Δ0 | Δsync |", "|---|---|---|---|---|---|"]
        mine = [r for r in rows if r["policy"] == pol and r["task"] == task]
        for r in sorted(mine, key=lambda r: (r["latency_ms"], r["mode"] != REFERENCE_MODE, r["mode"])):
            lo, hi = r["ci95"]
            jit = f" ±{r['jitter_ms']:g}" if r["jitter_ms"] else ""
            jerk = "–" if r["jerk"] is None else f"{r['jerk']:.1f}"
            success = f"{100 * r['success']:.0f} [{100 * lo:.0f}–{100 * hi:.0f}]"
            lines.append(
                f"| {r['mode']} | {r['latency_ms']} ms{jit} | {success} | {jerk}"
                f" | {_diff(r['vs_0ms'])} | {_diff(r['vs_sync'])} |"
            )
        lines.append("")
    seeds = sorted({r["seed"] for r in results})
    eps = sorted({r["episodes"] for r in results})
    lines.append(f"Seeds: {seeds}; episodes per cell and seed: {eps} (the same episodes for every mode).")
    return "\n".join(lines) + "\n"


def plot(results: Sequence[dict[str, Any]], path: Path) -> Path | None:
    """Success and jerk against latency, one line per mode, one column per (policy, task)."""
    rows = summary_cells(results)
    if not rows:
        return None
    from csp_sim.plots import pyplot, save_figure

    plt = pyplot()
    cols = list(dict.fromkeys((r["policy"], r["task"]) for r in rows))
    fig, axes = plt.subplots(2, len(cols), figsize=(4.6 * len(cols), 6.4), squeeze=False)
    modes = list(dict.fromkeys(r["mode"] for r in rows))
    colours = {m: plt.get_cmap("tab10").colors[i % 10] for i, m in enumerate(modes)}
    for j, (pol, task) in enumerate(cols):
        for m in modes:
            mine = sorted(
                (r for r in rows if (r["policy"], r["task"], r["mode"]) == (pol, task, m)),
                key=lambda r: r["latency_ms"],
            )
            if not mine:
                continue
            x = [r["latency_ms"] for r in mine]
            y = [100 * r["success"] for r in mine]
            err = [
                [100 * (r["success"] - r["ci95"][0]) for r in mine],
                [100 * (r["ci95"][1] - r["success"]) for r in mine],
            ]
            axes[0, j].errorbar(x, y, yerr=err, fmt="o-", color=colours[m], label=m, capsize=3, ms=4)
            jx = [r["latency_ms"] for r in mine if r["jerk"] is not None]
            jy = [r["jerk"] for r in mine if r["jerk"] is not None]
            axes[1, j].plot(jx, jy, "o-", color=colours[m], label=m, ms=4)
        axes[0, j].set_title(f"{task} ({pol})", fontsize=10)
        axes[0, j].set_ylabel("success %")
        axes[0, j].set_ylim(-5, 105)
        axes[1, j].set_ylabel("boundary jerk (m/s³)")
        axes[1, j].set_xlabel("latency (ms, sim time)")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    try:
        return save_figure(fig, path)
    finally:
        plt.close(fig)


def report(out: Path) -> tuple[str, list[dict[str, Any]]]:
    results = collect(out)
    table = markdown_table(results)
    write_atomic(out / "table.md", table)
    write_atomic(out / "results.jsonl", "".join(json.dumps(r) + "\n" for r in results))
    plot(results, out / "latency.png")
    return table, results


# ======================================================================== CLI
def _ints(text: str, flag: str) -> list[int]:
    try:
        vals = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{flag} takes comma-separated integers, got {text!r}") from None
    if not vals or any(v < 0 for v in vals):
        raise UsageError(f"{flag} takes comma-separated integers >= 0, got {text!r}")
    return vals


def _handler(args: argparse.Namespace) -> int:
    from csp_training.latency_sim import MODES

    os.environ.setdefault("CSP_ORT_THREADS", "1")
    out = Path(args.out)
    (out / "results").mkdir(parents=True, exist_ok=True)
    tasks = [t for t in args.tasks.split(",") if t]
    modes = [m for m in args.modes.split(",") if m]
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        raise UsageError(f"unknown mode(s) {unknown}; valid: {', '.join(MODES)}")
    latencies, seeds = _ints(args.latencies, "--latencies"), _ints(args.seeds, "--seeds")
    if args.episodes < 1 or args.horizon < 1 or args.chunk < 1:
        raise UsageError("--episodes, --horizon and --chunk must be >= 1")
    if not (math.isfinite(args.jitter_ms) and args.jitter_ms >= 0):
        raise UsageError(f"--jitter-ms must be a number >= 0, got {args.jitter_ms}")
    from csp_training.eval import make_env

    tag = _policy_tag(args.policy)
    policy = make_policy(args.policy, args.chunk)
    t0 = time.perf_counter()
    total = len(tasks) * len(modes) * len(latencies) * len(seeds)
    done = ran = 0
    for task in tasks:
        try:
            env = make_env(task, None, 20.0, policy.cameras, policy.image_size)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        try:
            for lat in latencies:
                for mode in modes:
                    for seed in seeds:
                        done += 1
                        name = cell_name(tag, task, mode, lat, args.jitter_ms, seed)
                        path = out / "results" / f"{name}.json"
                        if path.exists():
                            continue
                        rec = run_cell(
                            env, policy, task, mode, lat, args.jitter_ms, seed, args.episodes,
                            args.eval_seed, args.horizon, tag,
                        )  # fmt: skip
                        write_atomic(path, json.dumps(rec))
                        ran += 1
                        report(out)
                        if not args.quiet:
                            print(
                                f"[{done}/{total}] {name}: {100 * rec['success_rate']:.0f}% jerk "
                                f"{rec['jerk'] if rec['jerk'] is None else round(rec['jerk'], 1)}"
                                f" ({time.perf_counter() - t0:.0f} s)",
                                file=sys.stderr,
                            )
        finally:
            env.close()
    table, everything = report(out)
    figure = out / "latency.png"
    keep = (
        "task",
        "mode",
        "latency_ms",
        "jitter_ms",
        "success",
        "ci95",
        "jerk",
        "vs_0ms",
        "vs_sync",
        "policy",
    )
    emit(
        {
            "table": str(out / "table.md"),
            "figure": str(figure) if figure.exists() else None,
            "cells": [{k: r[k] for k in keep} for r in summary_cells(everything)],
            "cells_run": ran,
            "cells_skipped": total - ran,
            "seconds": time.perf_counter() - t0,
        },
        args.json,
        table,
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = parser("csp-latency-study", "Success and boundary jerk against latency, per mode, on sim time.")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--tasks", default="intercept,conveyor_pick", help="comma-separated sim tasks")
    p.add_argument("--latencies", default="0,100,200,300", help="comma-separated latencies, ms of sim time")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="jitter (std, ms) of every latency above 0")
    p.add_argument(
        "--modes", default="sync,naive,replace,crossfade,ensemble,spectral", help="comma-separated"
    )
    p.add_argument("--seeds", default="0,1,2", help="episode sets (and delay streams); one cell per seed")
    p.add_argument("--episodes", type=int, default=50, help="episodes per cell and seed")
    p.add_argument("--policy", default="oracle", help="'oracle' (the chunked expert) or a bundle directory")
    p.add_argument("--chunk", type=int, default=16, help="the oracle's chunk length K")
    p.add_argument("--horizon", type=int, default=8, help="actions sync executes per chunk")
    p.add_argument("--eval-seed", type=int, default=100_000)
    p.add_argument("--quiet", action="store_true")
    add_common_flags(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return run(_handler, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
