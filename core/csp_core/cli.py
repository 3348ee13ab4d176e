"""What every console script shares (docs/interfaces.md §2).

* exit 0 on success, 2 on usage errors, 1 on runtime errors;
* errors are one line ``error: ...`` on stderr, a traceback only with ``--debug``;
* with ``--json`` the last line on stdout is one JSON object; progress goes to stderr;
* ``--version`` prints the package's version (the installed distribution's, one for all eight
  commands) and exits 0.

Commands build an :class:`argparse.ArgumentParser` with :func:`add_common_flags`, and hand
their handler to :func:`run`, which owns the error policy so no command re-implements it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import traceback
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

__all__ = [
    "DISTRIBUTION",
    "CliError",
    "DeprecatedAlias",
    "UsageError",
    "add_common_flags",
    "deprecated_alias",
    "dispatch",
    "emit",
    "parse_int_list",
    "parser",
    "positive_int",
    "progress",
    "run",
    "version",
]

#: The distribution every console script belongs to (pyproject.toml ``[project] name``).
DISTRIBUTION = "causal-spectral-policy"


class CliError(Exception):
    """A runtime failure the user can act on (exit 1)."""

    exit_code = 1


class UsageError(CliError):
    """Bad flags or arguments (exit 2)."""

    exit_code = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(2, f"error: {message}\n")


def version() -> str:
    """The installed package's version (``importlib.metadata``); ``unknown`` when run from a
    source tree that was never installed."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version(DISTRIBUTION)
    except PackageNotFoundError:
        return "unknown"


def parser(prog: str, description: str) -> argparse.ArgumentParser:
    """An ArgumentParser whose usage errors print one ``error:`` line and exit 2, with
    ``--version`` (every command has it: the CLI vocabulary, tests/test_cli_vocabulary.py)."""
    p = _Parser(prog=prog, description=description)
    p.add_argument(
        "--version", action="version", version=f"{prog} {version()}", help="print the version and exit"
    )
    return p


def add_common_flags(p: argparse.ArgumentParser, *, inherited: bool = False) -> None:
    """``--json`` and ``--debug``. ``inherited=True`` on a sub-command whose parent parser has
    them too: argparse copies a sub-parser's defaults over the parent's values, so there the
    flags default to SUPPRESS and ``csp-triton --json repo`` keeps its ``--json``."""
    default: Any = argparse.SUPPRESS if inherited else False
    p.add_argument(
        "--json", action="store_true", default=default, help="print a JSON summary as the last line on stdout"
    )
    p.add_argument("--debug", action="store_true", default=default, help="show tracebacks on errors")


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def emit(summary: dict[str, Any], as_json: bool, human: str | None = None) -> None:
    """Print the run's summary: a JSON line with ``--json``, else the human text."""
    if as_json:
        print(json.dumps(_jsonable(summary), allow_nan=False), flush=True)
    elif human is not None:
        print(human, flush=True)


def progress(iterable: Any = None, *, total: int | None = None, desc: str = "", enable: bool = True) -> Any:
    """A tqdm bar on stderr (falls back to the plain iterable without tqdm)."""
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is in every extra that has long jobs
        return iterable
    return tqdm(
        iterable, total=total, desc=desc, file=sys.stderr, disable=not enable, leave=False, dynamic_ncols=True
    )


def positive_int(text: str) -> int:
    """An argparse ``type`` for counts (``--episodes``, ``--workers``...): 1 or more, else a usage error."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


class DeprecatedAlias(argparse.Action):
    """A renamed flag's old spelling: still accepted (same value, same destination), with one
    ``warning:`` line naming the new spelling; hidden from ``--help``."""

    def __init__(self, option_strings: Sequence[str], dest: str, *, new: str, **kwargs: Any) -> None:
        self.new = new
        super().__init__(option_strings, dest, **kwargs)

    def __call__(
        self, parser: Any, namespace: argparse.Namespace, values: Any, option_string: Any = None
    ) -> None:
        print(f"warning: {option_string} is deprecated, use {self.new} (same value)", file=sys.stderr)
        setattr(namespace, self.dest, values)


def deprecated_alias(p: Any, old: str, new: argparse.Action) -> argparse.Action:
    """Add ``old`` to ``p`` (a parser or a group) as a :class:`DeprecatedAlias` of ``new``:
    the value is converted and checked exactly as ``new``'s."""
    return p.add_argument(
        old, action=DeprecatedAlias, new=new.option_strings[-1], dest=new.dest, type=new.type,
        nargs=new.nargs, choices=new.choices, metavar=new.metavar, default=argparse.SUPPRESS,
        help=argparse.SUPPRESS,
    )  # fmt: skip


def parse_int_list(text: str, name: str) -> list[int]:
    """``"0,2,4"`` -> ``[0, 2, 4]``; a UsageError naming the flag otherwise."""
    try:
        values = [int(x) for x in text.split(",") if x.strip() != ""]
    except ValueError:
        raise UsageError(f"{name} must be a comma-separated list of integers, got {text!r}") from None
    if not values:
        raise UsageError(f"{name} is empty")
    return values


def run(handler: Callable[[argparse.Namespace], int | None], args: argparse.Namespace) -> int:
    """Call ``handler(args)`` under the shared error policy; returns the exit code."""
    try:
        code = handler(args)
        return 0 if code is None else int(code)
    except CliError as exc:
        if getattr(args, "debug", False):
            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if getattr(args, "debug", False):
            traceback.print_exc()
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"error: {msg}", file=sys.stderr)
        return 1


def dispatch(p: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    """Parse ``argv`` and run the sub-command stored in ``args.handler``."""
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:  # usage error (2) or --help (0): return instead of exiting
        return int(exc.code or 0)
    handler = getattr(args, "handler", None)
    if handler is None:
        p.print_help(sys.stderr)
        return 2
    return run(handler, args)
