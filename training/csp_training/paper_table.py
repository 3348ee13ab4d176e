"""The paper's comparison in miniature, as one resumable command.

For every task x noise regime it records expert demos with ``csp-sim record``; for every
method x chunk length x seed it trains (:func:`csp_training.trainer.train`), exports a
bundle and evaluates it closed-loop through onnxruntime (:func:`csp_training.eval.evaluate`).
Each finished cell is a JSON file under ``OUT/results/``, so an interrupted sweep continues
where it stopped. After every cell ``OUT/table.md``, ``OUT/results.jsonl`` and
``OUT/differences.png`` are rewritten from every cell under ``OUT/results/`` (those of runs
side by side included): the table gives each cell's mean over the training seeds with a
bootstrap interval and each baseline's paired difference from csp, the figure those
differences with their intervals (:mod:`csp_training.paper_figure`).

    python -m csp_training.paper_table --out paper_table            # CPU: minutes per cell
    python -m csp_training.paper_table --out paper_table --scale paper   # GPU host, paper config

``--scale cpu`` uses ``configs/table_cpu.json`` (a model that trains in a few minutes on 2
CPU cores); ``--scale paper`` the paper's hyperparameters, more demos and steps. A scale may
give a task its own demos and steps (``per_task``): at CPU scale stack_thin, five phases where
the others have one or two, gets 200 demos and 6000 steps (README, "stack_thin: why nothing
learned it"); the same for every method, and ``--demos`` / ``--steps`` override it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from csp_core.cli import CliError, UsageError, add_common_flags, emit, parser, run
from csp_training.config import CONFIG_DIR
from csp_training.eval import evaluate

SCALES: dict[str, dict[str, Any]] = {
    "cpu": {
        "config": str(CONFIG_DIR / "table_cpu.json"),
        "demos": 100,
        "steps": None,
        "per_task": {"stack_thin": {"demos": 200, "steps": 6000}},
    },
    "paper": {"config": "paper", "demos": 200, "steps": 50_000},
}


def task_budget(
    scale: dict[str, Any], task: str, demos: int | None, steps: int | None
) -> tuple[int, int | None]:
    """Demos and steps of one task: the flags, else the scale's entry for the task, else its default."""
    own = scale.get("per_task", {}).get(task, {})
    return (
        demos or own.get("demos") or scale["demos"],
        steps or own.get("steps") or scale["steps"],
    )


__all__ = ["main", "markdown_table"]


