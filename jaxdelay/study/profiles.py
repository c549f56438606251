"""A study without a grid, in numbers: the settling-time distribution with its censored draws, and the failure
rate and settling time against any sampled parameter (binned, one parameter or two).

Settling is censored at the horizon: a draw with ``settle_step = -1`` has not settled by ``n_steps`` (it
diverged, or it is still decaying), so its settling time is only known to exceed the horizon. Nothing here
treats it as fast, or leaves it out: every quantile is one of the **empirical CDF over all draws**,
``F(t) = #{draws settled by t} / n``, which ends at the settled fraction, below 1 when some draws are
censored. The ``q``-quantile is the smallest settling time ``t`` with ``F(t) >= q`` (the ``ceil(q n)``-th
smallest); where ``ceil(q n)`` passes the settled draws it is censored: "more than the horizon", reported as
``None`` with ``censored`` true, never as a number.

Times are in seconds where the spec has the sampling period ``T`` (``settle_step T``), else in steps.

Plain numpy; drawing is ``jaxdelay.plots.study``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study.columns import censored
from jaxdelay.study.schema import QUANTITIES
from jaxdelay.study.stats import wilson_interval

__all__ = [
    "QUANTILES",
    "FailureMap",
    "ParameterProfile",
    "Settling",
    "bin_edges",
    "failure_map",
    "parameter_profile",
    "sampled_parameters",
    "settling",
]

#: The settling quantiles a report states: median, 90th and 99th percentile.
QUANTILES = (0.5, 0.9, 0.99)
_CONVERGED = OUTCOMES.index("converged")
_FAILED = (OUTCOMES.index("diverged"), OUTCOMES.index("non_finite"))


def _period(results) -> float | None:
    T = results.spec.get("T")
    if isinstance(T, bool) or not isinstance(T, (int, float)) or not math.isfinite(T) or T <= 0:
        return None
    return float(T)


def _ecdf_quantile(settled: np.ndarray, n: int, q: float) -> tuple[float | None, bool]:
    """``(value, censored)``: the ``q``-quantile of the empirical CDF over ``n`` draws of which ``settled``
    (sorted) settled (module docstring)."""
    if n == 0:
        return None, False
    k = max(1, math.ceil(q * n - 1e-9))
    if k > settled.size:
        return None, True
    return float(settled[k - 1]), False


class Settling(NamedTuple):
    """The settling times of a set of draws (``settling``).

    ``times``: the settled draws' settling times, sorted, in ``unit`` (``"s"`` where ``T`` is known, else
    ``"steps"``); ``n``: all draws; ``n_censored``: draws not settled by the horizon, of which ``n_failed``
    diverged or went non-finite (they never settle) and the rest were still decaying or bounded;
    ``horizon``: the horizon in ``unit`` (``n_steps T`` or ``n_steps``; None when the spec has no ``n_steps``).
    """

    times: np.ndarray
    n: int
    n_censored: int
    n_failed: int
    unit: str
    horizon: float | None

    @property
    def settled_fraction(self) -> float | None:
        """Where the empirical CDF ends: the fraction of the draws that settled (None without draws)."""
        return self.times.size / self.n if self.n else None

    def quantile(self, q: float) -> tuple[float | None, bool]:
        """``(value, censored)``: the ``q``-quantile of the empirical CDF over all draws; ``(None, True)`` where
        it lies beyond the horizon (fewer than ``ceil(q n)`` draws settled), ``(None, False)`` without draws."""
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"q must be in [0, 1], got {q!r}")
        return _ecdf_quantile(self.times, self.n, q)


def settling(results) -> Settling:
    """The settling times of every row of ``results`` (pass ``results.variant(name)`` for one variant)."""
    columns = results.columns
    never = censored(columns, "settle_step")
    T = _period(results)
    scale, unit = (T, "s") if T is not None else (1.0, "steps")
    steps = np.asarray(columns["settle_step"], np.float64)
    n_steps = results.spec.get("n_steps")
    horizon = float(n_steps) * scale if isinstance(n_steps, int) and not isinstance(n_steps, bool) else None
    outcome = np.asarray(columns["outcome"])
    return Settling(
        times=np.sort(steps[~never]) * scale,
        n=int(never.size),
        n_censored=int(np.count_nonzero(never)),
        n_failed=int(np.count_nonzero(never & np.isin(outcome, _FAILED))),
        unit=unit,
        horizon=horizon,
    )


def _drawn(spec: dict) -> list[str]:
    """The quantities ``spec`` (a spec's dict) draws from a distribution, at the top level or in a table."""
    kinds = ("uniform", "log_uniform", "integers", "choice")
    tables = [spec, *(spec.get(section) for section in ("plant", "regulator", "stress"))]
    return [
        name
        for table in tables
        if isinstance(table, dict)
        for name, value in table.items()
        if isinstance(value, dict) and any(kind in value for kind in kinds)
    ]


def sampled_parameters(results) -> list[str]:
    """The columns of ``results`` that its spec draws from a distribution (``{ uniform = ... }`` and the like)
    and that take more than one value, in ``QUANTITIES`` order: the parameters a study without a grid varies.
    Results whose spec names none (made by hand) give every varying column of ``QUANTITIES``."""
    drawn = set(_drawn(results.spec)) or set(QUANTITIES)
    return [
        name
        for name in QUANTITIES
        if name in drawn
        and name in results.columns
        and len(results)
        and np.unique(np.asarray(results.columns[name])).size > 1
    ]


def bin_edges(values, bins: int = 8) -> np.ndarray:
    """Edges of at most ``bins`` bins of ``values`` (each bin ``[edge_i, edge_i+1)``, the last one closed):
    one bin per value where there are at most ``bins`` distinct values (edges half-way between them), else
    equal-count (quantile) bins, merged where values repeat."""
    arr = np.asarray(values, np.float64)
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 1:
        raise ValueError(f"bins must be a whole number >= 1, got {bins!r}")
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
        raise ValueError("values must be a non-empty 1-D array of finite numbers")
    distinct = np.unique(arr)
    if distinct.size == 1:
        v = float(distinct[0])
        return np.array([v - 0.5, v + 0.5])
    if distinct.size <= bins:
        middle = (distinct[1:] + distinct[:-1]) / 2
        first, last = distinct[0] - (middle[0] - distinct[0]), distinct[-1] + (distinct[-1] - middle[-1])
        return np.concatenate([[first], middle, [last]])
    return np.unique(np.quantile(arr, np.linspace(0.0, 1.0, bins + 1)))


def _bin_index(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    return np.clip(np.searchsorted(edges, values, side="right") - 1, 0, edges.size - 2)


class ParameterProfile(NamedTuple):
    """Failure rate and settling time per bin of one parameter (``parameter_profile``); arrays over bins.

    ``lo``, ``hi``: the bin edges; ``n``: draws; ``failures``: draws not converged, with the Wilson interval
    ``fail_low``, ``fail_high`` of their rate (``fail_rate``, NaN in an empty bin); ``settle_median``,
    ``settle_p90``: the bin's settling quantiles (empirical CDF over all its draws, in ``unit``), NaN where
    not known, with ``settle_median_censored``, ``settle_p90_censored`` true where they lie beyond the horizon.
    """

    column: str
    lo: np.ndarray
    hi: np.ndarray
    n: np.ndarray
    failures: np.ndarray
    fail_rate: np.ndarray
    fail_low: np.ndarray
    fail_high: np.ndarray
    settle_median: np.ndarray
    settle_median_censored: np.ndarray
    settle_p90: np.ndarray
    settle_p90_censored: np.ndarray
    unit: str
    horizon: float | None
    confidence: float


def _numeric_column(results, column: str) -> np.ndarray:
    if column not in results.columns:
        raise ValueError(f"column must be one of the results' columns {sorted(results.columns)}, got {column!r}")
    values = np.asarray(results.columns[column])
    if values.dtype == np.bool_ or not np.issubdtype(values.dtype, np.number):
        raise ValueError(f"column {column!r} is not numeric (dtype {values.dtype})")
    if len(results) == 0:
        raise ValueError("the results have no draws")
    return values.astype(np.float64)


def parameter_profile(results, column: str, bins: int = 8, confidence: float = 0.95) -> ParameterProfile:
    """Failure rate (not converged, with Wilson intervals) and settling quantiles per bin of ``column``
    (``bin_edges``) over the rows of ``results``."""
    values = _numeric_column(results, column)
    edges = bin_edges(values, bins)
    index = _bin_index(values, edges)
    k = edges.size - 1
    where = settling(results)
    T = _period(results)
    steps = np.asarray(results.columns["settle_step"], np.float64) * (T if T is not None else 1.0)
    never = censored(results.columns, "settle_step")
    failed = np.asarray(results.columns["outcome"]) != _CONVERGED
    n = np.bincount(index, minlength=k)
    failures = np.bincount(index, weights=failed, minlength=k).astype(np.int64)
    low, high = wilson_interval(failures, n, confidence)
    quantiles = {0.5: (np.full(k, np.nan), np.zeros(k, bool)), 0.9: (np.full(k, np.nan), np.zeros(k, bool))}
    for b in range(k):
        inside = index == b
        settled = np.sort(steps[inside & ~never])
        for q, (value, cut) in quantiles.items():
            v, c = _ecdf_quantile(settled, int(n[b]), q)
            value[b] = np.nan if v is None else v
            cut[b] = c
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(n > 0, failures / np.maximum(n, 1), np.nan)
    return ParameterProfile(
        column=column,
        lo=edges[:-1],
        hi=edges[1:],
        n=n,
        failures=failures,
        fail_rate=rate,
        fail_low=np.asarray(low, np.float64),
        fail_high=np.asarray(high, np.float64),
        settle_median=quantiles[0.5][0],
        settle_median_censored=quantiles[0.5][1],
        settle_p90=quantiles[0.9][0],
        settle_p90_censored=quantiles[0.9][1],
        unit=where.unit,
        horizon=where.horizon,
        confidence=float(confidence),
    )


class FailureMap(NamedTuple):
    """The failure rate (not converged) over bins of two parameters (``failure_map``): ``rate``, ``n`` and
    ``failures`` of shape ``(len(y_edges) - 1, len(x_edges) - 1)``, ``rate`` NaN in an empty bin."""

    x: str
    y: str
    x_edges: np.ndarray
    y_edges: np.ndarray
    n: np.ndarray
    failures: np.ndarray
    rate: np.ndarray


def failure_map(results, x: str, y: str, bins: int = 8) -> FailureMap:
    """The failure rate over ``bins`` x ``bins`` bins (``bin_edges`` of each) of the columns ``x`` and ``y``."""
    if x == y:
        raise ValueError(f"x and y must be two different columns, got x = y = {x!r}")
    xv, yv = _numeric_column(results, x), _numeric_column(results, y)
    x_edges, y_edges = bin_edges(xv, bins), bin_edges(yv, bins)
    ix, iy = _bin_index(xv, x_edges), _bin_index(yv, y_edges)
    shape = (y_edges.size - 1, x_edges.size - 1)
    n = np.zeros(shape, np.int64)
    failures = np.zeros(shape, np.int64)
    np.add.at(n, (iy, ix), 1)
    np.add.at(failures, (iy, ix), (np.asarray(results.columns["outcome"]) != _CONVERGED).astype(np.int64))
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(n > 0, failures / np.maximum(n, 1), np.nan)
    return FailureMap(x, y, x_edges, y_edges, n, failures, rate)
