"""A recording's finished episodes, each one durable the moment it ends.

``csp-sim record`` used to hold every episode in an open HDF5 file that only became real at
the end: Ctrl-C, a crash or a full disk lost them all. Now each finished episode (kept or
failed: a resume must know how many were *attempted*) is written to its own file in
``<out>.journal/``, fsynced and renamed into place, so at any instant the journal holds
exactly the episodes that finished, never a torn one. The dataset ``out`` is then assembled
from the journal (:mod:`csp_sim.record`); the journal stays until the run has attempted every
episode, so an interrupted run continues with ``--resume`` from lossless copies.

Layout::

    <out>.journal/settings.json      the run's settings (a resume must match them)
    <out>.journal/ep_000000.npz      episode 0: arrays + ``meta`` (JSON), ...

The files are plain ``.npz`` (``np.load(allow_pickle=False)``), written with ordinary file
writes: a full disk is a clean ``OSError`` here, not an HDF5 library fault.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["EpisodeJournal", "JournalError", "RecordSettings", "journal_path"]

_EP_RE = re.compile(r"^ep_(\d{6})\.npz$")
_SETTINGS = "settings.json"


class JournalError(Exception):
    """The journal cannot be used as asked (a settings mismatch, a gap, a foreign file)."""


@dataclass(frozen=True)
class RecordSettings:
    """What makes episode ``i`` the same episode in a resumed run (``--episodes`` may grow)."""

    task: str
    variant: str
    noise: str
    seed: int
    cameras: tuple[str, ...]
    image_size: int
    format: str

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["cameras"] = list(self.cameras)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RecordSettings:
        try:
            return cls(
                task=str(d["task"]),
                variant=str(d["variant"]),
                noise=str(d["noise"]),
                seed=int(d["seed"]),
                cameras=tuple(str(c) for c in d["cameras"]),
                image_size=int(d["image_size"]),
                format=str(d["format"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise JournalError(f"unreadable settings ({exc})") from None

    def differences(self, other: RecordSettings) -> list[str]:
        """``--flag: journal X, now Y`` for every setting that differs."""
        out = []
        for name, mine in self.to_json().items():
            theirs = other.to_json()[name]
            if mine != theirs:
                flag = "--" + name.replace("_", "-")
                out.append(f"{flag}: journal {mine!r}, now {theirs!r}")
        return out


def journal_path(out: str | os.PathLike[str]) -> Path:
    p = Path(out)
    return p.with_name(p.name + ".journal")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class EpisodeJournal:
    """The journal next to ``out``; see the module doc."""

    def __init__(self, out: str | os.PathLike[str]) -> None:
        self.dir = journal_path(out)

    def exists(self) -> bool:
        return (self.dir / _SETTINGS).is_file()

    def start(self, settings: RecordSettings) -> None:
        """A new, empty journal for ``settings`` (an existing one is the caller's to refuse)."""
        if self.dir.exists():
            shutil.rmtree(self.dir)
        self.dir.mkdir()
        self._write_bytes(self.dir / _SETTINGS, json.dumps(settings.to_json(), indent=1).encode())

    def settings(self) -> RecordSettings:
        try:
            return RecordSettings.from_json(json.loads((self.dir / _SETTINGS).read_text()))
        except (OSError, ValueError) as exc:
            raise JournalError(f"{self.dir / _SETTINGS}: unreadable ({exc})") from None

    def indices(self) -> list[int]:
        """Episodes ``0 .. n-1`` in the journal; a gap means it was not written by this code."""
        found = sorted(int(m.group(1)) for p in self.dir.iterdir() if (m := _EP_RE.match(p.name)))
        if found != list(range(len(found))):
            missing = sorted(set(range(found[-1] + 1)) - set(found))[:5]
            raise JournalError(f"{self.dir}: episodes {missing} are missing (not a csp-sim journal?)")
        return found

    def _path(self, index: int) -> Path:
        return self.dir / f"ep_{index:06d}.npz"

    def _write_bytes(self, final: Path, data: bytes | None, arrays: dict[str, Any] | None = None) -> None:
        """Write to a temporary name, fsync, rename over ``final``, fsync the folder: the
        file is either absent or complete, whatever stops the process. A failed write
        (a full disk) removes its temporary file and raises the ``OSError``."""
        tmp = final.with_name(f".{final.name}.tmp")
        try:
            with open(tmp, "wb") as f:
                if arrays is not None:
                    np.savez_compressed(f, **arrays)
                else:
                    assert data is not None
                    f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        _fsync_dir(self.dir)

    def write(self, index: int, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
        """Episode ``index``: its arrays (``obs/<key>`` for observations) and JSON ``meta``."""
        payload = {**arrays, "meta": np.array(json.dumps(meta))}
        path = self._path(index)
        self._write_bytes(path, None, payload)
        return path

    def read(self, index: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        path = self._path(index)
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files if k != "meta"}
                meta = json.loads(str(z["meta"][()]))
        except (OSError, ValueError, KeyError) as exc:
            raise JournalError(f"{path}: unreadable ({exc})") from None
        return arrays, meta

    def meta(self, index: int) -> dict[str, Any]:
        """Episode ``index``'s metadata alone (an ``.npz`` member is read only when asked for)."""
        path = self._path(index)
        try:
            with np.load(path, allow_pickle=False) as z:
                return dict(json.loads(str(z["meta"][()])))
        except (OSError, ValueError, KeyError) as exc:
            raise JournalError(f"{path}: unreadable ({exc})") from None

    def clean_partial(self) -> None:
        """Remove everything but the settings and finished episodes (a failed assembly's
        temporary files, whatever their writer called them)."""
        if not self.dir.is_dir():
            return
        for p in self.dir.iterdir():
            if p.name == _SETTINGS or _EP_RE.match(p.name):
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
