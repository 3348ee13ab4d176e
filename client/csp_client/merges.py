"""How a newly arrived chunk is combined with the plan the robot is already executing.

Every merge sees the same aligned inputs, a :class:`Junction` prepared by the scheduler
(``a`` is the first tick not yet executed, ``s <= a`` the new chunk's start tick, ``p = a - s``
the number of its ticks already executed):

* ``prefix``       ``(p, A)``  the actions actually executed for ticks ``[s, a)``;
* ``head``         ``(p, A)``  the new chunk's own prediction for those ticks (or ``(0, A)``);
* ``old``          ``(n, A)``  the current plan for ticks ``[a, a + n)`` (``n`` may be 0);
* ``weights_old``  ``(n,)``    the plan's weight sums (the ensemble's state);
* ``new``          ``(m, A)``  the new chunk for ticks ``[a, a + m)``, ``n <= m``;

and writes the merged plan for ticks ``[a, a + m)`` into ``out`` ``(m, A)`` and its weight
sums into ``weights_out`` ``(m,)``. Four strategies:

``replace``    the new chunk wins outright: the freshest observation, but a step at the
               junction whenever old and new disagree.
``crossfade``  linear ramp from old to new over the overlap (or ``width`` ticks).
``ensemble``   ACT's temporal ensemble: every chunk that predicted a tick contributes with
               weight ``exp(-m * i)``, ``i = 0`` for the oldest (Zhao et al., 2023); the
               running weight sums live in the scheduler's ``weights`` array.
``spectral``   the crossfade's correction, shaped in coefficient space. Over the new
               chunk's own K-tick window (which starts with the executed prefix) the
               correction ``e = target - new`` is: ``executed - head`` on the executed
               prefix (what the new chunk would have had to predict to agree with what
               really happened), ``(old - new)`` faded out with a raised cosine over the
               overlap, and 0 after. Its DCT coefficients are weighted with a Gaussian
               roll-off ``w_k = g + (1 - g) exp(-k^2 / 2 split^2)`` and transformed back:
               the plan is ``new + smooth(e)``, so it starts where the executed actions
               left off, turns into the new chunk without a kink, and keeps the new
               chunk's own detail (nothing of ``new`` itself is filtered). Uses the one DCT
               in :mod:`csp_core.spectral`; non-DCT dims (the gripper) are replaced.

All are allocation-light (they run once per chunk, not per tick) and deterministic.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from csp_core.spectral import dct_basis

__all__ = [
    "MERGES",
    "CrossfadeMerge",
    "EnsembleMerge",
    "Junction",
    "Merge",
    "ReplaceMerge",
    "SpectralMerge",
    "make_merge",
]


@dataclass(slots=True)
class Junction:
    """Where a new chunk meets the plan: a merge's aligned inputs and the buffers it writes.

    Views into the scheduler's preallocated arrays (one small object per chunk, none per tick).
    """

    prefix: np.ndarray
    head: np.ndarray
    old: np.ndarray
    weights_old: np.ndarray
    new: np.ndarray
    out: np.ndarray
    weights_out: np.ndarray


class Merge(abc.ABC):
    """Base class; see the module doc for the meaning of a :class:`Junction`'s arrays."""

    name = "merge"

    @abc.abstractmethod
    def merge(self, j: Junction) -> None:
        """Write the merged plan into ``j.out`` and its weight sums into ``j.weights_out``."""

    def describe(self) -> str:
        return self.name


class ReplaceMerge(Merge):
    name = "replace"

    def merge(self, j: Junction) -> None:
        j.out[:] = j.new
        j.weights_out[:] = 1.0


class CrossfadeMerge(Merge):
    """Linear crossfade over the overlap; ``width`` caps the ramp length in ticks."""

    name = "crossfade"

    def __init__(self, width: int | None = None) -> None:
        if width is not None and width < 1:
            raise ValueError("crossfade width must be >= 1")
        self.width = width

    def merge(self, j: Junction) -> None:
        j.out[:] = j.new
        j.weights_out[:] = 1.0
        n = j.old.shape[0] if self.width is None else min(self.width, j.old.shape[0])
        if n == 0:
            return
        alpha = (np.arange(1, n + 1, dtype=np.float64) / (n + 1))[:, None]
        j.out[:n] = (1.0 - alpha) * j.old[:n] + alpha * j.new[:n]

    def describe(self) -> str:
        return f"crossfade(width={self.width or 'overlap'})"


