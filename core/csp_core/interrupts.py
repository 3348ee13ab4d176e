"""SIGTERM handled like Ctrl-C, so long jobs keep their work on either.

``kill PID``, ``docker stop``, a batch scheduler's time limit and ``timeout`` all send
SIGTERM, whose default action ends the process on the spot: a recording loses its finished
episodes, a training run the steps since its last checkpoint. Inside
:func:`terminate_as_interrupt` SIGTERM raises :class:`KeyboardInterrupt` in the main thread
instead, so the one ``except KeyboardInterrupt`` path that saves work serves both signals.

A loop whose step must not be cut in half (an optimiser step: a checkpoint of half-updated
weights would not resume exactly) uses :class:`StopSignals` instead: the first SIGINT or
SIGTERM only sets :attr:`StopSignals.requested`, checked between steps; a second one
raises at once, for a loop that no longer answers.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["StopSignals", "ignore_interrupts", "terminate_as_interrupt"]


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


class StopSignals:
    """SIGINT and SIGTERM ask the loop to stop at its next step boundary (see the module doc)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, notice: str | None = None) -> None:
        """``notice`` is printed to stderr on the first signal (what will happen, and that a
        second signal quits at once)."""
        self.requested: str | None = None
        self.notice = notice
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.requested is not None:
            raise KeyboardInterrupt(f"second signal {signal.Signals(signum).name}")
        self.requested = signal.Signals(signum).name
        if self.notice:
            print(f"{self.requested}: {self.notice}", file=sys.stderr, flush=True)

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)  # type: ignore[arg-type]
        self._previous.clear()


def ignore_interrupts() -> None:
    """For worker processes: Ctrl-C (sent to the whole process group) is the parent's to
    handle; SIGTERM keeps its default so the parent can still end the worker."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
