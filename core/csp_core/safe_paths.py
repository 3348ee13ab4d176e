"""Paths named by untrusted files, kept inside their folder.

A dataset's ``meta/info.json``, a bundle's ``manifest.json`` and similar files name other
files by a relative path. Read as given, ``../../home/me/.ssh/id_rsa``, ``/etc/passwd`` or a
symlink that points out of the folder would make the reader load (and a converter copy) a
file that is not part of the dataset. Every such name goes through :func:`resolve_inside`:
the one implementation of "this name, inside this root".

The rule is strict on purpose: a relative name, no ``..`` component at all (even one that
would come back inside), no NUL byte, and after following every symlink the real path is
still under the real root. Symlinks *within* the root (a dataset that links one video file
from another chunk) stay allowed.

The check runs when the name is resolved, not when the file is opened; a folder that is
rewritten by someone else between the two is outside what this guards (the threat is the
author of the files, not a concurrent process on the same machine).
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath

__all__ = ["UnsafePathError", "check_relative", "resolve_inside"]


class UnsafePathError(ValueError):
    """A path named by a file points outside the folder it must stay in."""


def check_relative(name: object, where: str) -> str:
    """``name`` as a string if it is a plain relative path without ``..``; else raise.

    Lexical only (no filesystem access), so manifests can be validated before the bundle
    directory is known; :func:`resolve_inside` adds the symlink check.
    """
    if not isinstance(name, str) or not name:
        raise UnsafePathError(f"{where}: must be a non-empty relative path, got {name!r}")
    if "\x00" in name:
        raise UnsafePathError(f"{where}: path {name!r} contains a NUL byte")
    posix = PurePosixPath(name.replace("\\", "/"))
    if posix.is_absolute() or Path(name).is_absolute():
        raise UnsafePathError(f"{where}: path {name!r} is absolute; it must be relative to its folder")
    if ".." in posix.parts:
        raise UnsafePathError(f"{where}: path {name!r} goes up with '..'; it must stay inside its folder")
    return name


def resolve_inside(root: str | os.PathLike[str], name: object, where: str) -> Path:
    """``root / name`` after checking it stays in ``root`` once symlinks are followed.

    Returns the path as ``root / name`` (not the resolved one, so messages show what the
    file named). The target need not exist: a missing file is the caller's error to word.
    """
    rel = check_relative(name, where)
    base = Path(root)
    real_root = base.resolve()
    path = base / rel
    try:
        real = path.resolve()
    except (OSError, RuntimeError) as exc:  # a symlink loop: RuntimeError on 3.11, OSError later
        raise UnsafePathError(f"{where}: path {rel!r} cannot be resolved ({exc})") from None
    if real != real_root and real_root not in real.parents:
        raise UnsafePathError(
            f"{where}: path {rel!r} resolves to {real}, outside {real_root} (a symlink out of the folder)"
        )
    return path
