"""One CLI vocabulary across the eight console scripts (issue 25), checked on the real parsers.

Every command's ``build_parser()`` is imported and walked, sub-commands included:

* every command has ``--version`` (the package version) and every leaf ``--json``/``--debug``;
* a flag name means one kind of value everywhere (:data:`KINDS`: a count is a positive
  integer in every command, a list is a list...), and a flag used by two commands has the
  same kind in both unless :data:`SHARED_EXCEPTIONS` says why not;
* every ``--seed`` states its default in ``--help``;
* renamed flags keep their old spelling as a hidden alias that warns and names the new one;
* camera flags take camera names (``agentview``), ``--camera`` also the policy key;
* ``--json`` makes the last stdout line a JSON object (run for the commands that are cheap
  to run here; ``csp-train``, ``csp-export``, ``csp-eval`` and ``csp-server`` are run with
  ``--json`` by their own tests).

A kind is found by what the flag's converter does with sample values, not by its help text.
"""

from __future__ import annotations

import argparse
import importlib
import json
import re
import sys
from pathlib import Path

import pytest
import tomllib

from csp_core.cli import DeprecatedAlias

ROOT = Path(__file__).resolve().parents[1]

#: console script -> the module whose build_parser()/main() it runs (pyproject [project.scripts]).
COMMANDS = {
    "csp-sim": "csp_sim.cli",
    "csp-train": "csp_training.train_cli",
    "csp-export": "csp_training.export_cli",
    "csp-eval": "csp_training.eval_cli",
    "csp-server": "csp_server.cli",
    "csp-client": "csp_client.cli",
    "csp-data": "csp_data.cli",
    "csp-triton": "csp_server.triton.cli",
}

#: flag -> the kind of value it takes wherever it appears.
KINDS = {
    "--version": "switch",
    "--json": "switch",
    "--debug": "switch",
    "--quiet": "switch",
    "--episodes": "count",
    "--max-episodes": "count",
    "--workers": "count",
    "--instances": "count",
    "--limit": "count",
    "--image-size": "count",
    "--seed": "int",
    "--chunk": "int",
    "--steps": "int",
    "--threads": "int",
    "--episode-ids": "text",  # a comma list, parsed by the handler (csp_core.cli.parse_int_list)
    "--cameras": "list",
    "--camera": "list",
    "--format": "choice",
    "--rerun": "optional",
    "--out": "text",
    "--bundle": "text",
    "--config": "text",
    "--server": "text",
    "--token-file": "text",
    "--task": "text",
    "--variant": "text",
    "--instruction": "text",
    "--video": "text",
    "--timeout": "number",
    "--connect-timeout": "number",
}
#: Shared flags whose kinds differ on purpose.
SHARED_EXCEPTIONS = {
    # csp-sim truncate replays one dataset; spectrum and csp-train pool several
    "--dataset": "csp-sim truncate takes one file",
    # csp-server takes a comma list of onnxruntime providers; a Triton model is built for one
    "--providers": "csp-triton repo picks one of the same names",
}
#: samples the list-valued flags' converters must accept (a list of what the flag names)
LIST_SAMPLES = {"--cameras": "agentview,eye_in_hand", "--camera": "agentview=file:a.mp4"}


def _kind(flag: str, a: argparse.Action) -> str:
    if a.nargs == 0:
        return "switch"
    if a.nargs in ("+", "*") or isinstance(a, argparse._AppendAction):
        return "list"
    if a.nargs == "?":
        return "optional"
    if a.choices:
        return "choice"
    conv = a.type or str
    try:
        if type(conv("3")) is int:
            try:
                conv("0")
            except (ValueError, TypeError, argparse.ArgumentTypeError):
                return "count"
            return "int"
    except (ValueError, TypeError, argparse.ArgumentTypeError):
        pass
    try:
        if type(conv("1.5")) is float:
            return "number"
    except (ValueError, TypeError, argparse.ArgumentTypeError):
        pass
    try:
        if isinstance(conv(LIST_SAMPLES.get(flag, "0,1")), (list, tuple)):
            return "list"
    except (ValueError, TypeError, argparse.ArgumentTypeError):
        pass
    return "text"


def _fits(found: str, want: str) -> bool:
    return found == want or (want == "int" and found == "count")


def _leaves(name: str, p: argparse.ArgumentParser):
    """(name, parser, is_top) for the command and every sub-command."""
    subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield name, p
    for s in subs:
        for n, sp in s.choices.items():
            yield from _leaves(f"{name} {n}", sp)


