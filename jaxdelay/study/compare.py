"""Paired comparisons of a sweep's ``[[variants]]`` on common draws: per variant and grid cell, against a
baseline variant, the paired difference of a metric and a paired test of failure.

Every variant ran the same draws (plant, x0, noise), so a draw's two rows form a pair and the comparison
is of per-draw differences, not of two separate rates:

* ``median``: the median of ``metric(variant) - metric(baseline)`` over the cell's pairs, with the exact
  distribution-free interval of the sign test (``jaxdelay.study.stats.median_interval``, at least the
  requested confidence);
* ``better``, ``same``, ``worse``: the shares of pairs where the variant is better, equal, worse
  (lower is better, except ``decay_rate``, where higher is);
* failure (outcome other than ``converged``): ``fail``, ``fail_baseline`` (rates) and McNemar's exact
  test on the discordant pairs (``b``: only the variant fails, ``c``: only the baseline does).

A cell is the baseline's: a draw's pair is counted in the grid cell of the baseline's row, so with ``p`` a grid
axis, a variant whose ``p`` is its own (``p = "d"``, the draw's delay) is listed under the baseline's ``p``.

For ``decay_rate`` only pairs where both rates are defined (``decay_defined``) count towards the median;
for ``settle_step`` a draw that does not settle counts as settling at ``n_steps`` (censored, as
``excess_settle`` is). Plain numpy; drawing is ``jaxdelay.plots.compare``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study.stats import mcnemar_exact, median_interval

__all__ = ["DEFAULT_METRIC", "HIGHER_IS_BETTER", "Comparison", "compare"]

#: The metric compared unless another is named: settling beyond the oracle's, censored at the horizon.
DEFAULT_METRIC = "excess_settle"
#: Metrics where a larger value is the better one (for every other, smaller is better).
HIGHER_IS_BETTER = frozenset({"decay_rate"})
_CONVERGED = OUTCOMES.index("converged")


def _values(columns: dict, metric: str, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``(values, usable)`` of ``metric`` per row."""
    value = np.asarray(columns[metric], dtype=np.float64)
    usable = np.ones(value.shape, bool)
    if metric == "settle_step":
        value = np.where(value >= 0, value, float(n_steps))
    if metric == "decay_rate" and "decay_defined" in columns:
        usable = np.asarray(columns["decay_defined"], bool)
    return value, usable


def compare(results, metric: str = DEFAULT_METRIC, baseline: str | None = None, confidence: float = 0.95):
    """The ``Comparison`` of every variant of ``results`` (a ``Results`` with ``[[variants]]``) against
    ``baseline`` (default: the first variant) on ``metric`` (a numeric column), overall and per grid cell."""
    names = results.variant_names
    if len(names) < 2:
        raise ValueError("compare needs results of a spec with at least two [[variants]]")
    baseline = names[0] if baseline is None else baseline
    if baseline not in names:
        raise ValueError(f"baseline must be one of {list(names)}, got {baseline!r}")
    columns = results.columns
    numeric = sorted(n for n, c in columns.items() if c.dtype != np.bool_ and np.issubdtype(c.dtype, np.number))
    if metric not in numeric:
        raise ValueError(f"metric must be a numeric column, one of {numeric}, got {metric!r}")
    n_steps = int(results.spec.get("n_steps", 0))
    value, usable = _values(columns, metric, n_steps)
    failed = columns["outcome"] != _CONVERGED
    variant, draw = columns["variant"], columns["draw"]
    n_draws = int(draw.max(initial=-1)) + 1

    def by_draw(mask, arr):
        out = np.zeros(n_draws, arr.dtype)
        out[draw[mask]] = arr[mask]
        return out

    base = variant == names.index(baseline)
    base_value, base_usable, base_failed = (by_draw(base, a) for a in (value, usable, failed))
    base_cell = by_draw(base, columns["cell"]) if "cell" in columns else np.zeros(n_draws, np.int64)
    n_cells = int(np.prod([len(v) for _, v in results.grid_axes])) if results.grid_axes else 0
    rows = []
    for v, name in enumerate(names):
        if name == baseline:
            continue
        mine = variant == v
        present = np.zeros(n_draws, bool)
        present[draw[mine]] = True
        values, ok, fails = (by_draw(mine, a) for a in (value, usable, failed))
        for cell in [None, *range(n_cells)]:
            pair = present & (True if cell is None else base_cell == cell)
            usable_pair = ok & base_usable
            rows.append(_row(name, cell, values, base_value, usable_pair, fails, base_failed, pair, metric, confidence))
    return Comparison(metric, baseline, list(results.grid_axes), rows, confidence)


