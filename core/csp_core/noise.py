"""Human-inspired teleoperation noise (paper eq. for ã_t, appendix "Noise regimes").

    ã_t = a_t + λ(t) (1 - m_t) [ (s0 + k|a_t|) ⊙ n_t + Σ_j 1[t ∈ W_j] η_t^(j) ],
    n_t = ρ n_{t-1} + ε_t,  ε_t ~ N(0, σ²),  η_t^(j) ~ N(0, σ_b²)

The model is applied *as a teleoperator would*: step by step, to the action the closed-loop
expert just computed from the (already perturbed) state, so drift is corrected by feedback
the way a human corrects it. :class:`TeleopNoise` is therefore stateful (the AR(1) state,
the burst windows) and is fed one action at a time.

Choices where the paper leaves room (documented in the README and tested):

* **Units.** The appendix ranges (σ, s0, clip ~ 0.1-0.7) are in *normalized* action units,
  as in LIBERO/robomimic where actions live in [-1, 1]. Our actions are physical (m/s,
  rad/s), so the perturbation is computed on ``a / scale`` and mapped back with ``scale``
  (the action limits); the same numbers mean the same fraction of the limit on any robot.
* **Which dims.** Only the twist dims are perturbed by default; the gripper command is a
  discrete open/close intent whose noise would be a different model (a wrong grasp).
* **λ(t).** The regime's λ range gives ``w``, the final fraction of the task over which the
  noise ramps down: λ = 1 until progress ``1 - w``, then linearly to ``lambda_floor`` at
  completion. The high regime's smaller ``w`` (0.15-0.30 vs 0.25-0.40) is what the paper
  means by "noise decays later in the trajectory". λ stays in (0, 1] as the paper states.
  Progress is the expert's own estimate in [0, 1], so this works without knowing T.
* **Burst windows.** Each window W_j = [s_j, s_j + L_j) starts at the first tick where the
  expert's progress passes a start point drawn uniformly in [0.05, 0.95]: bursts land in
  task phases, not at absolute times, since the episode length is unknown in advance.
* **Clip.** The regime's clip range bounds the *perturbation* (not the action) per dim:
  each episode draws ``c_d`` from the range and ``|ã_d - a_d| <= c_d * scale_d``.
* **Mask.** m_t = 1 where the expert flags a critical step (around gripper close/open and
  final contact); the drift state keeps evolving underneath, so noise resumes smoothly.
* **Per-episode parameters.** ρ, σ, k, σ_b are scalars per episode; s0 and clip per dim
  (the paper calls s0 "per-dimension").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["REGIMES", "EpisodeNoise", "NoiseRegime", "TeleopNoise", "noise_regime"]

Range = tuple[float, float]


@dataclass(frozen=True)
class NoiseRegime:
    """Ranges from which each episode draws its noise parameters (appendix values)."""

    name: str
    rho: Range
    sigma: Range
    s0: Range
    k: Range
    n_bursts: tuple[int, int]  # inclusive
    burst_len: tuple[int, int]  # inclusive, in control ticks
    sigma_b: Range
    decay_window: Range  # the paper's λ(t) range, read as the final ramp-down fraction
    clip: Range


REGIMES: dict[str, NoiseRegime] = {
    "low": NoiseRegime(
        name="low",
        rho=(0.40, 0.65),
        sigma=(0.22, 0.35),
        s0=(0.05, 0.10),
        k=(0.15, 0.28),
        n_bursts=(0, 4),
        burst_len=(2, 4),
        sigma_b=(0.06, 0.12),
        decay_window=(0.25, 0.40),
        clip=(0.22, 0.36),
    ),
    "high": NoiseRegime(
        name="high",
        rho=(0.60, 0.90),
        sigma=(0.45, 0.75),
        s0=(0.12, 0.22),
        k=(0.32, 0.55),
        n_bursts=(0, 6),
        burst_len=(2, 5),
        sigma_b=(0.16, 0.32),
        decay_window=(0.15, 0.30),
        clip=(0.45, 0.75),
    ),
}

NOISE_CHOICES = ("none", *REGIMES)


def noise_regime(name: str) -> NoiseRegime | None:
    """``"none"`` -> None; ``"low"``/``"high"`` -> the regime; anything else -> ValueError."""
    if name == "none":
        return None
    try:
        return REGIMES[name]
    except KeyError:
        raise ValueError(f"unknown noise regime {name!r}; choose from {', '.join(NOISE_CHOICES)}") from None


@dataclass(frozen=True)
class EpisodeNoise:
    """The parameters one episode drew from its regime (stored in the dataset attrs)."""

    regime: str
    rho: float
    sigma: float
    k: float
    sigma_b: float
    decay_window: float
    s0: np.ndarray  # (d,)
    clip: np.ndarray  # (d,)
    burst_starts: np.ndarray  # (J,) progress values in [0.05, 0.95]
    burst_lens: np.ndarray  # (J,) ticks

    def to_json(self) -> dict:
        return {
            "regime": self.regime,
            "rho": self.rho,
            "sigma": self.sigma,
            "k": self.k,
            "sigma_b": self.sigma_b,
            "decay_window": self.decay_window,
            "s0": [float(x) for x in self.s0],
            "clip": [float(x) for x in self.clip],
            "burst_starts": [float(x) for x in self.burst_starts],
            "burst_lens": [int(x) for x in self.burst_lens],
        }

    @staticmethod
    def sample(regime: NoiseRegime, d: int, rng: np.random.Generator) -> EpisodeNoise:
        def u(r: Range, size: int | None = None) -> np.ndarray | float:
            return rng.uniform(r[0], r[1], size=size)

        n_bursts = int(rng.integers(regime.n_bursts[0], regime.n_bursts[1] + 1))
        return EpisodeNoise(
            regime=regime.name,
            rho=float(u(regime.rho)),
            sigma=float(u(regime.sigma)),
            k=float(u(regime.k)),
            sigma_b=float(u(regime.sigma_b)),
            decay_window=float(u(regime.decay_window)),
            s0=np.asarray(u(regime.s0, d), dtype=np.float64),
            clip=np.asarray(u(regime.clip, d), dtype=np.float64),
            burst_starts=np.sort(rng.uniform(0.05, 0.95, size=n_bursts)),
            burst_lens=rng.integers(regime.burst_len[0], regime.burst_len[1] + 1, size=n_bursts),
        )


@dataclass
class TeleopNoise:
    """Stateful per-episode noise source: call it once per control tick.

    ``scale`` holds the action limits used to normalize (length = action dim); ``dims`` the
    perturbed dims (default: all but the last, i.e. the twist and not the gripper).
    ``regime=None`` (noise "none") makes it the identity, so the recorder has one path.
    """

    regime: NoiseRegime | None
    scale: np.ndarray
    seed: int
    dims: Sequence[int] | None = None
    lambda_floor: float = 0.05
    params: EpisodeNoise | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.scale = np.asarray(self.scale, dtype=np.float64)
        if self.scale.ndim != 1 or np.any(self.scale <= 0):
            raise ValueError("scale must be a 1-D array of positive action limits")
        a = self.scale.shape[0]
        self._dims = np.arange(a - 1) if self.dims is None else np.asarray(self.dims, dtype=np.intp)
        if self._dims.size and (self._dims.min() < 0 or self._dims.max() >= a):
            raise ValueError(f"noise dims {self._dims.tolist()} out of range for action dim {a}")
        self._rng = np.random.default_rng(self.seed)
        d = self._dims.size
        if self.regime is not None:
            self.params = EpisodeNoise.sample(self.regime, d, self._rng)
            self._burst_left = np.zeros(self.params.burst_starts.size, dtype=np.int64)
            self._burst_fired = np.zeros(self.params.burst_starts.size, dtype=bool)
        self._n = np.zeros(d)
        self.last_perturbation = np.zeros(a)
        self.t = 0

    def phase_scale(self, progress: float) -> float:
        """λ(t) from the expert's progress (see module docstring)."""
        if self.params is None:
            return 0.0
        w = self.params.decay_window
        return float(np.clip((1.0 - progress) / w, self.lambda_floor, 1.0))

    def __call__(self, action: np.ndarray, progress: float, critical: bool) -> np.ndarray:
        """The executed action ã_t for the expert's clean ``action`` at this tick."""
        a = np.asarray(action, dtype=np.float64)
        self.t += 1
        if self.params is None:
            self.last_perturbation[:] = 0.0
            return a.copy()
        p = self.params
        d = self._dims.size
        # Always draw the same variates per tick so the stream does not depend on the mask.
        eps = self._rng.normal(0.0, p.sigma, size=d)
        burst_draw = self._rng.normal(0.0, p.sigma_b, size=(p.burst_starts.size, d))
        self._n = p.rho * self._n + eps

        start_now = (~self._burst_fired) & (progress >= p.burst_starts)
        self._burst_left[start_now] = p.burst_lens[start_now]
        self._burst_fired |= start_now
        active = self._burst_left > 0
        self._burst_left[active] -= 1

        u = a[self._dims] / self.scale[self._dims]
        delta = (p.s0 + p.k * np.abs(u)) * self._n + burst_draw[active].sum(axis=0)
        delta *= self.phase_scale(progress) * (0.0 if critical else 1.0)
        delta = np.clip(delta, -p.clip, p.clip)

        out = a.copy()
        out[self._dims] += delta * self.scale[self._dims]
        self.last_perturbation = out - a
        return out
