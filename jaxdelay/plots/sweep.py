"""Figures of a Monte-Carlo sweep (a ``jaxdelay.study.results.Results``), as free functions returning
``(fig, axes)``; drawing only: the numbers come from ``jaxdelay.study.summary``.

* ``plot_grid_heatmap``: one summary value (settling step, outcome rate, peak ratio) per cell of two grid
  axes, cells without a value hatched grey, the ``d = p`` bound outlined when the axes are ``p`` and ``d``;
* ``plot_outcome_rates``: stacked outcome rates per value of ``p - d`` (or a grid axis), with Wilson
  intervals on the converged rate and the not-settled share split into decaying and growing draws.

Each builds a fresh ``matplotlib.figure.Figure`` (no pyplot, no global state), like ``jaxdelay.plots.paper``.
"""

from __future__ import annotations

import math

import matplotlib
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study.stats import wilson_interval
from jaxdelay.study.summary import cell_grid, outcome_counts

__all__ = ["HEATMAP_VALUES", "plot_grid_heatmap", "plot_outcome_rates"]

# --- sweep summaries ------------------------------------------------------------------------------------

_SWEEP_FIGSIZE = (7.5, 6.3)  # 900 px wide at save's 120 dpi
_RATES_FIGSIZE = (7.5, 5.0)
_ANNOTATE_MAX = 15  # annotate heatmap cells when neither axis has more values than this
_MISSING_STYLE = dict(facecolor="0.88", edgecolor="0.62", hatch="///", linewidth=0.0)
_BOUND_COLOR = "#e8175d"
_AXIS_LABELS = {
    "p": "p (regulator's delay bound, steps)",
    "d": "d (plant delay, steps)",
    "p - d": "p - d (delay bound minus plant delay, steps)",
}
_OUTCOME_COLORS = {"converged": "#1b9e77", "not_settled": "#e6ab02", "diverged": "#b2182b", "non_finite": "#4d4d4d"}
_GROWING_COLOR = "#d95f02"  # not settled and growing: between not_settled's yellow and diverged's red
_RATE_CONFIDENCE = 0.95

# value -> (kind, what it is (axes title), colourbar label, why a cell can lack it). kind: "step" (log: the
# d <= p cells settle in tens of steps, the d > p ones in hundreds, and a linear scale makes the former one
# shade), "rate" (linear on [0, 1]), "ratio" (log) or "linear" (linear over the values shown: a decay rate, an
# excess over the oracle's settling, which can be 0 or negative). "failure_rate" is 1 - converged_rate.
_HEATMAP = {
    "settle_median": (
        "step",
        "Median settling step",
        "settling step (median over converged draws, log scale)",
        "no converged draw",
    ),
    "settle_p90": (
        "step",
        "90th-percentile settling step",
        "settling step (90th percentile over converged draws, log scale)",
        "no converged draw",
    ),
    "converged_rate": ("rate", "Converged rate", "converged (fraction of draws)", "no draws"),
    "failure_rate": ("rate", "Failure rate (1 - converged rate)", "not converged (fraction of draws)", "no draws"),
    "not_settled_rate": ("rate", "Not-settled rate", "not settled (fraction of draws)", "no draws"),
    "diverged_rate": ("rate", "Diverged rate", "diverged (fraction of draws)", "no draws"),
    "non_finite_rate": ("rate", "Non-finite rate", "non-finite (fraction of draws)", "no draws"),
    "peak_ratio_median": (
        "ratio",
        "Median peak ratio",
        r"peak ratio $\max\,|x_k|\,/\,|x_0|$ (median, log scale)",
        "no peak_ratio data",
    ),
    "peak_ratio_p90": (
        "ratio",
        "90th-percentile peak ratio",
        r"peak ratio $\max\,|x_k|\,/\,|x_0|$ (90th percentile, log scale)",
        "no peak_ratio data",
    ),
    "decay_rate_median": (
        "linear",
        "Median decay rate",
        r"decay rate, decades per step (median over draws with a rate: $-$slope of $\log_{10}|x_k|$)",
        "no draw with a decay rate",
    ),
    "transient_rate_median": (
        "linear",
        "Median transient rate",
        r"transient rate, decades per step (median over draws with one: 5 decades from $10^{-1}|x_0|$ to "
        r"$10^{-6}|x_0|$)",
        "no draw with a transient rate",
    ),
    "excess_settle_median": (
        "linear",
        "Median settling step beyond the known-plant oracle's",
        "settling step minus the oracle's on the same draw (median over converged draws)",
        "no converged draw",
    ),
}
#: Values taken over the converged draws only: censored where some draws of a cell did not converge.
_CENSORABLE = ("settle_median", "settle_p90", "excess_settle_median")
#: The summary values ``plot_grid_heatmap`` can show.
HEATMAP_VALUES = tuple(_HEATMAP)