def _row(name, cell, values, base_values, usable, fails, base_fails, pair, metric, confidence) -> dict:
    sign = -1.0 if metric in HIGHER_IS_BETTER else 1.0
    diff = (values - base_values)[pair & usable]
    low, high, achieved = median_interval(diff, confidence) if diff.size else (None, None, 0.0)
    n = int(np.count_nonzero(pair))
    b = int(np.count_nonzero(pair & fails & ~base_fails))
    c = int(np.count_nonzero(pair & ~fails & base_fails))
    share = (lambda k: k / diff.size) if diff.size else (lambda k: None)
    return {
        "variant": name,
        "cell": cell,
        "n": n,
        "n_compared": int(diff.size),
        "median": float(np.median(diff)) if diff.size else None,
        "low": low,
        "high": high,
        "coverage": achieved,
        "better": share(int(np.count_nonzero(sign * diff < 0))),
        "same": share(int(np.count_nonzero(diff == 0))),
        "worse": share(int(np.count_nonzero(sign * diff > 0))),
        "fail": float(np.count_nonzero(pair & fails) / n) if n else None,
        "fail_baseline": float(np.count_nonzero(pair & base_fails) / n) if n else None,
        "b": b,
        "c": c,
        "mcnemar_p": mcnemar_exact(b, c),
    }


@dataclass(frozen=True)
class Comparison:
    """Paired comparisons against ``baseline`` (module docstring). ``rows``: one dict per variant and cell
    (``cell`` None: all draws), with ``variant``, ``cell``, ``n`` (pairs), ``n_compared`` (pairs with a
    usable metric), ``median``, ``low``, ``high`` (the interval; None where too few pairs), ``coverage``
    (its exact confidence), ``better``, ``same``, ``worse`` (shares), ``fail``, ``fail_baseline``, ``b``,
    ``c`` and ``mcnemar_p``. Never NaN: a quantity without data is None."""

    metric: str
    baseline: str
    grid_axes: list
    rows: list
    confidence: float = 0.95

    def cell_values(self, cell) -> dict:
        """The grid values of cell index ``cell`` (``{}`` for None)."""
        if cell is None or not self.grid_axes:
            return {}
        position = np.unravel_index(cell, [len(v) for _, v in self.grid_axes])
        return {name: values[int(i)] for (name, values), i in zip(self.grid_axes, position, strict=True)}

    def to_dict(self) -> dict:
        """A JSON-able dict, grid values in each row."""
        rows = [{**row, **self.cell_values(row["cell"])} for row in self.rows]
        return {"metric": self.metric, "baseline": self.baseline, "confidence": self.confidence, "rows": rows}

    def __str__(self) -> str:
        axes = [name for name, _ in self.grid_axes]
        header = ["variant", *axes, "n", f"median diff [{100 * self.confidence:g}% CI]", "better/same/worse %"]
        header += ["fail % (baseline)", "McNemar p (b/c)"]
        table = [header]
        for row in self.rows:
            where = self.cell_values(row["cell"])
            cells = [row["variant"], *[str(where.get(a, "all")) for a in axes], str(row["n"])]
            if row["median"] is None:
                cells.append("-")
            else:
                interval = "" if row["low"] is None else f" [{row['low']:.4g}, {row['high']:.4g}]"
                cells.append(f"{row['median']:.4g}{interval}")
            shares = (row["better"], row["same"], row["worse"])
            cells.append("-" if shares[0] is None else "/".join(f"{100 * s:.0f}" for s in shares))
            cells.append("-" if row["fail"] is None else f"{100 * row['fail']:.1f} ({100 * row['fail_baseline']:.1f})")
            # An exact p-value below float64's range comes out as 0.0 (thousands of discordant draws): say so.
            p_value = f"{row['mcnemar_p']:.3g}" if row["mcnemar_p"] > 0 else "<1e-300"
            cells.append(f"{p_value} ({row['b']}/{row['c']})")
            table.append(cells)
        widths = [max(len(line[j]) for line in table) for j in range(len(header))]
        lines = ["  ".join(text.rjust(w) for text, w in zip(line, widths, strict=True)).rstrip() for line in table]
        better = "higher" if self.metric in HIGHER_IS_BETTER else "lower"
        title = (
            f"Paired on common draws against {self.baseline!r}: {self.metric} (variant - baseline; {better} is "
            "better); failure = not converged, McNemar's exact test (b: only the variant fails, c: only the baseline)"
        )
        return "\n".join([title, *lines])
