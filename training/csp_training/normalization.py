"""Normalisation statistics, computed on the training split and stored with the model.

Three spaces are normalised:

* **state**: the concatenated low-dim observation, per feature;
* **spectral coefficients** of the DCT dims, ``(K, S)`` mean and std. With
  ``coeff_norm="dim"`` (default) the std is one number per action dim shared by all
  frequencies, so the normalised coefficient loss stays proportional to the time-domain
  MSE (the DCT is orthonormal); ``"coeff"`` gives every coefficient unit variance, which
  up-weights the (small, noisy) high band;
* the **time domain**: per action dim, for the gripper channels of spectral methods and
  for every channel of ``time_chunk``.

The DCT is the shared numpy one (:func:`csp_core.spectral.dct`). The layout of the
``coeff_*`` and ``gripper_*`` fields is what :class:`csp_core.runtime.ChunkDecoder` reads.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from csp_core.spectral import dct

__all__ = ["Normalization", "compute_normalization"]

_EPS = 1e-6


def _safe_std(std: np.ndarray) -> np.ndarray:
    """A constant channel (std 0) is left unscaled instead of divided by ~0."""
    std = np.asarray(std, dtype=np.float64)
    return np.where(std < _EPS, 1.0, std)


STATE_STD_FLOOR = 1e-3


def _state_std(std: np.ndarray, floor: float = STATE_STD_FLOOR) -> np.ndarray:
    """Per-feature state scale, never below ``floor`` (in the feature's own units).

    A feature that barely moves across the demonstrations (a resting block's height or tilt,
    settled to within micrometres; a gripper that never opens) would be divided by a std of
    ~1e-5 and become a unit-variance feature made of nothing but settling noise. That noise
    differs per episode, so it is an episode identifier: the network memorises each demo's
    actions through it instead of learning the task (measured on stack_thin: held-out yaw R^2
    0.05, the block's yaw never matched), and at run time the same feature sits many "stds"
    away whenever the object is nudged. Flooring the scale at 1e-3 (1 mm, 1 mrad, 0.001 of a
    unit quaternion) keeps such features near zero unless they really move.
    """
    return np.maximum(np.asarray(std, dtype=np.float64), floor)


@dataclass
class Normalization:
    state_mean: np.ndarray  # (F,)
    state_std: np.ndarray  # (F,)
    coeff_mean: np.ndarray  # (K, S)
    coeff_std: np.ndarray  # (K, S)
    gripper_mean: np.ndarray  # (G,)
    gripper_std: np.ndarray  # (G,)
    action_mean: np.ndarray  # (A,) time domain, all dims
    action_std: np.ndarray  # (A,)
    spectral_dims: list[int]
    coeff_norm: str = "dim"

    @property
    def gripper_dims(self) -> list[int]:
        return [d for d in range(self.action_mean.shape[0]) if d not in set(self.spectral_dims)]

    # -- targets --------------------------------------------------------------------------
    def coeff_targets(self, chunks: np.ndarray) -> np.ndarray:
        """Raw chunks ``(N, K, A)`` -> normalised DCT coefficients ``(N, K, S)``."""
        c = dct(np.asarray(chunks, dtype=np.float64)[..., self.spectral_dims])
        return ((c - self.coeff_mean) / self.coeff_std).astype(np.float32)

    def gripper_targets(self, chunks: np.ndarray) -> np.ndarray:
        g = np.asarray(chunks, dtype=np.float64)[..., self.gripper_dims]
        return ((g - self.gripper_mean) / self.gripper_std).astype(np.float32)

    def time_targets(self, chunks: np.ndarray) -> np.ndarray:
        a = np.asarray(chunks, dtype=np.float64)
        return ((a - self.action_mean) / self.action_std).astype(np.float32)

    # -- serialisation --------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {
            "state_mean": self.state_mean.tolist(),
            "state_std": self.state_std.tolist(),
            "coeff_mean": self.coeff_mean.tolist(),
            "coeff_std": self.coeff_std.tolist(),
            "gripper_mean": self.gripper_mean.tolist(),
            "gripper_std": self.gripper_std.tolist(),
            "action_mean": self.action_mean.tolist(),
            "action_std": self.action_std.tolist(),
            "spectral_dims": list(self.spectral_dims),
            "coeff_norm": self.coeff_norm,
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> Normalization:
        def arr(key: str) -> np.ndarray:
            return np.asarray(d[key], dtype=np.float64)

        k = arr("coeff_mean")
        s = len(d["spectral_dims"])
        return Normalization(
            state_mean=arr("state_mean"),
            state_std=arr("state_std"),
            coeff_mean=k.reshape(-1, s) if k.size else np.zeros((0, s)),
            coeff_std=arr("coeff_std").reshape(-1, s) if k.size else np.zeros((0, s)),
            gripper_mean=arr("gripper_mean"),
            gripper_std=arr("gripper_std"),
            action_mean=arr("action_mean"),
            action_std=arr("action_std"),
            spectral_dims=[int(x) for x in d["spectral_dims"]],
            coeff_norm=str(d.get("coeff_norm", "dim")),
        )


def compute_normalization(
    state: np.ndarray, chunks: np.ndarray, spectral_dims: list[int], coeff_norm: str = "dim"
) -> Normalization:
    """Statistics of the training samples (``state (N, F)``, raw ``chunks (N, K, A)``)."""
    a = np.asarray(chunks, dtype=np.float64)
    a_dim = a.shape[-1]
    gripper = [d for d in range(a_dim) if d not in set(spectral_dims)]
    st = np.asarray(state, dtype=np.float64)
    flat = a.reshape(-1, a_dim)
    if spectral_dims:
        c = dct(a[..., spectral_dims])
        c_mean = c.mean(axis=0)
        if coeff_norm == "coeff":
            c_std = _safe_std(c.std(axis=0))
        else:
            per_dim = np.sqrt(c.var(axis=0).mean(axis=0))  # RMS over frequencies, (S,)
            c_std = np.broadcast_to(_safe_std(per_dim), c_mean.shape).copy()
    else:
        c_mean = c_std = np.zeros((a.shape[1], 0))
    return Normalization(
        state_mean=st.mean(axis=0) if st.shape[1] else np.zeros(0),
        state_std=_state_std(st.std(axis=0)) if st.shape[1] else np.zeros(0),
        coeff_mean=c_mean,
        coeff_std=c_std,
        gripper_mean=flat[:, gripper].mean(axis=0),
        gripper_std=_safe_std(flat[:, gripper].std(axis=0)),
        action_mean=flat.mean(axis=0),
        action_std=_safe_std(flat.std(axis=0)),
        spectral_dims=list(spectral_dims),
        coeff_norm=coeff_norm,
    )
