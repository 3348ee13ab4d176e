"""csp_core.settings (flags, environment and files from nested dataclasses) and the client's options on it."""

import argparse
import dataclasses
from dataclasses import dataclass, field

import pytest

from csp_core import settings
from csp_core.cli import UsageError, dispatch, parser
from csp_core.settings import option, option_meta, section_title


def _even(text: str) -> int:
    v = int(text)
    if v % 2:
        raise ValueError(f"must be even, got {v}")
    return v


@dataclass
class Inner:
    timeout_s: float = option(1.0, flag="--timeout-ms", scale=1e-3, minimum=0, help="timeout")
    pairs: int = option(2, parse=_even, help="an even number")


@dataclass
class Root:
    name: str = option("x", choices=("x", "y"), help="which")
    count: int = option(3, minimum=1, help="how many")
    verbose: bool = option(False, help="talk")
    listen: list[str] = field(default_factory=lambda: ["a"], metadata=option_meta(help="repeatable"))
    hidden: float = option(0.5, cli=False, help="only from the environment or a file")
    inner: Inner = field(default_factory=Inner, metadata=section_title("inner things"))
    plain: int = 7  # not a setting


def _parse(argv, layers=()):
    p = argparse.ArgumentParser(exit_on_error=False)
    settings.add_arguments(p, Root)
    return settings.from_args(Root, p.parse_args(argv), layers=layers)


def test_defaults_come_from_the_dataclasses_and_flags_fill_nested_fields():
    assert _parse([]) == Root()
    r = _parse(["--name", "y", "--count", "5", "--verbose", "--timeout-ms", "250", "--pairs", "4",
                "--listen", "p", "--listen", "q"])  # fmt: skip
    assert (r.name, r.count, r.verbose, r.listen) == ("y", 5, True, ["p", "q"])
    assert r.inner == Inner(timeout_s=0.25, pairs=4)  # ms on the command line, seconds in the config
    assert r.plain == 7 and r.hidden == 0.5
    p = argparse.ArgumentParser()
    settings.add_arguments(p, Root)
    assert "--hidden" not in p.format_help() and "--plain" not in p.format_help()
    assert "inner things" in p.format_help() and "(default 1000)" in p.format_help()


