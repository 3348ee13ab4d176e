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


def pyplot() -> Any:
    """matplotlib.pyplot on the headless Agg backend (imported only when a plot is made)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike[str]) -> Path:
    """Write ``fig`` as PNG under a temporary name and rename it into place (whole or not at all)."""
    out = Path(path)
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, out)
    return out


def plot_spectrum(result: SplitResult, path: str | os.PathLike[str], title: str = "") -> Path:
    """Mean DCT power (log) and cumulative energy, with cutoff, elbow and split marked."""
    plt = pyplot()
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
    return save_figure(fig, path)


def plot_truncation(
    curves: Mapping[str, Sequence[Mapping[str, Any]]], path: str | os.PathLike[str], title: str = ""
) -> Path:
    """Success rate (solid, left) and median precision error (dashed, right, log) vs removed coefficients.

    ``curves`` maps a label ``"<task> K=<k>"`` to rows with ``cut``, ``chunk``,
    ``success_rate`` and ``precision_error_median``. One panel per task; within a panel one
    colour per K, on an x axis of the *fraction* of the chunk removed so K=16 and K=64 align.
    """
    plt = pyplot()
    panels: dict[str, list[tuple[str, Sequence[Mapping[str, Any]]]]] = {}
    for label, rows in curves.items():
        panels.setdefault(label.split(" K=")[0], []).append((label, rows))
    n = len(panels)
    cols = min(2, n)
    nrows = (n + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 3.4 * nrows), squeeze=False)
    for ax, (task, series) in zip(axes.flat, panels.items(), strict=False):
        ax2 = ax.twinx()
        for i, (_label, rows) in enumerate(series):
            color = f"C{i}"
            k = float(rows[0]["chunk"])
            x = np.array([r["cut"] for r in rows], dtype=float) / k
            ax.plot(x, [r["success_rate"] for r in rows], "o-", color=color, label=f"K={int(k)} success")
            err = np.array(
                [
                    np.nan if r.get("precision_error_median") is None else 1000 * r["precision_error_median"]
                    for r in rows
                ]
            )
            ax2.semilogy(x, err, "s--", ms=3, color=color, alpha=0.7, label=f"K={int(k)} error")
        ax.set_title(task, fontsize=10)
        ax.set_ylim(-0.03, 1.03)
        ax.set_xlabel("fraction of coefficients removed (H / K)")
        ax.set_ylabel("replay success rate")
        ax2.set_ylabel("median precision error (mm)")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="center left")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.suptitle(title or "Truncation: precision fails, coarse motion survives", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, path)
