"""How to read each per-draw column of a sweep: which way is better, and where a value is not a measurement.

One declaration, ``COLUMNS``, covers every column a sweep writes (``jaxdelay.study.engine.column_dtypes``;
``tests/test_columns.py`` checks that none is missing). Comparisons (``jaxdelay.study.compare``), summaries
(``jaxdelay.study.summary``) and Sobol' outputs (``jaxdelay.study.sobol``) read columns through it, so that no
sentinel is ever compared or summarised as if it were a value. Two kinds of entry are not measurements:

* **censored**: the event (settling, divergence) did not happen by the horizon. The column writes -1 for
  "never"; the draw's true value is at least the horizon, ``n_steps`` steps (``n_steps * T`` seconds for
  ``settle_time``). ``censored_values`` reads such an entry as the horizon: a bound that orders it correctly
  against every measured value (each is below the horizon), and ties two censored draws, whose true order is
  unknown. ``excess_settle`` holds its censored value already (``settle_step`` censored at ``n_steps``, minus
  the oracle's, censored likewise), so it is read as it is; its censored draws are those where
  ``settle_step`` is -1. The decade crossings ``decade1_step`` .. ``decade6_step`` are censored as ``settle_step``
  is, each where it is -1.
* **undefined**: the quantity was not computed, or means nothing, on that draw: ``decay_rate`` where
  ``decay_defined`` is false (there it reads 0), ``transient_rate`` where ``transient_defined`` is false (0
  there too), ``final_theta_error`` where the plant is not
  ``representable`` (-1), the two Lyapunov columns where ``n_lyapunov_increase`` is -1 (``d > p``, a
  controller other than the paper's, ``[metrics] lyapunov = false``; ``max_lyapunov_increase`` then reads 0,
  indistinguishable from a true 0). Such entries are left out (``usable`` false).

Direction (``Column.better``): ``"lower"`` or ``"higher"`` is better, or ``"none"``: a sampled parameter, a
bookkeeping index, a category (``outcome``: compare tests failure with McNemar's test instead), a flag, or a
diagnostic that is neither good nor bad (``n_projection``, ``psi_argmax``, the oracle's own settling step,
the same under every variant, ``overflow_step``, which belongs to float64 rather than to the loop). Only a
column with a direction can be compared.

Plain data and numpy: no JAX.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

from jaxdelay.loop.metrics import DECADES
from jaxdelay.study.schema import QUANTITIES

__all__ = [
    "COLUMNS",
    "DIRECTIONS",
    "HIGHER",
    "LOWER",
    "NONE",
    "Column",
    "censored",
    "censored_values",
    "column",
    "comparable",
    "defined",
]

LOWER, HIGHER, NONE = "lower", "higher", "none"
#: The values of ``Column.better``.
DIRECTIONS = (LOWER, HIGHER, NONE)


class Column(NamedTuple):
    """How one per-draw column is read (module docstring)."""

    name: str
    better: str  # LOWER, HIGHER or NONE
    text: str  # what the column is
    #: ``(column, value)``: the entries censored at the horizon are those where that column holds that value
    #: (-1, "never"); None: never censored.
    censored_where: tuple | None = None
    #: What a censored entry is read as: ``"n_steps"`` or ``"n_steps * T"``; None: as it is (the column holds
    #: its censored value already).
    horizon: str | None = None
    #: ``(column, value)``: the entries that are undefined (left out) are those where that column holds that
    #: value; None: defined on every draw.
    undefined_where: tuple | None = None

    @property
    def reading(self) -> str:
        """The rule in words: the direction, the censoring and where the value is undefined."""
        parts = [f"{self.better} is better" if self.better != NONE else "no direction"]
        if self.censored_where is not None:
            at = self.horizon or "n_steps, already in the column"
            parts.append(f"never ({_equation(self.censored_where)}) counts as {at}")
        if self.undefined_where is not None:
            parts.append(f"undefined where {_equation(self.undefined_where)}")
        return "; ".join(parts)


def _equation(where: tuple) -> str:
    name, value = where
    return f"{name} = {value:g}" if not isinstance(value, bool) else f"{name} = {str(value).lower()}"


def _table(*entries: Column) -> dict[str, Column]:
    return {entry.name: entry for entry in entries}


#: Every per-draw column a sweep writes, by name.
COLUMNS: dict[str, Column] = _table(
    Column("draw", NONE, "the draw's index in the sweep (its random streams)"),
    Column("cell", NONE, "the grid cell, row-major over the grid axes"),
    Column("variant", NONE, "the index of the row's [[variants]] entry"),
    *(Column(name, NONE, f"the sampled quantity {q.key}") for name, q in QUANTITIES.items()),
    Column(
        "settle_step",
        LOWER,
        "the first step from which |x| stays within the settling band (settle_tol |x0|, or settle_abs); -1: not "
        "settled by the horizon",
        censored_where=("settle_step", -1),
        horizon="n_steps",
    ),
    Column(
        "settle_time",
        LOWER,
        "settle_step T in seconds; -1: not settled by the horizon",
        censored_where=("settle_time", -1),
        horizon="n_steps * T",
    ),
    Column(
        "excess_settle",
        LOWER,
        "settle_step - oracle_settle_step, each censored at n_steps where it is -1",
        censored_where=("settle_step", -1),
    ),
    Column(
        "oracle_settle_step",
        NONE,
        "the known-plant oracle's settling step on the draw's plant (the same under every variant); -1: not "
        "settled by the horizon",
        censored_where=("oracle_settle_step", -1),
        horizon="n_steps",
    ),
    Column(
        "diverge_step",
        HIGHER,
        "the first step past the divergence bound or not finite; -1: no divergence by the horizon",
        censored_where=("diverge_step", -1),
        horizon="n_steps",
    ),
    Column("outcome", NONE, "the index into OUTCOMES (a category)"),
    Column(
        "after_bound",
        NONE,
        "the index into AFTER_BOUND: within the bound, returned (passed it, then converged), overflowed (not "
        "finite in float64), unresolved (finite, outside the band at the horizon) (a category; [metrics] "
        "after_bound = true)",
    ),
    Column(
        "overflow_step",
        NONE,
        "the first step whose x, u or theta_hat is not finite, the loop run on past the divergence bound; -1: "
        "none by the horizon ([metrics] after_bound = true; a diagnostic of float64, not of the loop: which "
        "step overflows depends on the format)",
        censored_where=("overflow_step", -1),
        horizon="n_steps",
    ),
    Column("peak_abs_x", LOWER, "max |x_k| up to the divergence step"),
    Column("peak_abs_u", LOWER, "max |u_k| before the divergence step"),
    Column("final_abs_x", LOWER, "|x| at the horizon, or at the divergence step"),
    Column("peak_ratio", LOWER, "peak_abs_x / |x0|"),
    Column("control_effort", LOWER, "sum of u_k^2 before the divergence step"),
    Column("n_saturated", LOWER, "steps where the actuator clipped u (with saturation)"),
    Column("residual_x", LOWER, "max |x_k| over the last quarter of the run, before divergence (with a disturbance)"),
    Column("n_projection", NONE, "steps where L changed the estimate (a diagnostic)"),
    Column(
        "n_lyapunov_increase",
        LOWER,
        "steps where V (24) rose by more than 1e-9 relative; -1: not computed",
        undefined_where=("n_lyapunov_increase", -1),
    ),
    Column(
        "max_lyapunov_increase",
        LOWER,
        "the largest rise of V (24); 0 where not computed",
        undefined_where=("n_lyapunov_increase", -1),
    ),
    Column(
        "final_theta_error",
        LOWER,
        "|theta - theta_hat| at the last step; -1 where the plant is not representable (d > p)",
        undefined_where=("representable", False),
    ),
    Column("representable", NONE, "d <= p: the plant is in the regulator's model (6) (a flag)"),
    Column(
        "decay_rate",
        HIGHER,
        "the asymptotic rate: decades per step over the decay-rate window, late in the horizon (about -log10 of "
        "the spectral radius of the loop with the final estimate frozen); 0 where not decay_defined",
        undefined_where=("decay_defined", False),
    ),
    Column("decay_defined", NONE, "whether decay_rate is defined (a flag)"),
    *(
        Column(
            f"decade{n}_step",
            LOWER,
            f"the first step from which |x| stays within 1e-{n} |x0| (settle_step's rule); -1: not by the horizon",
            censored_where=(f"decade{n}_step", -1),
            horizon="n_steps",
        )
        for n in DECADES
    ),
    Column(
        "transient_rate",
        HIGHER,
        "the practical rate: 5 decades over the steps from decade1_step to decade6_step (at least one); 0 where "
        "not transient_defined",
        undefined_where=("transient_defined", False),
    ),
    Column("transient_defined", NONE, "whether transient_rate is defined: decade6_step >= 0, x0 != 0 (a flag)"),
    Column("growing", NONE, "not settled and not shown to decay (a flag)"),
    Column("psi_argmax", NONE, "the index j of the largest psi_hat_j (a position)"),
    Column("assumption_broken", NONE, "the draw leaves the paper's assumptions (a flag)"),
    Column("sensitivity_checked", NONE, "re-run by the rounding-sensitivity check (a flag)"),
    Column("sensitive", NONE, "its outcome class changed in a re-run (a flag)"),
)


def column(name: str) -> Column:
    """The declaration of column ``name``; a ``ValueError`` for a column that has none."""
    if name not in COLUMNS:
        raise ValueError(f"column {name!r} has no declaration in jaxdelay.study.columns.COLUMNS")
    return COLUMNS[name]


def comparable(names) -> list[str]:
    """The names among ``names`` (e.g. a results' columns) that are declared with a direction, sorted."""
    return sorted(name for name in names if name in COLUMNS and COLUMNS[name].better != NONE)


def _where(columns: Mapping, name: str, where: tuple | None, what: str) -> np.ndarray:
    """Whether each entry of column ``name`` is ``what`` (censored, undefined) by the rule ``where``."""
    if name not in columns:
        raise ValueError(f"column {name!r} is not in these columns")
    if where is None:
        return np.zeros(np.shape(columns[name]), bool)
    by, value = where
    if by not in columns:
        raise ValueError(f"column {name!r} is {what} where {_equation(where)}, and these columns have no {by!r}")
    return np.asarray(columns[by]) == value


def censored(columns: Mapping, name: str) -> np.ndarray:
    """Whether each entry of column ``name`` is censored at the horizon (all false for a column that is never
    censored)."""
    return _where(columns, name, column(name).censored_where, "censored")


def defined(columns: Mapping, name: str) -> np.ndarray:
    """Whether each entry of column ``name`` is defined (all true for a column defined on every draw)."""
    return ~_where(columns, name, column(name).undefined_where, "undefined")


def censored_values(
    columns: Mapping, name: str, *, n_steps: int | None = None, T: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(values, usable)`` of column ``name``: its values as float64 with every censored entry at its horizon
    (``n_steps`` or ``n_steps * T``, needed only by a column censored there), and whether each is defined.

    A censored entry is usable: it is a bound that orders it against the measured values (module docstring).
    """
    entry = column(name)
    usable = defined(columns, name)
    values = np.asarray(columns[name], np.float64)
    if entry.horizon is None:
        return values, usable
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise ValueError(
            f"{name!r} is censored at {entry.horizon}: n_steps must be a whole number >= 1, got {n_steps!r}"
        )
    horizon = float(n_steps)
    if entry.horizon == "n_steps * T":
        if isinstance(T, bool) or not isinstance(T, (int, float)) or not math.isfinite(T) or T <= 0:
            raise ValueError(f"{name!r} is censored at {entry.horizon}: T must be a number > 0, got {T!r}")
        horizon *= float(T)
    return np.where(censored(columns, name), horizon, values), usable
