"""Figures in the style of the paper's Figs. 2-7, as free functions returning ``(fig, axes)``.

Every function builds a fresh ``matplotlib.figure.Figure`` (no pyplot, no global state, nothing shown),
so it is safe under the Agg backend, in threads and in tests; write it with ``fig.savefig(path)`` or
``save``. Each figure has two panels sharing the legend:

* top: the signal on a **linear** axis over the transient window (the first ``n_show`` steps), the
  paper's view;
* bottom: its magnitude on a **log** axis over the whole horizon, which shows the convergence to zero
  that the linear view flattens into the axis after a few dozen steps.

Inputs are plain arrays with the step on the last axis (a ``Trajectory``'s fields). Non-finite samples
are left out of the lines rather than breaking the axis limits, and exact zeros are left out of the
log panel.

Two more figures summarise a Monte-Carlo sweep (a ``jaxdelay.results.Results``):

* ``plot_grid_heatmap``: one summary value (settling step, outcome rate, peak ratio) per cell of two grid
  axes, cells without a value hatched grey, the ``d = p`` bound outlined when the axes are ``p`` and ``d``;
* ``plot_outcome_rates``: stacked outcome rates per value of ``p - d`` (or a grid axis), with Wilson
  intervals on the converged rate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import FixedLocator, LogFormatterSciNotation, NullLocator

from jaxdelay.config import PAPER_THETA0_PHI, PAPER_THETA0_PSI
from jaxdelay.metrics import OUTCOMES
from jaxdelay.results import Results
from jaxdelay.stats import wilson_interval

__all__ = [
    "HEATMAP_VALUES",
    "plot_eta",
    "plot_grid_heatmap",
    "plot_inputs",
    "plot_outcome_rates",
    "plot_states",
    "save",
    "settings_title",
    "transient_window",
]

_FIGSIZE = (8.0, 6.4)


def _fmt(value) -> str:
    """A number as short as it reads: 2.0 -> '2', 0.01 -> '0.01', 1e-08 -> '1e-08'."""
    return f"{float(value):g}"


def _fmt_delays(d) -> str:
    ds = [int(v) for v in np.atleast_1d(np.asarray(d))]
    if len(ds) == 1:
        return f"d = {ds[0]}"
    if len(ds) > 2 and ds == list(range(ds[0], ds[0] + len(ds))):
        return f"d = {ds[0]}..{ds[-1]}"
    return "d = " + ", ".join(str(v) for v in ds)


def _fmt_theta0(theta0) -> str:
    if theta0 is None:
        return f"[{_fmt(PAPER_THETA0_PHI)}, {_fmt(PAPER_THETA0_PSI)}, ..., {_fmt(PAPER_THETA0_PSI)}]"
    values = [_fmt(v) for v in np.asarray(theta0, dtype=np.float64).ravel()]
    if len(values) > 4:
        values = values[:2] + ["..."] + values[-1:]
    return "[" + ", ".join(values) + "]"


def _fmt_P0(P0) -> str:
    arr = np.asarray(P0, dtype=np.float64)
    if arr.ndim == 0:
        return f"{_fmt(arr)} I"
    return f"{arr.shape[0]}x{arr.shape[1]} matrix"


def settings_title(*, p, d, x0, P0, theta0, phi_min, gamma_min) -> str:
    r"""The run's settings as one line of mathtext, for a figure title.

    ``d`` is one delay or a sequence (shown as ``d = 0..5`` when consecutive); ``theta0 = None`` is the
    paper's ``[0.1, 0.4, ..., 0.4]``; a scalar ``P0`` is shown as ``P0 I``.

    >>> settings_title(p=5, d=range(6), x0=2.0, P0=5.0, theta0=None, phi_min=0.5, gamma_min=0.01)
    '$p$ = 5, $d$ = 0..5, $x_0$ = 2, $P_0$ = 5 I, $\\hat\\theta_0$ = [0.1, 0.4, ..., 0.4], $\\phi_{min}$ = 0.5, $\\gamma_{min}$ = 0.01'
    """
    delays = _fmt_delays(d).replace("d =", "$d$ =")
    return (
        f"$p$ = {int(p)}, {delays}, $x_0$ = {_fmt(x0)}, $P_0$ = {_fmt_P0(P0)}, "
        rf"$\hat\theta_0$ = {_fmt_theta0(theta0)}, $\phi_{{min}}$ = {_fmt(phi_min)}, "
        rf"$\gamma_{{min}}$ = {_fmt(gamma_min)}"
    )


def transient_window(values, *, frac: float = 1e-3, margin: float = 1.5, minimum: int = 20) -> int:
    """How many leading steps to show on a linear axis so that every trace's transient is visible.

    For each trace (last axis = step) find the first step after which it stays within ``frac`` of its
    own peak magnitude (a non-finite sample never qualifies); take the latest such step over all traces,
    stretch it by ``margin`` and round up to a multiple of 10, between ``minimum`` and the horizon.
    A trace that never settles, or is all zero, asks for the whole horizon or nothing respectively.
    """
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] == 0:
        raise ValueError(f"values must have a non-empty step axis (the last), got shape {arr.shape}")
    arr = arr.reshape(-1, arr.shape[-1])
    n = arr.shape[-1]
    magnitude = np.where(np.isfinite(arr), np.abs(arr), np.inf)
    bound = frac * np.max(np.where(np.isfinite(magnitude), magnitude, 0.0), axis=-1, keepdims=True)
    ok = magnitude <= bound
    trailing = np.logical_and.accumulate(ok[:, ::-1], axis=-1).sum(axis=-1)
    latest = int(np.max(n - trailing))  # n when the last sample of some trace is outside its band
    window = int(math.ceil(margin * latest / 10.0)) * 10
    return int(min(n, max(minimum, window)))


def _finite(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    return np.where(np.isfinite(a), a, np.nan)


def _positive_abs(a: np.ndarray) -> np.ndarray:
    m = np.abs(_finite(a))
    return np.where(m > 0, m, np.nan)


def _decade_ticks(ax, max_ticks: int = 7) -> None:
    """Log-axis ticks on whole decades spaced 1, 2, 5, 10, 20, ... apart (at most ``max_ticks``).

    Matplotlib's default over ~100 decades lands on odd exponents (1e5, 1e-16, 1e-37); this keeps the
    labels round. A panel without positive data is left alone.
    """
    lo, hi = ax.get_ylim()
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        return
    # Whole decades around the data, within normal float64 (10.0**e underflows/overflows beyond).
    e_lo = max(math.floor(math.log10(lo)), -307)
    e_hi = min(max(math.ceil(math.log10(hi)), e_lo + 1), 308)
    for step in (1, 2, 5, 10, 20, 25, 50, 100, 200, 500, 1000):
        ticks = [e for e in range(math.ceil(e_lo / step) * step, e_hi + 1, step)]
        if len(ticks) <= max_ticks:
            break
    ax.set_ylim(10.0**e_lo, 10.0**e_hi)
    ax.yaxis.set_major_locator(FixedLocator([10.0**e for e in ticks]))
    ax.yaxis.set_major_formatter(LogFormatterSciNotation())
    ax.yaxis.set_minor_locator(NullLocator())


def _two_panels(title: str | None) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=_FIGSIZE, layout="constrained")
    axes = np.asarray(fig.subplots(2, 1, height_ratios=(3, 2)))
    if title:
        fig.suptitle(title, fontsize=10)
    for ax in axes:
        ax.grid(True, which="major", alpha=0.3)
        ax.set_xlabel("step $k$")
    return fig, axes


def _check_traces(name: str, values, labels_count: int | None = None) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[-1] == 0:
        raise ValueError(f"{name} must be (n_steps,) or (n_traces, n_steps) with n_steps >= 1, got {arr.shape}")
    if labels_count is not None and arr.shape[0] != labels_count:
        raise ValueError(f"{name} has {arr.shape[0]} traces but {labels_count} delays were given")
    return arr


def _resolve_window(n_show, n: int, values) -> int:
    if n_show is None:
        return transient_window(values)
    n_show = int(n_show)
    if n_show < 1:
        raise ValueError(f"n_show must be >= 1, got {n_show}")
    return min(n_show, n)


def _per_delay(values, ds, *, symbol: str, name: str, title, n_show) -> tuple[Figure, np.ndarray]:
    ds = [int(d) for d in np.atleast_1d(np.asarray(ds))]
    arr = _check_traces(name, values, len(ds))
    n = arr.shape[-1]
    shown = _resolve_window(n_show, n, arr)
    fig, (top, bottom) = _two_panels(title)
    steps = np.arange(n)
    colors = [f"C{i % 10}" for i in range(len(ds))]
    for trace, d, color in zip(arr, ds, colors, strict=True):
        top.plot(steps[:shown], _finite(trace[:shown]), color=color, lw=1.3, label=f"d = {d}")
        bottom.semilogy(steps, _positive_abs(trace), color=color, lw=1.0, label=f"d = {d}")
    top.axhline(0.0, color="0.4", lw=0.6, zorder=0)
    top.set_xlim(0, max(shown - 1, 1))
    top.set_ylabel(f"${symbol}$")
    top.set_title(f"${symbol}$, first {shown} steps (linear)", fontsize=9)
    top.legend(loc="upper right", fontsize=8, ncol=2 if len(ds) > 3 else 1, framealpha=0.9)
    bottom.set_xlim(0, max(n - 1, 1))
    _decade_ticks(bottom)
    bottom.set_ylabel(f"$|{symbol}|$")
    bottom.set_title(f"$|{symbol}|$, all {n} steps (log)", fontsize=9)
    return fig, np.array([top, bottom])


def plot_states(x, ds: Sequence[int], *, title: str | None = None, n_show: int | None = None):
    """The state ``x_k`` against step for several delays, one line per ``d`` (the paper's Figs. 4 and 7).

    Args:
        x: shape ``(len(ds), n_steps)`` (or ``(n_steps,)`` with one delay), e.g. ``Trajectory.x``.
        ds: the delay of each row, for the legend ``d = ..``.
        title: figure title (e.g. from ``settings_title``).
        n_show: steps in the linear panel; ``None`` picks ``transient_window(x)``.

    Returns:
        ``(fig, axes)`` with ``axes = [linear transient, log magnitude]``.
    """
    return _per_delay(x, ds, symbol="x_k", name="x", title=title, n_show=n_show)


def plot_inputs(u, ds: Sequence[int], *, title: str | None = None, n_show: int | None = None):
    """The control input ``u_k`` (15) against step for several delays (the paper's Figs. 3 and 6).

    Arguments and return value as ``plot_states``.
    """
    return _per_delay(u, ds, symbol="u_k", name="u", title=title, n_show=n_show)


def plot_eta(eta, eta_hat, *, title: str | None = None, n_show: int | None = None):
    r"""``eta_k`` (8) and its estimate ``eta_hat_k`` (9) against step for one run (the paper's Figs. 2, 5).

    Args:
        eta, eta_hat: shape ``(n_steps,)``, e.g. ``Trajectory.eta[i]`` and ``Trajectory.eta_hat[i]``.
        title: figure title.
        n_show: steps in the linear panel; ``None`` picks ``transient_window`` of both traces.

    Returns:
        ``(fig, axes)`` with ``axes = [linear transient, log magnitude]``.
    """
    eta = np.asarray(eta, dtype=np.float64)
    eta_hat = np.asarray(eta_hat, dtype=np.float64)
    if eta.ndim != 1 or eta.shape != eta_hat.shape or eta.shape[0] == 0:
        raise ValueError(f"eta and eta_hat must be 1-D of one non-empty length, got {eta.shape} and {eta_hat.shape}")
    n = eta.shape[0]
    shown = _resolve_window(n_show, n, np.stack([eta, eta_hat]))
    fig, (top, bottom) = _two_panels(title)
    steps = np.arange(n)
    traces = (
        (eta, r"$\eta_k$ (8)", dict(color="C0", lw=1.6)),
        (eta_hat, r"$\hat\eta_k$ (9)", dict(color="C3", lw=1.2, ls="--")),
    )
    for trace, label, style in traces:
        top.plot(steps[:shown], _finite(trace[:shown]), label=label, **style)
        bottom.semilogy(steps, _positive_abs(trace), label=label, **style)
    top.axhline(0.0, color="0.4", lw=0.6, zorder=0)
    top.set_xlim(0, max(shown - 1, 1))
    top.set_ylabel(r"$\eta_k$, $\hat\eta_k$")
    top.set_title(f"first {shown} steps (linear)", fontsize=9)
    top.legend(loc="upper right", fontsize=9, framealpha=0.9)
    bottom.set_xlim(0, max(n - 1, 1))
    _decade_ticks(bottom)
    bottom.set_ylabel(r"$|\eta_k|$, $|\hat\eta_k|$")
    bottom.set_title(f"magnitudes, all {n} steps (log)", fontsize=9)
    return fig, np.array([top, bottom])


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
_RATE_CONFIDENCE = 0.95

# value -> (kind, what it is (axes title), colourbar label, why a cell can lack it). kind: "step" (linear,
# from 0), "rate" (linear on [0, 1]) or "ratio" (log). "failure_rate" is 1 - converged_rate.
_HEATMAP = {
    "settle_median": (
        "step", "Median settling step", "settling step (median over converged draws)", "no converged draw"
    ),
    "settle_p90": (
        "step", "90th-percentile settling step", "settling step (90th percentile over converged draws)",
        "no converged draw",
    ),
    "converged_rate": ("rate", "Converged rate", "converged (fraction of draws)", "no draws"),
    "failure_rate": ("rate", "Failure rate (1 - converged rate)", "not converged (fraction of draws)", "no draws"),
    "not_settled_rate": ("rate", "Not-settled rate", "not settled (fraction of draws)", "no draws"),
    "diverged_rate": ("rate", "Diverged rate", "diverged (fraction of draws)", "no draws"),
    "non_finite_rate": ("rate", "Non-finite rate", "non-finite (fraction of draws)", "no draws"),
    "peak_ratio_median": (
        "ratio", "Median peak ratio", r"peak ratio $\max\,|x_k|\,/\,|x_0|$ (median, log scale)", "no peak_ratio data"
    ),
    "peak_ratio_p90": (
        "ratio", "90th-percentile peak ratio", r"peak ratio $\max\,|x_k|\,/\,|x_0|$ (90th percentile, log scale)",
        "no peak_ratio data",
    ),
}
#: The summary values ``plot_grid_heatmap`` can show.
HEATMAP_VALUES = tuple(_HEATMAP)


def _axis_label(name: str) -> str:
    return _AXIS_LABELS.get(name, name)


def _cell_grid(results, value: str, x, y):
    """The chosen value on the (y, x) grid: ``(values[ny, nx] with NaN = missing, draws[ny, nx],
    converged draws[ny, nx], y, x, y values, x values, names of the pooled axes)``."""
    axes = list(results.grid_axes)
    names = [name for name, _ in axes]
    if len(axes) < 2:
        raise ValueError(f"plot_grid_heatmap needs results on a grid of at least two axes, got grid axes {names}")
    for which, name in (("x", x), ("y", y)):
        if name is not None and name not in names:
            raise ValueError(f"{which} must be one of the grid axes {names}, got {name!r}")
    if y is None:
        y = next(name for name in names if name != x)
    if x is None:
        x = next(name for name in names if name != y)
    if x == y:
        raise ValueError(f"x and y must be two different grid axes, got x = y = {x!r}")
    iy, ix = names.index(y), names.index(x)
    yvals, xvals = axes[iy][1], axes[ix][1]
    pooled = [name for name in names if name not in (x, y)]
    if pooled:  # regroup the draws on the (y, x) grid, every value of the other axes together
        position = np.unravel_index(results.columns["cell"], tuple(len(v) for _, v in axes))
        cell = (position[iy] * len(xvals) + position[ix]).astype(np.int64)
        results = Results({**results.columns, "cell": cell}, grid_axes=[(y, yvals), (x, xvals)])
        iy, ix = 0, 1
    shape = tuple(len(v) for _, v in results.grid_axes)
    values = np.full((len(yvals), len(xvals)), np.nan)
    counts = np.zeros((len(yvals), len(xvals)), dtype=np.int64)
    converged = np.zeros_like(counts)
    for row in results.summary().rows[1:]:
        position = np.unravel_index(row["cell"], shape)
        at = (position[iy], position[ix])
        counts[at] = row["n"]
        converged[at] = row["converged_count"]
        if value == "failure_rate":
            v = None if row["converged_rate"] is None else 1.0 - row["converged_rate"]
        else:
            v = row[value]
        if v is not None:
            values[at] = v
    return values, counts, converged, y, x, yvals, xvals, pooled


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
    for i, j in zip(*np.nonzero(beyond[:, 1:] != beyond[:, :-1])):
        segments.append([(j + 0.5, i - 0.5), (j + 0.5, i + 0.5)])
    for i, j in zip(*np.nonzero(beyond[1:, :] != beyond[:-1, :])):
        segments.append([(j - 0.5, i + 0.5), (j + 0.5, i + 0.5)])
    sides = ""
    if np.all(np.diff(ys) > 0) and np.all(np.diff(xs) > 0):
        sides = "right of and below" if x == "d" else "above and left of"
    return segments, sides


def plot_grid_heatmap(results, value: str = "settle_median", *, x=None, y=None, title=None, annotate=None):
    """One summary value per cell of two grid axes of a sweep, as a heatmap.

    Args:
        results: a ``jaxdelay.results.Results`` on a grid of at least two axes.
        value: one of ``HEATMAP_VALUES``: ``"settle_median"``, ``"settle_p90"`` (settling step of the
            converged draws), ``"converged_rate"``, ``"failure_rate"`` (1 - converged rate),
            ``"not_settled_rate"``, ``"diverged_rate"``, ``"non_finite_rate"`` (fractions of draws, colour
            scale fixed to [0, 1]), ``"peak_ratio_median"``, ``"peak_ratio_p90"`` (log colour scale; a
            non-positive ratio, from ``x0 = 0``, takes the bottom colour).
        x, y: grid axis names for the columns and rows; by default ``y`` is the first grid axis and ``x``
            the second (for the default study: rows ``p``, columns ``d``). With more than two grid axes
            the draws of all values of the others are pooled into each (y, x) cell (the summary is taken
            over the pooled draws, not averaged over cells), and the title says so.
        title: figure title (suptitle).
        annotate: write each cell's value in it; ``None`` = when neither axis has more than 15 values.

    Cells without a value (no converged draw for a settling step, no draws for a rate) are hatched grey,
    not coloured as 0, and explained in the legend below. When the axes are ``p`` and ``d`` a line runs
    along the cell edges between ``d <= p`` and ``d > p`` (the plant delay beyond the regulator's bound).

    Returns:
        ``(fig, axes)`` with ``axes = [heatmap, colourbar]``. The heatmap is ``axes[0].images[0]``, whose
        array is the value masked where missing (rows = ``y`` values from the bottom up, columns = ``x``
        values); the cell annotations are the texts of ``axes[0]`` with gid ``"cell-value"``.
    """
    if value not in _HEATMAP:
        raise ValueError(f"value must be one of {list(HEATMAP_VALUES)}, got {value!r}")
    kind, what, cbar_label, missing_reason = _HEATMAP[value]
    values, counts, converged, y, x, yvals, xvals, pooled = _cell_grid(results, value, x, y)
    ny, nx = values.shape
    masked = np.ma.masked_invalid(values)
    finite = values[np.isfinite(values)]

    if kind == "rate":
        norm = Normalize(0.0, 1.0)
        shown = masked
    elif kind == "step":
        norm = Normalize(0.0, float(finite.max()) if finite.size and finite.max() > 0 else 1.0)
        shown = masked
    else:
        positive = finite[finite > 0]
        lo = float(positive.min()) if positive.size else 1.0
        hi = float(positive.max()) if positive.size else 10.0
        norm = LogNorm(lo, hi if hi > lo else lo * 10.0)
        shown = np.ma.masked_invalid(np.where(values > 0, values, lo))
        shown.mask = masked.mask  # the non-positive ones take the bottom colour, the missing ones stay masked
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad=(0.0, 0.0, 0.0, 0.0))

    fig = Figure(figsize=_SWEEP_FIGSIZE, layout="constrained")
    ax = fig.add_subplot()
    # The missing cells are transparent in the image and show this hatched background.
    ax.add_patch(Rectangle((-0.5, -0.5), nx, ny, zorder=0, **_MISSING_STYLE))
    image = ax.imshow(shown, cmap=cmap, norm=norm, origin="lower", aspect="auto", interpolation="nearest", zorder=1)
    ax.set_xlim(-0.5, nx - 0.5)
    ax.set_ylim(-0.5, ny - 0.5)
    _category_ticks(ax.xaxis, xvals)
    _category_ticks(ax.yaxis, yvals)
    ax.grid(True, which="minor", color="white", lw=0.8)
    ax.tick_params(which="minor", length=0)
    ax.set_xlabel(_axis_label(x))
    ax.set_ylabel(_axis_label(y))

    if annotate is None:
        annotate = nx <= _ANNOTATE_MAX and ny <= _ANNOTATE_MAX
    partial = kind == "step" and np.any(np.isfinite(values) & (converged < counts))
    if annotate:
        size = 9 if max(nx, ny) <= 10 else 7.5 if max(nx, ny) <= 12 else 6.5
        for i, j in zip(*np.nonzero(np.isfinite(values))):
            color = _text_color(cmap(norm(float(shown[i, j]))))
            # A settling quantile of a few converged draws says little: show how many it is taken over.
            below = kind == "step" and converged[i, j] < counts[i, j]
            ax.text(j, i + (0.1 if below else 0.0), _fmt_cell(float(values[i, j]), kind), ha="center",
                    va="center", fontsize=size, zorder=4, color=color, gid="cell-value")
            if below:
                ax.text(j, i - 0.22, f"{converged[i, j]}/{counts[i, j]}", ha="center", va="center",
                        fontsize=size - 2, zorder=4, color=color, gid="cell-count")

    handles = []
    if annotate and partial:
        handles.append(Line2D([], [], ls="none", marker="$k/n$", markersize=14, color="0.25",
                              label="small figures: converged draws / draws in the cell, where not all converged"))
    if np.any(~np.isfinite(values)):
        handles.append(Patch(label=f"no value: {missing_reason} in the cell", **_MISSING_STYLE))
    if {x, y} == {"p", "d"}:
        segments, sides = _bound_segments(yvals, xvals, x, y)
        if segments:
            ax.add_collection(LineCollection(segments, colors=_BOUND_COLOR, linewidths=2.5, zorder=3, capstyle="round"))
            where = f"cells {sides} the line" if sides else "cells on the far side of the line"
            handles.append(Line2D([], [], color=_BOUND_COLOR, lw=2.5,
                                  label=f"d = p, the bound: {where} have d > p (delay beyond the bound)"))
    if handles:
        fig.legend(handles=handles, loc="outside lower center", fontsize=8, frameon=False, handlelength=2.5)

    cbar = fig.colorbar(image, ax=ax, pad=0.02)
    cbar.set_label(cbar_label)
    n_cell = np.unique(counts)
    n_text = f"{n_cell[0]} draws per cell" if n_cell.size == 1 else f"{n_cell.min()}-{n_cell.max()} draws per cell"
    pooled_text = f", pooled over {', '.join(pooled)}" if pooled else ""
    ax.set_title(f"{what} per ({y}, {x}) cell ({n_text}{pooled_text})", fontsize=10)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig, np.array([ax, cbar.ax])


def _groups(results, by):
    """``(by, key per draw)`` for ``plot_outcome_rates``."""
    cols = results.columns
    names = [name for name, _ in results.grid_axes]
    allowed = (["p - d"] if "p" in cols and "d" in cols else []) + names
    allowed += [c for c in ("p", "d") if c in cols and c not in names]
    if by is None:
        if not allowed:
            raise ValueError("plot_outcome_rates needs a grid axis or 'p' and 'd' columns to group the draws by")
        by = allowed[0]
    if by not in allowed:
        raise ValueError(f"by must be one of {allowed}, got {by!r}")
    if by == "p - d":
        return by, cols["p"] - cols["d"]
    if by in names:
        position = np.unravel_index(cols["cell"], tuple(len(v) for _, v in results.grid_axes))
        return by, np.asarray(results.grid_axes[names.index(by)][1])[position[names.index(by)]]
    return by, cols[by]


def plot_outcome_rates(results, *, by=None, title=None):
    """The share of each outcome (``jaxdelay.metrics.OUTCOMES``) per value of one grouping, as stacked bars.

    Args:
        results: a ``jaxdelay.results.Results``.
        by: ``"p - d"`` (the delay bound minus the plant delay, per draw; offered when there are ``p``
            and ``d`` columns, and the default then; negative = delay beyond the bound, shaded), a grid
            axis name, or ``"p"`` / ``"d"``. Default: ``"p - d"`` if available, else the first grid axis.
        title: figure title (suptitle).

    Counts come from the per-draw columns. The converged share (the bottom of each bar) carries its
    Wilson 95% interval (``jaxdelay.stats.wilson_interval``) and each bar is labelled with its number of
    draws.

    Returns:
        ``(fig, axes)`` with ``axes = [bars]``.
    """
    by, key = _groups(results, by)
    groups, inverse = np.unique(key, return_inverse=True)
    counts = np.zeros((groups.size, len(OUTCOMES)), dtype=np.int64)
    np.add.at(counts, (inverse.ravel(), results.columns["outcome"].astype(np.int64)), 1)
    n = counts.sum(axis=1)
    rates = counts / np.maximum(n, 1)[:, None]
    xs = np.arange(groups.size)

    fig = Figure(figsize=_RATES_FIGSIZE, layout="constrained")
    ax = fig.add_subplot()
    handles = []
    if by == "p - d" and np.any(groups < 0):
        beyond = Patch(facecolor="0.9", label="p - d < 0: delay beyond the bound")
        ax.axvspan(-0.5, int(np.sum(groups < 0)) - 0.5, zorder=0, facecolor="0.9", edgecolor="none")
        handles.append(beyond)
    bottom = np.zeros(groups.size)
    for o, name in enumerate(OUTCOMES):
        bars = ax.bar(xs, rates[:, o], 0.78, bottom=bottom, color=_OUTCOME_COLORS[name], label=name, zorder=2)
        handles.insert(o, bars)
        bottom += rates[:, o]
    low, high = wilson_interval(counts[:, 0], n, _RATE_CONFIDENCE)
    conv = rates[:, 0]
    interval = ax.errorbar(xs, conv, yerr=np.stack([conv - low, high - conv]), fmt="none", ecolor="black",
                           elinewidth=1.0, capsize=3, zorder=3,
                           label=f"converged: Wilson {100 * _RATE_CONFIDENCE:g}% interval")
    handles.insert(len(OUTCOMES), interval)
    many = groups.size > 16
    for xi, ni in zip(xs, n):
        ax.text(xi, 1.015, f"n={ni}", ha="center", va="bottom", fontsize=7 if many else 8,
                rotation=90 if many else 0, gid="group-n")
    ax.set_xlim(-0.6, groups.size - 0.4)
    ax.set_ylim(0.0, 1.13 if many else 1.08)
    ax.set_yticks(np.linspace(0.0, 1.0, 6))
    ax.grid(True, axis="y", alpha=0.3, zorder=0)
    _category_ticks(ax.xaxis, groups.tolist(), max_labels=40)
    ax.tick_params(which="minor", length=0)
    ax.set_xlabel(_axis_label(by))
    ax.set_ylabel("fraction of draws")
    ax.set_title(f"Outcome of the draws by {by} ({int(n.sum())} draws)", fontsize=10)
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig, np.array([ax])


def save(fig: Figure, path, *, dpi: int = 120) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix) and return the path."""
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    return path
