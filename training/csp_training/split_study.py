"""Success against the low/high split under high noise (issue 13 item 2), resumable per cell.

For each task and chunk length K, every split rule of :mod:`csp_core.split_selection` picks a
split on each training seed's training episodes; each distinct split is trained once per seed
(``--seeds``, default 0,1,2; csp, the ``table_cpu`` config, state observations), exported and
evaluated closed loop (50 episodes, the same evaluation seeds for every split and seed); rules
that pick the same split for a seed share its result.
Recording, training (with resume) and evaluation reuse :mod:`csp_training.paper_table`'s
helpers. Every finished policy is ``OUT/results/TASK_kK_splitS_seedN.json``;
``OUT/rules/TASK_kK_seedN.json`` maps rules to splits; ``OUT/results.jsonl`` holds both;
``OUT/table.md`` and ``OUT/split_study.png`` are rewritten after every policy, and ``--report``
rebuilds them from what ran. The table ends with the rule ``--split auto`` should be, by
:func:`choose_auto`'s decision, fixed before the study ran.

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from csp_core.cli import UsageError, add_common_flags, emit, parser, run
from csp_core.split_selection import parse_rule
from csp_training.config import CONFIG_DIR
from csp_training.paired_stats import CellStats, DiffStats, cell_stats, paired_difference
from csp_training.paper_table import _record, train_export_evaluate, write_atomic

RULES = "paper,energy,elbow,energy_denoised,frac:0.125,frac:0.25,frac:0.375,frac:0.5"
#: cell (``TASK_kK``) -> training seed -> rule -> split it picked on that seed's training episodes
RulesDoc = dict[str, dict[int, dict[str, int]]]
#: result name (``TASK_kK_splitS_seedN``) -> its record
Results = dict[str, dict[str, Any]]
#: the rule every other is compared with: the paper's
REFERENCE_RULE = "paper"

__all__ = ["Comparison", "choose_auto", "compare", "main", "markdown_table", "rule_splits"]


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


def _k(cell: str) -> int:
    return int(cell.rsplit("_k", 1)[1])


def _result(results: Results, cell: str, split: int | None, seed: int) -> dict[str, Any] | None:
    return None if split is None else results.get(f"{cell}_split{split}_seed{seed}")


def rule_outcomes(rules_doc: RulesDoc, results: Results, cell: str, rule: str) -> dict[int, list[int]]:
    """Per training seed, the outcomes of the policy ``rule`` picked for that seed (absent: not run yet)."""
    got = {}
    for seed, splits in rules_doc[cell].items():
        r = _result(results, cell, splits.get(rule), seed)
        if r is not None:
            got[seed] = r["outcomes"]
    return got


def _splits_text(rules_doc: RulesDoc, cell: str, rule: str) -> str:
    picks = sorted({s[rule] for s in rules_doc[cell].values() if rule in s})
    if not picks:
        return "–"
    k = _k(cell)
    frac = f"{picks[0] / k:.2f}" if len(picks) == 1 else f"{picks[0] / k:.2f}–{picks[-1] / k:.2f}"
    return f"{picks[0]}" + (f"–{picks[-1]}" if len(picks) > 1 else "") + f" ({frac})"


def _pct(outcomes: dict[int, list[int]], n_seeds: int) -> str:
    c = cell_stats(list(outcomes.values()))
    short = f", {len(outcomes)}/{n_seeds} seeds" if len(outcomes) < n_seeds else ""
    return f"{100 * c.mean:.0f} [{100 * c.lo:.0f}–{100 * c.hi:.0f}{short}]"


def _same_policies(rules_doc: RulesDoc, cell: str, rule: str, seeds: Sequence[int]) -> bool:
    return all(rules_doc[cell][s].get(rule) == rules_doc[cell][s].get(REFERENCE_RULE) for s in seeds)


def _diff_text(d: DiffStats) -> str:
    return f"{100 * d.mean:+.0f}{'*' if d.significant else ''} [{100 * d.lo:+.0f}, {100 * d.hi:+.0f}]"


@dataclass
class Comparison:
    """One rule against the paper's: per cell a difference, ``"="`` (the same trained policies
    for every seed) or ``None`` (not run), and the difference pooled over the cells."""

    cells: list[DiffStats | str | None]
    pooled: DiffStats | None
    complete: bool  # every cell ran every seed for both rules


def compare(rules_doc: RulesDoc, results: Results, rule: str, alpha: float = 0.05) -> Comparison:
    """``rule`` minus the paper's rule, paired by evaluation episode, per cell and pooled.

    Pooled: each seed's episodes of every cell where both rules ran that seed, concatenated, so
    episode ``i`` of a cell stays paired with episode ``i`` and seeds stay the unit of resampling.
    """
    cells: list[DiffStats | str | None] = []
    pool_r: dict[int, list[int]] = {}
    pool_ref: dict[int, list[int]] = {}
    complete = True
    for c in rules_doc:
        got, ref = (
            rule_outcomes(rules_doc, results, c, rule),
            rule_outcomes(rules_doc, results, c, REFERENCE_RULE),
        )
        seeds = sorted(set(got) & set(ref))
        complete &= len(seeds) == len(rules_doc[c])
        if not seeds:
            cells.append(None)
            continue
        for s in seeds:
            pool_r.setdefault(s, []).extend(got[s])
            pool_ref.setdefault(s, []).extend(ref[s])
        if _same_policies(rules_doc, c, rule, seeds):
            cells.append("=")
        else:
            cells.append(paired_difference([got[s] for s in seeds], [ref[s] for s in seeds], alpha=alpha))
    pooled = None
    if pool_r:
        common = [s for s in pool_r if len(pool_r[s]) == max(len(v) for v in pool_r.values())]
        pooled = paired_difference([pool_r[s] for s in common], [pool_ref[s] for s in common], alpha=alpha)
    return Comparison(cells, pooled, complete)


def choose_auto(rules_doc: RulesDoc, results: Results) -> tuple[str, str]:
    """The rule ``--split auto`` should be, by the decision stated before the study ran, and why.

    A rule replaces the paper's only if the study is complete for it, its pooled difference from
    the paper's rule is positive with an interval that excludes zero at the Bonferroni level
    (``0.05 / n`` for ``n`` candidate rules, since the best of several is picked), and no cell
    is significantly worse (at 95%): better on average but worse on one task is not a default.
    Of several such rules the one with the largest pooled gain wins; otherwise the paper's stays.
    """
    rules = list(dict.fromkeys(r for c in rules_doc for splits in rules_doc[c].values() for r in splits))
    candidates = [r for r in rules if r != REFERENCE_RULE]
    if not candidates:
        return REFERENCE_RULE, "no other rule was studied"
    alpha = 0.05 / len(candidates)
    winners: list[tuple[float, str]] = []
    reasons = []
    for r in candidates:
        strict = compare(rules_doc, results, r, alpha=alpha)
        per_cell = compare(rules_doc, results, r)
        worse = [
            c for c, d in zip(rules_doc, per_cell.cells, strict=True) if isinstance(d, DiffStats) and d.hi < 0
        ]
        if not strict.complete or strict.pooled is None:
            reasons.append(f"{r}: not every cell and seed ran")
        elif all(d == "=" for d in strict.cells):
            reasons.append(f"{r}: the paper's splits")
        elif strict.pooled.lo <= 0:
            reasons.append(f"{r}: pooled {_diff_text(strict.pooled)} at {100 * (1 - alpha):.1f}%")
        elif worse:
            reasons.append(f"{r}: significantly worse on {', '.join(_label(c) for c in worse)}")
        else:
            winners.append((strict.pooled.mean, r))
    if winners:
        gain, best = max(winners)
        return (
            best,
            f"{best}: pooled {100 * gain:+.0f} points, excludes 0 at {100 * (1 - alpha):.1f}%, no cell worse",
        )
    return REFERENCE_RULE, "no rule qualifies (" + "; ".join(reasons) + ")"


def markdown_table(rules_doc: RulesDoc, results: Results) -> str:
    """One row per rule, one column per task/K: the split(s) it picks over the training seeds and
    the mean success over seeds with its bootstrap 95% interval; then each rule's paired difference
    from the paper's rule, per cell and pooled."""
    cols = list(rules_doc)
    rules = list(dict.fromkeys(r for c in cols for splits in rules_doc[c].values() for r in splits))
    lines = [
        "# Success against the split (csp)",
        "",
        "Per rule: the split it picks on the training episodes (fraction of K; a range when the",
        "training seeds' episode splits disagree) and the mean closed-loop success % over training",
        "seeds [95% bootstrap over seeds, then episodes]; rules that pick the same split for a seed",
        "share that seed's trained policy. – = not run (alone: the rule was not studied there).",
        "",
        "| rule | " + " | ".join(_label(c) for c in cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for rule in rules:
        cells = []
        for c in cols:
            got = rule_outcomes(rules_doc, results, c, rule)
            picked = _splits_text(rules_doc, c, rule)
            if picked == "–":  # the rule was not part of this cell's study
                cells.append("–")
                continue
            body = _pct(got, len(rules_doc[c])) if got else "–"
            cells.append(f"{picked}: {body}")
        lines.append(f"| {rule} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Each rule minus `{REFERENCE_RULE}`, in points: paired by evaluation episode, training seeds",
        "resampled per rule (95% bootstrap); * = interval excludes 0; = = the same trained policies.",
        "Pooled: every seed's episodes of the cells where both rules ran that seed, concatenated.",
        "",
        f"| rule − {REFERENCE_RULE} | " + " | ".join(_label(c) for c in cols) + " | pooled over the cells |",
        "|---|" + "---|" * (len(cols) + 1),
    ]
    for rule in rules:
        if rule == REFERENCE_RULE:
            continue
        cmp = compare(rules_doc, results, rule)
        texts = [d if isinstance(d, str) else "–" if d is None else _diff_text(d) for d in cmp.cells]
        if cmp.pooled is None:
            texts.append("–")
        else:
            ran = [d for d in cmp.cells if d is not None]
            texts.append("=" if all(d == "=" for d in ran) else _diff_text(cmp.pooled))
        lines.append(f"| {rule} | " + " | ".join(texts) + " |")
    auto, why = choose_auto(rules_doc, results)
    lines += [
        "",
        f"`--split auto` by the study's decision rule (`split_study.choose_auto`): **{auto}**; {why}.",
    ]
    done = list(results.values())
    if done:
        eps = sorted({r["episodes"] for r in done})
        seeds = sorted({r["seed"] for r in done})
        secs = sum(r.get("seconds", 0.0) for r in done)
        noise = sorted({r["noise"] for r in done})
        lines += [
            "",
            f"Noise {', '.join(noise)}; evaluation episodes per policy: {eps}, evaluation seed"
            f" {done[0]['eval_seed']} for every split and training seed; training seeds {seeds};"
            f" {len(done)} trained policies, {secs / 60:.0f} min of train+eval in all.",
        ]
    return "\n".join(lines) + "\n"


def plot(rules_doc: RulesDoc, results: Results, path: Path) -> Path:
    """Success vs split fraction, one line per task/K, one point per rule as the table has it (its
    picks averaged over the seeds, its mean success over the seeds with the bootstrap interval;
    rules with the same picks on every seed are one point), the named rules' points marked.

    Per rule rather than per distinct split: when a rule's pick differs between seeds (38 on two,
    39 on one), a point per split would show one seed's luck as a property of the split.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    markers = {"paper": "s", "energy": "^", "elbow": "v", "energy_denoised": "*"}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours = plt.get_cmap("tab10").colors  # fixed per cell: the rule markers must not shift the cycle
    for i, (c, by_seed) in enumerate(rules_doc.items()):
        k = _k(c)
        points: dict[tuple[tuple[int, int], ...], tuple[float, CellStats]] = {}
        at: dict[str, tuple[float, float]] = {}
        for rule in dict.fromkeys(r for splits in by_seed.values() for r in splits):
            picks = tuple((seed, splits[rule]) for seed, splits in by_seed.items() if rule in splits)
            got = rule_outcomes(rules_doc, results, c, rule)
            if not got:
                continue
            if picks not in points:
                points[picks] = (sum(p for _, p in picks) / len(picks) / k, cell_stats(list(got.values())))
            at[rule] = (points[picks][0], points[picks][1].mean)
        if not points:
            continue
        ordered = sorted(points.values(), key=lambda p: p[0])
        stats = [st for _, st in ordered]
        y = [st.mean for st in stats]
        err = [[st.mean - st.lo for st in stats], [st.hi - st.mean for st in stats]]
        colour = colours[i % len(colours)]
        ax.errorbar(
            [x for x, _ in ordered],
            y,
            yerr=err,
            fmt="-o" if k <= 16 else "--o",
            color=colour,
            ms=3,
            capsize=2,
            elinewidth=0.6,
            label=_label(c),
        )
        for rule, m in markers.items():
            if rule in at:
                ax.plot(*at[rule], m, ms=11, mfc="none", mec=colour)
    for rule, m in markers.items():
        ax.plot([], [], m, color="k", mfc="none", label=rule)
    noise = ", ".join(sorted({r["noise"] for r in results.values()}))
    seeds = len({r["seed"] for r in results.values()})
    ax.set_xlabel("split / K (fraction of coefficients in the coarse stage)")
    ax.set_ylabel(f"closed-loop success (mean of {seeds} training seeds)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"csp under {noise} teleoperation noise: success vs split")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _load(out: Path) -> tuple[RulesDoc, Results]:
    doc: dict[str, dict[int, dict[str, int]]] = {}
    for p in (out / "rules").glob("*_seed*.json"):
        cell, seed = p.stem.rsplit("_seed", 1)
        doc.setdefault(cell, {})[int(seed)] = json.loads(p.read_text())
    doc = {c: dict(sorted(doc[c].items())) for c in sorted(doc, key=lambda c: (_k(c), c))}  # K=16 first
    res = {p.stem: json.loads(p.read_text()) for p in sorted((out / "results").glob("*.json"))}
    return doc, res


def _report(out: Path) -> str:
    doc, res = _load(out)
    table = markdown_table(doc, res)
    write_atomic(out / "table.md", table)
    lines = [json.dumps({"cell": c, "seed": s, "rules": r}) for c, by in doc.items() for s, r in by.items()]
    lines += [json.dumps(r) for r in res.values()]
    write_atomic(out / "results.jsonl", "".join(x + "\n" for x in lines))
    if res:
        plot(doc, res, out / "split_study.png")
    return table


def _handler(args: argparse.Namespace) -> int:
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
    try:
        seeds = [int(x) for x in args.seeds.split(",")]
    except ValueError:
        raise UsageError(f"--seeds: expected comma-separated integers, got {args.seeds!r}") from None
    (out / "data").mkdir(parents=True, exist_ok=True)
    (out / "results").mkdir(exist_ok=True)
    (out / "rules").mkdir(exist_ok=True)
    t0 = time.perf_counter()
    for k in chunks:  # K=16 first: the cheaper half
        for task in tasks:
            data = out / "data" / f"{task}_{args.noise}.hdf5"
            _record(task, args.noise, args.demos, args.data_seed, data, args.quiet)
            cell = f"{task}_k{k}"
            for seed in seeds:  # a cell's seeds together: its row fills before the next cell starts
                splits = rule_splits(data, k, rules, args.config, seed)
                write_atomic(out / "rules" / f"{cell}_seed{seed}.json", json.dumps(splits, indent=1))
                for split in sorted(set(splits.values())):
                    name = f"{cell}_split{split}_seed{seed}"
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
                        seed=seed,
                        show_progress=not args.quiet,
                    )
                    _, measured = train_export_evaluate(
                        req, bundle, task, args.episodes, args.eval_seed, args.horizon
                    )
                    rec = {
                        "task": task,
                        "noise": args.noise,
                        "chunk": k,
                        "split": split,
                        "rules": by,
                        "seed": seed,
                        **measured,
                        "seconds": time.perf_counter() - t1,
                    }
                    write_atomic(path, json.dumps(rec))
                    _report(out)
                    if not args.quiet:
                        print(
                            f"{name} ({','.join(by)}): {100 * rec['success_rate']:.0f}%"
                            f" ({time.perf_counter() - t0:.0f} s)",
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
    p.add_argument(
        "--seeds",
        default="0,1,2",
        help="training seeds; a rule's cell is their mean, compared with `paper` seed for seed",
    )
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
