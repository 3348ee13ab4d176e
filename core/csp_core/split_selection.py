"""The paper's data-driven low/high frequency split (appendix "Frequency split selection").

Given demonstration chunks, the mean DCT power spectrum over demos and action dims is
optionally smoothed; the split is the larger of

* the **energy cutoff**: the fewest leading coefficients whose cumulative energy reaches
  ``alpha`` (default 0.9), and
* the **spectral elbow**: where the log power stops falling steeply and turns into the
  flat noise tail.

Two readings of the paper are fixed here and tested:

1. Both quantities are reported as *counts* of low coefficients, so either can be used
   directly as ``split`` with the low band ``c[0:split]``. The paper's "smallest index k
   with E_k >= alpha" includes coefficient k, i.e. ``k + 1`` coefficients.
2. The paper calls the elbow "the point of maximum negative curvature" of
   ``log(P_k + eps)``. The transition it describes (steep decay into a flat tail) is where
   the *decay* bends most, i.e. where the discrete second difference
   ``L[k-1] - 2 L[k] + L[k+1]`` is largest (the negative slope vanishes fastest). Index k
   is the last point of the steep part, so the elbow count is ``k + 1``.

Named rules (``--split NAME`` in ``csp-train``, ``csp-sim spectrum --rule NAME``; issue 13
item 2 studies them under high teleoperation noise):

* ``paper``: max(energy cutoff, elbow), the paper's rule above;
* ``energy``: the energy cutoff alone; ``elbow``: the elbow alone;
* ``energy_denoised``: the energy cutoff of the spectrum minus its noise floor, the floor
  being the mean power of the top ``noise_top`` coefficients (default ``max(2, K // 8)``),
  negative values clipped to zero. On a low-pass spectrum with a white-noise floor the plain
  cutoff reaches into the floor (the floor holds a share of the total energy proportional
  to K); the denoised one stops at the band edge;
* ``frac:F``: a fixed fraction of K, ``round(F * K)`` clipped to ``[1, K-1]``;
* ``auto``: :data:`AUTO_RULE`, the rule the study chose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from csp_core.spectral import dct

DEFAULT_SNAP_VALUES: tuple[int, ...] = (4, 8, 16, 24, 32)

#: the rules with a fixed name; ``frac:F`` (0 < F < 1) is the parametrised one
NAMED_RULES: tuple[str, ...] = ("paper", "energy", "elbow", "energy_denoised")
#: what ``auto`` means; the high-noise split study (README, "Split heuristic choices") kept
#: the paper's rule: no other rule was better in every cell, and one seed could not rank them
AUTO_RULE = "paper"

__all__ = [
    "AUTO_RULE",
    "DEFAULT_SNAP_VALUES",
    "NAMED_RULES",
    "SplitResult",
    "episode_chunks",
    "mean_power_spectrum",
    "parse_rule",
    "select_split",
]


def parse_rule(name: str) -> str:
    """The canonical rule for ``name`` (``auto`` -> :data:`AUTO_RULE`); ``ValueError`` otherwise."""
    rule = str(name).strip()
    if rule == "auto":
        rule = AUTO_RULE
    if rule in NAMED_RULES:
        return rule
    if rule.startswith("frac:"):
        try:
            f = float(rule[5:])
        except ValueError:
            f = float("nan")
        if not 0.0 < f < 1.0:
            raise ValueError(f"split rule {name!r}: frac:F needs 0 < F < 1")
        return f"frac:{f:g}"
    raise ValueError(f"unknown split rule {name!r}: use auto, {', '.join(NAMED_RULES)} or frac:F")


@dataclass(frozen=True)
class SplitResult:
    """Everything the heuristic looked at, so a plot or a log can show why it chose."""

    chunk: int
    power: np.ndarray  # (K,) mean power per coefficient, before smoothing
    smoothed: np.ndarray  # (K,) the spectrum the decisions were made on
    cumulative_energy: np.ndarray  # (K,) E_k of the smoothed spectrum
    energy_cutoff: int
    elbow: int
    split: int
    alpha: float
    rule: str = "paper"
    denoised_cutoff: int = 0  # the energy cutoff of the spectrum minus its noise floor
    noise_floor: float = 0.0  # mean power of the top ``noise_top`` coefficients
    noise_top: int = 0

    def to_json(self) -> dict:
        d = asdict(self)
        for key in ("power", "smoothed", "cumulative_energy"):
            d[key] = [float(x) for x in d[key]]
        return d


def episode_chunks(
    episodes: Sequence[np.ndarray],
    k: int,
    *,
    dims: Sequence[int] | None = None,
    stride: int | None = None,
) -> np.ndarray:
    """Full ``K``-step chunks ``(N, K, len(dims))`` cut from ``(T, A)`` episodes.

    Only complete chunks are used (a padded tail would add a fake constant segment and bias
    the spectrum towards DC). ``stride`` defaults to ``K`` (non-overlapping). Raises
    ``ValueError`` when no episode is at least ``K`` steps long.
    """
    if k < 2:
        raise ValueError(f"chunk length K must be >= 2, got {k}")
    step = k if stride is None else stride
    if step < 1:
        raise ValueError(f"stride must be >= 1, got {step}")
    out: list[np.ndarray] = []
    longest = 0
    for ep in episodes:
        a = np.asarray(ep, dtype=np.float64)
        longest = max(longest, a.shape[0])
        sel = a if dims is None else a[:, list(dims)]
        for start in range(0, a.shape[0] - k + 1, step):
            out.append(sel[start : start + k])
    if not out:
        raise ValueError(f"chunk length K={k} is longer than every episode (longest has {longest} steps)")
    return np.stack(out)


def mean_power_spectrum(chunks: np.ndarray) -> np.ndarray:
    """``P_k = mean over chunks and dims of |c_k|^2`` for chunks ``(N, K, d)``."""
    c = dct(np.asarray(chunks, dtype=np.float64))
    return np.mean(c**2, axis=(0, 2))


def _moving_average(x: np.ndarray, window: int) -> np.ndarray:
    if window <= 1:
        return x.copy()
    if window % 2 == 0:
        raise ValueError(f"smoothing window must be odd, got {window}")
    half = window // 2
    padded = np.pad(x, half, mode="edge")
    return np.convolve(padded, np.ones(window) / window, mode="valid")


def _snap(split: int, k: int, values: Sequence[int]) -> int:
    allowed = [v for v in values if 0 < v < k]
    if not allowed:
        return split
    # nearest allowed value; on a tie keep the larger, i.e. more coarse capacity
    return min(allowed, key=lambda v: (abs(v - split), -v))


def select_split(
    power: np.ndarray,
    *,
    alpha: float = 0.9,
    smooth: int = 1,
    elbow_range: tuple[int, int] | None = None,
    snap: Sequence[int] | None = None,
    eps: float = 1e-12,
    rule: str = "paper",
    noise_top: int | None = None,
) -> SplitResult:
    """Choose the split from a ``(K,)`` mean power spectrum.

    ``elbow_range`` is the inclusive range of indices searched for the elbow (default
    ``[1, K-2]``, where the second difference exists). ``snap`` optionally snaps the final
    split to the nearest of a set of architecture-friendly values below ``K``
    (e.g. :data:`DEFAULT_SNAP_VALUES`). ``rule`` picks the split (module docstring; the
    default is the paper's); every rule's ingredients are computed and reported either way.
    """
    rule = parse_rule(rule)
    p = np.asarray(power, dtype=np.float64)
    if p.ndim != 1 or p.shape[0] < 3:
        raise ValueError(f"power spectrum must be 1-D with K >= 3, got shape {p.shape}")
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha must be in (0, 1], got {alpha}")
    if np.any(~np.isfinite(p)) or np.any(p < 0):
        raise ValueError("power spectrum must be finite and non-negative")
    k = p.shape[0]
    sm = _moving_average(p, smooth)
    total = sm.sum()
    if total <= 0:
        raise ValueError("power spectrum is all zero: the actions are constant")
    cum = np.cumsum(sm) / total
    # counts: the fewest leading coefficients holding alpha of the energy
    energy_cutoff = int(np.searchsorted(cum, alpha - 1e-12) + 1)

    lo, hi = elbow_range if elbow_range is not None else (1, k - 2)
    lo, hi = max(1, lo), min(k - 2, hi)
    if lo > hi:
        raise ValueError(f"empty elbow range [{lo}, {hi}] for K={k}")
    log_p = np.log(sm + eps)
    second = log_p[:-2] - 2.0 * log_p[1:-1] + log_p[2:]  # second[i] is at index i+1
    idx = np.arange(lo, hi + 1)
    elbow = int(idx[np.argmax(second[idx - 1])] + 1)

    top = max(2, k // 8) if noise_top is None else int(noise_top)
    if not 1 <= top < k:
        raise ValueError(f"noise_top must be in [1, K-1] for K={k}, got {top}")
    floor = float(np.mean(sm[-top:]))
    clean = np.clip(sm - floor, 0.0, None)
    if clean.sum() > 0:
        cum_clean = np.cumsum(clean) / clean.sum()
        denoised_cutoff = int(np.searchsorted(cum_clean, alpha - 1e-12) + 1)
    else:  # a flat spectrum: nothing stands above the floor
        denoised_cutoff = 1

    if rule == "paper":
        raw = max(energy_cutoff, elbow)
    elif rule == "energy":
        raw = energy_cutoff
    elif rule == "elbow":
        raw = elbow
    elif rule == "energy_denoised":
        raw = denoised_cutoff
    else:  # frac:F
        raw = round(float(rule[5:]) * k)
    split = int(np.clip(raw, 1, k - 1))
    if snap:
        split = _snap(split, k, snap)
    return SplitResult(
        chunk=k,
        power=p,
        smoothed=sm,
        cumulative_energy=cum,
        energy_cutoff=energy_cutoff,
        elbow=elbow,
        split=split,
        alpha=alpha,
        rule=rule,
        denoised_cutoff=denoised_cutoff,
        noise_floor=floor,
        noise_top=top,
    )
