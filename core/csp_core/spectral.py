"""Orthonormal DCT-II along the time axis of action chunks, and the operations built on it.

Everything in the project that moves between time-domain action chunks and frequency
coefficients goes through this module (training targets, the server's coarse chunk, the
client's interpolation and spectral merge, the truncation experiment), so the convention
is fixed in one place:

* arrays are ``(..., K, d)``: time (or frequency index) on axis -2, action dims last;
* the basis is the orthonormal DCT-II, ``C = F @ A`` with ``F[k, n] = s_k cos(pi/K (n+1/2) k)``,
  ``s_0 = sqrt(1/K)``, ``s_k = sqrt(2/K)``; it equals ``scipy.fft.dct(type=2, norm="ortho")``
  and, being orthonormal, ``F^-1 = F^T`` preserves squared error between chunks.

Bases are cached per ``K`` (they are tiny) and built in float64; callers in float32 get a
float32 view of the same numbers, so the hot paths allocate only their outputs.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = [
    "chunk_actions",
    "cosine_series",
    "dct",
    "dct_basis",
    "idct",
    "merge_coefficients",
    "split_coefficients",
    "truncate_high",
]


@lru_cache(maxsize=64)
def _basis64(k: int) -> np.ndarray:
    n = np.arange(k, dtype=np.float64)
    freqs = np.arange(k, dtype=np.float64)[:, None]
    basis = np.cos(np.pi / k * (n[None, :] + 0.5) * freqs)
    basis *= np.sqrt(2.0 / k)
    basis[0] *= np.sqrt(0.5)
    basis.setflags(write=False)
    return basis


@lru_cache(maxsize=64)
def _basis32(k: int) -> np.ndarray:
    b = _basis64(k).astype(np.float32)
    b.setflags(write=False)
    return b


def dct_basis(k: int, dtype: np.dtype | type = np.float64) -> np.ndarray:
    """The ``(K, K)`` orthonormal DCT-II matrix ``F`` (rows are frequencies). Read-only."""
    if k < 1:
        raise ValueError(f"chunk length must be >= 1, got {k}")
    return _basis32(k) if np.dtype(dtype) == np.float32 else _basis64(k)


def _check_time_axis(x: np.ndarray) -> int:
    if x.ndim < 2:
        raise ValueError(f"expected an array of shape (..., K, d), got shape {x.shape}")
    return x.shape[-2]


def dct(actions: np.ndarray) -> np.ndarray:
    """Time-domain chunk(s) ``(..., K, d)`` -> DCT-II coefficients ``(..., K, d)``."""
    a = np.asarray(actions)
    f = dct_basis(_check_time_axis(a), np.float32 if a.dtype == np.float32 else np.float64)
    return f @ a


def idct(coeffs: np.ndarray) -> np.ndarray:
    """Coefficients ``(..., K, d)`` -> time-domain chunk(s); exact inverse of :func:`dct`."""
    c = np.asarray(coeffs)
    f = dct_basis(_check_time_axis(c), np.float32 if c.dtype == np.float32 else np.float64)
    return f.T @ c


def _check_split(k: int, split: int) -> None:
    if not 0 < split < k:
        raise ValueError(f"split must satisfy 0 < split < K={k}, got {split}")


def split_coefficients(coeffs: np.ndarray, split: int) -> tuple[np.ndarray, np.ndarray]:
    """``(..., K, d)`` -> (low ``(..., split, d)``, high ``(..., K-split, d)``); views, no copies."""
    k = _check_time_axis(coeffs)
    _check_split(k, split)
    return coeffs[..., :split, :], coeffs[..., split:, :]


def merge_coefficients(low: np.ndarray, high: np.ndarray | None = None, k: int | None = None) -> np.ndarray:
    """Concatenate low and high coefficients along frequency.

    With ``high=None`` the high band is zero-filled up to ``k``: this is the coarse chunk the
    server can send as soon as the low stage has run.
    """
    if high is not None:
        return np.concatenate([low, high], axis=-2)
    if k is None:
        raise ValueError("k is required when high is None")
    out = np.zeros((*low.shape[:-2], k, low.shape[-1]), dtype=low.dtype)
    out[..., : low.shape[-2], :] = low
    return out


def truncate_high(actions: np.ndarray, cut: int, dims: np.ndarray | list[int] | None = None) -> np.ndarray:
    """Zero the highest ``cut`` DCT coefficients of each chunk and return the reconstruction.

    ``actions`` is ``(..., K, d)``. Only ``dims`` (default: all) are filtered; other channels
    (e.g. the gripper) are returned unchanged. ``cut=0`` returns an exact copy; ``cut=K-1``
    keeps only the chunk mean (DC term).
    """
    a = np.asarray(actions, dtype=np.float64)
    k = _check_time_axis(a)
    if not 0 <= cut < k:
        raise ValueError(f"cut must satisfy 0 <= cut < K={k}, got {cut}")
    out = a.copy()
    if cut == 0:
        return out
    sel = slice(None) if dims is None else np.asarray(dims, dtype=np.intp)
    c = dct(a[..., sel])
    c[..., k - cut :, :] = 0.0
    out[..., sel] = idct(c)
    return out


def cosine_series(coeffs: np.ndarray, ticks: np.ndarray | float) -> np.ndarray:
    """Evaluate a chunk's cosine series at fractional ticks.

    The inverse DCT-II is a sum of cosines in the continuous tick ``t``; at integer ``t`` it
    reproduces the chunk exactly, in between it is a smooth band-limited interpolant. A
    client running a faster inner loop than the policy's control rate uses this to get
    actions between ticks without a discontinuity. ``coeffs`` is ``(K, d)``; ``ticks`` is a
    scalar or 1-D array of times in ``[0, K-1]``; returns ``(len(ticks), d)`` (or ``(d,)``).
    """
    c = np.asarray(coeffs, dtype=np.float64)
    if c.ndim != 2:
        raise ValueError(f"expected coefficients of shape (K, d), got {c.shape}")
    k = c.shape[0]
    t = np.atleast_1d(np.asarray(ticks, dtype=np.float64))
    freqs = np.arange(k, dtype=np.float64)
    scale = np.full(k, np.sqrt(2.0 / k))
    scale[0] = np.sqrt(1.0 / k)
    basis = np.cos(np.pi / k * (t[:, None] + 0.5) * freqs[None, :]) * scale[None, :]
    out = basis @ c
    return out[0] if np.ndim(ticks) == 0 else out


def chunk_actions(actions: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """The ``K``-step chunk of an episode's ``(T, d)`` actions beginning at ``start``.

    Past the end of the episode the last action is repeated (in raw action space), which is
    what a robot holding its final command does; padding with zeros would invent a stop.
    """
    a = np.asarray(actions)
    if a.ndim != 2 or a.shape[0] == 0:
        raise ValueError(f"expected a non-empty (T, d) action array, got shape {a.shape}")
    idx = np.minimum(np.arange(start, start + k), a.shape[0] - 1)
    return a[idx]