#: Columns (and groupings) counted in sampling steps: their axes say what a step is in seconds.
_STEP_COLUMNS = (
    "p",
    "d",
    "p - d",
    "k0",
    "settle_step",
    "oracle_settle_step",
    "excess_settle",
    "diverge_step",
    "decade1_step",
    "decade2_step",
    "decade3_step",
    "decade6_step",
    "delay_change_step",
    "d_after",
    "jitter_lo",
    "jitter_hi",
    "ramp_from",
    "ramp_to",
    "psi_argmax",
)


def _axis_label(name: str, results) -> str:
    """The axis label of a column or grouping; one counted in steps also gives a step in seconds where the
    results' spec has the sampling period T, so that both units can be read off."""
    label = _AXIS_LABELS.get(name, name)
    T = results.spec.get("T")
    return f"{label}; 1 step = {T:g} s" if T and name in _STEP_COLUMNS else label


def _fmt_cell(v: float, kind: str) -> str:
    if kind == "ratio" and abs(v) >= 1e4:
        mantissa, exponent = f"{v:.1e}".split("e")
        return f"{mantissa}e{int(exponent)}"
    return f"{v:.4g}" if kind == "step" else f"{v:.3g}"


def _text_color(rgba) -> str:
    r, g, b = rgba[:3]
    return "black" if 0.2126 * r + 0.7152 * g + 0.0722 * b > 0.45 else "white"


def _category_ticks(axis, values, max_labels: int = 20) -> None:
    step = max(1, math.ceil(len(values) / max_labels))
    ticks = list(range(0, len(values), step))
    axis.set_ticks(ticks, labels=[str(values[i]) for i in ticks])
    axis.set_ticks(np.arange(len(values) + 1) - 0.5, minor=True)


def _bound_segments(yvals, xvals, x: str, y: str):
    """Cell edges between ``d <= p`` and ``d > p`` cells, as line segments in image coordinates, and which
    sides of them hold ``d > p`` (words for the legend)."""
    try:
        ys, xs = np.asarray(yvals, dtype=np.float64), np.asarray(xvals, dtype=np.float64)
    except (TypeError, ValueError):
        return [], ""
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    p, d = (yy, xx) if y == "p" else (xx, yy)
    beyond = d > p
    segments = []
    for i, j in zip(*np.nonzero(beyond[:, 1:] != beyond[:, :-1]), strict=True):
        segments.append([(j + 0.5, i - 0.5), (j + 0.5, i + 0.5)])
    for i, j in zip(*np.nonzero(beyond[1:, :] != beyond[:-1, :]), strict=True):
        segments.append([(j - 0.5, i + 0.5), (j + 0.5, i + 0.5)])
    sides = ""
    if np.all(np.diff(ys) > 0) and np.all(np.diff(xs) > 0):
        sides = "right of and below" if x == "d" else "above and left of"
    return segments, sides


def _censored_patch(x, y, label=None) -> Rectangle:
    return Rectangle(
        (x - 0.45, y - 0.45),
        0.9,
        0.9,
        fill=False,
        edgecolor="white",
        ls=(0, (2, 1.5)),
        lw=1.4,
        zorder=3,
        gid="censored",
        label=label,
    )


def _figure(ax, figsize):
    """``(fig, ax)``: the given axes and their figure (to compose figures of one's own), or a new figure."""
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot()