def parsers() -> dict[str, argparse.ArgumentParser]:
    return {cmd: importlib.import_module(mod).build_parser() for cmd, mod in COMMANDS.items()}


def flag_table(ps: dict[str, argparse.ArgumentParser]):
    """[(command path, flag, action)] over every leaf parser (deprecated aliases apart)."""
    rows = []
    for cmd, p in ps.items():
        for name, leaf in _leaves(cmd, p):
            for a in leaf._actions:
                if isinstance(a, DeprecatedAlias):
                    continue
                rows += [(name, o, a) for o in a.option_strings if o.startswith("--")]
    return rows


@pytest.fixture(scope="module")
def all_parsers():
    return parsers()


def test_every_console_script_is_walked():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert {k: v.rsplit(":", 1)[0] for k, v in scripts.items()} == COMMANDS
    assert all(v.endswith(":main") for v in scripts.values())


def test_every_command_has_version(all_parsers, capsys):
    from csp_core.cli import version

    missing = [c for c, p in all_parsers.items() if "--version" not in p._option_string_actions]
    assert not missing, f"no --version: {missing}"
    for cmd, mod in COMMANDS.items():
        main = importlib.import_module(mod).main
        try:
            code = main(["--version"])
        except SystemExit as exc:  # the commands that parse outside csp_core.cli.dispatch
            code = exc.code
        assert code == 0, cmd
        assert capsys.readouterr().out.strip() == f"{cmd} {version()}"
    assert version() not in ("", "unknown")  # the installed distribution's


def test_every_leaf_has_json_and_debug(all_parsers):
    missing = [
        f"{name} {flag}"
        for cmd, p in all_parsers.items()
        for name, leaf in _leaves(cmd, p)
        for flag in ("--json", "--debug")
        if flag not in leaf._option_string_actions
    ]
    assert not missing


def test_a_flag_means_one_kind_of_value_everywhere(all_parsers):
    rows = flag_table(all_parsers)
    wrong = [
        f"{name} {flag}: {_kind(flag, a)}, the vocabulary says {KINDS[flag]}"
        for name, flag, a in rows
        if flag in KINDS and not _fits(_kind(flag, a), KINDS[flag])
    ]
    assert not wrong, wrong
    seen: dict[str, dict[str, str]] = {}
    for name, flag, a in rows:
        base = "int" if _kind(flag, a) == "count" else _kind(flag, a)
        seen.setdefault(flag, {})[name] = base
    mixed = {
        f: by
        for f, by in seen.items()
        if len(set(by.values())) > 1 and f not in KINDS and f not in SHARED_EXCEPTIONS
    }
    assert not mixed, mixed


def test_every_seed_states_its_default(all_parsers):
    seeds = [(name, a) for name, flag, a in flag_table(all_parsers) if flag == "--seed"]
    assert len(seeds) >= 3  # csp-sim record, csp-train, csp-eval, csp-client
    for name, a in seeds:
        said = re.search(r"\(default (-?\d+)", a.help or "")
        assert said, (name, a.help)
        # settings-built flags default to SUPPRESS in the parser: their default is the dataclass's
        real = a.default if a.default is not argparse.SUPPRESS else _settings_default(name, a.dest)
        assert int(said[1]) == real, (name, a.help, real)


def _settings_default(command: str, dest: str):
    from csp_client.options import ClientOptions
    from csp_core.settings import leaves

    assert command == "csp-client", command
    return next(leaf.default for leaf in leaves(ClientOptions) if leaf.dest == dest)


@pytest.mark.parametrize(
    "cmd,path,old,new",
    [
        ("csp-data", ["view"], "--episodes", "--episode-ids"),
        ("csp-data", ["convert"], "--to", "--format"),
        ("csp-triton", ["repo"], "--version", "--model-version"),
    ],
)
def test_renamed_flags_keep_their_old_spelling_with_a_warning(all_parsers, capsys, cmd, path, old, new):
    p = all_parsers[cmd]
    leaf = dict(_leaves(cmd, p))[" ".join([cmd, *path])]
    alias = leaf._option_string_actions[old]
    assert isinstance(alias, DeprecatedAlias) and alias.new == new and alias.help == argparse.SUPPRESS
    assert alias.dest == leaf._option_string_actions[new].dest
    value = {"--episodes": "0,2", "--to": "lerobot", "--version": "3"}[old]
    required = {"view": ["DATASET"], "convert": ["a", "b"], "repo": ["--bundle", "b", "--out", "o"]}[path[0]]
    args = p.parse_args([*path, *required, old, value])
    want = {"--version": 3}.get(old, value)
    assert getattr(args, alias.dest) == want
    err = capsys.readouterr().err
    assert f"warning: {old} is deprecated, use {new}" in err


