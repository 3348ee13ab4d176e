"""Seeds and paired statistics for the method comparison (numpy; the Wilson interval is eval's).

One training seed per cell cannot tell a real difference from luck, and pooling the episodes of
several seeds into one Wilson interval pretends the seeds are one policy. So a cell here is the
mean success over training seeds, and its 95% interval comes from a two-level bootstrap:
resample the training seeds, then the evaluation episodes within each seed.

Every method is evaluated on the same evaluation seeds (episode ``i`` starts from the same
initial state for every method and training seed), so a baseline's difference from csp is
*paired* by episode: the bootstrap resamples episode indices once and applies them to both
methods, which removes the variance of easy and hard initial states from the difference.
A difference is called significant when its 95% interval excludes zero.

A cell where every episode of every seed has the same outcome (all 50 x 3 succeed) gives a
bootstrap interval of one point, which would claim certainty that 150 trials cannot give. A
cell's interval is therefore never narrower than the Wilson interval of its pooled episodes
(which knows the binomial limits but not the seeds): the union of the two.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from csp_training.eval import wilson_interval

__all__ = ["CellStats", "DiffStats", "cell_stats", "paired_difference", "record_outcomes"]


def record_outcomes(record: Mapping[str, Any]) -> list[int]:
    """Per-episode outcomes of one result record (one cell and training seed), in
    evaluation-seed order.

    Records written before outcomes were kept have counts only; they are expanded to a list
    with the successes first, which keeps the mean but gives up the episode pairing (the
    interval of a difference is then wider than it needs to be, never narrower).
    """
    if "outcomes" in record:
        return [int(x) for x in record["outcomes"]]
    return [1] * int(record["successes"]) + [0] * (int(record["episodes"]) - int(record["successes"]))


DEFAULT_RESAMPLES = 4000


@dataclass(frozen=True)
class CellStats:
    """Mean success over training seeds and its bootstrap 95% interval."""

    mean: float
    lo: float
    hi: float
    seeds: int
    episodes: int  # per seed


@dataclass(frozen=True)
class DiffStats:
    """``baseline - reference`` success, paired by evaluation episode, with its 95% interval."""

    mean: float
    lo: float
    hi: float

    @property
    def significant(self) -> bool:
        return self.lo > 0.0 or self.hi < 0.0


def _matrix(outcomes: Sequence[Sequence[bool | int | float]]) -> np.ndarray:
    """``(seeds, episodes)`` array; every seed must have been evaluated on the same episodes."""
    lengths = {len(o) for o in outcomes}
    if not outcomes or len(lengths) != 1 or 0 in lengths:
        raise ValueError(
            f"need one non-empty outcome list per seed, all of one length (got lengths {sorted(lengths)})"
        )
    return np.asarray(outcomes, dtype=np.float64)


def _boot_means(m: np.ndarray, seed_idx: np.ndarray, ep_idx: np.ndarray) -> np.ndarray:
    """Bootstrap means: for each resample r, mean over resampled seeds of their resampled episodes."""
    # m[seed_idx] -> (R, S, E); gather episodes per resample with the same indices for all seeds
    picked = np.take_along_axis(m[seed_idx], ep_idx[:, None, :].repeat(seed_idx.shape[1], axis=1), axis=2)
    return picked.mean(axis=(1, 2))


def cell_stats(
    outcomes: Sequence[Sequence[bool | int | float]], resamples: int = DEFAULT_RESAMPLES, rng_seed: int = 0
) -> CellStats:
    """Mean over seeds of per-seed success, with a seeds-then-episodes bootstrap interval
    widened, where it is narrower, to the pooled episodes' Wilson interval (module docstring)."""
    m = _matrix(outcomes)
    s, e = m.shape
    rng = np.random.default_rng(rng_seed)
    seed_idx = rng.integers(0, s, size=(resamples, s))
    ep_idx = rng.integers(0, e, size=(resamples, e))
    boots = _boot_means(m, seed_idx, ep_idx)
    lo, hi = np.quantile(boots, [0.025, 0.975])
    w_lo, w_hi = wilson_interval(round(float(m.sum())), m.size)
    return CellStats(float(m.mean()), float(min(lo, w_lo)), float(max(hi, w_hi)), s, e)


def paired_difference(
    baseline: Sequence[Sequence[bool | int | float]],
    reference: Sequence[Sequence[bool | int | float]],
    resamples: int = DEFAULT_RESAMPLES,
    rng_seed: int = 0,
    alpha: float = 0.05,
) -> DiffStats:
    """``mean(baseline) - mean(reference)`` with a bootstrap that shares episode indices.

    Training seeds are resampled independently per method (they are different training runs);
    evaluation episodes are resampled once for both, since episode ``i`` is the same initial
    state for both methods. The interval is the central ``1 - alpha`` one (95% by default; a
    caller choosing among several candidates passes ``0.05 / n`` so that picking the best of
    ``n`` does not turn luck into a finding).
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    b, r = _matrix(baseline), _matrix(reference)
    if b.shape[1] != r.shape[1]:
        raise ValueError(f"the methods were evaluated on different episodes ({b.shape[1]} vs {r.shape[1]})")
    rng = np.random.default_rng(rng_seed)
    e = b.shape[1]
    ep_idx = rng.integers(0, e, size=(resamples, e))
    boots = _boot_means(b, rng.integers(0, b.shape[0], size=(resamples, b.shape[0])), ep_idx) - _boot_means(
        r, rng.integers(0, r.shape[0], size=(resamples, r.shape[0])), ep_idx
    )
    lo, hi = np.quantile(boots, [alpha / 2, 1.0 - alpha / 2])
    return DiffStats(float(b.mean() - r.mean()), float(lo), float(hi))
