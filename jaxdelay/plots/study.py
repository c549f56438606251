"""Figures of a study without a grid (a ``jaxdelay.study.results.Results``); drawing only, the numbers come from
``jaxdelay.study.profiles``.

* ``plot_settling_cdf``: the empirical CDF of the settling time, one curve per variant on one axis; each curve
  ends at its settled fraction, below 1 where draws did not settle by the horizon, with a marker there and a
  label saying how many are censored;
* ``plot_failure_by``, ``plot_settling_by``: the failure rate (Wilson intervals) and the settling time (median
  and 90th percentile, a censored bin marked at the horizon) per bin of any sampled parameter;
* ``plot_failure_map``: the failure rate over bins of two parameters.

Each takes ``ax=`` (draw into those axes; default a new figure) and returns ``(fig, ax)``; its legend stays in
its own axes.
"""

from __future__ import annotations

import numpy as np
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from jaxdelay.study.profiles import failure_map, parameter_profile, settling

__all__ = ["plot_failure_by", "plot_failure_map", "plot_settling_by", "plot_settling_cdf"]

_FIGSIZE = (6.4, 4.4)


def _figure(ax, figsize=_FIGSIZE):
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot()


def _groups(results):
    """``[(label, rows)]``: one per variant, or the results as they are."""
    names = results.variant_names
    return [(name, results.variant(name)) for name in names] if names else [(None, results)]


def _time_label(unit: str) -> str:
    return "settling time (s)" if unit == "s" else "settling step"