class EnsembleMerge(Merge):
    """ACT temporal ensemble with weights ``exp(-m * i)``, oldest prediction first."""

    name = "ensemble"

    def __init__(self, m: float = 0.01) -> None:
        if m < 0 or not math.isfinite(m):
            raise ValueError("ensemble m must be a finite number >= 0")
        self.m = float(m)

    def merge(self, j: Junction) -> None:
        old, new = j.old, j.new
        n = old.shape[0]
        j.out[:] = new
        j.weights_out[:] = 1.0
        if n == 0:
            return
        # weights_old holds sum_i exp(-m i) over the i predictions so far; the count i of
        # predictions follows from it, so one array carries the whole ensemble state.
        w_sum = j.weights_old[:n]
        if self.m == 0.0:
            w_new = np.ones(n)
        else:
            q = math.exp(-self.m)
            # sum_{i<c} q^i = (1 - q^c) / (1 - q)  =>  the c-th weight q^c = 1 - w_sum (1 - q)
            w_new = np.clip(1.0 - w_sum * (1.0 - q), 0.0, 1.0)
        total = w_sum + w_new
        j.out[:n] = (old * w_sum[:, None] + new[:n] * w_new[:, None]) / total[:, None]
        j.weights_out[:n] = total

    def describe(self) -> str:
        return f"ensemble(m={self.m})"


class SpectralMerge(Merge):
    """The crossfade's correction low-passed in DCT space, prefix-aware (module doc).

    Args:
        dims: the action dims that go through the DCT (the spec's spectral dims).
        split: the policy's low/high boundary; sets the roll-off frequency.
        high_gain: floor of the weight at high frequencies (1: the correction unfiltered).
    """

    name = "spectral"

    def __init__(self, dims: Sequence[int], split: int, high_gain: float = 0.0) -> None:
        if split < 1:
            raise ValueError("spectral merge split must be >= 1")
        if not 0.0 <= high_gain <= 1.0:
            raise ValueError("spectral merge high_gain must be within [0, 1]")
        self.dims = np.asarray(list(dims), dtype=np.intp)
        self.split = int(split)
        self.high_gain = float(high_gain)
        self._filters: dict[int, np.ndarray] = {}
        self._fades: dict[int, np.ndarray] = {}

    def filter_matrix(self, k: int) -> np.ndarray:
        """``F^T diag(w) F`` for window length ``k`` (cached: one (k, k) matrix per length)."""
        h = self._filters.get(k)
        if h is None:
            f = dct_basis(k)
            freq = np.arange(k, dtype=np.float64)
            w = self.high_gain + (1.0 - self.high_gain) * np.exp(-0.5 * (freq / self.split) ** 2)
            h = f.T @ (w[:, None] * f)
            self._filters[k] = h
        return h

    def _fade(self, n: int) -> np.ndarray:
        f = self._fades.get(n)
        if f is None:
            f = (0.5 * (1.0 + np.cos(np.pi * np.arange(1, n + 1) / (n + 1))))[:, None]
            self._fades[n] = f
        return f

    def merge(self, j: Junction) -> None:
        old, new, prefix, head = j.old, j.new, j.prefix, j.head
        j.out[:] = new
        j.weights_out[:] = 1.0
        n = old.shape[0]
        if n == 0 or self.dims.size == 0:
            return
        d = self.dims
        # the executed prefix counts only with the new chunk's own prediction of those ticks
        p = prefix.shape[0] if head.shape[0] == prefix.shape[0] else 0
        m = new.shape[0]
        e = np.zeros((p + m, d.size))
        if p:
            e[:p] = prefix[:, d] - head[:, d]
        e[p : p + n] = self._fade(n) * (old[:, d] - new[:n][:, d])
        j.out[:, d] = new[:, d] + (self.filter_matrix(p + m) @ e)[p:]

    def describe(self) -> str:
        return f"spectral(split={self.split}, high_gain={self.high_gain})"


MERGES = ("replace", "crossfade", "ensemble", "spectral")


def make_merge(
    name: str,
    *,
    dims: Sequence[int] = (),
    split: int = 0,
    chunk: int = 16,
    crossfade_width: int | None = None,
    ensemble_m: float = 0.01,
    high_gain: float = 0.0,
) -> Merge:
    """Build a merge by name; ``split=0`` (no split in the spec) falls back to ``chunk // 4``."""
    if name == "replace":
        return ReplaceMerge()
    if name == "crossfade":
        return CrossfadeMerge(crossfade_width)
    if name == "ensemble":
        return EnsembleMerge(ensemble_m)
    if name == "spectral":
        return SpectralMerge(dims, split if split > 0 else max(1, chunk // 4), high_gain)
    raise ValueError(f"unknown merge {name!r}; valid: {', '.join(MERGES)}")
