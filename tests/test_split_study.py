"""The split study's report: several training seeds per rule, rules that share policies, pooling.

Built from synthetic result records (no training), so it checks what a reader of the table
relies on: a rule that picked the paper's split for every seed shows "=", not a made-up
difference; a rule whose seeds picked different splits shows the range; a real gap is starred;
an unfinished seed is named; the records and the plot are written from what ran.
"""

import json

import numpy as np

from csp_training.split_study import _report, choose_auto, compare, markdown_table


def _rec(task, k, split, seed, rate, episodes=40, rng_seed=0):
    rng = np.random.default_rng(rng_seed)
    outcomes = (rng.random(episodes) < rate).astype(int).tolist()
    return {
        "task": task,
        "noise": "high",
        "chunk": k,
        "split": split,
        "seed": seed,
        "episodes": episodes,
        "outcomes": outcomes,
        "eval_seed": 100_000,
        "success_rate": float(np.mean(outcomes)),
        "seconds": 60.0,
    }


def _study():
    # press_key K=16: `energy` picks the paper's split for every seed; `elbow` picks 2 or 3 and is far better
    rules = {
        "press_key_k16": {
            0: {"paper": 10, "energy": 10, "elbow": 2},
            1: {"paper": 10, "energy": 10, "elbow": 3},
            2: {"paper": 10, "energy": 10, "elbow": 2},
        }
    }
    results = {}
    for seed, splits in rules["press_key_k16"].items():
        for rule, split in splits.items():
            rate = 0.95 if rule == "elbow" else 0.3
            results[f"press_key_k16_split{split}_seed{seed}"] = _rec(
                "press_key", 16, split, seed, rate, rng_seed=seed
            )
    return rules, results


def _row(table, rule, section):
    part = table.split("| rule − paper |")[section]
    return next(line for line in part.splitlines() if line.startswith(f"| {rule} |"))


def test_shared_policies_read_as_equal_and_a_real_gap_is_starred():
    rules, results = _study()
    table = markdown_table(rules, results)
    assert _row(table, "energy", 1) == "| energy | = | = |"  # per cell and pooled
    elbow = _row(table, "elbow", 1)
    assert "*" in elbow.split("|")[2]  # the per-cell difference excludes zero
    assert elbow.split("|")[2].strip().startswith("+6")  # 95% vs 30%, in points
    assert "2–3 (0.12–0.19)" in _row(table, "elbow", 0)  # the seeds disagreed on the split
    assert "10 (0.62)" in _row(table, "paper", 0)
    assert "training seeds [0, 1, 2]" in table


def test_an_unfinished_seed_is_named_not_hidden():
    rules, results = _study()
    del results["press_key_k16_split2_seed2"]
    row = _row(markdown_table(rules, results), "elbow", 0)
    assert "2/3 seeds" in row


def test_report_writes_table_records_and_plot(tmp_path):
    rules, results = _study()
    (tmp_path / "rules").mkdir()
    (tmp_path / "results").mkdir()
    for cell, by_seed in rules.items():
        for seed, splits in by_seed.items():
            (tmp_path / "rules" / f"{cell}_seed{seed}.json").write_text(json.dumps(splits))
    for name, rec in results.items():
        (tmp_path / "results" / f"{name}.json").write_text(json.dumps(rec))
    table = _report(tmp_path)
    assert (tmp_path / "table.md").read_text() == table
    lines = [json.loads(x) for x in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert sum("rules" in x and "cell" in x for x in lines) == 3
    assert sum("outcomes" in x for x in lines) == len(results)
    assert (tmp_path / "split_study.png").stat().st_size > 10_000


def _two_cells(rates):
    """press_key and peg_insert at K=16, three seeds; ``rates[cell][rule]`` is each policy's success."""
    rules, results = {}, {}
    splits = {"paper": 10, "elbow": 2, "frac:0.5": 8}
    for cell, task in (("press_key_k16", "press_key"), ("peg_insert_k16", "peg_insert")):
        rules[cell] = {seed: dict(splits) for seed in range(3)}
        for seed in range(3):
            for rule, split in splits.items():
                rate = rates[cell][rule]
                results[f"{cell}_split{split}_seed{seed}"] = _rec(
                    task, 16, split, seed, rate, episodes=50, rng_seed=seed * 7 + split
                )
    return rules, results


def test_auto_changes_only_for_a_rule_better_overall_and_worse_nowhere():
    # elbow is far better on both tasks: it becomes auto
    rules, results = _two_cells(
        {c: {"paper": 0.4, "elbow": 0.95, "frac:0.5": 0.4} for c in ("press_key_k16", "peg_insert_k16")}
    )
    auto, why = choose_auto(rules, results)
    assert auto == "elbow", why
    assert "**elbow**" in markdown_table(rules, results)

    # elbow wins big on press_key but loses clearly on peg_insert: pooled gain or not, paper stays
    rules, results = _two_cells(
        {
            "press_key_k16": {"paper": 0.1, "elbow": 1.0, "frac:0.5": 0.1},
            "peg_insert_k16": {"paper": 0.9, "elbow": 0.5, "frac:0.5": 0.9},
        }
    )
    auto, why = choose_auto(rules, results)
    assert auto == "paper" and "elbow: significantly worse on peg_insert K=16" in why

    # the same policies as the paper's, or an unfinished seed: nothing to change to
    rules, results = _two_cells(
        {c: {"paper": 0.5, "elbow": 0.5, "frac:0.5": 0.5} for c in ("press_key_k16", "peg_insert_k16")}
    )
    assert choose_auto(rules, results)[0] == "paper"
    rules, results = _two_cells(
        {c: {"paper": 0.4, "elbow": 0.95, "frac:0.5": 0.4} for c in ("press_key_k16", "peg_insert_k16")}
    )
    del results["peg_insert_k16_split2_seed1"]
    auto, why = choose_auto(rules, results)
    assert auto == "paper" and "elbow: not every cell and seed ran" in why


def test_a_small_gain_is_not_enough_when_several_rules_compete():
    # +10 points pooled over 300 paired episodes excludes zero at 95% but not at the Bonferroni
    # level for two candidates (97.5%): choosing the best of several must not promote luck
    rules, results = _two_cells(
        {c: {"paper": 0.80, "elbow": 0.92, "frac:0.5": 0.80} for c in ("press_key_k16", "peg_insert_k16")}
    )
    cmp95 = compare(rules, results, "elbow")
    strict = compare(rules, results, "elbow", alpha=0.025)
    assert cmp95.pooled.lo > 0 >= strict.pooled.lo
    auto, why = choose_auto(rules, results)
    assert auto == "paper" and "elbow: pooled +10 [" in why and "at 97.5%" in why