def plot_settling_cdf(results, *, ax=None, title=None):
    """The empirical CDF of the settling time over all draws, one step curve per variant.

    A curve rises by ``1 / n`` at each settled draw and ends at the settled fraction: the draws not settled by
    the horizon (censored, ``settle_step = -1``) are not left out, they are what keeps the curve below 1. Where
    there are some, a marker at the horizon on the curve's last level and a legend entry say how many (and how
    many of them diverged). Returns ``(fig, ax)``; the curves are ``ax.lines`` with gid ``"cdf"``, the censoring
    markers those with gid ``"censored"``.
    """
    fig, ax = _figure(ax)
    unit = "steps"
    horizon = None
    for label, rows in _groups(results):
        s = settling(rows)
        unit, horizon = s.unit, s.horizon if s.horizon is not None else horizon
        n = max(s.n, 1)
        end = s.horizon if s.horizon is not None else (float(s.times[-1]) if s.times.size else 1.0)
        xs = np.concatenate([[0.0], s.times, [end]])
        ys = np.concatenate([[0.0], np.arange(1, s.times.size + 1) / n, [s.times.size / n]])
        name = label or "all draws"
        what = f"{name}: {s.n - s.n_censored}/{s.n} settled"
        (line,) = ax.step(xs, ys, where="post", label=what, gid="cdf")
        if s.n_censored:
            failed = f", {s.n_failed} diverged or non-finite" if s.n_failed else ""
            ax.plot(
                [end],
                [s.times.size / n],
                marker=">",
                ls="none",
                markersize=8,
                color=line.get_color(),
                gid="censored",
                label=f"{name}: {s.n_censored}/{s.n} ({100 * s.n_censored / n:.1f}%) not settled by the horizon"
                + failed,
            )
    if horizon is not None:
        ax.axvline(horizon, color="0.4", ls=":", lw=1.0, label=f"horizon ({horizon:g} {unit})")
    ax.set_ylim(0.0, 1.05)
    ax.set_xlim(left=0.0)
    ax.set_xlabel(_time_label(unit))
    ax.set_ylabel("fraction of draws settled")
    ax.grid(alpha=0.3)
    ax.set_title(title or "Settling time: empirical CDF over all draws (censored draws keep it below 1)", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    return fig, ax


def _bin_labels(profile) -> list[str]:
    return [f"[{lo:.3g}, {hi:.3g})" for lo, hi in zip(profile.lo, profile.hi, strict=True)]


def plot_failure_by(results, column: str, *, bins: int = 8, ax=None, title=None):
    """The failure rate (not converged) per bin of ``column``, with Wilson intervals, one series per variant.
    Returns ``(fig, ax)``; each series is an errorbar container whose line has gid ``"failure"``."""
    fig, ax = _figure(ax)
    groups = _groups(results)
    width = 0.6 / max(len(groups), 1)
    profile = None
    for j, (label, rows) in enumerate(groups):
        profile = parameter_profile(rows, column, bins)
        x = np.arange(profile.n.size) + (j - (len(groups) - 1) / 2) * width
        rate = profile.fail_rate
        errors = np.vstack([np.nan_to_num(rate - profile.fail_low), np.nan_to_num(profile.fail_high - rate)])
        bars = ax.errorbar(x, rate, yerr=errors, fmt="o", capsize=3, markersize=4, label=label or "all draws")
        bars.lines[0].set_gid("failure")
    ax.set_xticks(np.arange(profile.n.size), _bin_labels(profile), rotation=30, ha="right", fontsize=7)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(f"{column} (bins; n per bin {int(profile.n.min())}-{int(profile.n.max())})")
    ax.set_ylabel("failure rate (not converged)")
    ax.grid(alpha=0.3)
    ax.set_title(title or f"Failure rate by {column}, Wilson {100 * profile.confidence:g}% intervals", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    return fig, ax


def plot_settling_by(results, column: str, *, bins: int = 8, ax=None, title=None):
    """The settling time per bin of ``column``: the median (dots) and 90th percentile (bars up to it) of the
    empirical CDF over the bin's draws, one series per variant. A quantile beyond the horizon (too few draws of
    the bin settled) is drawn as an open triangle at the horizon (gid ``"censored"``), not as a value.
    Returns ``(fig, ax)``."""
    fig, ax = _figure(ax)
    groups = _groups(results)
    width = 0.6 / max(len(groups), 1)
    profile = None
    any_censored = False
    for j, (label, rows) in enumerate(groups):
        profile = parameter_profile(rows, column, bins)
        x = np.arange(profile.n.size) + (j - (len(groups) - 1) / 2) * width
        median, p90 = profile.settle_median, profile.settle_p90
        (dots,) = ax.plot(x, median, "o", markersize=5, label=f"{label or 'all draws'}: median", gid="median")
        top = np.where(profile.settle_p90_censored, profile.horizon if profile.horizon else np.nan, p90)
        ax.vlines(x, median, top, color=dots.get_color(), lw=1.5, alpha=0.7)
        ax.plot(x, p90, "_", markersize=10, color=dots.get_color())
        cut = profile.settle_median_censored | profile.settle_p90_censored
        if np.any(cut) and profile.horizon is not None:
            any_censored = True
            ax.plot(
                x[cut],
                np.full(int(cut.sum()), profile.horizon),
                "^",
                mfc="none",
                color=dots.get_color(),
                markersize=8,
                gid="censored",
                label=f"{label or 'all draws'}: quantile beyond the horizon (censored)",
            )
    if profile.horizon is not None:
        ax.axhline(profile.horizon, color="0.4", ls=":", lw=1.0, label="horizon" if any_censored else None)
    ax.set_xticks(np.arange(profile.n.size), _bin_labels(profile), rotation=30, ha="right", fontsize=7)
    ax.set_xlabel(f"{column} (bins)")
    ax.set_ylabel(_time_label(profile.unit))
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    ax.set_title(title or f"Settling time by {column}: median, bar to the 90th percentile", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    return fig, ax


def plot_failure_map(results, x: str, y: str, *, bins: int | None = None, ax=None, title=None, annotate: bool = True):
    """The failure rate (not converged) over bins of the columns ``x`` and ``y`` (pooled over variants: pass
    ``results.variant(name)`` for one), empty bins blank; each bin annotated ``failures/n`` (texts with gid
    ``"bin-count"``). ``bins`` per parameter: default about ``sqrt(draws / 5)``, 2 to 8, so that a bin holds
    some draws. Returns ``(fig, ax)``; the map is ``ax.collections[0]``."""
    if bins is None:
        bins = int(max(2, min(8, round(np.sqrt(len(results) / 5)))))
    fig, ax = _figure(ax, (6.4, 5.0))
    m = failure_map(results, x, y, bins)
    mesh = ax.pcolormesh(
        m.x_edges, m.y_edges, np.ma.masked_invalid(m.rate), cmap="magma_r", norm=Normalize(0.0, 1.0), shading="flat"
    )
    if annotate:
        xc, yc = (m.x_edges[1:] + m.x_edges[:-1]) / 2, (m.y_edges[1:] + m.y_edges[:-1]) / 2
        for i, j in zip(*np.nonzero(m.n), strict=True):
            dark = m.rate[i, j] > 0.5
            ax.text(
                xc[j],
                yc[i],
                f"{m.failures[i, j]}/{m.n[i, j]}",
                ha="center",
                va="center",
                fontsize=6,
                color="white" if dark else "black",
                gid="bin-count",
            )
    fig.colorbar(mesh, ax=ax, label="failure rate (not converged)", pad=0.02)
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(title or f"Failure rate over ({x}, {y}); bin text: failures/draws", fontsize=9)
    return fig, ax
