"""Seeds and paired statistics of the method comparison: intervals that mean what they say."""

import numpy as np
import pytest

from csp_training.paired_stats import cell_stats, paired_difference
from csp_training.paper_table import markdown_table


def outcomes(rate, seeds=3, episodes=50, rng_seed=0, hard=None):
    """Per-seed outcomes; ``hard`` marks episodes (initial states) every method fails."""
    rng = np.random.default_rng(rng_seed)
    out = (rng.random((seeds, episodes)) < rate).astype(int)
    if hard is not None:
        out[:, hard] = 0
    return out.tolist()


def test_cell_interval_covers_the_mean_and_narrows_with_more_seeds():
    few = cell_stats(outcomes(0.6, seeds=3))
    many = cell_stats(outcomes(0.6, seeds=12))
    assert few.lo <= few.mean <= few.hi and many.lo <= many.mean <= many.hi
    assert (many.hi - many.lo) < (few.hi - few.lo)
    assert few.seeds == 3 and few.episodes == 50
    assert cell_stats([[1] * 20] * 3) == cell_stats([[1] * 20] * 3)  # fixed resampling seed: reproducible
    with pytest.raises(ValueError, match="all of one length"):
        cell_stats([[1, 0], [1]])


def test_paired_difference_sees_real_gaps_and_not_luck():
    same = paired_difference(outcomes(0.7, rng_seed=1), outcomes(0.7, rng_seed=2))
    assert same.lo <= 0.0 <= same.hi and not same.significant
    better = paired_difference(outcomes(0.9, rng_seed=3), outcomes(0.4, rng_seed=4))
    assert better.significant and better.lo > 0.2
    worse = paired_difference(outcomes(0.2, rng_seed=5), outcomes(0.8, rng_seed=6))
    assert worse.significant and worse.hi < 0
    with pytest.raises(ValueError, match="different episodes"):
        paired_difference([[1] * 10], [[1] * 12])
    strict = paired_difference(outcomes(0.9, rng_seed=3), outcomes(0.4, rng_seed=4), alpha=0.001)
    assert strict.lo < better.lo and strict.hi > better.hi and strict.mean == better.mean
    with pytest.raises(ValueError, match="alpha"):
        paired_difference([[1] * 10], [[1] * 10], alpha=0.0)


def test_pairing_by_episode_removes_the_variance_of_hard_initial_states():
    hard = np.arange(0, 50, 2)  # half the initial states defeat every method
    a, b = outcomes(0.8, rng_seed=7, hard=hard), outcomes(0.6, rng_seed=8, hard=hard)
    paired = paired_difference(a, b)
    rng = np.random.default_rng(0)
    shuffled = [list(rng.permutation(row)) for row in a]  # the same successes, pairing destroyed
    unpaired = paired_difference(shuffled, b)
    assert paired.mean == pytest.approx(unpaired.mean)
    assert (paired.hi - paired.lo) < (unpaired.hi - unpaired.lo)


def test_markdown_table_reports_seed_means_and_marks_significant_differences():
    rec = {"task": "press_key", "noise": "high", "chunk": 16, "episodes": 40}
    rows = []
    for seed in range(3):
        rows.append(
            {**rec, "method": "csp", "seed": seed, "outcomes": outcomes(0.9, 1, 40, seed)[0], "successes": 0}
        )
        rows.append(
            {
                **rec,
                "method": "time_chunk",
                "seed": seed,
                "outcomes": outcomes(0.2, 1, 40, 10 + seed)[0],
                "successes": 0,
            }
        )
        rows.append(
            {
                **rec,
                "method": "no_hierarchy",
                "seed": seed,
                "outcomes": outcomes(0.9, 1, 40, 20 + seed)[0],
                "successes": 0,
            }
        )
    rows.append({**rec, "noise": "low", "method": "csp", "seed": 0, "successes": 30})  # counts only, one seed
    md = markdown_table(rows)
    assert "| method | press_key / low | press_key / high |" in md
    assert "| baseline − csp | press_key / low | press_key / high |" in md
    time_chunk = next(line for line in md.splitlines() if line.startswith("| time_chunk |") and "[-" in line)
    no_hier = next(line for line in md.splitlines() if line.startswith("| no_hierarchy |") and "," in line)
    assert "*" in time_chunk.split("|")[3]  # a 70-point gap over 3 seeds x 40 episodes is significant
    assert "*" not in no_hier.split("|")[3]  # the same success rate is not
    low = next(line for line in md.splitlines() if line.startswith("| csp |")).split("|")[2]
    assert low.strip().startswith("75 [") and low.strip().endswith("(n=1)")  # one seed: said so


