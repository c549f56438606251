"""The sweep specification: which plants, regulators and initial states a Monte-Carlo study draws.

A spec is a TOML file (``SweepSpec.from_toml``), the same nested structure as a Python mapping
(``SweepSpec.from_dict``) or keyword arguments (``SweepSpec(seed=0, T=0.1, plant={...}, ...)``).
It is checked completely when it is built: every mistake is a ``ValueError`` naming the dotted key
(``plant.tau``, ``grid.p``, ``regulator.tau_p``) and the allowed range, before anything is computed.

Sampled quantities
    ``x0`` (top level); ``a, b, tau, d, delay_fraction, phi, gamma1, gamma2`` in ``[plant]``;
    ``p, phi_min, gamma_min, P0, k0`` in ``[regulator]``. Each is a fixed number or a distribution::

        { uniform = [lo, hi] }       lo < hi; draws in [lo, hi)
        { log_uniform = [lo, hi] }   0 < lo < hi; exp(uniform(log lo, log hi)), draws in [lo, hi)
        { integers = [lo, hi] }      whole numbers, lo <= hi; uniform over lo, lo + 1, ..., hi
        { choice = [v1, v2, ...] }   non-empty; uniform over the list

    The integer quantities ``d, p, k0`` take only whole numbers, ``integers`` or ``choice``. A
    distribution that can leave the quantity's support (``QUANTITIES`` below) is an error.

Plant forms
    continuous: ``a, b`` and either ``tau`` or ``d`` (+ ``delay_fraction``, default 0, giving
    ``tau = (d + delay_fraction) T``), sampled by ``jaxdelay.plant.zoh``; discrete: ``phi, gamma1,
    gamma2, d``. The regulator's ``p`` is given directly or as ``tau_p`` (``p = delay_bound_steps(tau_p,
    T)``, Assumption 1), in which case no delay may exceed ``tau_p``.

Regulator options (fixed strings, not sampled; the same for every draw)
    ``projection = "paper" | "metric"`` and ``rls = "covariance" | "ud"`` in ``[regulator]``, as in
    ``RegulatorConfig``. Canonical form and fingerprint hold them only when they differ from the
    defaults ``"paper"`` and ``"covariance"``, so the specs written before they existed keep their
    fingerprints (and their sweeps stay resumable).

Rounding sensitivity
    ``[sensitivity]`` with ``peak_ratio_above = r`` (> 0): draws whose ``peak_ratio`` exceeds ``r`` are
    re-run twice, with ``x0 (1 + 1e-12)`` and with the other ``rls`` form, and marked ``sensitive`` where
    either re-run ends in another outcome class (see ``jaxdelay.sweep``). Absent: off.

Grid
    ``[grid]`` lists values of any sampled quantities (the axes, in TOML order) and ``replicates``.
    Cell ``c`` is the row-major cell of the cartesian product of the axes (the last axis varies
    fastest); draw ``i`` belongs to cell ``i // replicates``, so ``n_draws = n_cells * replicates``.

Controllers and stresses (issue 8; ``harness``, ``controllers``)
    Top-level ``controller = "paper" | "oracle" | "fixed_delay_rls"`` (default ``"paper"``) and, for
    ``fixed_delay_rls`` only, ``d_hat = "p"`` (default: each draw's p) or a whole number in ``[0, smallest
    p]``. ``[stress]`` takes sampled quantities: ``noise_std`` (>= 0), ``u_max`` (> 0), ``drift`` (da/dt,
    continuous form only), ``delay_change_step`` and ``d_after`` (whole, together). A stress that is
    absent is off and not compiled in. Like the other quantities they may be grid axes.

Reproducibility
    Draw ``i`` uses only ``draw_key = fold_in(key(seed), i)``, and each random quantity its own
    ``fold_in(draw_key, QUANTITY_ID[name])``. A draw's value of one quantity therefore does not
    depend on the chunk it is computed in, nor on which other quantities are random. The ids are
    part of the file format: never renumber them.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import numbers
import tomllib
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdelay import _validate, harness, kernel, paper
from jaxdelay.controllers import CONTROLLERS
from jaxdelay.plant import delay_bound_steps, zoh

_MAX_WHOLE = 2**53  # whole numbers beyond this are not exact in float64
_MAX_DRAWS = 2**32  # fold_in folds the draw index in as a uint32


class Support(NamedTuple):
    """An interval of allowed values, ``lo`` and ``hi`` each open or closed."""

    lo: float
    hi: float
    lo_open: bool
    hi_open: bool
    text: str

    def admits(self, lo: float, hi: float, hi_reached: bool) -> bool:
        """Whether draws from ``lo`` up to ``hi`` (``hi`` itself only when ``hi_reached``) all lie inside."""
        above = lo > self.lo if self.lo_open else lo >= self.lo
        below = hi < self.hi if (self.hi_open and hi_reached) else hi <= self.hi
        return above and below


REAL = Support(-math.inf, math.inf, True, True, "a finite real number")
NON_NEGATIVE = Support(0.0, math.inf, False, True, ">= 0")
POSITIVE = Support(0.0, math.inf, True, True, "> 0")
FRACTION = Support(0.0, 1.0, False, True, "in [0, 1)")


class Quantity(NamedTuple):
    name: str
    section: str  # "" for the top level, else "plant" or "regulator"
    integer: bool  # whole numbers (int64 columns) rather than reals (float64 columns)
    support: Support
    id: int  # its subkey is fold_in(draw_key, id); part of the format, never renumber

    @property
    def key(self) -> str:
        return f"{self.section}.{self.name}" if self.section else self.name


#: Every sampled quantity, in canonical order.
QUANTITIES = {
    q.name: q
    for q in (
        Quantity("a", "plant", False, REAL, 1),
        Quantity("b", "plant", False, REAL, 2),
        Quantity("tau", "plant", False, NON_NEGATIVE, 3),
        Quantity("d", "plant", True, NON_NEGATIVE, 4),
        Quantity("delay_fraction", "plant", False, FRACTION, 5),
        Quantity("phi", "plant", False, REAL, 6),
        Quantity("gamma1", "plant", False, REAL, 7),
        Quantity("gamma2", "plant", False, REAL, 8),
        Quantity("x0", "", False, REAL, 9),
        Quantity("p", "regulator", True, NON_NEGATIVE, 10),
        Quantity("phi_min", "regulator", False, POSITIVE, 11),
        Quantity("gamma_min", "regulator", False, POSITIVE, 12),
        Quantity("P0", "regulator", False, POSITIVE, 13),
        Quantity("k0", "regulator", True, NON_NEGATIVE, 14),
        # [stress] (issue 8; see "Stresses" above)
        Quantity("noise_std", "stress", False, NON_NEGATIVE, 15),
        Quantity("u_max", "stress", False, POSITIVE, 16),
        Quantity("drift", "stress", False, REAL, 17),
        Quantity("delay_change_step", "stress", True, NON_NEGATIVE, 18),
        Quantity("d_after", "stress", True, NON_NEGATIVE, 19),
    )
}
#: The documented subkey id of each quantity (see "Reproducibility" above).
QUANTITY_ID = {name: q.id for name, q in QUANTITIES.items()}
#: The measurement-noise stream of a draw, fold_in(draw_key, 20), then fold_in(step) (``harness``).
QUANTITY_ID["noise_stream"] = 20
#: The [stress] quantities, and the controllers the top-level ``controller`` selects (the first the default).
_STRESS = tuple(n for n, q in QUANTITIES.items() if q.section == "stress")
_CONTROLLERS = tuple(CONTROLLERS)

_SECTION_KEYS = {
    "": ("seed", "n_steps", "T", "n_draws", "x0", "plant", "regulator", "metrics", "sensitivity", "grid",
         "controller", "d_hat", "stress"),
    "stress": _STRESS,
    "plant": tuple(n for n, q in QUANTITIES.items() if q.section == "plant"),
    "regulator": ("p", "tau_p", "phi_min", "gamma_min", "P0", "k0", "theta0", "projection", "rls"),
    "metrics": ("settle_tol", "divergence_bound"),
    "sensitivity": ("peak_ratio_above",),
    "grid": ("replicates", *QUANTITIES),
}
_REGULATOR_DEFAULTS = {"phi_min": paper.PHI_MIN, "gamma_min": paper.GAMMA_MIN, "P0": paper.P0, "k0": paper.K0}
_METRIC_DEFAULTS = {"settle_tol": 1e-3, "divergence_bound": 1e12}
#: The regulator's fixed-string options: allowed values, the first the default (``kernel.Options``).
_REGULATOR_CHOICES = {"projection": tuple(kernel.PROJECTIONS), "rls": tuple(kernel.RLS_FORMS)}
_CONTINUOUS = ("a", "b", "tau", "delay_fraction")
_DISCRETE = ("phi", "gamma1", "gamma2")
_DISTRIBUTION_KINDS = ("uniform", "log_uniform", "integers", "choice")


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A fixed value or a distribution of one quantity."""

    kind: str  # "fixed" or one of _DISTRIBUTION_KINDS
    params: tuple  # (value,), (lo, hi) or the choices
    integer: bool  # draws are int64 (else float64)

    @property
    def random(self) -> bool:
        return self.kind != "fixed"

    def bounds(self) -> tuple[float, float, bool]:
        """``(smallest, largest, largest_is_drawn)``: uniform and log_uniform draw from ``[lo, hi)``."""
        if self.kind in ("uniform", "log_uniform"):
            return (*self.params, False)
        return (min(self.params), max(self.params), True)

    def sample(self, key):
        """One draw (a scalar array), pure and traceable; ``key`` is unused (may be None) when fixed."""
        dtype = jnp.int64 if self.integer else jnp.float64
        if self.kind == "fixed":
            return jnp.asarray(self.params[0], dtype)
        if self.kind == "choice":
            return jnp.asarray(self.params, dtype)[jax.random.randint(key, (), 0, len(self.params))]
        lo, hi = self.params
        if self.kind == "integers":
            return jax.random.randint(key, (), lo, hi + 1, jnp.int64).astype(dtype)
        if self.kind == "uniform":
            x = jax.random.uniform(key, (), jnp.float64, lo, hi)
        else:
            x = jnp.exp(jax.random.uniform(key, (), jnp.float64, math.log(lo), math.log(hi)))
        return jnp.clip(x, lo, np.nextafter(hi, lo))  # exactly [lo, hi), whatever the rounding

    def to_value(self):
        """The canonical TOML / dict form."""
        return self.params[0] if self.kind == "fixed" else {self.kind: list(self.params)}


