"""Settings from nested dataclasses: one source of defaults and help for flags, environment and files.

Why: a command's options used to be declared twice, once as argparse flags (with their own
defaults and help) and once as dataclasses, and then copied field by field from the flat
parse result into the nested configs (the client's ``_options`` was 106 lines of that, and
two defaults had already drifted apart). Here the dataclasses are the only declaration:

* a **leaf** is a field declared with :func:`option` (default, help, and optionally the
  flag's name when it differs from the field's, metavar, choices, bounds, a parse hook, a
  unit scale, its help group; ``cli=False`` for a setting with no flag). A plain field is
  not a setting and keeps its default;
* a **section** is a field whose type is another such dataclass
  (``field(default_factory=X)``, optionally with :func:`section_title` as its metadata); it
  nests the config, not the command line. Flags stay flat: ``Options.safety.max_lin_speed``
  is ``--max-lin-speed``, so every leaf's name (its ``dest``) must be unique in the tree;
* :func:`add_arguments` builds the argparse flags (one argument group per section or per
  ``group=``), and :func:`from_args` builds the nested instance back from the parse result.

Flags are parsed with argparse's ``default=SUPPRESS``, so :func:`from_args` knows which
flags were *given*; what was not given comes from the optional **layers** (mappings of leaf
name -> value, highest precedence first), then from the dataclass default. Two layer
builders cover the usual sources: :func:`env_layer` (``PREFIX_<NAME>`` variables) and
:func:`file_layer` (a JSON/TOML object with flat leaf names, or nested by section). So the
server's "flags > environment > file > defaults" is::

    args = parser.parse_args(argv)
    cfg = from_args(ServerConfig, args, layers=[env_layer(ServerConfig, os.environ, "CSP_SERVER_"),
                                                file_layer(ServerConfig, json.load(f), "--config f")])

A leaf's name in the namespace, environment variables and files is its ``dest``: the
field name, or, when ``flag=`` renames it, the flag's name (a field ``link_timeout_s`` with
``flag="--link-timeout-ms"`` is ``link_timeout_ms``), or what ``dest=`` says. Values in every
source are in the flag's units (``--link-timeout-ms 500``, ``PREFIX_LINK_TIMEOUT_MS=500``,
``"link_timeout_ms": 500``) and go through the same conversion and checks as the flag;
``scale`` then converts to the field's unit (``scale=1e-3``: milliseconds on the command
line, seconds in the config). Errors are
:class:`csp_core.cli.UsageError` (exit 2) naming the flag, variable or file key; inside
argparse they are its own one-line usage errors.

Pure standard library; the robot client and the server both build their CLI on it.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import types
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import MISSING, dataclass
from typing import Any

from csp_core.cli import UsageError

__all__ = [
    "Leaf",
    "OptionSpec",
    "add_arguments",
    "env_layer",
    "file_layer",
    "flag_rows",
    "from_args",
    "leaves",
    "option",
    "option_meta",
    "read_file",
    "section_title",
]

_KEY = "csp_settings"
_SECTION = "csp_settings_section"


@dataclass(frozen=True)
class OptionSpec:
    """What :func:`option` records in a field's metadata."""

    help: str = ""
    flag: str | None = None  # "--name"; default: "--" + the field name with "-" for "_"
    dest: str | None = None  # the leaf's name in args, env and files; default: from the flag
    metavar: str | None = None
    choices: tuple[Any, ...] | None = None
    required: bool = False  # on the command line (the dataclass keeps its default for library use)
    parse: Callable[[str], Any] | None = None  # text -> value (ValueError = a usage error)
    scale: float | None = None  # field value = flag value * scale
    minimum: float | None = None  # inclusive
    above: float | None = None  # exclusive lower bound
    maximum: float | None = None  # inclusive
    group: str | None = None  # help group; default: the enclosing section's title
    cli: bool = True  # False: no flag (environment and files still set it)
    default_text: str | None = None  # how the default reads in the help ("" hides it)


def option_meta(help: str = "", **spec: Any) -> dict[str, Any]:
    """The metadata :func:`option` puts on its field, for ``dataclasses.field`` itself.

    For a mutable type (a list, another class) ruff's RUF009 flags any call but
    ``dataclasses.field`` as a default, so write
    ``listen: list[str] = field(default_factory=list, metadata=option_meta(help=...))``.
    """
    if spec.get("choices") is not None:
        spec["choices"] = tuple(spec["choices"])
    return {_KEY: OptionSpec(help=help, **spec)}


