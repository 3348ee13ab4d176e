"""Instructions beyond the training set: press_key paraphrases against the originals.

A bundle exported from a MiniLM-trained policy ships its sentence encoder, so it embeds
instructions it never saw (docs/interfaces.md §4). This measures what that buys: for each
key A-H, ``--episodes`` closed-loop episodes (the same eval seeds for every condition) with

* ``original``: the training instruction ("press the C key", a table row);
* ``paraphrase``: each text of ``bench/paraphrases_press_key.json`` (through the encoder);
* ``other key``: the original instruction of the next key (C -> "press the D key"): the
  control that says whether the policy reads the instruction at all; if it succeeds here,
  the scene alone gives the key away and the paraphrase numbers mean nothing.

For each paraphrase it also reports the cosine similarity to its key's table row and
whether that row is the nearest of all eight (what the policy can tell apart). A bundle
without the encoder refuses every paraphrase, which is reported as such (no episodes run).
Prints a table: success % with a 95% Wilson interval per condition and key, and pooled.

    python bench/paraphrase_press_key.py --bundle BUNDLE [--episodes 50] [--json out.json]
    python bench/paraphrase_press_key.py --bundle BUNDLE --report out.json   # tables again
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.contract import InstructionError
from csp_core.runtime import BundleRuntime
from csp_training.eval import evaluate, wilson_interval

HERE = Path(__file__).resolve().parent
DEFAULT_PARAPHRASES = HERE / "paraphrases_press_key.json"


def _cell(successes: int, n: int) -> str:
    lo, hi = wilson_interval(successes, n)
    return f"{successes}/{n} = {100 * successes / n:.0f}% [{100 * lo:.0f}-{100 * hi:.0f}]"


def print_tables(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The per-condition table and the pooled one (markdown, on stdout); returns the pooled counts."""
    print("\n| key | condition | instruction | success [95% CI] | cos to original | nearest row |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        if "refused" in r:
            print(f"| {r['key']} | {r['condition']} | {r['instruction']} | refused | | |")
            continue
        print(
            f"| {r['key']} | {r['condition']} | {r['instruction']} | {_cell(r['successes'], r['episodes'])}"
            f" | {r['cosine_to_original']:.3f} | {r['nearest_original']} |"
        )
    print("\n| condition (pooled over keys) | success [95% CI] | refused texts | nearest row is the key's |")
    print("|---|---|---|---|")
    pooled: dict[str, Any] = {}
    for kind in ("original", "paraphrase", "other key"):
        ran = [r for r in rows if r["condition"] == kind and "refused" not in r]
        refused = sum(1 for r in rows if r["condition"] == kind and "refused" in r)
        s, n = sum(r["successes"] for r in ran), sum(r["episodes"] for r in ran)
        own = sum(1 for r in ran if r["nearest_original"] == r["key"])
        pooled[kind] = {"successes": s, "episodes": n, "refused": refused, "nearest_is_own_key": own}
        print(f"| {kind} | {_cell(s, n) if n else 'n/a'} | {refused} | {own}/{len(ran)} |")
    return pooled


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", required=True)
    p.add_argument("--paraphrases", type=Path, default=DEFAULT_PARAPHRASES)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=100_000, help="episode i of every condition uses seed + i")
    p.add_argument("--keys", default="ABCDEFGH")
    p.add_argument("--json", type=Path, default=None, help="write every result here")
    p.add_argument(
        "--report", type=Path, default=None, help="print the tables of a saved --json run, run nothing"
    )
    args = p.parse_args()
    if args.report:
        print_tables(json.loads(args.report.read_text())["rows"])
        return 0
    spec = json.loads(args.paraphrases.read_text())
    task, originals, paraphrases = spec["task"], spec["original"], spec["paraphrases"]
    keys = [k for k in args.keys if k in originals]
    all_keys = sorted(originals)

    runtime = BundleRuntime(args.bundle, lazy=True)
    table = runtime.instructions
    print(
        f"bundle {args.bundle}: encoder {runtime.manifest.language.get('encoder')},"
        f" free_text={table.free_text}, {args.episodes} episodes per condition, seeds {args.seed}+i",
        file=sys.stderr,
    )
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for k in keys:
        other = all_keys[(all_keys.index(k) + 1) % len(all_keys)]
        conditions = [("original", originals[k])]
        conditions += [("paraphrase", t) for t in paraphrases[k]]
        conditions.append(("other key", originals[other]))
        ref = table.embed(originals[k])
        for kind, text in conditions:
            row: dict[str, Any] = {"key": k, "condition": kind, "instruction": text}
            try:
                vec = table.embed(text)
            except InstructionError as exc:
                row.update(refused=str(exc))
                rows.append(row)
                continue
            sims = {kk: float(np.dot(vec, table.embed(originals[kk]))) for kk in all_keys}
            row["cosine_to_original"] = float(np.dot(vec, ref) / (np.linalg.norm(vec) * np.linalg.norm(ref)))
            row["nearest_original"] = max(sims, key=lambda kk: sims[kk])
            res = evaluate(
                args.bundle, task, variant=k, episodes=args.episodes, seed=args.seed, instruction=text
            )
            row.update(successes=res.successes, episodes=res.episodes)
            rows.append(row)
            print(f"  {k} {kind:10s} {text!r}: {_cell(res.successes, res.episodes)}", file=sys.stderr)
    seconds = time.perf_counter() - t0

    pooled = print_tables(rows)
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "bundle": os.fspath(args.bundle),
                    "episodes": args.episodes,
                    "seed": args.seed,
                    "free_text": table.free_text,
                    "rows": rows,
                    "pooled": pooled,
                    "seconds": seconds,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