# ----------------------------------------------------------------------------------------------------
# Parsing: every check raises ValueError naming the dotted key.
# ----------------------------------------------------------------------------------------------------


def _number(key: str, value, what: str = "a finite real number") -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{key} must be {what}, got {value!r}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise ValueError(f"{key} must be {what}, got {value!r}")
    return x


def _whole(key: str, value, lo: int | None = None, hi: int | None = None) -> int:
    if lo is None:
        what = "a whole number"
    else:
        what = f"a whole number >= {lo}" if hi is None else f"a whole number in [{lo}, {hi}]"
    x = _number(key, value, what)
    lo_, hi_ = (-_MAX_WHOLE if lo is None else lo), (_MAX_WHOLE if hi is None else hi)
    if x != math.floor(x) or not lo_ <= x <= hi_:
        raise ValueError(f"{key} must be {what}, got {value!r}")
    return int(x)


def _table(key: str, value) -> Mapping:
    """A (possibly absent) table whose keys are all known."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ValueError(f"{key or 'the spec'} must be a table (mapping), got {value!r}")
    allowed = _SECTION_KEYS[key]
    for name in value:
        if name not in allowed:
            dotted = f"{key}.{name}" if key else str(name)
            raise ValueError(f"{dotted} is not a known key; allowed in {key or 'the top level'}: {', '.join(allowed)}")
    return value


def _list(key: str, value) -> Sequence:
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence):
        raise ValueError(f"{key} must be a list, got {value!r}")
    return value


def _parse_quantity(q: Quantity, key: str, value) -> Distribution:
    """A fixed value or distribution of quantity ``q`` found at ``key``, inside ``q``'s support."""
    number = _whole if q.integer else _number
    if isinstance(value, Mapping):
        allowed = ("integers", "choice") if q.integer else _DISTRIBUTION_KINDS
        if len(value) != 1 or next(iter(value)) not in allowed:
            kinds = " or ".join(f"{{ {k} = [...] }}" for k in allowed)
            raise ValueError(f"{key} must be a {'whole ' * q.integer}number or {kinds}, got {value!r}")
        kind, params = next(iter(value.items()))
        params = _list(key, params)
        if kind == "choice":
            if not params:
                raise ValueError(f"{key}: choice needs at least one value, got []")
            params = tuple(number(key, v) for v in params)
        else:
            if len(params) != 2:
                raise ValueError(f"{key}: {kind} takes [lo, hi], got {list(params)!r}")
            bound = _whole if kind == "integers" else _number
            lo, hi = bound(key, params[0]), bound(key, params[1])
            if lo > hi or (lo == hi and kind != "integers"):
                need = "lo <= hi" if kind == "integers" else "lo < hi"
                raise ValueError(f"{key}: {kind} range [{lo}, {hi}] is empty (need {need})")
            if kind == "log_uniform" and lo <= 0:
                raise ValueError(f"{key}: log_uniform needs 0 < lo < hi, got [{lo}, {hi}]")
            params = (lo, hi)
        dist = Distribution(kind, params, q.integer)
    else:
        dist = Distribution("fixed", (number(key, value),), q.integer)
    lo, hi, reached = dist.bounds()
    if not q.support.admits(lo, hi, reached):
        raise ValueError(f"{key} must be {q.support.text}, got {value!r}")
    return dist


