"""Paired comparisons of a sweep's ``[[variants]]`` on common draws: per variant and grid cell, against a
baseline variant, the paired difference of a metric and a paired test of failure.

Every variant ran the same draws (plant, x0, noise), so a draw's two rows form a pair and the comparison
is of per-draw differences, not of two separate rates:

* ``median``: the median of ``metric(variant) - metric(baseline)`` over the cell's pairs, with the exact
  distribution-free interval of the sign test (``jaxdelay.study.stats.median_interval``, at least the
  requested confidence);
* ``better``, ``same``, ``worse``: the shares of pairs where the variant is better, equal, worse, in the
  metric's declared direction (``jaxdelay.study.columns.COLUMNS``: lower is better, except ``decay_rate``,
  ``transient_rate`` and ``diverge_step``, where higher is);
* failure (outcome other than ``converged``): ``fail``, ``fail_baseline`` (rates) and McNemar's exact
  test on the discordant pairs (``b``: only the variant fails, ``c``: only the baseline does).

A cell is the baseline's: a draw's pair is counted in the grid cell of the baseline's row, so with ``p`` a grid
axis, a variant whose ``p`` is its own (``p = "d"``, the draw's delay) is listed under the baseline's ``p``.

Only a column declared with a direction can be compared (a parameter, ``outcome``, a flag or a diagnostic
such as ``n_projection`` is a ``ValueError`` that lists those that can). Every metric is read through the
declaration (``jaxdelay.study.columns.censored_values``), so no sentinel is compared as a value:

* censored at the horizon: ``settle_step`` and ``diverge_step`` read -1 ("never by the horizon") as
  ``n_steps``, and so do the decade crossings ``decade1_step``, ``decade2_step``, ``decade3_step`` and
  ``decade6_step``; ``settle_time`` reads it as ``n_steps * T``; ``excess_settle`` holds it already (a draw
  that does not settle counts as settling at ``n_steps``). A pair where only the baseline never settled is a pair the
  variant does better (its difference ``value - horizon``, a bound), one where only the variant never
  settled is worse, and one where neither settled is the same (difference 0);
* undefined: a pair counts towards the median and the shares only where both rows are defined:
  ``decay_rate`` where ``decay_defined``, ``transient_rate`` where ``transient_defined``,
  ``final_theta_error`` where ``representable``, ``n_lyapunov_increase`` and ``max_lyapunov_increase``
  where ``n_lyapunov_increase`` is not -1 (V (24) evaluated); ``n_compared`` of the ``n`` pairs count.

Plain numpy; drawing is ``jaxdelay.plots.compare``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study.columns import COLUMNS, HIGHER, censored_values, comparable
from jaxdelay.study.stats import mcnemar_exact, median_interval

__all__ = ["DEFAULT_METRIC", "Comparison", "compare"]

#: The metric compared unless another is named: settling beyond the oracle's, censored at the horizon.
DEFAULT_METRIC = "excess_settle"
_CONVERGED = OUTCOMES.index("converged")


def _check_metric(columns: dict, metric: str) -> None:
    """A ``ValueError`` unless ``metric`` is a column of ``columns`` with a declared direction; it lists
    those that are, each with its rule."""
    choices = comparable(columns)
    if metric in choices:
        return
    if metric not in columns:
        why = "is not a column of these results"
    elif metric not in COLUMNS:
        why = "has no declaration in jaxdelay.study.columns.COLUMNS"
    else:
        why = f"has no better direction ({COLUMNS[metric].text})"
    listed = "; ".join(f"{name} ({COLUMNS[name].reading})" for name in choices)
    raise ValueError(f"metric {metric!r} {why}: the metric must be one of {listed}")


def compare(results, metric: str = DEFAULT_METRIC, baseline: str | None = None, confidence: float = 0.95):
    """The ``Comparison`` of every variant of ``results`` (a ``Results`` with ``[[variants]]``) against
    ``baseline`` (default: the first variant) on ``metric``, overall and per grid cell. ``metric`` is a column
    declared with a direction (``jaxdelay.study.columns.comparable``), read by its declaration: censored
    entries at the horizon of the results' spec (``n_steps``, ``T``), undefined pairs left out."""
    names = results.variant_names
    if len(names) < 2:
        raise ValueError("compare needs results of a spec with at least two [[variants]]")
    baseline = names[0] if baseline is None else baseline
    if baseline not in names:
        raise ValueError(f"baseline must be one of {list(names)}, got {baseline!r}")
    columns = results.columns
    _check_metric(columns, metric)
    value, usable = censored_values(columns, metric, n_steps=results.spec.get("n_steps"), T=results.spec.get("T"))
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
    sign = -1.0 if COLUMNS[metric].better == HIGHER else 1.0
    # Two equal values differ by 0, two infinite ones too (both overflowed: inf - inf would be NaN).
    with np.errstate(invalid="ignore"):
        diff = np.where(values == base_values, 0.0, values - base_values)[pair & usable]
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
        "median": _median(diff) if diff.size else None,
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


def _median(diff: np.ndarray) -> float:
    """The median of the paired differences; of an even count, the mean of the middle two, or the lower of
    them where that mean is undefined (-inf and +inf)."""
    ordered = np.sort(diff)
    low, high = ordered[(ordered.size - 1) // 2], ordered[ordered.size // 2]
    if low == high:
        return float(low)
    return float(0.5 * (low + high) if np.isfinite(low) or np.isfinite(high) else low)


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
        """A JSON-able dict, grid values in each row; ``reading`` is the metric's rule in words (its direction,
        censoring and where it is undefined: ``jaxdelay.study.columns.Column.reading``)."""
        rows = [{**row, **self.cell_values(row["cell"])} for row in self.rows]
        reading = COLUMNS[self.metric].reading
        return {
            "metric": self.metric,
            "reading": reading,
            "baseline": self.baseline,
            "confidence": self.confidence,
            "rows": rows,
        }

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
        title = (
            f"Paired on common draws against {self.baseline!r}: {self.metric} (variant - baseline; "
            f"{COLUMNS[self.metric].reading}); failure = not converged, McNemar's exact test (b: only the variant "
            "fails, c: only the baseline)"
        )
        return "\n".join([title, *lines])