def plot_grid_heatmap(results, value: str = "settle_median", *, x=None, y=None, title=None, annotate=None, ax=None):
    """One summary value per cell of two grid axes of a sweep, as a heatmap.

    Args:
        results: a ``jaxdelay.study.results.Results`` on a grid of at least two axes.
        value: one of ``HEATMAP_VALUES``: ``"settle_median"``, ``"settle_p90"`` (settling step of the
            converged draws), ``"converged_rate"``, ``"failure_rate"`` (1 - converged rate),
            ``"not_settled_rate"``, ``"diverged_rate"``, ``"non_finite_rate"`` (fractions of draws, colour
            scale fixed to [0, 1]), ``"peak_ratio_median"``, ``"peak_ratio_p90"`` (log colour scale; a
            non-positive ratio, from ``x0 = 0``, takes the bottom colour). Settling steps are drawn on a log
            colour scale too, so that cells of tens and of hundreds of steps are told apart.
            ``"decay_rate_median"`` (decades per step, over the draws with ``decay_defined``),
            ``"transient_rate_median"`` (decades per step, over the draws with ``transient_defined``) and
            ``"excess_settle_median"`` (settling step minus the oracle's, over the converged draws) need a
            sweep with the rate columns and use a linear scale over the values shown.
        x, y: grid axis names for the columns and rows; by default ``y`` is the first grid axis and ``x``
            the second (for the default study: rows ``p``, columns ``d``). With more than two grid axes
            the draws of all values of the others are pooled into each (y, x) cell (the summary is taken
            over the pooled draws, not averaged over cells), and the title says so.
        title: figure title (suptitle).
        ax: draw into these matplotlib axes (a figure of one's own); default a new figure. The legend is then
            drawn inside these axes rather than below the figure, which is the caller's.
        annotate: write each cell's value in it; ``None`` = when neither axis has more than 15 values.

    Cells without a value (no converged draw for a settling step, no draws for a rate) are hatched grey,
    not coloured as 0, and explained in the legend (below the figure, or inside ``ax`` when given). A settling
    quantile taken over the converged draws of a cell where some draws did not converge is censored (biased
    low); those cells are outlined (patches of ``axes[0]`` with gid ``"censored"``) and the legend says so. When
    the axes are ``p`` and ``d`` a line runs along the cell edges between ``d <= p`` and ``d > p`` (the plant
    delay beyond the regulator's bound).

    Returns:
        ``(fig, axes)`` with ``axes = [heatmap, colourbar]``. The heatmap is ``axes[0].images[0]``, whose
        array is the value masked where missing (rows = ``y`` values from the bottom up, columns = ``x``
        values); the cell annotations are the texts of ``axes[0]`` with gid ``"cell-value"``.
    """
    if value not in _HEATMAP:
        raise ValueError(f"value must be one of {list(HEATMAP_VALUES)}, got {value!r}")
    kind, what, cbar_label, missing_reason = _HEATMAP[value]
    values, counts, converged, y, x, yvals, xvals, pooled = cell_grid(results, value, x, y)
    ny, nx = values.shape
    masked = np.ma.masked_invalid(values)
    finite = values[np.isfinite(values)]

    if kind == "rate":
        norm = Normalize(0.0, 1.0)
        shown = masked
    elif kind == "linear":  # a rate or a difference of steps: may be 0 or negative, so no log scale
        lo = float(finite.min()) if finite.size else 0.0
        hi = float(finite.max()) if finite.size else 1.0
        norm = Normalize(lo, hi if hi > lo else lo + 1.0)
        shown = masked
    else:
        positive = finite[finite > 0]
        lo = float(positive.min()) if positive.size else 1.0
        hi = float(positive.max()) if positive.size else 10.0
        norm = LogNorm(lo, hi if hi > lo else lo * 10.0)
        # The non-positive ones (a ratio from x0 = 0, a settling step 0) take the bottom colour, the missing
        # ones stay masked.
        shown = np.ma.masked_invalid(np.where(values > 0, values, lo))
        shown.mask = masked.mask
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad=(0.0, 0.0, 0.0, 0.0))

    own = ax is None
    fig, ax = _figure(ax, _SWEEP_FIGSIZE)
    # The missing cells are transparent in the image and show this hatched background.
    ax.add_patch(Rectangle((-0.5, -0.5), nx, ny, zorder=0, **_MISSING_STYLE))
    image = ax.imshow(shown, cmap=cmap, norm=norm, origin="lower", aspect="auto", interpolation="nearest", zorder=1)
    ax.set_xlim(-0.5, nx - 0.5)
    ax.set_ylim(-0.5, ny - 0.5)
    _category_ticks(ax.xaxis, xvals)
    _category_ticks(ax.yaxis, yvals)
    ax.grid(True, which="minor", color="white", lw=0.8)
    ax.tick_params(which="minor", length=0)
    ax.set_xlabel(_axis_label(x, results))
    ax.set_ylabel(_axis_label(y, results))

    if annotate is None:
        annotate = nx <= _ANNOTATE_MAX and ny <= _ANNOTATE_MAX
    # A settling quantile over the converged draws of a cell where some did not converge is censored: the
    # draws that never settled would have pushed it up. Such cells are outlined, annotated or not.
    censored = (value in _CENSORABLE) & np.isfinite(values) & (converged < counts)
    partial = bool(np.any(censored))
    for i, j in zip(*np.nonzero(censored), strict=True):
        ax.add_patch(_censored_patch(j, i))
    if annotate:
        size = 9 if max(nx, ny) <= 10 else 7.5 if max(nx, ny) <= 12 else 6.5
        for i, j in zip(*np.nonzero(np.isfinite(values)), strict=True):
            color = _text_color(cmap(norm(float(shown[i, j]))))
            # A settling quantile of a few converged draws says little: show how many it is taken over.
            below = value in _CENSORABLE and converged[i, j] < counts[i, j]
            ax.text(
                j,
                i + (0.1 if below else 0.0),
                _fmt_cell(float(values[i, j]), kind),
                ha="center",
                va="center",
                fontsize=size,
                zorder=4,
                color=color,
                gid="cell-value",
            )
            if below:
                ax.text(
                    j,
                    i - 0.22,
                    f"{converged[i, j]}/{counts[i, j]}",
                    ha="center",
                    va="center",
                    fontsize=size - 2,
                    zorder=4,
                    color=color,
                    gid="cell-count",
                )

    handles = []
    if partial:
        handles.append(_censored_patch(0, 0, label="censored: some draws of the cell never settled (outlined)"))
    if annotate and partial:
        handles.append(
            Line2D(
                [],
                [],
                ls="none",
                marker="$k/n$",
                markersize=14,
                color="0.25",
                label="small figures: converged draws / draws in the cell, where not all converged",
            )
        )
    if np.any(~np.isfinite(values)):
        handles.append(Patch(label=f"no value: {missing_reason} in the cell", **_MISSING_STYLE))
    if {x, y} == {"p", "d"}:
        segments, sides = _bound_segments(yvals, xvals, x, y)
        if segments:
            ax.add_collection(LineCollection(segments, colors=_BOUND_COLOR, linewidths=2.5, zorder=3, capstyle="round"))
            where = f"cells {sides} the line" if sides else "cells on the far side of the line"
            handles.append(
                Line2D(
                    [],
                    [],
                    color=_BOUND_COLOR,
                    lw=2.5,
                    label=f"d = p, the bound: {where} have d > p (delay beyond the bound)",
                )
            )
    if handles and own:
        fig.legend(handles=handles, loc="outside lower center", fontsize=8, frameon=False, handlelength=2.5)
    elif handles:  # axes of the caller's figure: the legend stays inside them
        ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.85, handlelength=2.5)

    cbar = fig.colorbar(image, ax=ax, pad=0.02)
    T = results.spec.get("T")
    # Where the spec has T, the label says what a step is in seconds (the settle_time column holds them).
    cbar.set_label(f"{cbar_label}; 1 step = {T:g} s" if kind == "step" and T else cbar_label)
    n_cell = np.unique(counts)
    n_text = f"{n_cell[0]} draws per cell" if n_cell.size == 1 else f"{n_cell.min()}-{n_cell.max()} draws per cell"
    pooled_text = f", pooled over {', '.join(pooled)}" if pooled else ""
    ax.set_title(f"{what} per ({y}, {x}) cell ({n_text}{pooled_text})", fontsize=10)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig, np.array([ax, cbar.ax])


