"""Summaries of a sweep's per-draw columns: outcome rates with Wilson intervals and quantiles, per grid cell,
and the aggregations its figures show (a value on two grid axes, outcome counts per group).

A quantile of a metric is over a population of draws the summary chooses (``_QUANTILES``: the settling
quantiles over the converged draws, the others over all), and within it only over the draws where the metric
is a measurement by the columns' declaration (``jaxdelay.study.columns``): defined and not censored. So no
sentinel enters a quantile: a settling step that never happened by the horizon (-1) is a bound, not a value
(the converged draws are exactly those whose settling is not censored, and the outcome rates beside the
quantiles count the others), ``decay_rate`` is over the draws with ``decay_defined`` and ``transient_rate`` over
those with ``transient_defined``.

Plain numpy; nothing here draws (``jaxdelay.plots`` does) and nothing is ever NaN: a quantity without data is
``None`` (in rows) or NaN only in the arrays handed to a plot as "missing".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study.columns import censored, defined
from jaxdelay.study.stats import quantile, wilson_interval

__all__ = [
    "BINS",
    "CELL_VALUES",
    "GROUPS_MAX",
    "SUMMARY_KEYS",
    "CellGrid",
    "Summary",
    "cell_grid",
    "compact",
    "group_keys",
    "outcome_counts",
    "summarize",
]

#: The quantiles of a summary row: ``(key, column, q, over the converged draws only)``, each over the draws
#: where its column is a measurement (module docstring). Without the column the key is None, or absent for
#: the rate columns (``_OPTIONAL_COLUMNS``), which a sweep of an older version did not write.
_QUANTILES = (
    ("settle_median", "settle_step", 0.5, True),
    ("settle_p90", "settle_step", 0.9, True),
    ("settle_time_median", "settle_time", 0.5, True),
    ("settle_time_p90", "settle_time", 0.9, True),
    ("peak_ratio_median", "peak_ratio", 0.5, False),
    ("peak_ratio_p90", "peak_ratio", 0.9, False),
    ("decay_rate_median", "decay_rate", 0.5, False),
    ("transient_rate_median", "transient_rate", 0.5, False),
    ("excess_settle_median", "excess_settle", 0.5, True),
)
#: Columns that results written by older versions (or without the rate columns) may lack: their keys are then
#: absent from a row, not None.
_OPTIONAL_COLUMNS = ("decay_rate", "transient_rate", "excess_settle", "settle_time")
_QUANTILE_KEYS = tuple(key for key, *_ in _QUANTILES)
#: Keys of a summary row; a grid axis may not take one of these names, or its value would overwrite it.
SUMMARY_KEYS = frozenset(
    ("cell", "n", *_QUANTILE_KEYS, *(f"{o}_{s}" for o in OUTCOMES for s in ("count", "rate", "low", "high")))
)


def _shape(grid_axes) -> tuple[int, ...]:
    return tuple(len(values) for _, values in grid_axes)


def summarize(columns: dict, grid_axes, confidence: float = 0.95) -> Summary:
    """The ``Summary`` of per-draw ``columns`` (``outcome``, ``settle_step``, optionally ``peak_ratio``,
    ``sensitive``, ``sensitivity_checked`` and, on a grid, ``cell``) over ``grid_axes``.

    Per-cell rows are given only when there is a grid, for every cell of it (an empty cell has ``n == 0``
    and ``None`` rates).
    """
    n = int(columns["outcome"].shape[0])
    names = {name for _, name, _, _ in _QUANTILES if name in columns}
    measured = {name: defined(columns, name) & ~censored(columns, name) for name in names}
    rows = [_row(columns, measured, grid_axes, np.arange(n), None, confidence)]
    if grid_axes:
        shape = _shape(grid_axes)
        cell = columns["cell"]
        order = np.argsort(cell, kind="stable")
        bounds = np.searchsorted(cell[order], np.arange(int(np.prod(shape)) + 1))
        for c in range(int(np.prod(shape))):
            rows.append(_row(columns, measured, grid_axes, order[bounds[c] : bounds[c + 1]], c, confidence))
    return Summary(rows=rows, grid_axes=list(grid_axes), confidence=float(confidence))


def _row(columns, measured: dict, grid_axes, idx: np.ndarray, cell: int | None, confidence: float) -> dict:
    """The summary row of the draws ``idx`` (``measured``: where each quantile's column is a measurement)."""
    row: dict = {"cell": cell}
    if grid_axes:
        position = np.unravel_index(cell, _shape(grid_axes)) if cell is not None else None
        for a, (name, values) in enumerate(grid_axes):
            row[name] = None if position is None else values[int(position[a])]
    n = int(idx.size)
    row["n"] = n
    outcome = columns["outcome"][idx]
    counts = np.bincount(outcome.astype(np.int64), minlength=len(OUTCOMES))
    low, high = wilson_interval(counts, n, confidence)
    for o, name in enumerate(OUTCOMES):
        row[f"{name}_count"] = int(counts[o])
        row[f"{name}_rate"] = float(counts[o] / n) if n else None
        row[f"{name}_low"] = float(low[o])
        row[f"{name}_high"] = float(high[o])
    converged = outcome == OUTCOMES.index("converged")
    for key, name, q, converged_only in _QUANTILES:
        if name in columns:
            keep = measured[name][idx] & converged if converged_only else measured[name][idx]
            row[key] = quantile(columns[name][idx][keep], q)
        elif name not in _OPTIONAL_COLUMNS:
            row[key] = None
    if "growing" in columns:  # not_settled split: growing (or not shown to decay) and decaying draws
        k = int(np.count_nonzero(columns["growing"][idx]))
        low, high = wilson_interval(k, n, confidence)
        row.update(growing_count=k, growing_rate=float(k / n) if n else None, growing_low=low, growing_high=high)
    if "sensitive" in columns:  # a sweep with [sensitivity]: the rate is over all the cell's draws
        k = int(np.count_nonzero(columns["sensitive"][idx]))
        low, high = wilson_interval(k, n, confidence)
        row.update(
            sensitive_count=k,
            sensitive_rate=float(k / n) if n else None,
            sensitive_low=low,
            sensitive_high=high,
            sensitivity_checked_count=int(np.count_nonzero(columns["sensitivity_checked"][idx])),
        )
    return row


@dataclass(frozen=True)
class Summary:
    """A sweep's summary table. ``rows[0]`` is over all draws (``cell`` and grid values ``None``), then one row per
    grid cell.

    Each row (a dict of Python scalars / ``None``, never NaN) has ``cell``, one key per grid axis with the
    cell's value on it, ``n``, and for each outcome ``o`` in OUTCOMES: ``o_count``, ``o_rate`` (``None`` if ``n
    == 0``), ``o_low``, ``o_high`` (Wilson interval); then ``settle_median``, ``settle_p90`` (settling step over
    the converged draws), ``settle_time_median``, ``settle_time_p90`` (the same in seconds, with the spec's T;
    absent from results without a ``settle_time`` column) and ``peak_ratio_median``, ``peak_ratio_p90``:
    ``None`` where there is no value to take a quantile of. Results with the rate columns add
    ``decay_rate_median`` (over the draws with ``decay_defined``), ``transient_rate_median`` (over the draws
    with ``transient_defined``; absent from results written before that column), ``excess_settle_median`` (over
    the converged draws) and the ``growing_*`` counts of the not-settled draws that do not decay. Results with a
    ``sensitive`` column (a sweep with ``[sensitivity]``) add ``sensitive_count``, ``sensitive_rate``,
    ``sensitive_low``, ``sensitive_high`` (over all of the row's draws) and ``sensitivity_checked_count`` (draws
    that were re-run).
    """

    rows: list
    grid_axes: list
    confidence: float = 0.95

    def to_dict(self) -> dict:
        """A JSON-able dict: ``outcomes``, ``confidence``, ``grid_axes`` as ``[[name, [values]], ...]``, ``rows``."""
        return {
            "outcomes": list(OUTCOMES),
            "confidence": self.confidence,
            "grid_axes": [[name, list(values)] for name, values in self.grid_axes],
            "rows": [dict(row) for row in self.rows],
        }

    def __str__(self) -> str:
        axes = [name for name, _ in self.grid_axes]
        sensitivity = bool(self.rows) and "sensitive_count" in self.rows[0]
        growing = bool(self.rows) and "growing_count" in self.rows[0]
        outcomes = [*OUTCOMES[:2], "of which growing", *OUTCOMES[2:]] if growing else list(OUTCOMES)
        seconds = bool(self.rows) and "settle_time_median" in self.rows[0]  # the spec's T is known
        settle = ["settle med", "settle p90", *(["settle med (s)", "settle p90 (s)"] if seconds else [])]
        header = ["cell", *axes, "n", *outcomes, *settle, "peak_ratio med", "peak_ratio p90"]
        header += ["sensitive (checked)"] if sensitivity else []
        table = [header]
        for row in self.rows:
            cells = ["all" if row["cell"] is None else str(row["cell"])]
            cells += [_fmt(row[name], "{}") for name in axes]
            cells.append(str(row["n"]))
            cells += [_rate(row, o) for o in (o.replace("of which ", "") for o in outcomes)]
            cells += [_fmt(row[k], "{:.1f}") for k in ("settle_median", "settle_p90")]
            cells += [_fmt(row[k], "{:.4g}") for k in ("settle_time_median", "settle_time_p90") if seconds]
            cells += [_fmt(row[k], "{:.3g}") for k in ("peak_ratio_median", "peak_ratio_p90")]
            if sensitivity:
                cells.append(_rate(row, "sensitive") + f" ({row['sensitivity_checked_count']})")
            table.append(cells)
        widths = [max(len(line[j]) for line in table) for j in range(len(header))]
        lines = ["  ".join(text.rjust(w) for text, w in zip(line, widths, strict=True)).rstrip() for line in table]
        title = (
            f"Outcome rates in % with Wilson {100 * self.confidence:g}% intervals; "
            "settle = settling step of the converged draws" + (" (and in seconds, (s))" if seconds else "")
        )
        return "\n".join([title, *lines])


def compact(summary: Summary) -> str | None:
    """The summary of a two-axis grid as one small table: the first axis down, the second across, each cell
    ``converged % / median settle`` (``-`` where nothing converged); on a ``p`` x ``d`` grid the cells with
    ``d > p`` (outside Assumption 1) are marked ``*``. None for any other grid (the full table serves)."""
    if len(summary.grid_axes) != 2:
        return None
    (y, yvals), (x, xvals) = summary.grid_axes
    beyond_bound = {y, x} == {"p", "d"}
    cells = {row["cell"]: row for row in summary.rows[1:]}
    table = [[f"{y} \\ {x}", *map(str, xvals)]]
    for i, yv in enumerate(yvals):
        line = [str(yv)]
        for j, xv in enumerate(xvals):
            row = cells[i * len(xvals) + j]
            rate, settle = row["converged_rate"], row["settle_median"]
            text = "-" if rate is None else f"{100 * rate:.0f}% / {'-' if settle is None else f'{settle:.0f}'}"
            p, d = (yv, xv) if y == "p" else (xv, yv)
            line.append(text + ("*" if beyond_bound and d > p else ""))
        table.append(line)
    widths = [max(len(line[j]) for line in table) for j in range(len(table[0]))]
    lines = ["  ".join(text.rjust(w) for text, w in zip(line, widths, strict=True)) for line in table]
    overall = summary.rows[0]
    head = (
        f"All {overall['n']} draws: converged {_rate(overall, 'converged')}, median settle "
        f"{_fmt(overall['settle_median'], '{:.1f}')} steps"
        + (
            f"; not settled {_rate(overall, 'not_settled')}, growing {_rate(overall, 'growing')}"
            if "growing_count" in overall
            else ""
        )
        + ". Per cell: converged % / median settling step of the "
        "converged draws" + ("; * = d > p, outside Assumption 1" if beyond_bound else "") + " (per-cell table "
        "with intervals: jaxdelay show --long)"
    )
    return "\n".join([head, *lines])


def _rate(row: dict, name: str) -> str:
    rate = row[f"{name}_rate"]
    return (
        "-" if rate is None else f"{100 * rate:.1f}% [{100 * row[f'{name}_low']:.1f}, {100 * row[f'{name}_high']:.1f}]"
    )


def _fmt(value, spec: str) -> str:
    return "-" if value is None else spec.format(value)


# --- aggregations the sweep figures show ------------------------------------------------------------------

#: The per-cell values ``cell_grid`` can lay on two grid axes: ``Summary`` row values, and
#: ``"failure_rate"`` = 1 - converged rate.
CELL_VALUES = (
    "settle_median",
    "settle_p90",
    "converged_rate",
    "failure_rate",
    "not_settled_rate",
    "diverged_rate",
    "non_finite_rate",
    "peak_ratio_median",
    "peak_ratio_p90",
    "decay_rate_median",
    "transient_rate_median",
    "excess_settle_median",
)


class CellGrid(NamedTuple):
    """One summary value on a (y, x) grid of two grid axes (``cell_grid``)."""

    values: np.ndarray  # (ny, nx), NaN where the cell has no value
    counts: np.ndarray  # (ny, nx), draws per cell
    converged: np.ndarray  # (ny, nx), converged draws per cell
    y: str  # the row axis
    x: str  # the column axis
    yvals: tuple
    xvals: tuple
    pooled: list  # the other grid axes, whose draws are pooled into each (y, x) cell


def cell_grid(results, value: str, x=None, y=None) -> CellGrid:
    """``value`` (one of ``CELL_VALUES``) per (y, x) cell of a sweep on two or more grid axes.

    ``results`` is a ``Results``. By default ``y`` is the first grid axis and ``x`` the second. With more
    than two grid axes the draws of all values of the others are pooled into each (y, x) cell (the summary
    is taken over the pooled draws, not averaged over cells).
    """
    if value not in CELL_VALUES:
        raise ValueError(f"value must be one of {list(CELL_VALUES)}, got {value!r}")
    axes = list(results.grid_axes)
    names = [name for name, _ in axes]
    if len(axes) < 2:
        raise ValueError(f"a (y, x) grid needs results on a grid of at least two axes, got grid axes {names}")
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
    columns, grid = results.columns, axes
    if pooled:  # regroup the draws on the (y, x) grid, every value of the other axes together
        position = np.unravel_index(columns["cell"], _shape(axes))
        cell = (position[iy] * len(xvals) + position[ix]).astype(np.int64)
        columns, grid = {**columns, "cell": cell}, [(y, yvals), (x, xvals)]
        iy, ix = 0, 1
    shape = _shape(grid)
    values = np.full((len(yvals), len(xvals)), np.nan)
    counts = np.zeros((len(yvals), len(xvals)), dtype=np.int64)
    converged = np.zeros_like(counts)
    for row in summarize(columns, grid).rows[1:]:
        position = np.unravel_index(row["cell"], shape)
        at = (position[iy], position[ix])
        counts[at] = row["n"]
        converged[at] = row["converged_count"]
        if value == "failure_rate":
            v = None if row["converged_rate"] is None else 1.0 - row["converged_rate"]
        else:
            v = row.get(value)  # None where the sweep lacks the column (a rate from a sweep before issue 14)
        if v is not None:
            values[at] = v
    return CellGrid(values, counts, converged, y, x, yvals, xvals, pooled)


def group_keys(results, by=None):
    """``(by, key per draw)``: the grouping ``outcome_counts`` uses.

    ``by`` is ``"p - d"`` (offered when there are ``p`` and ``d`` columns, and the default then), a grid
    axis name, or any numeric column; default: ``"p - d"`` if available, else the first grid axis. A column
    with more than ``GROUPS_MAX`` distinct values is binned into at most ``BINS`` quantile bins, each draw
    keyed by the lower edge of its bin.
    """
    cols = results.columns
    names = [name for name, _ in results.grid_axes]
    allowed = (["p - d"] if "p" in cols and "d" in cols else []) + names
    allowed += [c for c in ("p", "d") if c in cols and c not in names]
    if by is not None and by not in allowed and by in cols and _numeric(cols[by]):
        return by, _binned(np.asarray(cols[by]))
    if by is None:
        if not allowed:
            raise ValueError("grouping the draws needs a grid axis or 'p' and 'd' columns")
        by = allowed[0]
    if by not in allowed:
        raise ValueError(f"by must be one of {allowed} or a numeric column, got {by!r}")
    if by == "p - d":
        return by, cols["p"] - cols["d"]
    if by in names:
        position = np.unravel_index(cols["cell"], _shape(results.grid_axes))
        return by, np.asarray(results.grid_axes[names.index(by)][1])[position[names.index(by)]]
    return by, cols[by]


#: ``group_keys`` bins a column with more distinct values than this into ``BINS`` quantile bins.
GROUPS_MAX, BINS = 12, 8


def _numeric(column) -> bool:
    return column.dtype != np.bool_ and np.issubdtype(column.dtype, np.number)


def _binned(values: np.ndarray) -> np.ndarray:
    """Each value's bin, keyed by its lower edge: at most ``BINS`` quantile bins when there are more than
    ``GROUPS_MAX`` distinct values, else the values themselves."""
    if np.unique(values).size <= GROUPS_MAX:
        return values
    edges = np.unique(np.quantile(values, np.linspace(0.0, 1.0, BINS + 1))[:-1])
    return edges[np.searchsorted(edges, values, side="right") - 1]


def outcome_counts(results, by=None):
    """``(by, groups, counts, growing)``: the sorted group values (``group_keys``) and, per group, how many
    draws ended in each outcome of ``OUTCOMES`` (``counts`` of shape ``(len(groups), len(OUTCOMES))``) and how
    many of the not-settled ones are ``growing`` (``None`` without that column)."""
    by, key = group_keys(results, by)
    groups, inverse = np.unique(key, return_inverse=True)
    counts = np.zeros((groups.size, len(OUTCOMES)), dtype=np.int64)
    np.add.at(counts, (inverse.ravel(), results.columns["outcome"].astype(np.int64)), 1)
    growing = None
    if "growing" in results.columns:
        growing = np.bincount(inverse.ravel(), weights=results.columns["growing"], minlength=groups.size)
        growing = growing.astype(np.int64)
    return by, groups, counts, growing
