"""The figure of a paired comparison on common draws (``jaxdelay.study.compare.Comparison``): drawing only."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

__all__ = ["plot_comparison"]


def plot_comparison(comparison, ax=None):
    """Per variant, the median paired difference of the metric with its interval, for every grid cell (and
    all draws, first), against the baseline at 0. ``ax``: draw into these axes (a figure of one's own);
    default a new figure. Returns ``(fig, ax)``."""
    if ax is None:
        fig = Figure(figsize=(8.0, 4.8), layout="constrained")
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    variants = list(dict.fromkeys(row["variant"] for row in comparison.rows))
    cells = list(dict.fromkeys(row["cell"] for row in comparison.rows))
    labels = []
    for cell in cells:
        where = comparison.cell_values(cell)
        labels.append("all" if cell is None else ", ".join(f"{k}={v}" for k, v in where.items()))
    width = 0.8 / max(len(variants), 1)
    for j, name in enumerate(variants):
        rows = {row["cell"]: row for row in comparison.rows if row["variant"] == name}
        x = np.arange(len(cells)) + (j - (len(variants) - 1) / 2) * width
        median = np.array([np.nan if rows[c]["median"] is None else rows[c]["median"] for c in cells])
        low = np.array([np.nan if rows[c]["low"] is None else rows[c]["low"] for c in cells])
        high = np.array([np.nan if rows[c]["high"] is None else rows[c]["high"] for c in cells])
        errors = np.vstack([np.nan_to_num(median - low), np.nan_to_num(high - median)])
        ax.errorbar(x, median, yerr=errors, fmt="o", capsize=2, markersize=4, label=name)
    ax.axhline(0.0, color="0.3", linewidth=0.8)
    ax.set_xticks(np.arange(len(cells)), labels, rotation=90 if len(cells) > 8 else 0, fontsize=7)
    ax.set_ylabel(f"{comparison.metric}: variant - {comparison.baseline}")
    ax.set_title(f"Paired differences on common draws, median and {100 * comparison.confidence:g}% interval")
    ax.legend(fontsize=8)
    return fig, ax