def plot_outcome_rates(results, *, by=None, title=None, ax=None):
    """The share of each outcome (``jaxdelay.loop.metrics.OUTCOMES``) per value of one grouping, as stacked bars.

    Args:
        results: a ``jaxdelay.study.results.Results``.
        by: ``"p - d"`` (the delay bound minus the plant delay, per draw; offered when there are ``p``
            and ``d`` columns, and the default then; negative = delay beyond the bound, shaded), a grid
            axis name, or any numeric column (binned into at most 8 quantile bins when it has more than
            12 values). Default: ``"p - d"`` if available, else the first grid axis.
        title: figure title (suptitle).
        ax: draw into these matplotlib axes (a figure of one's own); default a new figure. The legend is then
            drawn inside these axes rather than below the figure, which is the caller's.

    Counts come from the per-draw columns. With a ``growing`` column (a sweep's results) the not-settled share
    is two segments, ``"not_settled, decaying"`` and ``"not_settled, growing"`` (hatched). The converged share
    (the bottom of each bar) carries its
    Wilson 95% interval (``jaxdelay.study.stats.wilson_interval``) and each bar is labelled with its number of
    draws.

    Returns:
        ``(fig, axes)`` with ``axes = [bars]``.
    """
    by, groups, counts, growing = outcome_counts(results, by)
    n = counts.sum(axis=1)
    rates = counts / np.maximum(n, 1)[:, None]
    xs = np.arange(groups.size)
    # (label, share, colour, hatch) from the bottom up; with a growing column the not-settled share is split,
    # so that a short horizon cannot pass growing draws off as slow ones.
    segments = [(name, rates[:, o], _OUTCOME_COLORS[name], None) for o, name in enumerate(OUTCOMES)]
    if growing is not None:
        o = OUTCOMES.index("not_settled")
        segments[o : o + 1] = [
            (
                "not_settled, decaying",
                (counts[:, o] - growing) / np.maximum(n, 1),
                _OUTCOME_COLORS["not_settled"],
                None,
            ),
            ("not_settled, growing", growing / np.maximum(n, 1), _GROWING_COLOR, "///"),
        ]

    own = ax is None
    fig, ax = _figure(ax, _RATES_FIGSIZE)
    handles = []
    if by == "p - d" and np.any(groups < 0):
        beyond = Patch(facecolor="0.9", label="p - d < 0: delay beyond the bound")
        ax.axvspan(-0.5, int(np.sum(groups < 0)) - 0.5, zorder=0, facecolor="0.9", edgecolor="none")
        handles.append(beyond)
    bottom = np.zeros(groups.size)
    for o, (label, share, color, hatch) in enumerate(segments):
        hatched = {} if hatch is None else {"hatch": hatch, "edgecolor": "white", "linewidth": 0.0}
        bars = ax.bar(xs, share, 0.78, bottom=bottom, color=color, label=label, zorder=2, **hatched)
        handles.insert(o, bars)
        bottom += share
    low, high = wilson_interval(counts[:, 0], n, _RATE_CONFIDENCE)
    conv = rates[:, 0]
    interval = ax.errorbar(
        xs,
        conv,
        yerr=np.stack([conv - low, high - conv]),
        fmt="none",
        ecolor="black",
        elinewidth=1.0,
        capsize=3,
        zorder=3,
        label=f"converged: Wilson {100 * _RATE_CONFIDENCE:g}% interval",
    )
    handles.insert(len(segments), interval)
    many = groups.size > 16
    for xi, ni in zip(xs, n, strict=True):
        ax.text(
            xi,
            1.015,
            f"n={ni}",
            ha="center",
            va="bottom",
            fontsize=7 if many else 8,
            rotation=90 if many else 0,
            gid="group-n",
        )
    ax.set_xlim(-0.6, groups.size - 0.4)
    ax.set_ylim(0.0, 1.13 if many else 1.08)
    ax.set_yticks(np.linspace(0.0, 1.0, 6))
    ax.grid(True, axis="y", alpha=0.3, zorder=0)
    # Binned columns are keyed by their bins' lower edges: three digits say enough.
    labels = [float(f"{g:.3g}") for g in groups.tolist()] if groups.dtype.kind == "f" else groups.tolist()
    _category_ticks(ax.xaxis, labels, max_labels=40)
    ax.tick_params(which="minor", length=0)
    ax.set_xlabel(_axis_label(by, results))
    ax.set_ylabel("fraction of draws")
    ax.set_title(f"Outcome of the draws by {by} ({int(n.sum())} draws)", fontsize=10)
    if own:
        fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    else:  # axes of the caller's figure: the legend stays inside them
        ax.legend(handles=handles, loc="lower left", ncol=2, fontsize=7, framealpha=0.85)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig, np.array([ax])
