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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import FixedLocator, LogFormatterSciNotation, NullLocator

from jaxdelay.model.paper import THETA0_PHI, THETA0_PSI

__all__ = ["plot_eta", "plot_inputs", "plot_states", "save", "settings_title", "transient_window"]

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
        return f"[{_fmt(THETA0_PHI)}, {_fmt(THETA0_PSI)}, ..., {_fmt(THETA0_PSI)}]"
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

    >>> settings_title(p=5, d=range(6), x0=2.0, P0=5.0, theta0=None, phi_min=0.5, gamma_min=0.01)  # doctest: +ELLIPSIS
    '$p$ = 5, $d$ = 0..5, $x_0$ = 2, $P_0$ = 5 I, $\\hat\\theta_0$ = [0.1, 0.4, ..., 0.4], ...'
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


def _two_panels(title: str | None, ax=None) -> tuple[Figure, np.ndarray]:
    """A new figure of two panels, or the caller's two axes ``ax`` (then the title goes on the first)."""
    if ax is None:
        fig = Figure(figsize=_FIGSIZE, layout="constrained")
        axes = np.asarray(fig.subplots(2, 1, height_ratios=(3, 2)))
        if title:
            fig.suptitle(title, fontsize=10)
    else:
        axes = np.atleast_1d(np.asarray(ax, dtype=object))
        if axes.size != 2:
            raise ValueError(f"ax must be two axes (the linear and the log panel), got {axes.size}")
        fig = axes[0].figure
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


def _titled(top, title, ax) -> None:
    """In the caller's axes the figure title goes above the first panel's own (the figure is theirs)."""
    if ax is not None and title:
        top.set_title(f"{title}\n{top.get_title()}", fontsize=8)


def _per_delay(values, ds, *, symbol: str, name: str, title, n_show, ax=None) -> tuple[Figure, np.ndarray]:
    ds = [int(d) for d in np.atleast_1d(np.asarray(ds))]
    arr = _check_traces(name, values, len(ds))
    n = arr.shape[-1]
    shown = _resolve_window(n_show, n, arr)
    fig, (top, bottom) = _two_panels(title, ax)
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
    _titled(top, title, ax)
    return fig, np.array([top, bottom])


def plot_states(x, ds: Sequence[int], *, title: str | None = None, n_show: int | None = None, ax=None):
    """The state ``x_k`` against step for several delays, one line per ``d`` (the paper's Figs. 4 and 7).

    Args:
        x: shape ``(len(ds), n_steps)`` (or ``(n_steps,)`` with one delay), e.g. ``Trajectory.x``.
        ds: the delay of each row, for the legend ``d = ..``.
        title: figure title (e.g. from ``settings_title``).
        n_show: steps in the linear panel; ``None`` picks ``transient_window(x)``.
        ax: two matplotlib axes of one's own figure (linear, log) to draw into; default a new figure.

    Returns:
        ``(fig, axes)`` with ``axes = [linear transient, log magnitude]``.
    """
    return _per_delay(x, ds, symbol="x_k", name="x", title=title, n_show=n_show, ax=ax)


def plot_inputs(u, ds: Sequence[int], *, title: str | None = None, n_show: int | None = None, ax=None):
    """The control input ``u_k`` (15) against step for several delays (the paper's Figs. 3 and 6).

    Arguments and return value as ``plot_states``.
    """
    return _per_delay(u, ds, symbol="u_k", name="u", title=title, n_show=n_show, ax=ax)


def plot_eta(eta, eta_hat, *, title: str | None = None, n_show: int | None = None, ax=None):
    r"""``eta_k`` (8) and its estimate ``eta_hat_k`` (9) against step for one run (the paper's Figs. 2, 5).

    Args:
        eta, eta_hat: shape ``(n_steps,)``, e.g. ``Trajectory.eta[i]`` and ``Trajectory.eta_hat[i]``.
        title: figure title.
        n_show: steps in the linear panel; ``None`` picks ``transient_window`` of both traces.
        ax: two matplotlib axes of one's own figure (linear, log) to draw into; default a new figure.

    Returns:
        ``(fig, axes)`` with ``axes = [linear transient, log magnitude]``.
    """
    eta = np.asarray(eta, dtype=np.float64)
    eta_hat = np.asarray(eta_hat, dtype=np.float64)
    if eta.ndim != 1 or eta.shape != eta_hat.shape or eta.shape[0] == 0:
        raise ValueError(f"eta and eta_hat must be 1-D of one non-empty length, got {eta.shape} and {eta_hat.shape}")
    n = eta.shape[0]
    shown = _resolve_window(n_show, n, np.stack([eta, eta_hat]))
    fig, (top, bottom) = _two_panels(title, ax)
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
    _titled(top, title, ax)
    return fig, np.array([top, bottom])


def save(fig: Figure, path, *, dpi: int = 120) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix) and return the path."""
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    return path