def test_a_task_keeps_its_own_budget_unless_the_flags_override_it():
    from csp_training.paper_table import SCALES, task_budget

    cpu = SCALES["cpu"]
    assert task_budget(cpu, "peg_insert", None, None) == (100, None)  # the config's steps
    assert task_budget(cpu, "stack_thin", None, None) == (200, 6000)
    assert task_budget(cpu, "stack_thin", 50, 1000) == (50, 1000)
    assert task_budget(SCALES["paper"], "stack_thin", None, None) == (200, 50_000)


def test_markdown_table_states_each_tasks_demos_and_steps():
    rec = {"noise": "low", "chunk": 16, "episodes": 2, "method": "csp", "seed": 0, "outcomes": [1, 0]}
    rows = [
        {**rec, "task": "peg_insert", "demos": 100, "steps": 2000, "successes": 1},
        {**rec, "task": "stack_thin", "demos": 200, "steps": 6000, "successes": 1},
    ]
    md = markdown_table(rows)
    assert "Demos and training steps per task: peg_insert 100 / 2000, stack_thin 200 / 6000." in md


def test_a_cell_where_everything_succeeded_is_not_called_certain():
    """150 successes out of 150 are not proof of 100%: the interval keeps Wilson's width."""
    c = cell_stats([[1] * 50] * 3)
    assert c.mean == 1.0 and c.hi == 1.0 and 0.96 < c.lo < 0.985
    z = cell_stats([[0] * 50] * 3)
    assert z.lo == 0.0 and 0.015 < z.hi < 0.04
    mixed = cell_stats(outcomes(0.5, 3, 50, 1))  # the bootstrap, already wider, is kept
    assert mixed.hi - mixed.lo > 0.15


def _record(task, method, seed, rate, noise="high", chunk=16, episodes=40):
    import zlib

    outs = outcomes(rate, 1, episodes, zlib.crc32(f"{task}/{method}/{seed}".encode()))[0]  # reproducible
    return {
        "task": task, "noise": noise, "method": method, "chunk": chunk, "seed": seed,
        "episodes": episodes, "outcomes": outs, "successes": sum(outs), "success_rate": sum(outs) / episodes,
    }  # fmt: skip


def test_runs_side_by_side_on_one_out_get_one_table_and_figure_of_all_their_cells(tmp_path):
    """The README runs --tasks a and --tasks b side by side on one OUT; each run used to write
    the table of its own cells only. The report is now made from every record under OUT."""
    import json

    from csp_training.paper_table import report

    (tmp_path / "results").mkdir()
    for task, gap in (("press_key", 0.7), ("peg_insert", 0.0)):  # as two runs would write them
        for seed in range(3):
            for method, rate in (("csp", 0.9), ("time_chunk", 0.9 - gap)):
                rec = _record(task, method, seed, rate)
                name = f"{task}_high_{method}_k16_s{seed}.json"
                (tmp_path / "results" / name).write_text(json.dumps(rec))
    table, records = report(tmp_path)
    assert len(records) == 12 and "| method | peg_insert / high | press_key / high |" in table
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    assert len(lines) == 12 and json.loads(lines[0])["task"] == "peg_insert"  # table order
    png = (tmp_path / "differences.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".*tmp*")) and not list((tmp_path / "results").glob(".*"))


def test_a_damaged_record_is_named_not_skipped(tmp_path):
    from csp_core.cli import CliError
    from csp_training.paper_table import report

    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "press_key_high_csp_k16_s0.json").write_text('{"task": "press_key"')
    with pytest.raises(CliError, match=r"press_key_high_csp_k16_s0\.json.*delete it to rerun"):
        report(tmp_path)


def test_the_figure_has_each_paired_difference_with_its_sign_and_significance(tmp_path):
    from csp_training.paper_figure import differences, plot_differences

    rows = [_record("press_key", "csp", s, 0.9) for s in range(3)]
    rows += [_record("press_key", "time_chunk", s, 0.2) for s in range(3)]
    rows += [_record("press_key", "no_hierarchy", s, 0.9) for s in range(2)]  # a seed still running
    rows += [_record("dart", "time_chunk", 0, 0.5)]  # no csp for dart yet: nothing to pair
    diffs = differences(rows)
    assert set(diffs) == {16} and set(diffs[16]) == {"time_chunk", "no_hierarchy"}
    [(label, mean, lo, hi, sig)] = diffs[16]["time_chunk"]
    assert label == "press_key / high" and hi < 0 and mean < -50 and sig  # csp far ahead
    [(_, mean, lo, hi, sig)] = diffs[16]["no_hierarchy"]
    assert lo < 0 < hi and not sig
    assert plot_differences(rows, tmp_path / "d.png") == tmp_path / "d.png"
    assert plot_differences(rows[-1:], tmp_path / "none.png") is None and not (tmp_path / "none.png").exists()