def test_bad_values_are_one_line_usage_errors_naming_the_flag(capsys):
    def handler(args):
        return 0

    for argv, msg in [
        (["--count", "0"], "argument --count: must be >= 1, got 0"),
        (["--pairs", "3"], "argument --pairs: must be even, got 3"),
        (["--timeout-ms", "-1"], "argument --timeout-ms: must be >= 0"),
        (["--name", "z"], "invalid choice"),
        (["--count", "many"], "argument --count: invalid literal"),
    ]:
        p = parser("t", "t")
        settings.add_arguments(p, Root)
        p.set_defaults(handler=handler)
        assert dispatch(p, argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("error: ") and msg in err[-1], err


def test_layers_flags_then_environment_then_file_then_defaults():
    env = settings.env_layer(
        Root, {"T_COUNT": "9", "T_TIMEOUT_MS": "40", "T_HIDDEN": "0.1", "OTHER": "1"}, "T_"
    )
    assert env == {"count": 9, "timeout_ms": pytest.approx(0.04), "hidden": 0.1}
    file = settings.file_layer(
        Root,
        {"count": 4, "name": "y", "inner": {"pairs": 6}, "listen": ["u", "v"], "verbose": "yes"},
        "f.json",
    )
    r = _parse(["--count", "2"], layers=[env, file])
    assert r.count == 2  # the flag wins
    assert r.inner.timeout_s == pytest.approx(0.04) and r.hidden == 0.1  # then the environment
    assert (r.name, r.inner.pairs, r.listen, r.verbose) == ("y", 6, ["u", "v"], True)  # then the file
    assert settings.file_layer(Root, {"timeout-ms": 5}, "f")["timeout_ms"] == pytest.approx(0.005)
    with pytest.raises(UsageError, match="unknown setting 'nope'"):
        settings.file_layer(Root, {"nope": 1}, "f.json")
    with pytest.raises(UsageError, match=r"unknown setting 'inner\.count'"):
        settings.file_layer(Root, {"inner": {"count": 1}}, "f.json")
    with pytest.raises(UsageError, match=r"T_PAIRS: invalid value '5'.*must be even"):
        settings.env_layer(Root, {"T_PAIRS": "5"}, "T_")
    with pytest.raises(UsageError, match="f count"):
        settings.file_layer(Root, {"count": 1.5}, "f")
    with pytest.raises(UsageError, match="f verbose"):
        settings.file_layer(Root, {"verbose": "maybe"}, "f")


def test_leaf_names_must_be_unique_across_sections():
    @dataclass
    class A:
        count: int = option(1, help="a")

    @dataclass
    class B:
        count: int = option(1, help="b")
        a: A = field(default_factory=A)

    with pytest.raises(TypeError, match="share the name 'count'"):
        settings.leaves(B)
    assert [leaf.dest for leaf in settings.leaves(Root)][-2:] == ["timeout_ms", "pairs"]
    rows = dict((f, (d, h)) for f, d, h in settings.flag_rows(Root))
    assert rows["--timeout-ms MS"] == ("1000", "timeout") and rows["--name {x,y}"] == ("x", "which")


# ----------------------------------------------------------------- the client's options
def test_client_flags_build_the_nested_options_without_copying():
    from csp_client.cli import _options, build_parser
    from csp_client.options import ClientOptions, FaultOptions, SafetyLimits
    from csp_client.safety import SafetyConfig

    args = build_parser().parse_args(["--robot", "mock", "--server", "fake://"])
    opts = _options(args)
    defaults = ClientOptions(robot="mock", server="fake://", session_id=opts.session_id)
    assert opts == defaults  # no flag given: exactly the dataclass defaults
    assert opts.safety.to_config() == SafetyConfig()  # one set of defaults for the filter too
    argv = ["--robot", "panda", "--server", "grpc://a:1,grpc://b:2", "--max-steps", "30", "--link-timeout-ms",
            "400", "--watchdog-ms", "100", "--max-lin-speed", "0.1", "--workspace", "0,0,0,1,1,1",
            "--inject-latency-ms", "20", "--threshold", "4", "--home", "0,-0.785,0,-2.356,0,1.571,0.785",
            "--max-stop-distance", "0.05", "--dynamics-factor", "0.3", "--zenoh-prefix", "fleet/a",
            "--first-chunk-timeout", "2"]  # fmt: skip
    opts = _options(build_parser().parse_args(argv))
    assert opts.servers == ["grpc://a:1", "grpc://b:2"]
    assert (opts.loop.max_steps, opts.loop.link_timeout_s, opts.loop.threshold) == (30, 0.4, 4)
    assert opts.loop.first_chunk_timeout_s == 2.0
    assert opts.safety == SafetyLimits(max_lin_speed=0.1, workspace=((0, 0, 0), (1, 1, 1)), watchdog_s=0.1)
    assert opts.faults == FaultOptions(latency_s=0.02)
    assert (opts.home_q, opts.max_stop_distance, opts.dynamics_factor) == (
        (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785),
        0.05,
        0.3,
    )
    assert opts.zenoh_prefix == "fleet/a"
    cfg = opts.safety.to_config(((0.2, 0.2, 0.2), (0.4, 0.4, 0.4)))
    assert cfg.workspace_low == (0, 0, 0)  # the flag's box, not the robot's
    none = _options(
        build_parser().parse_args(["--robot", "mock", "--server", "fake://", "--workspace", "none"])
    )
    assert none.safety.to_config(((0.2, 0.2, 0.2), (0.4, 0.4, 0.4))).workspace_low is None


def test_client_usage_errors(capsys, tmp_path):
    from csp_client.cli import main

    for argv, msg in [
        (["--server", "grpc://a:1,fake://"], "fake:// cannot be part of a list"),
        (["--server", "grpc://a:1,grpc://b"], "'grpc://b'"),
        (["--server", "fake://", "--token-file", str(tmp_path / "missing")], "--token-file"),
        (["--server", "fake://", "--home", "1,2"], "7 comma-separated"),
        (["--server", "fake://", "--max-stop-distance", "0"], "--max-stop-distance: must be > 0"),
        (["--server", "fake://", "--record", str(tmp_path / "no" / "r.hdf5")], "does not exist"),
    ]:
        assert main(["--robot", "mock", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("error:") and msg in err[-1], err


def test_dynamics_factor_help_and_max_stop_distance_reach_the_panda(monkeypatch):
    from csp_client.cli import _options, build_parser
    from csp_client.policies import fake_spec
    from csp_client.runner import build_robot

    text = " ".join(build_parser().format_help().split())
    assert "acceleration and jerk limits (and of the homing speed) on both backends" in text
    assert "does not scale the speed" in text
    spec = fake_spec(16, 20.0)
    speeds = []
    for d in ("0.02", "0.05"):
        argv = [
            "--robot",
            "panda",
            "--server",
            "fake://",
            "--panda-backend",
            "fake",
            "--max-stop-distance",
            d,
        ]
        robot = build_robot(_options(build_parser().parse_args(argv)), spec)
        speeds.append(robot.max_lin_speed)
    assert 0 < speeds[0] < speeds[1] < 1.0  # a longer allowed stop lets the arm go faster


def test_options_are_plain_dataclasses_for_library_users():
    from csp_client.options import ClientOptions

    opts = ClientOptions(robot="sim", server="fake://", task="reach", episodes=2, video="v.mp4")
    opts.validate()
    assert opts.video == "v_{episode}.mp4"
    with pytest.raises(ValueError, match="needs --task"):
        dataclasses.replace(opts, task=None).validate()


def test_settings_needs_only_the_standard_library():
    import subprocess
    import sys

    code = (
        "import sys\nimport csp_core.settings\n"
        "print([m for m in sys.modules if m.split('.')[0] in ('numpy', 'grpc', 'zenoh')])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"
