"""One csp-train per ``--out``: two runs writing one checkpoint directory corrupt it silently.

The lock is ``OUT/train.lock``, held with ``flock`` for the life of the run. The kernel drops
an flock when its process dies however it dies, so a lock left by a crashed or killed run is
never in the way: the file stays (it only names the last holder's pid, for the message) and
the next run takes it over. The file is never deleted while held: deleting it would let a
second run lock a fresh inode beside the first.
"""

from __future__ import annotations

import fcntl
import os
import shutil
from pathlib import Path

__all__ = ["LOCK_FILE", "RunLock", "RunLockedError"]

LOCK_FILE = "train.lock"


class RunLockedError(RuntimeError):
    """Another live process holds the lock."""


class RunLock:
    """``with RunLock(out):`` creates ``out`` if needed and holds its lock (see the module doc)."""

    def __init__(self, out: str | os.PathLike[str]) -> None:
        self.out = Path(out)
        self.path = self.out / LOCK_FILE
        self._fd: int | None = None
        self._created = False

    def acquire(self) -> None:
        self._created = not self.out.exists()
        self.out.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise RunLockedError(
                f"{self.out} is in use by another csp-train (pid {holder}, lock {self.path}):"
                " wait for it to finish, or use another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd

    def release(self) -> None:
        """Drop the lock; a directory this run created and left empty goes too."""
        if self._fd is None:
            return
        if self._created and {p.name for p in self.out.iterdir()} == {LOCK_FILE}:
            shutil.rmtree(self.out, ignore_errors=True)
        os.close(self._fd)  # closing releases the flock
        self._fd = None

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