def _parse_axis(name: str, values) -> Distribution:
    key = f"grid.{name}"
    values = _list(key, values)
    if not values:
        raise ValueError(f"{key} must list at least one value, got []")
    if any(isinstance(v, Mapping) for v in values):
        raise ValueError(f"{key} must list fixed values (a grid axis takes no distributions), got {values!r}")
    fixed = [_parse_quantity(QUANTITIES[name], key, v) for v in values]
    return Distribution("choice", tuple(f.params[0] for f in fixed), QUANTITIES[name].integer)


@dataclasses.dataclass
class _Draws:
    """Where each quantity comes from: a grid axis (a choice over the cells) or a distribution."""

    axes: dict[str, Distribution]  # in TOML order
    dists: dict[str, Distribution]

    def __contains__(self, name: str) -> bool:
        return name in self.axes or name in self.dists

    def where(self, name: str) -> str:
        """The dotted key the quantity was given at."""
        return f"grid.{name}" if name in self.axes else QUANTITIES[name].key

    def largest(self, name: str):
        return (self.axes[name] if name in self.axes else self.dists[name]).bounds()[1]

    def smallest(self, name: str):
        return (self.axes[name] if name in self.axes else self.dists[name]).bounds()[0]


def _collect(plant: Mapping, regulator: Mapping, x0, grid: Mapping, stress: Mapping = MappingProxyType({})) -> _Draws:
    """Parse the grid axes and every quantity set in its own section."""
    axes = {name: _parse_axis(name, v) for name, v in grid.items() if name != "replicates"}
    given = {n: v for section in (plant, regulator, stress) for n, v in section.items() if n in QUANTITIES}
    if x0 is not None:
        given["x0"] = x0
    for name in given:
        if name in axes:
            raise ValueError(f"grid.{name}: {QUANTITIES[name].key} is also set outside the grid; set it in one place")
    return _Draws(axes, {n: _parse_quantity(QUANTITIES[n], QUANTITIES[n].key, v) for n, v in given.items()})