def option(
    default: Any = MISSING,
    *,
    help: str = "",
    default_factory: Callable[[], Any] | Any = MISSING,
    **spec: Any,
) -> Any:
    """A settings leaf: ``dataclasses.field`` with an :class:`OptionSpec` in its metadata.

    ``spec`` takes :class:`OptionSpec`'s fields: ``flag``, ``dest``, ``metavar``, ``choices``,
    ``required``, ``parse``, ``scale``, ``minimum``, ``above``, ``maximum``, ``group``,
    ``cli``, ``default_text``.
    """
    meta = option_meta(help, **spec)
    if default_factory is not MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def section_title(title: str) -> dict[str, Any]:
    """Metadata naming the help group of a section's leaves (those that do not name their own)::

    safety: SafetyLimits = field(default_factory=SafetyLimits, metadata=section_title("safety"))
    """
    return {_SECTION: title}


@dataclass(frozen=True)
class Leaf:
    """One leaf of a settings tree, with what it takes to parse and place it."""

    path: tuple[str, ...]  # field names from the root, e.g. ("safety", "max_lin_speed")
    spec: OptionSpec
    kind: type  # int, float, str, bool (after Optional is removed), or the parse hook's result
    repeat: bool  # list[...] field: a repeatable flag
    elem: type | None  # tuple[X, ...] element type for the comma-list default parser
    default: Any  # in the field's units (MISSING for a default_factory)
    group: str | None

    @property
    def name(self) -> str:
        return self.path[-1]

    @property
    def flag(self) -> str:
        return self.spec.flag or "--" + self.name.replace("_", "-")

    @property
    def dest(self) -> str:
        if self.spec.dest:
            return self.spec.dest
        if self.spec.flag:
            return self.spec.flag.lstrip("-").replace("-", "_")
        return self.name

    @property
    def metavar(self) -> str:
        """``metavar=``, else by kind: ``N`` (int), ``MS`` / ``S`` / ``X`` (float), the name (text)."""
        if self.spec.metavar:
            return self.spec.metavar
        if self.kind is int and self.spec.parse is None:
            return "N"
        if self.kind is float and self.spec.parse is None:
            return "MS" if self.dest.endswith("_ms") else "S" if self.dest.endswith("_s") else "X"
        return self.dest.upper()

    # --------------------------------------------------------------- conversion
    def convert(self, text: str) -> Any:
        """One flag value (text) -> the value in flag units, checked; ValueError on bad input."""
        if self.spec.parse is not None:
            value = self.spec.parse(text)
        elif self.elem is not None:
            value = tuple(_scalar(self.elem, t.strip()) for t in text.split(",") if t.strip())
        else:
            value = _scalar(self.kind, text)
        self.check(value)
        return value

    def check(self, value: Any) -> None:
        s = self.spec
        if value is None:
            return
        if s.choices is not None and value not in s.choices:
            raise ValueError(f"invalid choice {value!r} (choose from {', '.join(map(str, s.choices))})")
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if isinstance(value, float) and math.isnan(value):
                raise ValueError("must be a number, got nan")
            if s.minimum is not None and value < s.minimum:
                raise ValueError(f"must be >= {s.minimum:g}, got {value:g}")
            if s.above is not None and value <= s.above:
                raise ValueError(f"must be > {s.above:g}, got {value:g}")
            if s.maximum is not None and value > s.maximum:
                raise ValueError(f"must be <= {s.maximum:g}, got {value:g}")

    def to_field(self, value: Any) -> Any:
        """Flag units -> field units (``scale``)."""
        if self.spec.scale is None or value is None:
            return value
        if self.repeat:
            return [v * self.spec.scale for v in value]
        return value * self.spec.scale

    def coerce(self, raw: Any, source: str) -> Any:
        """A value from a layer (text from the environment, JSON/TOML from a file) -> field units."""
        try:
            if self.repeat:
                items = raw.split(",") if isinstance(raw, str) else list(raw)
                value: Any = [self._one(v) for v in items if not (isinstance(v, str) and not v.strip())]
            else:
                value = self._one(raw)
        except (TypeError, ValueError) as exc:
            raise UsageError(f"{source}: invalid value {raw!r} for {self.dest} ({exc})") from None
        return self.to_field(value)

    def _one(self, raw: Any) -> Any:
        if raw is None:
            return None
        if self.kind is bool and not self.spec.parse:
            if isinstance(raw, bool):
                return raw
            word = str(raw).strip().lower()
            if word in ("1", "true", "yes", "on"):
                return True
            if word in ("0", "false", "no", "off", ""):
                return False
            raise ValueError("expected true or false")
        if isinstance(raw, str):
            return self.convert(raw.strip())
        if isinstance(raw, (list, tuple)):
            return self.convert(",".join(str(v) for v in raw))
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise ValueError(f"expected {getattr(self.kind, '__name__', 'a value')}")
        if self.kind is float and self.spec.parse is None:
            value = float(raw)
            self.check(value)
            return value
        if self.kind is int and self.spec.parse is None and isinstance(raw, float) and not raw.is_integer():
            raise ValueError("expected an integer")
        return self.convert(str(int(raw)) if self.kind is int and self.spec.parse is None else str(raw))

    # ------------------------------------------------------------------ display
    def default_text(self) -> str:
        """The default in flag units, for help and docs ("" when there is nothing to say)."""
        if self.spec.default_text is not None:
            return self.spec.default_text
        d = self.default
        if d is MISSING or d is None or d is False or d == [] or d == ():
            return ""
        if self.spec.scale and isinstance(d, (int, float)) and not isinstance(d, bool):
            d = d / self.spec.scale
        if isinstance(d, float):
            return f"{d:g}"
        if isinstance(d, (list, tuple)):
            return ",".join(map(str, d))
        return str(d)


