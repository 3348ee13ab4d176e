"""``--suite`` on csp-sim record and csp-eval: the configured suite reaches the recorder and the
evaluator, and a camera of another suite is a usage error naming the suite's own cameras."""

import pytest

from csp_sim import cli as sim_cli
from csp_training import eval_cli


def test_record_passes_the_suite_and_checks_cameras_against_it(tmp_path, monkeypatch, capsys):
    from csp_sim import record

    seen = {}

    def fake_record_dataset(**kw):
        seen.update(kw)
        raise record.RecordError("stop here")

    monkeypatch.setattr(record, "record_dataset", fake_record_dataset)
    out = str(tmp_path / "mw.hdf5")
    argv = ["record", "--suite", "metaworld", "--task", "drawer-open", "--episodes", "2", "--out", out]
    assert sim_cli.main([*argv, "--cameras", "corner,gripperPOV"]) == 1
    assert seen["suite"] == "metaworld" and seen["cameras"] == ["corner", "gripperPOV"]
    capsys.readouterr()

    seen.clear()
    assert sim_cli.main([*argv, "--cameras", "agentview"]) == 2  # our sim's camera, not Meta-World's
    err = capsys.readouterr().err
    assert "unknown camera" in err and "gripperPOV" in err and "suite metaworld" in err
    assert not seen  # refused before anything is recorded

    assert sim_cli.main(["record", "--task", "reach", "--out", out, "--cameras", "corner"]) == 2
    assert "agentview, eye_in_hand" in capsys.readouterr().err  # and the other way round


def test_record_resume_command_names_the_suite(tmp_path):
    args = sim_cli.build_parser().parse_args(
        ["record", "--suite", "metaworld", "--task", "push", "--out", str(tmp_path / "p.hdf5")]
    )
    assert "--suite metaworld" in sim_cli._resume_command(args, tmp_path / "p.hdf5")
    args = sim_cli.build_parser().parse_args(["record", "--task", "reach", "--out", "r.hdf5"])
    assert "--suite" not in sim_cli._resume_command(args, tmp_path / "r.hdf5")


@pytest.mark.parametrize("suite", ["csp", "metaworld"])
def test_eval_passes_the_suite(monkeypatch, capsys, suite):
    seen = {}

    def fake_evaluate(bundle, task, **kw):
        seen.update(kw)
        raise ValueError("stop here")

    from csp_training import eval as evaluation

    monkeypatch.setattr(evaluation, "evaluate", fake_evaluate)  # eval_cli imports it when it runs
    argv = ["--bundle", "b", "--task", "reach"] + ([] if suite == "csp" else ["--suite", suite])
    assert eval_cli.main(argv) == 1
    assert seen["suite"] == suite
    assert "stop here" in capsys.readouterr().err


def test_suite_is_a_choice():
    with pytest.raises(SystemExit) as exc:
        eval_cli.build_parser().parse_args(["--bundle", "b", "--task", "t", "--suite", "libero"])
    assert exc.value.code == 2