def _plant_form(draws: _Draws) -> str:
    """``"continuous"`` or ``"discrete"``, checking that the plant is complete and of one form."""
    continuous = [n for n in _CONTINUOUS if n in draws]
    discrete = [n for n in _DISCRETE if n in draws]
    if continuous and discrete:
        raise ValueError(
            f"{draws.where(continuous[0])} and {draws.where(discrete[0])} mix the plant forms: give either a, b "
            "and tau (or d [+ delay_fraction]) (continuous), or phi, gamma1, gamma2, d (discrete)"
        )
    form = "discrete" if discrete else "continuous"
    if form == "continuous":
        if "tau" in draws and "d" in draws:
            raise ValueError(
                f"{draws.where('tau')} and {draws.where('d')}: give either tau or d (+ delay_fraction), not both"
            )
        if "delay_fraction" in draws and "d" not in draws:
            raise ValueError(f"{draws.where('delay_fraction')} needs plant.d: tau = (d + delay_fraction) * T")
        if "tau" not in draws and "d" not in draws:
            raise ValueError("plant.tau (or plant.d with an optional plant.delay_fraction) is required")
        if "d" in draws and "delay_fraction" not in draws:
            draws.dists["delay_fraction"] = Distribution("fixed", (0.0,), False)
    required = ("a", "b") if form == "continuous" else (*_DISCRETE, "d")
    for name in required:
        if name not in draws:
            raise ValueError(f"plant.{name} is required in the {form} form (plant: {', '.join(required)})")
    return form


def _delay_bound(draws: _Draws, regulator: Mapping, form: str, T: float) -> float | None:
    """Check p / tau_p; with tau_p, set p from it (Assumption 1) and check that no delay exceeds it."""
    if ("p" in draws) == ("tau_p" in regulator):
        raise ValueError(
            "regulator.p and regulator.tau_p: give exactly one of them, "
            f"got {'both' if 'p' in draws else 'neither'} (p = delay bound in steps, or "
            "tau_p >= 0 with p = floor(tau_p / T) by Assumption 1)"
        )
    if "tau_p" not in regulator:
        return None
    tau_p = _number("regulator.tau_p", regulator["tau_p"], "a fixed number >= 0")
    if tau_p < 0:
        raise ValueError(f"regulator.tau_p must be a fixed number >= 0, got {tau_p!r}")
    p = int(delay_bound_steps(tau_p, T))
    draws.dists["p"] = Distribution("fixed", (p,), True)
    advice = "to study d > p set regulator.p instead"
    if form == "discrete":
        if draws.largest("d") > p:
            raise ValueError(
                f"{draws.where('d')}: largest d = {draws.largest('d')} exceeds p = {p} from "
                f"regulator.tau_p = {tau_p}; {advice}"
            )
        return tau_p
    name = "tau" if "tau" in draws else "d"
    largest = draws.largest("tau") if name == "tau" else (draws.largest("d") + draws.largest("delay_fraction")) * T
    if largest > tau_p:
        raise ValueError(
            f"{draws.where(name)}: the largest delay tau = {largest} exceeds regulator.tau_p = {tau_p}; {advice}"
        )
    return tau_p


def _theta0(draws: _Draws, regulator: Mapping) -> list[float] | None:
    if "theta0" not in regulator:
        return None
    if draws.smallest("p") != draws.largest("p"):
        raise ValueError(
            f"regulator.theta0 needs a fixed p (one value, or regulator.tau_p), but {draws.where('p')} "
            f"ranges over {draws.smallest('p')}..{draws.largest('p')}"
        )
    p = draws.largest("p")
    theta0 = [_number("regulator.theta0", v) for v in _list("regulator.theta0", regulator["theta0"])]
    if len(theta0) != p + 3:
        raise ValueError(f"regulator.theta0 must have p + 3 = {p + 3} entries, got {len(theta0)}")
    return theta0


