"""What the run summary (``csp-client --json``) tells about the link and the optional sinks."""

import json

from csp_client import cli, runner


def test_requests_forgotten_unanswered_are_counted_in_the_json_summary(monkeypatch, capsys):
    """A lossy link: pending requests expire by age, and the run summary says how many."""

    real = runner.Mailbox
    monkeypatch.setattr(runner, "Mailbox", lambda link: real(link, pending_s=0.05))
    argv = ["--robot", "mock", "--server", "fake://", "--episodes", "1", "--max-steps", "30"]
    rc = cli.main([*argv, "--inject-loss", "1.0", "--first-chunk-timeout", "1", "--json"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 1 and summary["chunks"] == 0  # the episode failed: no chunk ever came
    assert 1 <= summary["expired_requests"] <= summary["requests"]
    assert summary["evicted_requests"] == 0
