"""SIGTERM handled like Ctrl-C, so long jobs keep their work on either.

``kill PID``, ``docker stop``, a batch scheduler's time limit and ``timeout`` all send
SIGTERM, whose default action ends the process on the spot: a recording loses its finished
episodes, a training run the steps since its last checkpoint. Inside
:func:`terminate_as_interrupt` SIGTERM raises :class:`KeyboardInterrupt` in the main thread
instead, so the one ``except KeyboardInterrupt`` path that saves work serves both signals.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["ignore_interrupts", "terminate_as_interrupt"]


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt while the block runs (main thread only; a no-op elsewhere)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def ignore_interrupts() -> None:
    """For worker processes: Ctrl-C (sent to the whole process group) is the parent's to
    handle; SIGTERM keeps its default so the parent can still end the worker."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