def _controller(controller, d_hat, draws: _Draws, form: str):
    """Check ``controller``, ``d_hat`` and the [stress] combinations; ``(controller, canonical d_hat)``."""
    controller = _validate.choice("controller", _CONTROLLERS[0] if controller is None else controller, _CONTROLLERS)
    if controller != "fixed_delay_rls":
        if d_hat is not None:
            raise ValueError(f"d_hat applies to controller = 'fixed_delay_rls' only, got controller = {controller!r}")
    elif d_hat is None or d_hat == "p":
        d_hat = "p"
    else:
        d_hat = _whole("d_hat", d_hat, 0) if not isinstance(d_hat, str) else d_hat
        if isinstance(d_hat, str) or d_hat > draws.smallest("p"):
            raise ValueError(f"d_hat must be \"p\" or a whole number in [0, smallest p = {draws.smallest('p')}], "
                             f"got {d_hat!r}")
    if ("delay_change_step" in draws) != ("d_after" in draws):
        given, missing = ("delay_change_step", "d_after") if "delay_change_step" in draws else ("d_after", "delay_change_step")
        raise ValueError(f"{draws.where(given)} needs stress.{missing}: the delay becomes d_after at step delay_change_step")
    if "drift" in draws and form != "continuous":
        raise ValueError(f"{draws.where('drift')} needs the continuous plant form (a, b, tau): a(t) = a + drift t")
    return controller, d_hat


def _metrics(metrics: Mapping) -> dict[str, float]:
    metrics = {**_METRIC_DEFAULTS, **metrics}
    settle_tol = _number("metrics.settle_tol", metrics["settle_tol"], "in (0, 1)")
    if not 0.0 < settle_tol < 1.0:
        raise ValueError(f"metrics.settle_tol must be in (0, 1), got {settle_tol!r}")
    bound = _number("metrics.divergence_bound", metrics["divergence_bound"], "> 0")
    if bound <= 0:
        raise ValueError(f"metrics.divergence_bound must be > 0, got {bound!r}")
    return {"settle_tol": settle_tol, "divergence_bound": bound}


def _choices(regulator: Mapping) -> dict[str, str]:
    """The regulator's string options that differ from their defaults (the defaults are left implicit)."""
    out = {}
    for name, allowed in _REGULATOR_CHOICES.items():
        if name in regulator:
            value = _validate.choice(f"regulator.{name}", regulator[name], allowed)
            if value != allowed[0]:
                out[name] = value
    return out


def _sensitivity(table: Mapping) -> dict[str, float]:
    if "peak_ratio_above" not in table:
        raise ValueError("sensitivity.peak_ratio_above is required in a [sensitivity] table: a number > 0")
    above = _number("sensitivity.peak_ratio_above", table["peak_ratio_above"], "> 0")
    if above <= 0:
        raise ValueError(f"sensitivity.peak_ratio_above must be > 0, got {above!r}")
    return {"peak_ratio_above": above}


def _draw_count(n_draws, grid: Mapping | None, n_cells: int) -> tuple[int, int]:
    """``(n_draws, replicates)``: from the grid, or the given ``n_draws`` (all one cell)."""
    if grid is None:
        if n_draws is None:
            raise ValueError(f"n_draws is required without a [grid]: a whole number in [1, {_MAX_DRAWS}]")
        n_draws = _whole("n_draws", n_draws, 1, _MAX_DRAWS)
        return n_draws, n_draws
    if "replicates" not in grid:
        raise ValueError("grid.replicates is required with a [grid]: the number of draws per cell")
    replicates = _whole("grid.replicates", grid["replicates"], 1, _MAX_DRAWS)
    total = n_cells * replicates
    if n_draws is not None and _whole("n_draws", n_draws, 1) != total:
        raise ValueError(
            f"n_draws = {n_draws!r} is inconsistent with the grid: n_cells * grid.replicates = "
            f"{n_cells} * {replicates} = {total}; omit n_draws or give {total}"
        )
    if total > _MAX_DRAWS:
        raise ValueError(f"grid: n_cells * grid.replicates = {total} exceeds {_MAX_DRAWS} draws")
    return total, replicates


