"""PNG figures for the spectral analysis: the power spectrum and the truncation curve.

matplotlib is used headless (Agg) and imported lazily, so nothing here costs anything
unless a plot is asked for. Files are written to a temporary name and renamed.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.split_selection import SplitResult


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | os.PathLike[str]) -> Path:
    out = Path(path)
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, out)
    return out


def plot_spectrum(result: SplitResult, path: str | os.PathLike[str], title: str = "") -> Path:
    """Mean DCT power (log) and cumulative energy, with cutoff, elbow and split marked."""
    plt = _pyplot()
    k = np.arange(result.chunk)
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    ax.semilogy(k, result.power, "o-", ms=3, color="tab:blue", label="mean power")
    if not np.allclose(result.smoothed, result.power):
        ax.semilogy(k, result.smoothed, "-", color="tab:cyan", lw=1, label="smoothed")
    ax.set_xlabel("DCT coefficient k")
    ax.set_ylabel("mean power |c_k|²")
    ax2 = ax.twinx()
    ax2.plot(k, result.cumulative_energy, color="tab:gray", lw=1, ls="--", label="cumulative energy")
    ax2.axhline(result.alpha, color="tab:gray", lw=0.5, ls=":")
    ax2.set_ylim(0, 1.02)
    ax2.set_ylabel("cumulative energy")
    # the low band is c[0:n]: draw each boundary between coefficient n-1 and n; the split as a
    # wide translucent band so cutoff and elbow stay visible when they coincide with it
    ax.axvline(result.split - 0.5, color="tab:red", lw=6, alpha=0.3, label=f"split ({result.split})")
    ax.axvline(
        result.energy_cutoff - 0.5,
        color="tab:green",
        lw=1.2,
        ls="--",
        label=f"energy cutoff ({result.energy_cutoff})",
    )
    ax.axvline(result.elbow - 0.5, color="tab:orange", lw=1.2, ls=":", label=f"elbow ({result.elbow})")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=7, loc="center right")
    ax.set_title(title or f"Action spectrum, K={result.chunk}", fontsize=10)
    return _save(fig, path)


def plot_truncation(
    curves: Mapping[str, Sequence[Mapping[str, Any]]], path: str | os.PathLike[str], title: str = ""
) -> Path:
    """Success rate (solid) and median precision error (dashed) against removed coefficients.

    ``curves`` maps a label (e.g. ``"press_key K=16"``) to rows with ``cut``,
    ``success_rate`` and ``precision_error_median``; the x axis is the *fraction* of the
    chunk removed so that different K share one plot.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    ax2 = ax.twinx()
    for i, (label, rows) in enumerate(curves.items()):
        color = f"C{i}"
        k = int(rows[0].get("chunk", 0)) or None
        cuts = np.array([r["cut"] for r in rows], dtype=float)
        x = cuts / k if k else cuts
        ax.plot(x, [r["success_rate"] for r in rows], "o-", color=color, label=label)
        err = [r.get("precision_error_median") for r in rows]
        if any(e is not None for e in err):
            ax2.plot(x, [np.nan if e is None else 1000 * e for e in err], "s--", ms=3, color=color, alpha=0.6)
    ax.set_xlabel(
        "fraction of coefficients removed (H / K)"
        if rows and rows[0].get("chunk")
        else "coefficients removed H"
    )
    ax.set_ylabel("replay success rate")
    ax.set_ylim(-0.03, 1.03)
    ax2.set_ylabel("median precision error (mm, dashed)")
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title(title or "Truncation: precision fails, coarse motion survives", fontsize=10)
    return _save(fig, path)