def _scalar(kind: type, text: str) -> Any:
    if kind is int:
        return int(text)
    if kind is float:
        return float(text)
    if kind is str:
        return text
    return kind(text)


# ---------------------------------------------------------------------- the tree
def _is_section(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _unwrap(tp: Any) -> tuple[Any, bool]:
    """``X | None`` -> (X, True); anything else -> (tp, False)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


@functools.cache
def leaves(cls: type) -> tuple[Leaf, ...]:
    """Every leaf of the settings tree rooted at ``cls``, in declaration order.

    Raises TypeError for a field that is neither a leaf nor a section, and for two leaves
    with the same name (flags are flat, so names must be unique in the whole tree).
    """
    out: list[Leaf] = []
    _collect(cls, (), None, out)
    seen: dict[str, Leaf] = {}
    for leaf in out:
        if leaf.dest in seen:
            raise TypeError(f"settings leaves {'.'.join(seen[leaf.dest].path)} and {'.'.join(leaf.path)} "
                            f"share the name {leaf.dest!r}")  # fmt: skip
        seen[leaf.dest] = leaf
    return tuple(out)


def _collect(cls: type, prefix: tuple[str, ...], group: str | None, out: list[Leaf]) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp, _ = _unwrap(hints[f.name])
        if _is_section(tp):
            title = f.metadata.get(_SECTION)
            _collect(tp, (*prefix, f.name), title if title is not None else group, out)
            continue
        spec = f.metadata.get(_KEY)
        if spec is None:
            continue  # a plain field is not a setting: it keeps its default
        origin = typing.get_origin(tp)
        repeat, elem, kind = False, None, tp
        if origin is list:
            repeat, kind = True, typing.get_args(tp)[0]
        elif origin is tuple:
            args = typing.get_args(tp)
            kind = tuple
            if len(args) == 2 and args[1] is Ellipsis and spec.parse is None:
                elem = args[0]
        default = f.default if f.default is not MISSING else MISSING
        if f.default_factory is not MISSING and spec.default_text is None:
            try:
                default = f.default_factory()
            except Exception:  # a factory that needs the environment: show nothing
                default = MISSING
        out.append(Leaf((*prefix, f.name), spec, kind, repeat, elem, default, spec.group or group))


# ------------------------------------------------------------------ the parser
def _argparse_type(leaf: Leaf) -> Callable[[str], Any]:
    def conv(text: str) -> Any:
        try:
            return leaf.convert(text)
        except argparse.ArgumentTypeError:
            raise
        except (TypeError, ValueError) as exc:
            raise argparse.ArgumentTypeError(str(exc) or f"invalid value {text!r}") from None

    conv.__name__ = leaf.dest
    return conv


def add_arguments(
    parser: argparse.ArgumentParser, cls: type, *, group_order: Sequence[str] = ()
) -> dict[str, Any]:
    """Add a flag for every leaf of ``cls`` (``cli=False`` ones excepted); returns the groups.

    Groups are created in ``group_order`` first, then as leaves name them; leaves without a
    group go on the parser itself. Every flag defaults to ``argparse.SUPPRESS``: only given
    flags appear in the namespace, which is how :func:`from_args` layers the other sources.
    """
    groups: dict[str, Any] = {}

    def group(title: str | None) -> Any:
        if title is None:
            return parser
        if title not in groups:
            groups[title] = parser.add_argument_group(title)
        return groups[title]

    for title in group_order:
        group(title)
    for leaf in leaves(cls):
        s = leaf.spec
        if not s.cli:
            continue
        text = "" if s.required else leaf.default_text()
        help_text = s.help + (f" (default {text})" if text and s.help else "")
        kw: dict[str, Any] = {"dest": leaf.dest, "default": argparse.SUPPRESS, "help": help_text}
        if leaf.kind is bool and s.parse is None:
            kw["action"] = argparse.BooleanOptionalAction if leaf.default is True else "store_true"
        else:
            kw["type"] = _argparse_type(leaf)
            if s.choices is None:
                kw["metavar"] = leaf.metavar
            if s.choices is not None:
                kw["choices"] = s.choices
            if leaf.repeat:
                kw["action"] = "append"
        if s.required:
            kw["required"] = True
        group(leaf.group).add_argument(leaf.flag, **kw)
    return groups


def from_args(
    cls: type, args: argparse.Namespace | Mapping[str, Any], *, layers: Iterable[Mapping[str, Any]] = ()
) -> Any:
    """The nested ``cls`` instance: given flags, else the first layer that has the leaf, else the default.

    ``args`` holds flag values in flag units (what :func:`add_arguments`' parser returns);
    ``layers`` hold values already in field units (what :func:`env_layer` and
    :func:`file_layer` return). Names in ``args`` that are not leaves are ignored.
    """
    given = dict(vars(args)) if isinstance(args, argparse.Namespace) else dict(args)
    layers = list(layers)
    values: dict[tuple[str, ...], Any] = {}
    for leaf in leaves(cls):
        if leaf.spec.cli and leaf.dest in given:
            values[leaf.path] = leaf.to_field(given[leaf.dest])
            continue
        for layer in layers:
            if leaf.dest in layer:
                values[leaf.path] = layer[leaf.dest]
                break
    return _build(cls, (), values)


def _build(cls: type, prefix: tuple[str, ...], values: dict[tuple[str, ...], Any]) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        path = (*prefix, f.name)
        tp = _unwrap(hints[f.name])[0]
        if _is_section(tp):
            kwargs[f.name] = _build(tp, path, values)
        elif path in values:
            kwargs[f.name] = values[path]
    return cls(**kwargs)


# -------------------------------------------------------------------- layers
def env_layer(cls: type, environ: Mapping[str, str], prefix: str) -> dict[str, Any]:
    """``PREFIX_<LEAF NAME>`` variables -> a layer (``CSP_SERVER_MAX_BATCH=8`` sets ``max_batch``)."""
    out: dict[str, Any] = {}
    for leaf in leaves(cls):
        key = prefix + leaf.dest.upper()
        if key in environ:
            out[leaf.dest] = leaf.coerce(environ[key], key)
    return out


def file_layer(cls: type, data: Mapping[str, Any], source: str) -> dict[str, Any]:
    """A settings object (from JSON or TOML) -> a layer; an unknown key is a usage error.

    Keys are leaf names (``-`` or ``_``), at the top level or nested under their section's
    field name (``{"safety": {"max_lin_speed": 0.1}}``).
    """
    by_dest = {leaf.dest: leaf for leaf in leaves(cls)}
    by_path = {leaf.path: leaf for leaf in leaves(cls)}
    sections = {leaf.path[:i] for leaf in leaves(cls) for i in range(1, len(leaf.path))}
    out: dict[str, Any] = {}

    def walk(obj: Mapping[str, Any], path: tuple[str, ...]) -> None:
        if not isinstance(obj, Mapping):
            raise UsageError(f"{source}: expected an object of settings")
        for k, v in obj.items():
            key = str(k).replace("-", "_")
            if (*path, key) in sections and isinstance(v, Mapping):
                walk(v, (*path, key))
                continue
            leaf = by_path.get((*path, key)) or (by_dest.get(key) if not path else None)
            if leaf is None:
                where = ".".join((*path, str(k)))
                raise UsageError(f"{source}: unknown setting {where!r}")
            out[leaf.dest] = leaf.coerce(v, f"{source} {leaf.dest}")

    walk(data, ())
    return out


def read_file(path: str, flag: str = "--config") -> dict[str, Any]:
    """A settings file (``.toml``: TOML, anything else: JSON) -> its object, for :func:`file_layer`;
    a usage error naming ``flag`` and the file when it is missing, unreadable or not an object."""
    import json
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{flag} {path}: no such file")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"{flag} {path}: cannot read it ({exc})") from None
    if p.suffix == ".toml":
        try:
            import tomllib
        except ImportError:  # pragma: no cover - Python 3.10
            raise UsageError(f"{flag} {path}: TOML settings files need Python >= 3.11; use JSON") from None
        try:
            data: Any = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise UsageError(f"{flag} {path}: invalid TOML ({exc})") from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UsageError(f"{flag} {path}: invalid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise UsageError(f"{flag} {path}: expected an object of settings, got {type(data).__name__}")
    return data


def flag_rows(cls: type) -> list[tuple[str, str, str]]:
    """``(flag with metavar, default, help)`` per flag, for the docs' tables."""
    rows = []
    for leaf in leaves(cls):
        if not leaf.spec.cli:
            continue
        flag = leaf.flag
        if leaf.spec.choices is not None:
            flag += " {" + ",".join(map(str, leaf.spec.choices)) + "}"
        elif not (leaf.kind is bool and leaf.spec.parse is None):
            flag += " " + leaf.metavar
        rows.append((flag, leaf.default_text() or ("required" if leaf.spec.required else ""), leaf.spec.help))
    return rows