def _freeze(value):
    if isinstance(value, Mapping):
        return MappingProxyType({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(_freeze(v) for v in value)
    return value


def _thaw(value):
    if isinstance(value, Mapping):
        return {k: _thaw(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
    return value


# ----------------------------------------------------------------------------------------------------
# The spec.
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False, repr=False)
class SweepSpec:
    """A sweep specification, validated and canonicalised when built (see the module docstring).

    The fields mirror the TOML file; after construction they hold the canonical, fully-defaulted form
    (read-only mappings and tuples). Two specs are equal when their fingerprints are.

    Defaults: ``seed = 0``, ``n_steps = 500``, ``T = 0.1``; ``regulator.phi_min / gamma_min / P0 / k0``
    from ``jaxdelay.paper``; ``metrics.settle_tol = 1e-3``, ``metrics.divergence_bound = 1e12``.
    ``plant`` and ``x0`` (unless a grid axis) are required, as are ``regulator.p`` or ``regulator.tau_p``,
    and ``n_draws`` unless there is a ``[grid]``.
    """

    seed: object = None
    n_steps: object = None
    T: object = None
    n_draws: object = None
    x0: object = None
    plant: object = None
    regulator: object = None
    metrics: object = None
    sensitivity: object = None
    grid: object = None
    controller: object = None
    d_hat: object = None
    stress: object = None

    def __post_init__(self):
        seed = _whole("seed", 0 if self.seed is None else self.seed, 0, 2**63 - 1)
        n_steps = _whole("n_steps", 500 if self.n_steps is None else self.n_steps, 1)
        T = _number("T", 0.1 if self.T is None else self.T, "> 0 (the sampling period)")
        if T <= 0:
            raise ValueError(f"T must be > 0 (the sampling period), got {self.T!r}")
        if self.plant is None:
            raise ValueError("plant is required: a [plant] table with a, b and tau (or d), or phi, gamma1, gamma2, d")
        plant, regulator = _table("plant", self.plant), _table("regulator", self.regulator)
        metrics, grid = _table("metrics", self.metrics), _table("grid", self.grid)
        choices = _choices(regulator)
        sensitivity = None if self.sensitivity is None else _sensitivity(_table("sensitivity", self.sensitivity))

        stress = _table("stress", self.stress)
        draws = _collect(plant, regulator, self.x0, grid, stress)
        form = _plant_form(draws)
        controller, d_hat = _controller(self.controller, self.d_hat, draws, form)
        if "x0" not in draws:
            raise ValueError("x0 is required: a number or a distribution, e.g. x0 = { uniform = [-5.0, 5.0] }")
        if form == "continuous" and draws.largest("a") * T >= 709.0:
            raise ValueError(
                f"{draws.where('a')}: a * T reaches {draws.largest('a') * T}; phi = exp(a T) overflows "
                "(need a * T < 709)"
            )
        tau_p = _delay_bound(draws, regulator, form, T)
        for name, default in _REGULATOR_DEFAULTS.items():
            if name not in draws:
                draws.dists[name] = _parse_quantity(QUANTITIES[name], QUANTITIES[name].key, default)
        theta0 = _theta0(draws, regulator)
        n_cells = math.prod(len(axis.params) for axis in draws.axes.values())
        n_draws, replicates = _draw_count(self.n_draws, None if self.grid is None else grid, n_cells)

        # The canonical fields, quantities in QUANTITIES order; derived state in private attributes.
        draws.dists = {n: draws.dists[n] for n in QUANTITIES if n in draws.dists}

        def section(name):
            return {n: d.to_value() for n, d in draws.dists.items() if QUANTITIES[n].section == name}

        regulator_out = section("regulator")
        if tau_p is not None:
            regulator_out = {"tau_p": tau_p, **{k: v for k, v in regulator_out.items() if k != "p"}}
        if theta0 is not None:
            regulator_out["theta0"] = theta0
        regulator_out.update(choices)
        canonical = {
            "seed": seed,
            "n_steps": n_steps,
            "T": T,
            "n_draws": n_draws,
            "x0": draws.dists["x0"].to_value() if "x0" in draws.dists else None,
            "plant": section("plant"),
            "regulator": regulator_out,
            "metrics": _metrics(metrics),
            "sensitivity": sensitivity,
            "grid": None,
        }
        if self.grid is not None:
            canonical["grid"] = {"replicates": replicates, **{n: axis.params for n, axis in draws.axes.items()}}
        # issue 8: present only when not the defaults, so older specs keep their fingerprints
        canonical.update(controller=None if controller == _CONTROLLERS[0] else controller, d_hat=d_hat,
                         stress=section("stress") or None)
        for name, value in canonical.items():
            object.__setattr__(self, name, _freeze(value))
        object.__setattr__(self, "_draws", draws)
        object.__setattr__(self, "_form", form)
        object.__setattr__(self, "_replicates", replicates)
        object.__setattr__(self, "_fingerprint", self._hash_canonical())

    # -- construction -------------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, mapping: Mapping) -> SweepSpec:
        """A spec from the nested mapping of the TOML structure (e.g. ``to_dict()``'s output)."""
        return cls(**_table("", mapping))

    @classmethod
    def from_toml_text(cls, text: str, name: str = "<string>") -> SweepSpec:
        """A spec from TOML text; errors (syntax or content) are ValueErrors prefixed with ``name``."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{name}: invalid TOML: {err}") from err
        try:
            return cls.from_dict(data)
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from err

    @classmethod
    def from_toml(cls, path) -> SweepSpec:
        """A spec from a TOML file; a missing, unreadable or non-UTF-8 file is a ``ValueError``."""
        try:
            with open(path, "rb") as f:
                text = f.read().decode("utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise ValueError(f"cannot read the sweep spec {path}: {err}") from err
        return cls.from_toml_text(text, str(path))

    def replace(self, **changes) -> SweepSpec:
        """A copy with top-level fields replaced (``spec.replace(seed=1)``), validated anew."""
        return dataclasses.replace(self, **changes)

    # -- canonical form -----------------------------------------------------------------------------

    def to_dict(self) -> dict:
        """The canonical, fully-defaulted, JSON-serialisable nested dict; ``from_dict`` round-trips it."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {name: _thaw(value) for name, value in fields.items() if value is not None}

    def fingerprint(self) -> str:
        """sha256 hex of the canonical JSON (sorted keys). Sorting loses the order of the grid axes, which
        decides the cell numbering, so the axis names in order are hashed along."""
        return self._fingerprint

    def _hash_canonical(self) -> str:
        canonical = [self.to_dict(), list(self._draws.axes)]
        return hashlib.sha256(json.dumps(canonical, sort_keys=True, separators=(",", ":")).encode()).hexdigest()

    def __eq__(self, other):
        return isinstance(other, SweepSpec) and self.fingerprint() == other.fingerprint()

    def __hash__(self):
        return hash(self.fingerprint())

    def __repr__(self):
        return f"SweepSpec.from_dict({self.to_dict()!r})"

    # -- static properties for the engine ------------------------------------------------------------

    @property
    def form(self) -> str:
        """``"continuous"`` (a, b, tau or d) or ``"discrete"`` (phi, gamma1, gamma2, d)."""
        return self._form

    @property
    def grid_axes(self) -> tuple[tuple[str, tuple], ...]:
        """``((name, values), ...)`` in TOML order; empty without a grid."""
        return tuple((name, axis.params) for name, axis in self._draws.axes.items())

    @property
    def n_cells(self) -> int:
        return math.prod(len(values) for _, values in self.grid_axes)

    @property
    def replicates(self) -> int:
        """Draws per grid cell (``n_draws`` without a grid)."""
        return self._replicates

    @property
    def p_max(self) -> int:
        """The largest p any draw can have."""
        return int(self._draws.largest("p"))

    @property
    def d_max(self) -> int:
        """An upper bound on the plant delay d of every draw (exact, or one too large when the largest
        delay is an excluded upper end of a uniform range)."""
        largest = self._draws.largest
        if self._form == "discrete":
            return int(largest("d"))
        if "tau" in self._draws:
            tau_max = largest("tau")
        else:
            tau_max = (largest("d") + largest("delay_fraction")) * self.T
        return int(delay_bound_steps(tau_max, self.T))

    @property
    def theta0(self) -> tuple[float, ...] | None:
        """The fixed initial estimate, or None for the paper's ``[0.1, 0.4, ..., 0.4]``."""
        return self.regulator.get("theta0")

    @property
    def scenario(self):
        """The static ``harness.Scenario`` (controller, which stresses), or None for the paper's regulator
        without stresses, which runs on ``kernel`` as before issue 8."""
        has = self._draws.__contains__
        scenario = harness.Scenario(controller=self.controller or _CONTROLLERS[0], noise=has("noise_std"),
                                    saturation=has("u_max"), drift=has("drift"), delay_change=has("d_after"))
        return None if scenario == harness.Scenario() else scenario

    @property
    def history_length(self) -> int:
        """Past inputs the plant keeps: the largest delay before and after a change, plus 2."""
        return max(self.d_max, int(self._draws.largest("d_after")) if "d_after" in self._draws else 0) + 2

    @property
    def options(self) -> kernel.Options:
        """The regulator's static kernel choices (``projection``, ``rls``)."""
        return kernel.Options(**{name: self.regulator.get(name, allowed[0]) for name, allowed in _REGULATOR_CHOICES.items()})

    @property
    def sensitivity_threshold(self) -> float | None:
        """``sensitivity.peak_ratio_above``, or None when the rounding-sensitivity re-runs are off."""
        return None if self.sensitivity is None else self.sensitivity["peak_ratio_above"]

    @property
    def settle_tol(self) -> float:
        return self.metrics["settle_tol"]

    @property
    def divergence_bound(self) -> float:
        return self.metrics["divergence_bound"]

    # -- sampling ------------------------------------------------------------------------------------

    def sample(self, indices) -> dict[str, jax.Array]:
        """Per-draw columns for the draw indices ``indices`` (shape ``(C,)``); pure and traceable.

        Always ``phi, gamma1, gamma2`` (float64), ``d`` (int64), ``x0``, ``p`` (int64), ``phi_min``,
        ``gamma_min``, ``P0``, ``k0`` (int64) and ``cell`` (int64); in the continuous form also ``a, b,
        tau`` (and ``delay_fraction`` when the delay is given as d + delay_fraction).
        """
        indices = jnp.asarray(indices)
        if indices.ndim != 1:
            raise ValueError(f"indices must be a 1-D array of draw indices, got shape {indices.shape}")
        return _sampler(self)(indices.astype(jnp.int64))

    def _draw(self, i):
        draw_key = jax.random.fold_in(jax.random.key(self.seed), i)
        cell = i // self._replicates
        v = {}
        axes = self._draws.axes
        if axes:
            where = jnp.unravel_index(cell, tuple(len(axis.params) for axis in axes.values()))
            for (name, axis), j in zip(axes.items(), where):
                v[name] = jnp.asarray(axis.params, jnp.int64 if axis.integer else jnp.float64)[j]
        for name, dist in self._draws.dists.items():
            v[name] = dist.sample(jax.random.fold_in(draw_key, QUANTITY_ID[name]) if dist.random else None)
        names = ("phi", "gamma1", "gamma2", "d", "x0", "p", "phi_min", "gamma_min", "P0", "k0", "cell")
        names += tuple(n for n in _STRESS if n in v)  # [stress] columns (issue 8)
        if self._form == "continuous":
            if "delay_fraction" in v:
                v["tau"] = (v["d"].astype(jnp.float64) + v["delay_fraction"]) * self.T
                names += ("a", "b", "tau", "delay_fraction")
            else:
                names += ("a", "b", "tau")
            plant = zoh(v["a"], v["b"], v["tau"], self.T)
            v.update(phi=plant.phi, gamma1=plant.gamma1, gamma2=plant.gamma2, d=plant.d)
        v["cell"] = cell
        return {name: v[name] for name in names}


@functools.lru_cache(maxsize=16)
def _sampler(spec: SweepSpec):
    """The compiled sampler of a spec, shared by equal specs. Always compiled, also when called
    eagerly: XLA rewrites some float expressions (``(d + f) T / T`` to ``d + f``, ``tau - d T`` to a
    fused multiply-add), so an op-by-op evaluation could differ from a jitted one in the last bits."""
    return jax.jit(jax.vmap(spec._draw))


# ----------------------------------------------------------------------------------------------------
# The default study.
# ----------------------------------------------------------------------------------------------------

DEFAULT_SPEC_TOML = """\
# The default study of `jaxdelay sweep`: how the regulator copes when the delay bound p it is
# given is too small (p < d), right (p = d) or generous (p > d), over plants scattered around
# the paper's Section 4 example.
#
# The paper's plant (45) is x[k+1] = 1.05 x[k] + 1.0 u[k-d] + 1.1 u[k-d-1]: unstable (phi > 1)
# with a sampled zero at -gamma2/gamma1 = -1.1, outside the unit circle. Here the plants are
# drawn in continuous time, xdot = a x + b u(t - tau), and sampled by zero-order hold with
# period T:
#   a in [0, 1)             phi = exp(a T) in [1, 1.105): the paper's 1.05 is a = 0.49;
#   b in [5, 25)            gamma1 + gamma2 = b (exp(a T) - 1) / a, about b T, in [0.5, 2.63):
#                           the paper's 2.1 is b = 20.5;
#   tau = (d + delay_fraction) T with delay_fraction in [0, 1): the fraction splits the input
#                           over two samples, and gamma2 > gamma1 (a zero outside the unit
#                           circle, as in the paper) once it exceeds about 1/2.
# The grid crosses p = 1..10 with d = 0..10; every (p, d) cell gets 100 random plants and
# initial states: 10 * 11 cells * 100 = 11000 draws.

seed = 0          # draw i uses only fold_in(key(seed), i): any chunking gives the same draws
n_steps = 600     # simulated steps per draw
T = 0.1           # sampling period
x0 = { uniform = [-5.0, 5.0] }   # initial state (the paper's is 2.0)

[plant]           # continuous form; d is a grid axis below
a = { uniform = [0.0, 1.0] }
b = { uniform = [5.0, 25.0] }
delay_fraction = { uniform = [0.0, 1.0] }

[regulator]       # p is a grid axis below; the paper's settings otherwise
phi_min = 0.5     # Assumption 2: phi >= phi_min (every plant here has phi >= 1)
gamma_min = 0.01  # Assumption 3: gamma1 + gamma2 >= gamma_min
P0 = 5.0          # initial covariance P0 * I
k0 = 0            # adapt from the first step on

[metrics]
settle_tol = 1e-3          # settled once |x_j| <= 1e-3 |x_0| for all later j
divergence_bound = 1e12    # a draw with |x| beyond this is diverged

[grid]            # cell = (p, d), p varying slowest
replicates = 100
p = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
d = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
"""


def default_spec() -> SweepSpec:
    """The embedded default study (``DEFAULT_SPEC_TOML``)."""
    return SweepSpec.from_toml_text(DEFAULT_SPEC_TOML, "default")
