"""The paper table's paired differences as a picture: where a baseline is ahead of csp or behind.

A table of 9 cells x 2 baselines x 2 chunk lengths, each ``-5 [-16, +7]``, makes the reader
do the comparison; the figure puts every paired difference (baseline minus csp, points, with
its 95% interval) on one axis per chunk length, with zero drawn, so "which differences are
real and in which direction" is read at a glance. Filled markers are the significant ones
(interval excludes zero), the same ``*`` the table prints. matplotlib is imported lazily and
used headless, and the file is written whole or not at all (:func:`csp_sim.plots.save_figure`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from csp_training.paper_table import cell_order, paired_differences


def differences(
    results: Sequence[dict[str, Any]],
) -> dict[int, dict[str, list[tuple[str, float, float, float, bool]]]]:
    """``{chunk: {baseline: [(task / noise, mean, lo, hi, significant), ...]}}`` in points,
    cells in table order: :func:`csp_training.paper_table.paired_differences` as points to draw."""
    return {
        k: {
            m: [
                (f"{task} / {noise}", 100 * d.mean, 100 * d.lo, 100 * d.hi, d.significant)
                for (task, noise), d in sorted(cells.items(), key=lambda c: cell_order(c[0]))
            ]
            for m, cells in by_method.items()
        }
        for k, by_method in sorted(paired_differences(results).items())
    }


def plot_differences(results: Sequence[dict[str, Any]], path: str | os.PathLike[str]) -> Path | None:
    """One panel per chunk length; ``None`` (nothing written) when no cell has both sides."""
    diffs = differences(results)
    if not diffs:
        return None
    from csp_sim.plots import pyplot, save_figure

    plt = pyplot()
    chunks = sorted(diffs)
    labels = {k: list(dict.fromkeys(row[0] for rows in diffs[k].values() for row in rows)) for k in chunks}
    width = max(6.0, 0.55 * max(len(v) for v in labels.values()) + 2.0)
    fig, axes = plt.subplots(len(chunks), 1, figsize=(width, 3.2 * len(chunks)), squeeze=False)
    colours = dict(zip(("no_hierarchy", "time_chunk"), plt.get_cmap("tab10").colors[:2], strict=True))
    legend: dict[str, Any] = {}
    for ax, k in zip(axes[:, 0], chunks, strict=True):
        baselines = list(diffs[k])
        step = 0.6 / max(len(baselines), 1)
        for j, m in enumerate(baselines):
            colour = colours.get(m, plt.get_cmap("tab10").colors[(2 + j) % 10])
            for label, mean, lo, hi, sig in diffs[k][m]:
                x = labels[k].index(label) + (j - (len(baselines) - 1) / 2) * step
                ax.errorbar(
                    x, mean, yerr=[[mean - lo], [hi - mean]], fmt="o", color=colour, ms=6,
                    mfc=colour if sig else "white", capsize=3, elinewidth=1.0,
                )  # fmt: skip
            legend.setdefault(f"{m} - csp", colour)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xticks(range(len(labels[k])), labels[k], rotation=30, ha="right", fontsize=8)
        ax.set_xlim(-0.6, len(labels[k]) - 0.4)
        ax.set_ylabel("points")
        ax.set_title(f"K = {k}: baseline minus csp (below 0: csp ahead)", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    handles = [axes[0, 0].plot([], [], "o", color=c, label=name)[0] for name, c in legend.items()]
    handles += [
        axes[0, 0].plot([], [], "o", color="k", label="filled: 95% interval excludes 0")[0],
        axes[0, 0].plot([], [], "o", color="k", mfc="white", label="hollow: it includes 0")[0],
    ]
    fig.legend(handles=handles, loc="upper center", ncol=len(handles), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()))
    try:
        return save_figure(fig, path)
    finally:
        plt.close(fig)