def _record(task: str, noise: str, demos: int, seed: int, out: Path, quiet: bool) -> None:
    """Record the demos once; written beside ``out`` and renamed, so an interrupted or concurrent
    run never leaves a half-written file that a later run would take for finished."""
    if out.exists():
        return
    part = out.with_name(f"{out.stem}.{os.getpid()}.partial{out.suffix}")
    cmd = [
        sys.executable,
        "-m",
        "csp_sim.cli",
        "record",
        "--task",
        task,
        "--episodes",
        str(demos),
        "--seed",
        str(seed),
        "--noise",
        noise,
        "--out",
        str(part),
        "--quiet",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        part.unlink(missing_ok=True)
        msg = (res.stderr.strip().splitlines() or ["csp-sim record failed"])[-1]
        raise CliError(f"recording {task}/{noise}: {msg}")
    os.replace(part, out)
    if not quiet:
        print(f"recorded {out.name}", file=sys.stderr)


def _trained(req: Any) -> dict[str, Any]:
    """Train the cell's checkpoint, finish an interrupted one, or reuse a finished one."""
    from csp_training.trainer import train

    meta = Path(req.out) / "checkpoint.json"
    if meta.exists():
        doc = json.loads(meta.read_text())
        if doc.get("step", 0) >= (req.steps or doc["config"]["steps"]):
            return {**doc["info"], "split": doc["meta"]["split"]}
        req.resume = True
    return train(req).to_json()


def train_export_evaluate(
    req: Any, bundle: Path, task: str, episodes: int, eval_seed: int, horizon: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """One policy of a study: train ``req`` (or resume / reuse it), export it to ``bundle`` and
    evaluate it closed loop on ``episodes`` seeded episodes. Returns the training info and the
    record fields every study stores (losses, parity, per-episode outcomes, success, interval)."""
    from csp_training.export import export_bundle

    tr = _trained(req)
    ex = export_bundle(req.out, bundle)
    ev = evaluate(bundle, task, episodes=episodes, seed=eval_seed, horizon=horizon)
    return tr, {
        "final_loss": tr.get("final_loss"),
        "val_loss": tr.get("val_loss"),
        "parity_max_abs_err": ex.parity_max_abs_err,
        "episodes": ev.episodes,
        "successes": ev.successes,
        "outcomes": [int(e.success) for e in ev.per_episode],
        "eval_seed": eval_seed,
        "success_rate": ev.success_rate,
        "ci95": list(ev.ci95),
        "horizon": ev.horizon,
        "mean_precision_error": ev.mean_precision_error,
    }


def _cell(r: dict[str, Any]) -> str:
    lo, hi = r["ci95"]
    return f"{100 * r['success_rate']:.0f} [{100 * lo:.0f}–{100 * hi:.0f}]"


REFERENCE = "csp"
NOISE_LEVELS = ("none", "low", "high")


def cell_order(cell: tuple[str, str]) -> tuple[str, int]:
    """``(task, noise)`` columns by task, then none / low / high."""
    return cell[0], NOISE_LEVELS.index(cell[1])


def _outcomes_by_cell(results: Sequence[dict[str, Any]]) -> dict[tuple[int, str, str, str], list[list[int]]]:
    """``{(chunk, method, task, noise): per-seed outcomes}``, seeds in order."""
    from csp_training.paired_stats import record_outcomes

    per: dict[tuple[int, str, str, str], list[list[int]]] = {}
    for r in sorted(results, key=lambda r: r["seed"]):
        per.setdefault((r["chunk"], r["method"], r["task"], r["noise"]), []).append(record_outcomes(r))
    return per


def paired_differences(results: Sequence[dict[str, Any]]) -> dict[int, dict[str, dict[tuple[str, str], Any]]]:
    """``{chunk: {baseline: {(task, noise): DiffStats}}}``: each baseline minus csp, paired by
    evaluation episode, for every cell where both have results; what the table's lower half
    and the figure (:mod:`csp_training.paper_figure`) show."""
    from csp_training.paired_stats import paired_difference

    per = _outcomes_by_cell(results)
    out: dict[int, dict[str, dict[tuple[str, str], Any]]] = {}
    for k, m, task, noise in per:
        ref = per.get((k, REFERENCE, task, noise))
        if m != REFERENCE and ref:
            out.setdefault(k, {}).setdefault(m, {})[(task, noise)] = paired_difference(
                per[(k, m, task, noise)], ref
            )
    return out


def markdown_table(results: Sequence[dict[str, Any]]) -> str:
    """Per chunk length: success (mean over training seeds, bootstrap 95% interval) per method
    and task x noise, then each baseline's paired difference from csp; ``*`` marks differences
    whose interval excludes zero."""
    from csp_training.paired_stats import cell_stats

    lines = [
        "# CSP vs baselines",
        "",
        "Success % (mean over training seeds, 95% bootstrap interval over seeds and episodes);",
        "below, each baseline minus csp in points, paired by evaluation episode; * = interval excludes 0.",
        "",
    ]
    per, diffs = _outcomes_by_cell(results), paired_differences(results)
    for k in sorted({r["chunk"] for r in results}):
        rows = [r for r in results if r["chunk"] == k]
        cols = sorted({(r["task"], r["noise"]) for r in rows}, key=cell_order)
        methods = list(dict.fromkeys(r["method"] for r in rows))
        head = "| " + " | ".join(f"{t} / {n}" for t, n in cols) + " |"
        lines += [f"## Chunk K = {k}", "", "| method " + head, "|---|" + "---|" * len(cols)]
        for m in methods:
            cells = []
            for t, n in cols:
                outs = per.get((k, m, t, n))
                if not outs:
                    cells.append("–")
                    continue
                c = cell_stats(outs)
                seeds = f" (n={c.seeds})" if c.seeds < 3 else ""
                cells.append(f"{100 * c.mean:.0f} [{100 * c.lo:.0f}–{100 * c.hi:.0f}]{seeds}")
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        baselines = [m for m in methods if m != REFERENCE]
        if REFERENCE in methods and baselines:
            lines += ["", f"| baseline − {REFERENCE} " + head, "|---|" + "---|" * len(cols)]
            for m in baselines:
                cells = []
                for t, n in cols:
                    d = diffs.get(k, {}).get(m, {}).get((t, n))
                    if d is None:
                        cells.append("–")
                        continue
                    mark = "*" if d.significant else ""
                    cells.append(f"{100 * d.mean:+.0f}{mark} [{100 * d.lo:+.0f}, {100 * d.hi:+.0f}]")
                lines.append(f"| {m} | " + " | ".join(cells) + " |")
        lines.append("")
    eps = sorted({r["episodes"] for r in results})
    seeds = sorted({r["seed"] for r in results})
    lines.append(
        f"Evaluation episodes per cell and seed: {eps} (the same evaluation seeds for every method);"
        f" training seeds: {seeds}."
    )
    budgets = sorted({(r["task"], r["demos"], r["steps"]) for r in results if "demos" in r and "steps" in r})
    if budgets:
        lines.append(
            "Demos and training steps per task: " + ", ".join(f"{t} {d} / {s}" for t, d, s in budgets) + "."
        )
    return "\n".join(lines) + "\n"


def write_atomic(path: Path, text: str) -> None:
    """Whole or not at all: runs side by side share ``OUT`` and read each other's files."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def collect(out: Path) -> list[dict[str, Any]]:
    """Every finished cell under ``OUT/results/``, whichever run wrote it, in table order.

    Why not the run's own list: the README's way to use two cores is several runs side by
    side on one ``OUT`` (``--tasks a`` and ``--tasks b``); each used to rewrite ``table.md``
    with its own cells only, so the table held whichever run finished a cell last.
    """
    records = []
    for path in sorted((out / "results").glob("*.json")):
        try:
            rec = json.loads(path.read_text())
            key = (rec["chunk"], rec["task"], NOISE_LEVELS.index(rec["noise"]), rec["method"], rec["seed"])
        except (ValueError, KeyError, TypeError) as exc:
            raise CliError(f"{path}: not a paper-table record ({exc}); delete it to rerun that cell") from exc
        records.append((key, rec))
    return [rec for _, rec in sorted(records, key=lambda kr: kr[0])]


def report(out: Path) -> tuple[str, list[dict[str, Any]]]:
    """Rewrite ``table.md``, ``results.jsonl`` and ``differences.png`` from every cell in OUT."""
    from csp_training.paper_figure import plot_differences

    results = collect(out)
    table = markdown_table(results)
    write_atomic(out / "table.md", table)
    write_atomic(out / "results.jsonl", "".join(json.dumps(r) + "\n" for r in results))
    plot_differences(results, out / "differences.png")
    return table, results


def _handler(args: argparse.Namespace) -> int:
    from csp_training.trainer import TrainRequest

    scale = SCALES[args.scale]
    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
        os.environ.setdefault("CSP_ORT_THREADS", str(args.threads))
    out = Path(args.out)
    (out / "data").mkdir(parents=True, exist_ok=True)
    (out / "results").mkdir(exist_ok=True)
    tasks, noises = args.tasks.split(","), args.noise.split(",")
    methods, chunks = args.methods.split(","), [int(k) for k in args.chunks.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    if any(n not in NOISE_LEVELS for n in noises):
        raise UsageError(f"--noise takes none,low,high, got {args.noise}")
    config = args.config or scale["config"]
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    total = len(tasks) * len(noises) * len(methods) * len(chunks) * len(seeds)
    done = 0
    for task in tasks:
        for noise in noises:
            demos, steps = task_budget(scale, task, args.demos, args.steps)
            data = out / "data" / f"{task}_{noise}.hdf5"
            _record(task, noise, demos, args.data_seed, data, args.quiet)
            for k in chunks:
                for method in methods:
                    for seed in seeds:
                        name = f"{task}_{noise}_{method}_k{k}_s{seed}"
                        path = out / "results" / f"{name}.json"
                        done += 1
                        if path.exists():
                            results.append(json.loads(path.read_text()))
                            continue
                        ck, bundle = out / "runs" / name, out / "bundles" / name
                        req = TrainRequest(
                            [str(data)],
                            method,
                            k,
                            ck,
                            config=config,
                            steps=steps,
                            seed=seed,
                            language=args.language,
                            show_progress=not args.quiet,
                        )
                        tr, measured = train_export_evaluate(
                            req, bundle, task, args.episodes, args.eval_seed, args.horizon
                        )
                        rec = {
                            "task": task,
                            "noise": noise,
                            "method": method,
                            "chunk": k,
                            "seed": seed,
                            "demos": demos,
                            "steps": tr.get("steps", steps),
                            "split": tr.get("split"),
                            **measured,
                        }
                        write_atomic(path, json.dumps(rec))
                        results.append(rec)
                        report(out)
                        if not args.quiet:
                            print(
                                f"[{done}/{total}] {name}: {_cell(rec)} ({time.perf_counter() - t0:.0f} s)",
                                file=sys.stderr,
                            )
    table, everything = report(out)
    figure = out / "differences.png"
    emit(
        {
            "table": str(out / "table.md"),
            "figure": str(figure) if figure.exists() else None,
            "cells": len(results),
            "cells_in_table": len(everything),
            "seconds": time.perf_counter() - t0,
        },
        args.json,
        table,
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = parser("csp-paper-table", "Record, train, export and evaluate the CSP vs baselines sweep.")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--scale", choices=list(SCALES), default="cpu")
    p.add_argument("--tasks", default="peg_insert,stack_thin", help="comma-separated sim tasks")
    p.add_argument("--methods", default="csp,no_hierarchy,time_chunk")
    p.add_argument("--noise", default="none,low,high")
    p.add_argument("--chunks", default="16", help="comma-separated chunk lengths, e.g. 16,64")
    p.add_argument(
        "--seeds",
        default="0,1,2",
        help="training seeds; each cell is their mean with a bootstrap interval (at least 3 for an interval)",
    )
    p.add_argument("--episodes", type=int, default=50, help="evaluation episodes per cell and seed")
    p.add_argument("--horizon", type=int, default=8, help="actions executed per chunk")
    p.add_argument("--demos", type=int, default=None, help="demos per task and noise (default: by scale)")
    p.add_argument("--config", default=None, help="override the scale's config")
    p.add_argument("--steps", type=int, default=None, help="override the config's steps")
    p.add_argument("--language", default="auto")
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--eval-seed", type=int, default=100_000)
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch and onnxruntime threads (1 is fastest for these small models on a busy CPU)",
    )
    p.add_argument("--quiet", action="store_true")
    add_common_flags(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return run(_handler, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
