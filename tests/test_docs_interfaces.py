"""docs/interfaces.md against the real parsers (issue 25: "docs that are true").

What is checked, on the text as written:

* §2 lists every console script of pyproject.toml (the count in words, and a ``### `csp-x```
  section each);
* every flag the document attributes to a command exists in that command's parser:
  - in a ``### `csp-x [sub]``` section of §2, every backticked ``--flag`` (table rows of
    ``csp-triton``/``csp-data`` name their sub-command first: the flags of that row belong to it);
  - anywhere, a backticked span that starts with a console script (``csp-eval --rerun ADDR``)
    names that command (and sub-command) and its flags;
  - a bare backticked ``--flag`` outside those sections must be a flag of some command;
* a sub-command row whose synopsis has a positional placeholder (``serve REPO``) belongs to a
  sub-command that takes a positional argument (``--repo REPO`` otherwise).

Flags of other programs (``docker compose --profile``, ``zenohd``, ``grpcurl``, ``pip``...) are
in spans that start with that program and are not checked; the few bare ones are listed in
:data:`OTHER_PROGRAMS_FLAGS`.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import pytest

from csp_core.cli import DeprecatedAlias

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_cli_vocabulary import COMMANDS, parsers

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "interfaces.md"

#: Bare flags in the document that belong to programs other than the eight commands.
OTHER_PROGRAMS_FLAGS = {
    "--nproc_per_node",  # torchrun
    "--no-multicast-scouting",  # zenohd
    "--profile",  # docker compose
    "--build",  # docker compose
    "--extra-index-url",  # pip
    "--index-url",  # pip
    "--no-gpu-image",  # tools/docker_test.py (make docker-test's DOCKER_TEST_ARGS)
    "--no-triton",
    "--keep",
    "--remove-base",
}
WORDS = {6: "Six", 7: "Seven", 8: "Eight", 9: "Nine"}
_SPAN = re.compile(r"`([^`\n]+)`")
_FLAG = re.compile(r"(?<![\w-])(--[a-z0-9]+(?:-[a-z0-9]+)*(?:-\*)?)")


def _subcommands(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


def _flags(p: argparse.ArgumentParser) -> set[str]:
    """The flags a document may name: deprecated spellings are not among them."""
    return {
        o
        for a in p._actions
        if not isinstance(a, DeprecatedAlias)
        for o in a.option_strings
        if o.startswith("--")
    }


def _positionals(p: argparse.ArgumentParser) -> int:
    return sum(
        1 for a in p._actions if not a.option_strings and not isinstance(a, argparse._SubParsersAction)
    )


class Parsers:
    def __init__(self) -> None:
        self.top = parsers()

    def leaf(self, cmd: str, sub: str | None) -> argparse.ArgumentParser | None:
        p = self.top[cmd]
        subs = _subcommands(p)
        if sub is None:
            return p
        return subs.get(sub)

    def has(self, cmd: str, sub: str | None, flag: str) -> bool:
        """``flag`` is one of the command's (sub-command's) flags; ``--zenoh-*``: a prefix of one."""
        p = self.top[cmd]
        subs = _subcommands(p)
        leaves = [p] + ([subs[sub]] if sub in subs else [] if sub is not None else list(subs.values()))
        have = set().union(*(_flags(x) for x in leaves))
        if flag.endswith("-*"):
            return any(f.startswith(flag[:-1]) for f in have)
        return flag in have

    def anywhere(self, flag: str) -> bool:
        return any(self.has(c, None, flag) for c in self.top)


def problems(text: str, ps: Parsers) -> list[str]:
    """Every mismatch between ``text`` (interfaces.md) and the parsers, as readable lines."""
    out: list[str] = []
    sec2 = text.split("\n## 2.", 1)[1].split("\n## 3.", 1)[0]
    n = len(COMMANDS)
    if f"{WORDS.get(n, n)} console scripts" not in sec2:
        out.append(f"§2 does not say '{WORDS.get(n, n)} console scripts'")
    for cmd in COMMANDS:
        if not re.search(rf"^### `{cmd}( |`)", sec2, re.M):
            out.append(f"§2 has no section for {cmd}")
        if f"`{cmd}`" not in sec2.split("\n### ", 1)[0]:
            out.append(f"§2's list of console scripts does not name {cmd}")
    section: tuple[str, str | None] | None = None  # the §2 command section we are in
    context: list[tuple[str, str | None]] = []  # the commands named in this paragraph
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.startswith(("|", "* ", "- ")):
            context = []  # a paragraph, a table row or a list item begins
        head = re.match(r"^#{2,4} (.*)", line)
        if head:
            m = re.match(r"^### `(csp-[a-z]+)(?: ([a-z-]+))?`", line)
            if m and m[1] in COMMANDS:
                section = (m[1], m[2])
            elif line.startswith(("## ", "### ")):
                section = None
            continue
        row_sub = None
        if section is not None and line.startswith("| `") and _subcommands(ps.top[section[0]]):
            first = _SPAN.search(line)
            word = first[1].split()[0] if first else ""
            if word in _subcommands(ps.top[section[0]]):
                row_sub = word
                synopsis = [w.strip("[]") for w in first[1].replace("\\|", "|").split()[1:]]
                lone = [w for i, w in enumerate(synopsis) if not w.startswith("-")
                        and not (i and synopsis[i - 1].startswith("-"))]  # fmt: skip
                leaf = ps.leaf(section[0], word)
                if lone and leaf is not None and _positionals(leaf) == 0:
                    out.append(
                        f"line {lineno}: `{first[1]}`: {section[0]} {word} takes no positional {lone[0]}"
                    )
        for span in _SPAN.findall(line):
            span = span.replace("\\|", "|")
            words = span.split()
            if not words:
                continue
            if words[0] in COMMANDS:
                cmd = words[0]
                subs = _subcommands(ps.top[cmd])
                sub = words[1] if len(words) > 1 and words[1] in subs else None
                context.append((cmd, sub))
                for flag in _FLAG.findall(span):
                    if not ps.has(cmd, sub, flag):
                        out.append(f"line {lineno}: `{span}`: {cmd}{' ' + sub if sub else ''} has no {flag}")
                continue
            if not words[0].startswith("--") and not (row_sub and span.split()[0] == row_sub):
                continue  # another program's command line, a value, a name
            for flag in _FLAG.findall(span):
                if context or section is not None:
                    owners = context or [(section[0], row_sub or section[1])]
                    if not any(ps.has(cmd, sub, flag) for cmd, sub in owners):
                        names = " / ".join(f"{c}{' ' + s if s else ''}" for c, s in owners)
                        out.append(f"line {lineno}: `{span}`: {names} has no {flag}")
                elif flag not in OTHER_PROGRAMS_FLAGS and not ps.anywhere(flag):
                    out.append(f"line {lineno}: `{span}`: no command has {flag}")
    return out


@pytest.fixture(scope="module")
def ps() -> Parsers:
    return Parsers()


def test_interfaces_md_names_only_flags_the_commands_have(ps):
    found = problems(DOC.read_text(), ps)
    assert not found, "\n".join(found)


def test_the_checker_catches_what_it_is_for(ps):
    """The checker itself, on planted slips: a flag a command lacks, a flag in another
    command's section, a positional synopsis for a flag, a missing console script."""
    good = (
        "# Interfaces\n\n## 2. Console scripts\n\n"
        + "Eight console scripts: "
        + ", ".join(f"`{c}`" for c in COMMANDS)
        + ".\n\n"
        + "".join(f"### `{c}`\n\nText.\n\n" for c in COMMANDS)
        + "## 3. Files\n\nUse `csp-eval --rerun ADDR` and `--episodes N`.\n"
    )
    assert problems(good, ps) == []
    slips = {
        "`csp-eval --rerun ADDR`": "`csp-eval --no-such-flag`",
        "### `csp-eval`\n\nText.": "### `csp-eval`\n\n| `--format F` | x |",
        "`--episodes N`": "`--episodez N`",
        "Eight console scripts": "Six console scripts",
        "### `csp-triton`\n\nText.": "### `csp-triton`\n\n| `serve REPO` | x |",
        "### `csp-data`\n\nText.": "### `csp-data`\n\n| `view DATASET` | x | `--rerun ADDR`, `--compare` |",
        "`csp-client`, ": "",
    }
    for old, new in slips.items():
        assert old in good
        assert problems(good.replace(old, new), ps), new
