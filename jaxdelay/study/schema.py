"""The sweep spec's schema: every sampled quantity, its support, its subkey id, and the keys of each table.

Plain data: ``jaxdelay.study.parse`` checks a spec against it, ``jaxdelay.study.sampler`` draws from
the ``Distribution`` s it yields. The subkey ids (``QUANTITY_ID``) are part of the file format: draw ``i``'s
value of quantity ``q`` comes from ``fold_in(fold_in(key(seed), i), QUANTITY_ID[q])``; never renumber them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

from jaxdelay.model import paper
from jaxdelay.model.plant import MAX_ORDER
from jaxdelay.options import INITIAL_GAINS, PROJECTIONS, RLS_FORMS

__all__ = [
    "CONTINUOUS",
    "DISCRETE",
    "DISTRIBUTION_KINDS",
    "DISTURBANCE_KINDS",
    "FRACTION",
    "MAX_DRAWS",
    "MAX_WHOLE",
    "METRIC_DEFAULTS",
    "MODEL_QUANTITIES",
    "NEGATIVE",
    "NON_NEGATIVE",
    "POLES",
    "POSITIVE",
    "QUANTITIES",
    "QUANTITY_ID",
    "REAL",
    "REGULATOR_CHOICES",
    "REGULATOR_DEFAULTS",
    "SECTION_KEYS",
    "STRESS_QUANTITIES",
    "ZEROS",
    "Distribution",
    "Quantity",
    "Support",
]

MAX_WHOLE = 2**53  # whole numbers beyond this are not exact in float64
MAX_DRAWS = 2**32  # fold_in folds the draw index in as a uint32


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
NEGATIVE = Support(-math.inf, 0.0, True, True, "< 0")


class Quantity(NamedTuple):
    """One sampled quantity of a spec: where it is given, its type, its support and its subkey id."""

    name: str
    section: str  # "" for the top level, else "plant", "regulator" or "stress"
    integer: bool  # whole numbers (int64 columns) rather than reals (float64 columns)
    support: Support
    id: int  # its subkey is fold_in(draw_key, id); part of the format, never renumber

    @property
    def key(self) -> str:
        """The dotted key it is given at (``plant.a``, ``x0``)."""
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
        # [stress] (jaxdelay.loop.stresses)
        Quantity("noise_std", "stress", False, NON_NEGATIVE, 15),
        Quantity("u_max", "stress", False, POSITIVE, 16),
        Quantity("drift", "stress", False, REAL, 17),
        Quantity("delay_change_step", "stress", True, NON_NEGATIVE, 18),
        Quantity("d_after", "stress", True, NON_NEGATIVE, 19),
        Quantity("jitter_lo", "stress", True, NON_NEGATIVE, 21),
        Quantity("jitter_hi", "stress", True, NON_NEGATIVE, 22),
        Quantity("ramp_from", "stress", True, NON_NEGATIVE, 23),
        Quantity("ramp_to", "stress", True, NON_NEGATIVE, 24),
        Quantity("disturbance_const", "stress", False, REAL, 25),
        Quantity("disturbance_sine", "stress", False, NON_NEGATIVE, 26),
        Quantity("disturbance_freq", "stress", False, NON_NEGATIVE, 27),
        Quantity("disturbance_random", "stress", False, NON_NEGATIVE, 28),
        # The higher-order plants (``plant.model``, ``jaxdelay.model.plant.cascade``); ids 20, 29 and 30 are the
        # noise, jitter and disturbance streams.
        Quantity("t_a", "plant", False, POSITIVE, 31),
        *(Quantity(f"pole_{i}", "plant", False, NEGATIVE, 31 + i) for i in range(1, MAX_ORDER)),
        *(Quantity(f"zero_{i}", "plant", False, REAL, 36 + i) for i in range(1, MAX_ORDER)),
    )
}
#: The documented subkey id of each quantity (module docstring).
QUANTITY_ID = {name: q.id for name, q in QUANTITIES.items()}
#: The measurement-noise stream of a draw, fold_in(draw_key, 20), then fold_in(step) (``jaxdelay.loop.stresses``).
QUANTITY_ID["noise_stream"] = 20
#: The per-packet delays of network jitter and the random disturbance, each its own stream likewise.
QUANTITY_ID["jitter_stream"] = 29
QUANTITY_ID["disturbance_stream"] = 30
#: Where an input disturbance enters the plant (``jaxdelay.loop.stresses``); the first is the default.
DISTURBANCE_KINDS = ("input", "state")
#: The [stress] quantities.
STRESS_QUANTITIES = tuple(n for n, q in QUANTITIES.items() if q.section == "stress")

#: The keys each table of a spec may hold ("" is the top level).
SECTION_KEYS = {
    "": (
        "seed",
        "n_steps",
        "T",
        "n_draws",
        "x0",
        "plant",
        "regulator",
        "metrics",
        "sensitivity",
        "grid",
        "controller",
        "d_hat",
        "stress",
        "variants",
    ),
    # The sampled stresses; ``noise_draw``: every draw sees the random streams (noise, jitter, random
    # disturbance) of that draw index; ``disturbance_kind``: where the disturbance enters (DISTURBANCE_KINDS).
    "stress": (*STRESS_QUANTITIES, "noise_draw", "disturbance_kind"),
    # A [[variants]] table: a name and overrides of the controller, the regulator's static choices, its initial
    # estimate and covariance and the values of the spec's stresses.
    "variants": (
        "name",
        "controller",
        "d_hat",
        "p",
        "projection",
        "rls",
        "project_theta0",
        "initial_gain",
        "forgetting",
        "hysteresis",
        "theta0",
        "P0",
        *STRESS_QUANTITIES,
    ),
    "plant": (*(n for n, q in QUANTITIES.items() if q.section == "plant"), "model"),
    "regulator": (
        "p",
        "tau_p",
        "phi_min",
        "gamma_min",
        "P0",
        "k0",
        "theta0",
        "projection",
        "rls",
        "project_theta0",
        "initial_gain",
        "forgetting",
        "hysteresis",
    ),
    "metrics": ("settle_tol", "settle_pct", "settle_abs", "divergence_bound", "lyapunov", "after_bound"),
    "sensitivity": ("peak_ratio_above",),
    "grid": ("replicates", *QUANTITIES),
}
#: The regulator settings the paper does not give, and the spec's defaults for them (``jaxdelay.model.paper``).
REGULATOR_DEFAULTS = {"phi_min": paper.PHI_MIN, "gamma_min": paper.GAMMA_MIN, "P0": paper.P0, "k0": paper.K0}
#: The ``[metrics]`` defaults.
METRIC_DEFAULTS = {"settle_tol": 1e-3, "divergence_bound": 1e12}
#: The regulator's fixed-string options: allowed values, the first the default (``jaxdelay.options.Options``).
REGULATOR_CHOICES = {"projection": PROJECTIONS, "rls": RLS_FORMS, "initial_gain": INITIAL_GAINS}
#: The plant's quantities in the continuous form (4) and the discrete form (5) (``d`` belongs to both).
CONTINUOUS = ("a", "b", "tau", "delay_fraction")
DISCRETE = ("phi", "gamma1", "gamma2")
#: The extra poles and zeros of ``model = "state_space"``: section i has pole_i and, optionally, zero_i.
POLES = tuple(f"pole_{i}" for i in range(1, MAX_ORDER))
ZEROS = tuple(f"zero_{i}" for i in range(1, MAX_ORDER))
#: The quantities of each plant model beyond (4)'s ``a, b`` and delay.
MODEL_QUANTITIES = {"first_order": (), "actuator_lag": ("t_a",), "state_space": (*POLES, *ZEROS)}
#: The distributions a quantity may take besides a fixed value.
DISTRIBUTION_KINDS = ("uniform", "log_uniform", "integers", "choice")


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A fixed value or a distribution of one quantity."""

    kind: str  # "fixed" or one of DISTRIBUTION_KINDS
    params: tuple  # (value,), (lo, hi) or the choices
    integer: bool  # draws are int64 (else float64)

    @property
    def random(self) -> bool:
        """Whether the quantity varies between draws (anything but a fixed value)."""
        return self.kind != "fixed"

    def bounds(self) -> tuple[float, float, bool]:
        """``(smallest, largest, largest_is_drawn)``: uniform and log_uniform draw from ``[lo, hi)``."""
        if self.kind in ("uniform", "log_uniform"):
            return (*self.params, False)
        return (min(self.params), max(self.params), True)

    def to_value(self):
        """The canonical TOML / dict form."""
        return self.params[0] if self.kind == "fixed" else {self.kind: list(self.params)}
