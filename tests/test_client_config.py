"""``csp-client --config FILE`` and ``CSP_CLIENT_*`` variables, the server's scheme mirrored
(issue 25): flags > environment > file > defaults, unknown keys refused by name, every value
through the flag's own checks."""

from __future__ import annotations

import json

import pytest

from csp_client.cli import _options, build_parser, main
from csp_client.settings import load_options
from csp_core.cli import UsageError


def opts(argv, env=None, config=None):
    args = build_parser().parse_args(argv + (["--config", str(config)] if config else []))
    return _options(args, env or {})


def write(tmp_path, data, name="c.json"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return p


def test_flags_beat_the_environment_which_beats_the_file_which_beats_the_defaults(tmp_path):
    cfg = write(tmp_path, {"robot": "mock", "server": "fake://", "max_lin_speed": 0.1, "episodes": 2,
                           "watchdog_ms": 100})  # fmt: skip
    env = {"CSP_CLIENT_MAX_LIN_SPEED": "0.2", "CSP_CLIENT_WATCHDOG_MS": "50"}
    assert opts(["--max-lin-speed", "0.3"], env, cfg).safety.max_lin_speed == 0.3
    o = opts([], env, cfg)
    assert o.safety.max_lin_speed == 0.2 and o.episodes == 2  # env over file; the file's own
    assert o.safety.watchdog_s == pytest.approx(0.05)  # the flag's units (ms), scaled like the flag
    assert opts([], {}, cfg).safety.max_lin_speed == 0.1
    assert opts(["--robot", "mock", "--server", "fake://"]).safety.max_lin_speed == 0.25  # the default
    assert (
        opts([], env, cfg).robot == "mock"
        and opts(["--robot", "sim", "--task", "reach"], {}, cfg).robot == "sim"
    )


def test_sections_nest_in_files_and_toml_is_read(tmp_path):
    toml = write(tmp_path, 'robot = "mock"\nserver = "fake://"\n[safety]\nmax_lin_speed = 0.15\n', "c.toml")
    assert opts([], {}, toml).safety.max_lin_speed == 0.15
    nested = write(tmp_path, {"robot": "mock", "server": "fake://", "loop": {"max_steps": 7}})
    assert opts([], {}, nested).loop.max_steps == 7


def test_the_environment_names_the_flag_not_the_field(tmp_path):
    token = tmp_path / "tok"
    token.write_text("s3cret\n")
    env = {"CSP_CLIENT_ROBOT": "mock", "CSP_CLIENT_SERVER": "fake://", "CSP_CLIENT_TOKEN_FILE": str(token),
           "CSP_CLIENT_CAMERAS": "agentview"}  # fmt: skip
    o = opts([], env)
    assert o.token == "s3cret" and o.cameras == ("agentview",)


@pytest.mark.parametrize(
    "content,env,msg",
    [
        ({"robot": "mock", "server": "fake://", "max_lin_sped": 1}, {}, "unknown setting 'max_lin_sped'"),
        (
            {"robot": "mock", "server": "fake://", "safety": {"max_lin": 1}},
            {},
            "unknown setting 'safety.max_lin'",
        ),
        ({"robot": "mock", "server": "fake://", "episodes": "many"}, {}, "episodes"),
        ({"robot": "mock", "server": "fake://", "episodes": 1.5}, {}, "expected an integer"),
        ({"robot": "mock", "server": "fake://", "episodes": 0}, {}, "must be >= 1"),
        ({"robot": "mock", "server": "fake://", "max_lin_speed": True}, {}, "max_lin_speed"),
        ({"robot": "tank", "server": "fake://"}, {}, "invalid choice 'tank'"),
        ({"robot": "mock", "server": "http://x:1"}, {}, "unknown scheme"),
        ({"robot": "mock", "server": "fake://"}, {"CSP_CLIENT_EPISODES": "many"}, "CSP_CLIENT_EPISODES"),
        ({"robot": "mock", "server": "fake://"}, {"CSP_CLIENT_INJECT_LOSS": "2"}, "CSP_CLIENT_INJECT_LOSS"),
        (
            {"server": "fake://"},
            {},
            "--robot is required (or CSP_CLIENT_ROBOT, or 'robot' in a --config file)",
        ),
        ({"robot": "mock"}, {}, "--server is required"),
        ("{not json", {}, "invalid JSON"),
        ('["robot", "mock"]', {}, "expected an object of settings"),
    ],
)
def test_a_bad_setting_is_a_usage_error_naming_it(tmp_path, content, env, msg):
    cfg = write(tmp_path, content)
    with pytest.raises(UsageError) as exc:
        load_options({}, env, str(cfg))
    assert msg in str(exc.value)
    assert (
        f"--config {cfg}" in str(exc.value) or "CSP_CLIENT_" in str(exc.value) or "required" in str(exc.value)
    )


def test_a_missing_or_bad_file_is_exit_2_with_one_line(tmp_path, capsys):
    for argv, msg in [
        (["--config", str(tmp_path / "none.json")], "none.json: no such file"),
        (["--config", str(write(tmp_path, "robot = [", "bad.toml"))], "invalid TOML"),
        (
            ["--config", str(write(tmp_path, {"robot": "mock", "server": "fake://", "max_lin_sped": 1}))],
            "max_lin_sped",
        ),
    ]:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and msg in err[0], err


def test_a_run_from_the_file_alone(tmp_path, capsys, monkeypatch):
    cfg = write(tmp_path, {"robot": "mock", "server": "fake://", "episodes": 2, "loop": {"max_steps": 5}})
    monkeypatch.setenv("CSP_CLIENT_SEED", "7")
    assert main(["--config", str(cfg), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 2 and [e["seed"] for e in summary["per_episode"]] == [7, 8]
