"""Success against the low/high split under high noise (issue 13 item 2), resumable per cell.

For each task and chunk length K, every split rule of :mod:`csp_core.split_selection` picks a
split on the training episodes; each distinct split is trained once (csp, the ``table_cpu``
config, state observations), exported and evaluated closed loop (50 episodes, the same
evaluation seeds for every split); rules that pick the same split share its result.
Recording, training (with resume) and evaluation reuse :mod:`csp_training.paper_table`'s
helpers. Every finished split is ``OUT/results/TASK_kK_splitS.json``; ``OUT/rules/TASK_kK.json``
maps rules to splits; ``OUT/table.md`` and ``OUT/split_study.png`` are rewritten after every
cell, and ``--report`` rebuilds them from what ran.

    python -m csp_training.split_study --out split_study                 # K=16 first, then 64
    python -m csp_training.split_study --out split_study --chunks 16 --tasks press_key
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from csp_core.cli import UsageError, add_common_flags, emit, parser, run
from csp_core.split_selection import parse_rule
from csp_training.config import CONFIG_DIR
from csp_training.eval import evaluate
from csp_training.paired_stats import paired_difference
from csp_training.paper_table import _record, _trained

RULES = "paper,energy,elbow,energy_denoised,frac:0.125,frac:0.25,frac:0.375,frac:0.5"

__all__ = ["main", "markdown_table", "rule_splits"]


def rule_splits(data: Path, k: int, rules: Sequence[str], config: str, seed: int) -> dict[str, int]:
    """The split each rule picks on the training episodes, exactly as ``csp-train`` would."""
    from csp_training.config import load_config
    from csp_training.data import load_demos, split_by_episode
    from csp_training.trainer import _auto_split

    cfg = load_config(config, {})
    demos = load_demos([str(data)], None, chunk=k)
    train_ids, _ = split_by_episode(demos, cfg.val_fraction, seed)
    dims = list(range(demos.action_dim - 1))
    return {r: _auto_split(demos, train_ids, k, dims, r)[0] for r in rules}


def _label(cell: str) -> str:
    task, k = cell.rsplit("_k", 1)
    return f"{task} K={k}"


def _diff(rule: list[int], ref: list[int]) -> str:
    d = paired_difference([rule], [ref])
    return f"{100 * d.mean:+.0f}{'*' if d.significant else ''} [{100 * d.lo:+.0f}, {100 * d.hi:+.0f}]"


def _pct(r: dict[str, Any]) -> str:
    lo, hi = r["ci95"]
    return f"{100 * r['success_rate']:.0f} [{100 * lo:.0f}–{100 * hi:.0f}]"


def markdown_table(rules_doc: dict[str, dict[str, int]], results: dict[str, dict[str, Any]]) -> str:
    """One row per rule, one column per task/K: split (fraction) and success % [Wilson 95%]."""
    cols = list(rules_doc)
    rules = list(dict.fromkeys(r for c in cols for r in rules_doc[c]))
    lines = [
        "# Success against the split (csp, noise high)",
        "",
        "Per rule: the split it picks (fraction of K) and closed-loop success % [95% Wilson interval];",
        "rules that pick the same split share one trained policy. – = not run.",
        "",
        "| rule | " + " | ".join(_label(c) for c in cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for rule in rules:
        cells = []
        for c in cols:
            s = rules_doc[c].get(rule)
            if s is None:
                cells.append("–")
                continue
            k = int(c.rsplit("_k", 1)[1])
            r = results.get(f"{c}_split{s}")
            cells.append(f"{s} ({s / k:.2f}): " + (_pct(r) if r else "–"))
        lines.append(f"| {rule} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Each rule minus `paper`, in points, paired by evaluation episode (95% bootstrap over episodes;",
        "one training seed, so training-seed variance is not in the interval); * = interval excludes 0.",
        "",
        "| rule − paper | " + " | ".join(_label(c) for c in cols) + " | pooled over the cells both ran |",
        "|---|" + "---|" * (len(cols) + 1),
    ]
    for rule in rules:
        if rule == "paper":
            continue
        cells, pool_r, pool_ref = [], [], []
        for c in cols:
            ref = results.get(f"{c}_split{rules_doc[c].get('paper')}")
            r = results.get(f"{c}_split{rules_doc[c].get(rule)}")
            if ref is None or r is None:
                cells.append("–")
                continue
            pool_r += r["outcomes"]
            pool_ref += ref["outcomes"]  # episode i of a cell stays paired with episode i
            cells.append(_diff(r["outcomes"], ref["outcomes"]))
        cells.append(_diff(pool_r, pool_ref) if pool_r else "–")
        lines.append(f"| {rule} | " + " | ".join(cells) + " |")
    done = [r for r in results.values()]
    if done:
        eps = sorted({r["episodes"] for r in done})
        secs = sum(r.get("seconds", 0.0) for r in done)
        lines += [
            "",
            f"Evaluation episodes per split: {eps}, evaluation seed {done[0]['eval_seed']} for every"
            f" split; training seed {done[0]['seed']}; {len(done)} trained splits,"
            f" {secs / 60:.0f} min of train+eval in all.",
        ]
    return "\n".join(lines) + "\n"


def plot(rules_doc: dict[str, dict[str, int]], results: dict[str, dict[str, Any]], path: Path) -> Path:
    """Success vs split fraction, one line per task/K, the named rules' points marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    markers = {"paper": "s", "energy": "^", "elbow": "v", "energy_denoised": "*"}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours = plt.get_cmap("tab10").colors  # fixed per cell: the rule markers must not shift the cycle
    for i, (c, rmap) in enumerate(rules_doc.items()):
        k = int(c.rsplit("_k", 1)[1])
        splits = sorted({s for s in rmap.values() if f"{c}_split{s}" in results})
        if not splits:
            continue
        rs = [results[f"{c}_split{s}"] for s in splits]
        x, y = [s / k for s in splits], [r["success_rate"] for r in rs]
        err = [[r["success_rate"] - r["ci95"][0] for r in rs], [r["ci95"][1] - r["success_rate"] for r in rs]]
        line = ax.errorbar(
            x,
            y,
            yerr=err,
            fmt="-o" if k <= 16 else "--o",
            color=colours[i % len(colours)],
            ms=3,
            capsize=2,
            elinewidth=0.6,
            label=_label(c),
        ).lines[0]
        for rule, m in markers.items():
            s = rmap.get(rule)
            r = results.get(f"{c}_split{s}")
            if r is not None:
                ax.plot(s / k, r["success_rate"], m, ms=11, mfc="none", mec=line.get_color())
    for rule, m in markers.items():
        ax.plot([], [], m, color="k", mfc="none", label=rule)
    ax.set_xlabel("split / K (fraction of coefficients in the coarse stage)")
    ax.set_ylabel("closed-loop success (50 episodes)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("csp under high teleoperation noise: success vs split")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _load(out: Path) -> tuple[dict[str, dict[str, int]], dict[str, dict[str, Any]]]:
    files = sorted((out / "rules").glob("*.json"), key=lambda p: (int(p.stem.rsplit("_k", 1)[1]), p.stem))
    doc = {p.stem: json.loads(p.read_text()) for p in files}  # K=16 columns first
    res = {p.stem: json.loads(p.read_text()) for p in sorted((out / "results").glob("*.json"))}
    return doc, res


def _report(out: Path) -> str:
    doc, res = _load(out)
    table = markdown_table(doc, res)
    (out / "table.md").write_text(table)
    if res:
        plot(doc, res, out / "split_study.png")
    return table


def _handler(args: argparse.Namespace) -> int:
    from csp_training.export import export_bundle
    from csp_training.trainer import TrainRequest

    out = Path(args.out)
    if args.report:
        table = _report(out)
        emit({"table": str(out / "table.md")}, args.json, table)
        return 0
    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
        os.environ.setdefault("CSP_ORT_THREADS", str(args.threads))
    try:
        rules = [parse_rule(r) for r in args.rules.split(",")]
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    tasks, chunks = args.tasks.split(","), [int(k) for k in args.chunks.split(",")]
    (out / "data").mkdir(parents=True, exist_ok=True)
    (out / "results").mkdir(exist_ok=True)
    (out / "rules").mkdir(exist_ok=True)
    t0 = time.perf_counter()
    for k in chunks:  # K=16 first: the cheaper half
        for task in tasks:
            data = out / "data" / f"{task}_{args.noise}.hdf5"
            _record(task, args.noise, args.demos, args.data_seed, data, args.quiet)
            cell = f"{task}_k{k}"
            splits = rule_splits(data, k, rules, args.config, args.seed)
            (out / "rules" / f"{cell}.json").write_text(json.dumps(splits, indent=1))
            for split in sorted(set(splits.values())):
                name = f"{cell}_split{split}"
                path = out / "results" / f"{name}.json"
                if path.exists():
                    continue
                t1 = time.perf_counter()
                ck, bundle = out / "runs" / name, out / "bundles" / name
                by = [r for r, s in splits.items() if s == split]
                req = TrainRequest(
                    [str(data)],
                    "csp",
                    k,
                    ck,
                    split=split,
                    config=args.config,
                    steps=args.steps,
                    seed=args.seed,
                    show_progress=not args.quiet,
                )
                tr = _trained(req)
                ex = export_bundle(ck, bundle)
                ev = evaluate(bundle, task, episodes=args.episodes, seed=args.eval_seed, horizon=args.horizon)
                rec = {
                    "task": task,
                    "noise": args.noise,
                    "chunk": k,
                    "split": split,
                    "rules": by,
                    "seed": args.seed,
                    "final_loss": tr.get("final_loss"),
                    "val_loss": tr.get("val_loss"),
                    "parity_max_abs_err": ex.parity_max_abs_err,
                    "episodes": ev.episodes,
                    "successes": ev.successes,
                    "outcomes": [int(e.success) for e in ev.per_episode],
                    "eval_seed": args.eval_seed,
                    "success_rate": ev.success_rate,
                    "ci95": list(ev.ci95),
                    "mean_precision_error": ev.mean_precision_error,
                    "seconds": time.perf_counter() - t1,
                }
                path.write_text(json.dumps(rec))
                _report(out)
                if not args.quiet:
                    print(
                        f"{name} ({','.join(by)}): {_pct(rec)} ({time.perf_counter() - t0:.0f} s)",
                        file=sys.stderr,
                    )
    table = _report(out)
    emit({"table": str(out / "table.md"), "seconds": time.perf_counter() - t0}, args.json, table)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = parser("csp-split-study", "Success against the low/high split rule under high noise.")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--tasks", default="press_key,peg_insert")
    p.add_argument("--chunks", default="16,64")
    p.add_argument("--rules", default=RULES, help="comma-separated split rules")
    p.add_argument("--noise", default="high")
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--config", default=str(CONFIG_DIR / "table_cpu.json"))
    p.add_argument("--steps", type=int, default=None, help="override the config's steps (smoke tests)")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--eval-seed", type=int, default=100_000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--report", action="store_true", help="only rebuild table.md and the plot from OUT")
    p.add_argument("--quiet", action="store_true")
    add_common_flags(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return run(_handler, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