def test_episodes_is_a_count_in_csp_data_view_too_and_refused_as_a_list(all_parsers, capsys):
    """The trap the rename closes: ``--episode-ids`` is the list; ``--episodes`` alone is only
    the deprecated alias (it is never a count there), and a count elsewhere refuses a list."""
    with pytest.raises(SystemExit) as exc:
        all_parsers["csp-eval"].parse_args(["--bundle", "b", "--task", "t", "--episodes", "0,2"])
    assert exc.value.code == 2
    assert "positive integer" in capsys.readouterr().err


def test_cameras_take_camera_names_and_say_which_for_a_policy_key(all_parsers, capsys):
    sim = all_parsers["csp-sim"]
    args = sim.parse_args(["record", "--task", "t", "--out", "x.hdf5", "--cameras", "agentview,eye_in_hand"])
    assert args.cameras == ("agentview", "eye_in_hand")
    for p, argv in [
        (sim, ["record", "--task", "t", "--out", "x.hdf5", "--cameras", "agentview_image"]),
        (
            all_parsers["csp-client"],
            ["--robot", "sim", "--server", "fake://", "--cameras", "agentview_image"],
        ),
    ]:
        with pytest.raises(SystemExit) as exc:
            p.parse_args(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "that is the policy key" in err and "write agentview" in err


def test_camera_takes_the_camera_name_or_the_policy_key_for_the_same_camera(all_parsers):
    from csp_client.cli import _options

    client = all_parsers["csp-client"]
    by_name = _options(
        client.parse_args(["--robot", "mock", "--server", "fake://", "--camera", "agentview=uvc:0"]), {}
    )
    by_key = _options(
        client.parse_args(["--robot", "mock", "--server", "fake://", "--camera", "agentview_image=uvc:0"]), {}
    )
    assert by_name.camera == by_key.camera == ["agentview_image=uvc:0"]
    other = _options(
        client.parse_args(["--robot", "mock", "--server", "fake://", "--camera", "wrist_rgb=uvc:1"]), {}
    )
    assert other.camera == ["wrist_rgb=uvc:1"]  # a key the sim does not know is the policy's own


def test_the_camera_tables_agree():
    from csp_core.camera_names import CAMERA_KEYS

    pytest.importorskip("mujoco")
    from csp_sim.cameras import CAMERA_NAMES, OBS_KEYS

    assert CAMERA_KEYS == OBS_KEYS and tuple(CAMERA_KEYS) == CAMERA_NAMES


# --------------------------------------------------------------- --json: the last line
def _last_json(out: str) -> dict:
    last = out.strip().splitlines()[-1]
    obj = json.loads(last)
    assert isinstance(obj, dict)
    return obj


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    sys.path.insert(0, str(ROOT / "tests"))
    from support.demo_data import write_hdf5

    return write_hdf5(tmp_path_factory.mktemp("vocab") / "d.hdf5", episodes=2, t=6, size=16)


@pytest.fixture(scope="module")
def small_bundle(tmp_path_factory):
    pytest.importorskip("onnx")
    from support.bundles import build_bundle

    d = tmp_path_factory.mktemp("vocab_b") / "b"
    build_bundle(d)
    return d


@pytest.mark.parametrize("where", ["after", "before"])
def test_json_is_the_last_stdout_line_wherever_it_is_given(
    where, small_dataset, small_bundle, tmp_path, capsys
):
    """``--json`` after the sub-command or before it (``csp-triton --json repo`` ignored it)."""
    from csp_data.cli import main as data
    from csp_server.triton.cli import main as triton
    from csp_sim.cli import main as sim

    def argv(sub: list[str], rest: list[str]) -> list[str]:
        return [*sub, *rest, "--json"] if where == "after" else ["--json", *sub, *rest]

    runs = [
        (data, argv(["info"], [str(small_dataset)]), "episodes"),
        (triton, argv(["repo"], ["--bundle", str(small_bundle), "--out", str(tmp_path / "repo")]), "models"),
    ]
    if importlib.util.find_spec("mujoco") is not None:
        runs.append((sim, argv(["tasks"], []), "tasks"))
    for main, args, key in runs:
        assert main(args) == 0, args
        assert key in _last_json(capsys.readouterr().out), args


def test_csp_client_json_is_the_last_stdout_line(capsys):
    from csp_client.cli import main

    assert main(["--robot", "mock", "--server", "fake://", "--max-steps", "5", "--json"]) == 0
    assert "episodes" in _last_json(capsys.readouterr().out)
