"""Parsing a sweep spec: every check against ``jaxdelay.study.schema``, each a ``ValueError`` naming the dotted key.

``parse_spec`` takes the fields of a ``SweepSpec`` (the TOML tables as mappings) and returns their
canonical, fully-defaulted form with what the engine derives from it (where each quantity comes from, the
plant form, the replicates per grid cell). Nothing here computes anything: a spec is checked completely
before a sweep starts.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import NamedTuple

from jaxdelay import _validate
from jaxdelay.model.config import NominalTheta0, check_nominal
from jaxdelay.model.plant import MAX_ORDER, PLANT_MODELS, delay_bound_steps
from jaxdelay.options import CONTROLLERS, NUMBER_OPTIONS, Options, Scenario, number_option
from jaxdelay.protocol import resolve_controller
from jaxdelay.study.schema import (
    CONTINUOUS,
    DISCRETE,
    DISTRIBUTION_KINDS,
    DISTURBANCE_KINDS,
    MAX_DRAWS,
    MAX_WHOLE,
    METRIC_DEFAULTS,
    MODEL_QUANTITIES,
    POLES,
    QUANTITIES,
    REGULATOR_CHOICES,
    REGULATOR_DEFAULTS,
    SECTION_KEYS,
    ZEROS,
    Distribution,
    Quantity,
)

__all__ = [
    "MAX_DELAY",
    "MAX_P",
    "MAX_STEPS",
    "MAX_VARIANTS",
    "Draws",
    "ParsedSpec",
    "STREAM_STRESSES",
    "Variant",
    "freeze",
    "number",
    "parse_quantity",
    "parse_spec",
    "table",
    "thaw",
    "whole",
]

# Upper limits of a spec, beside ``schema.MAX_DRAWS`` (2^32 draws: ``fold_in`` takes the draw index as a
# uint32). They refuse what cannot be meant; what this machine can hold is checked before a sweep runs
# (``jaxdelay.study.resources``).
#: The largest delay bound p. Each draw carries two (p + 3) x (p + 3) matrices (P and P^-1) and the kernel's
#: graph grows with p: at p = 1000 one block of 64 draws took 6.5 GB and 161 s (compilation included) for
#: five steps on the 2-core development machine (``/tmp`` measurement in the issue 16 report).
MAX_P = 1000
#: The longest horizon. The noise of step k comes from ``fold_in(key, k)`` (a uint32, so at most 2^32
#: steps), and at about 1.8e5 steps per second per block of 64 draws (p = 5, one core) a kernel call of
#: 10^8 steps already takes hours per block.
MAX_STEPS = 10**8
#: The most [[variants]] one spec may list (each compiles its own kernel).
MAX_VARIANTS = 32
#: The longest plant delay, in steps: a delay past the longest horizon never reaches the plant, which keeps its
#: last d + 2 inputs (``SweepSpec.history_length``). Checked before any delay in steps is cast to int64, which
#: wraps past 2^63: tau = 0.45 at T = 1e-300 is 4.5e299 steps.
MAX_DELAY = MAX_STEPS


def number(key: str, value, what: str = "a finite real number") -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{key} must be {what}, got {_validate.shown(value)}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise ValueError(f"{key} must be {what}, got {_validate.shown(value)}")
    return x


def whole(key: str, value, lo: int | None = None, hi: int | None = None) -> int:
    """``value`` as an int in ``[lo, hi]`` (default ``[-MAX_WHOLE, MAX_WHOLE]``).

    An integer is taken exactly, never through float64, whose whole numbers thin out past ``2^53``: a seed of
    ``2^53 + 1`` stays ``2^53 + 1`` (rounded, it would run, and resume, as the seed ``2^53``). A float must be
    whole, and beyond ``2^53`` it is refused: it no longer says which whole number was written.
    """
    if lo is None:
        what = "a whole number"
    else:
        what = f"a whole number >= {lo}" if hi is None else f"a whole number in [{lo}, {hi}]"
    lo_, hi_ = (-MAX_WHOLE if lo is None else lo), (MAX_WHOLE if hi is None else hi)
    exact = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    x = int(value) if exact else number(key, value, what)
    if x != math.floor(x) or not lo_ <= x <= hi_:
        raise ValueError(f"{key} must be {what}, got {_validate.shown(value)}")
    if not exact and abs(x) > MAX_WHOLE:
        raise ValueError(
            f"{key} must be {what} written as an integer (no decimal point or exponent): {_validate.shown(value)} is a "
            "float, and floats are whole numbers exactly only up to 2^53"
        )
    return int(x)


def table(key: str, value) -> Mapping:
    """A (possibly absent) table whose keys are all known."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ValueError(f"{key or 'the spec'} must be a table (mapping), got {_validate.shown(value)}")
    allowed = SECTION_KEYS[key]
    for name in value:
        if name not in allowed:
            dotted = f"{key}.{name}" if key else str(name)
            raise ValueError(f"{dotted} is not a known key; allowed in {key or 'the top level'}: {', '.join(allowed)}")
    return value


def _list(key: str, value) -> Sequence:
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence):
        raise ValueError(f"{key} must be a list, got {_validate.shown(value)}")
    return value


def parse_quantity(q: Quantity, key: str, value) -> Distribution:
    """A fixed value or distribution of quantity ``q`` found at ``key``, inside ``q``'s support."""
    number_ = whole if q.integer else number
    if isinstance(value, Mapping):
        allowed = ("integers", "choice") if q.integer else DISTRIBUTION_KINDS
        if len(value) != 1 or next(iter(value)) not in allowed:
            kinds = " or ".join(f"{{ {k} = [...] }}" for k in allowed)
            raise ValueError(f"{key} must be a {'whole ' * q.integer}number or {kinds}, got {_validate.shown(value)}")
        kind, params = next(iter(value.items()))
        params = _list(key, params)
        if kind == "choice":
            if not params:
                raise ValueError(f"{key}: choice needs at least one value, got []")
            params = tuple(number_(key, v) for v in params)
        else:
            if len(params) != 2:
                raise ValueError(f"{key}: {kind} takes [lo, hi], got {_validate.shown(list(params))}")
            bound = whole if kind == "integers" else number
            lo, hi = bound(key, params[0]), bound(key, params[1])
            if lo > hi or (lo == hi and kind != "integers"):
                need = "lo <= hi" if kind == "integers" else "lo < hi"
                raise ValueError(f"{key}: {kind} range [{lo}, {hi}] is empty (need {need})")
            if kind == "log_uniform" and lo <= 0:
                raise ValueError(f"{key}: log_uniform needs 0 < lo < hi, got [{lo}, {hi}]")
            params = (lo, hi)
        dist = Distribution(kind, params, q.integer)
    else:
        dist = Distribution("fixed", (number_(key, value),), q.integer)
    lo, hi, reached = dist.bounds()
    if not q.support.admits(lo, hi, reached):
        raise ValueError(f"{key} must be {q.support.text}, got {_validate.shown(value)}")
    return dist


def _parse_axis(name: str, values) -> Distribution:
    key = f"grid.{name}"
    values = _list(key, values)
    if not values:
        raise ValueError(f"{key} must list at least one value, got []")
    if any(isinstance(v, Mapping) for v in values):
        raise ValueError(
            f"{key} must list fixed values (a grid axis takes no distributions), got {_validate.shown(values)}"
        )
    fixed = [parse_quantity(QUANTITIES[name], key, v) for v in values]
    return Distribution("choice", tuple(f.params[0] for f in fixed), QUANTITIES[name].integer)


@dataclass
class Draws:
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


def _collect(plant: Mapping, regulator: Mapping, x0, grid: Mapping, stress: Mapping = MappingProxyType({})) -> Draws:
    """Parse the grid axes and every quantity set in its own section."""
    axes = {name: _parse_axis(name, v) for name, v in grid.items() if name != "replicates"}
    given = {n: v for section in (plant, regulator, stress) for n, v in section.items() if n in QUANTITIES}
    if x0 is not None:
        given["x0"] = x0
    for name in given:
        if name in axes:
            raise ValueError(f"grid.{name}: {QUANTITIES[name].key} is also set outside the grid; set it in one place")
    return Draws(axes, {n: parse_quantity(QUANTITIES[n], QUANTITIES[n].key, v) for n, v in given.items()})


def _plant_form(draws: Draws) -> str:
    """``"continuous"`` or ``"discrete"``, checking that the plant is complete and of one form."""
    continuous = [n for n in CONTINUOUS if n in draws]
    discrete = [n for n in DISCRETE if n in draws]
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
    required = ("a", "b") if form == "continuous" else (*DISCRETE, "d")
    for name in required:
        if name not in draws:
            raise ValueError(f"plant.{name} is required in the {form} form (plant: {', '.join(required)})")
    return form


#: The stiffest extra section sampled: ``T / t_a`` or ``-pole T`` up to this. Past it Van Loan's exponential
#: needs ever more squarings, each compounding rounding, for a section that has settled within a millionth of
#: a step: such a section belongs out of the model.
MAX_STIFFNESS = 1e6


def _plant_model(plant: Mapping, draws: Draws, form: str, T: float) -> str:
    """``plant.model`` (default ``"first_order"``), checking that the plant's quantities are the model's own:
    ``t_a`` for ``"actuator_lag"``, ``pole_1 .. pole_m`` (no gaps) and optional ``zero_i`` beside ``pole_i`` for
    ``"state_space"`` (``jaxdelay.model.plant.cascade``), the continuous form, and no section too stiff to
    sample."""
    model = _validate.choice("plant.model", plant.get("model", PLANT_MODELS[0]), PLANT_MODELS)
    own = MODEL_QUANTITIES[model]
    for name in (n for quantities in MODEL_QUANTITIES.values() for n in quantities):
        if name in draws and name not in own:
            needs = next(m for m, quantities in MODEL_QUANTITIES.items() if name in quantities)
            raise ValueError(f"{draws.where(name)} belongs to plant.model = {needs!r}, not {model!r}")
    if model == PLANT_MODELS[0]:
        return model
    if form != "continuous":
        raise ValueError(
            f"plant.model = {model!r} needs the continuous plant form a, b and tau (or d): the higher-order plant "
            "is (4) behind extra dynamics, sampled together"
        )
    if model == "actuator_lag":
        if "t_a" not in draws:
            raise ValueError(
                "plant.t_a is required with plant.model = 'actuator_lag': the actuator's time constant, > 0 s"
            )
        if T / draws.smallest("t_a") > MAX_STIFFNESS:
            raise ValueError(
                f"{draws.where('t_a')} must be >= T / {MAX_STIFFNESS:g} = {T / MAX_STIFFNESS:.6g} s: a faster actuator "
                "has settled within a millionth of a step (use model = 'first_order')"
            )
        return model
    poles = [n for n in POLES if n in draws]
    if poles != list(POLES[: len(poles)]):
        gap = next(n for n in POLES if n not in draws)
        raise ValueError(
            f"{draws.where(poles[-1])} needs plant.{gap}: number the extra poles pole_1, pole_2, ... in order"
        )
    for pole, zero in zip(POLES, ZEROS, strict=True):
        if pole in draws and -draws.smallest(pole) * T > MAX_STIFFNESS:
            raise ValueError(
                f"{draws.where(pole)} must be >= -{MAX_STIFFNESS:g} / T = {-MAX_STIFFNESS / T:.6g}: a faster pole has "
                "settled within a millionth of a step (leave it out)"
            )
        if zero not in draws:
            continue
        if pole not in draws:
            raise ValueError(
                f"{draws.where(zero)} needs plant.{pole}: a zero sits in the section of the pole with its number, so "
                "the plant stays strictly proper"
            )
        dist = draws.axes.get(zero) or draws.dists[zero]
        lo, hi, _ = dist.bounds()
        if (0.0 in dist.params) if dist.kind in ("fixed", "choice") else lo <= 0.0 <= hi:
            raise ValueError(
                f"{draws.where(zero)} must be non-zero (> 0: a right-half-plane zero, < 0: a left-half-plane one), "
                f"a range that excludes 0; got {dist.to_value()!r}"
            )
    return model


def _refuse_extra_poles(plant) -> None:
    """Name the order limit for a pole or zero past the last (``table`` would only call it an unknown key)."""
    for name in plant if isinstance(plant, Mapping) else ():
        head, _, index = str(name).partition("_")
        if head in ("pole", "zero") and index.isdigit() and int(index) >= MAX_ORDER:
            raise ValueError(
                f"plant.{name}: a state_space plant has order <= {MAX_ORDER}, (4)'s pole and pole_1 .. "
                f"pole_{MAX_ORDER - 1} (each with an optional zero_i)"
            )


def _delay_bound(draws: Draws, regulator: Mapping, form: str, T: float) -> float | None:
    """Check p / tau_p; with tau_p, set p from it (Assumption 1) and check that no delay exceeds it."""
    if ("p" in draws) == ("tau_p" in regulator):
        raise ValueError(
            "regulator.p and regulator.tau_p: give exactly one of them, "
            f"got {'both' if 'p' in draws else 'neither'} (p = delay bound in steps, or "
            "tau_p >= 0 with p = floor(tau_p / T) by Assumption 1)"
        )
    if "tau_p" not in regulator:
        return None
    tau_p = number("regulator.tau_p", regulator["tau_p"], "a fixed number >= 0")
    if tau_p < 0:
        raise ValueError(f"regulator.tau_p must be a fixed number >= 0, got {tau_p!r}")
    steps = tau_p / T  # may be inf
    if steps >= MAX_P + 1:  # refused before delay_bound_steps casts it to int64, which wraps past 2^63
        raise ValueError(_p_too_large("regulator.tau_p", math.floor(steps) if steps < 2**63 else steps))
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


def _p_too_large(where: str, p) -> str:
    return (
        f"{where}: the largest delay bound p = {p:.6g} exceeds {MAX_P}, the largest jaxdelay runs (each draw holds "
        "two (p + 3) x (p + 3) matrices)"
    )


def _check_delay(where: str, steps: float) -> None:
    """Refuse a largest delay of ``steps`` steps beyond ``MAX_DELAY``."""
    if steps > MAX_DELAY:
        raise ValueError(
            f"{where}: the largest delay is {steps:.6g} steps, more than {MAX_DELAY}, the longest jaxdelay runs (a "
            "delay past the longest horizon never reaches the plant)"
        )


def _check_delays(draws: Draws, T: float) -> None:
    """The plant's largest delays in steps (``tau / T``, ``d``, ``d_after``) against ``MAX_DELAY``."""
    for name in ("tau", "d", "d_after"):
        if name in draws:
            _check_delay(draws.where(name), draws.largest(name) / T if name == "tau" else draws.largest(name))


def _theta0(draws: Draws, regulator: Mapping, T: float) -> list[float] | dict | None:
    """The canonical ``regulator.theta0``: absent, a list of ``p + 3`` numbers (a fixed p), or
    ``{"nominal": {"a": A, "b": B}}`` (``jaxdelay.model.config.NominalTheta0`` with the spec's T, any p)."""
    if "theta0" not in regulator:
        return None
    if isinstance(regulator["theta0"], Mapping):
        return {"nominal": _nominal("regulator.theta0", regulator["theta0"], T)}
    if draws.smallest("p") != draws.largest("p"):
        raise ValueError(
            f"regulator.theta0 needs a fixed p (one value, or regulator.tau_p), but {draws.where('p')} "
            f"ranges over {draws.smallest('p')}..{draws.largest('p')}"
        )
    return _theta0_vector("regulator.theta0", regulator["theta0"], draws.largest("p"))


def _theta0_vector(key: str, value, p: int) -> list[float]:
    theta0 = [number(key, v) for v in _list(key, value)]
    if len(theta0) != p + 3:
        raise ValueError(f"{key} must have p + 3 = {p + 3} entries, got {len(theta0)}")
    return theta0


def _nominal(key: str, value: Mapping, T: float) -> dict[str, float]:
    if list(value) != ["nominal"] or not isinstance(value["nominal"], Mapping):
        raise ValueError(f"{key} must be a list of p + 3 numbers or {{ nominal = {{ a = A, b = B }} }}, got {value!r}")
    nominal = value["nominal"]
    if sorted(nominal) != ["a", "b"]:
        raise ValueError(
            f"{key}.nominal takes exactly a and b (the nominal plant xdot = a x + b u, sampled with the spec's T), "
            f"got {dict(nominal)!r}"
        )
    a, b, *_ = check_nominal(nominal["a"], nominal["b"], T, where=f"{key}.nominal")
    return {"a": a, "b": b}


def initial_estimate(theta0, T: float) -> tuple[float, ...] | NominalTheta0 | None:
    """The kernel's initial estimate for a canonical ``theta0`` (``_theta0``): a fixed vector, a
    ``NominalTheta0`` with the spec's T, or None for the paper's ``[0.1, 0.4, ..., 0.4]``."""
    if isinstance(theta0, Mapping):
        return NominalTheta0(theta0["nominal"]["a"], theta0["nominal"]["b"], T)
    return None if theta0 is None else tuple(theta0)


def controller_reference(key: str, value) -> tuple[str, dict]:
    """``(name, its options)`` from a spec's ``controller``: a name (``jaxdelay.protocol.resolve_controller``:
    a built-in, a registered name, ``"module:attribute"`` or an entry point) or a table with ``name`` and the
    controller's own options. Resolved here, so a name that names nothing fails before anything runs."""
    if value is None:
        return CONTROLLERS[0], {}
    if isinstance(value, Mapping):
        options = dict(value)
        name = options.pop("name", None)
        if not isinstance(name, str):
            raise ValueError(f'{key} as a table needs name = "..." (the controller), got {value!r}')
    elif isinstance(value, str):
        name, options = value, {}
    else:
        raise ValueError(
            f'{key} must be a name ("paper", "module:attribute", ...) or a table with a name, got {value!r}'
        )
    try:
        resolve_controller(name)
    except ValueError as err:
        raise ValueError(f"{key}: {err}") from None
    return name, options


def controller_value(name: str, options: tuple):
    """The canonical form of a controller and its options: None for the default, its name, or a table."""
    if not options:
        return None if name == CONTROLLERS[0] else name
    return {"name": name, **dict(options)}


def _told_d_hat(name: str) -> bool:
    return "d_hat" in resolve_controller(name).told


def _controller(controller, d_hat, draws: Draws, form: str):
    """Check ``controller``, ``d_hat`` and the [stress] combinations; ``(controller, its options, canonical
    d_hat)``."""
    controller, own = controller_reference("controller", controller)
    if not _told_d_hat(controller):
        if d_hat is not None:
            raise ValueError(
                f"d_hat applies to a controller told an assumed delay (fixed_delay_rls, adaptive_predictor), got "
                f"controller = {controller!r}"
            )
    elif d_hat is None or d_hat == "p":
        d_hat = "p"
    elif d_hat != "d":  # "d": each draw's true delay (the known-delay adaptive regulator)
        d_hat = whole("d_hat", d_hat, 0) if not isinstance(d_hat, str) else d_hat
        if isinstance(d_hat, str) or d_hat > draws.smallest("p"):
            raise ValueError(
                f'd_hat must be "p", "d" or a whole number in [0, smallest p = {draws.smallest("p")}], got {d_hat!r}'
            )
    if ("delay_change_step" in draws) != ("d_after" in draws):
        given, missing = (
            ("delay_change_step", "d_after") if "delay_change_step" in draws else ("d_after", "delay_change_step")
        )
        raise ValueError(
            f"{draws.where(given)} needs stress.{missing}: the delay becomes d_after at step delay_change_step"
        )
    if "drift" in draws and form != "continuous":
        raise ValueError(f"{draws.where('drift')} needs the continuous plant form (a, b, tau): a(t) = a + drift t")
    _packet_delays(draws)
    if "disturbance_freq" in draws and "disturbance_sine" not in draws:
        raise ValueError(
            f"{draws.where('disturbance_freq')} needs stress.disturbance_sine: the sinusoid's amplitude, "
            "e_k = ... + disturbance_sine sin(disturbance_freq k T)"
        )
    return controller, own, d_hat


#: The disturbance's amplitudes (``jaxdelay.loop.stresses``): any of them makes the stress.
_DISTURBANCES = ("disturbance_const", "disturbance_sine", "disturbance_random")
#: The [stress] quantities that read a random stream of the draw: what ``stress.noise_draw`` replays.
STREAM_STRESSES = ("noise_std", "jitter_lo", "disturbance_random")
#: The pairs of [stress] quantities given together: each is one stress.
_PAIRS = (
    ("jitter_lo", "jitter_hi", "each packet's delay is uniform on jitter_lo .. jitter_hi steps"),
    ("ramp_from", "ramp_to", "the packet delay moves from ramp_from at step 0 to ramp_to at the last step"),
)


def _packet_delays(draws: Draws) -> None:
    """Check jitter and the delay ramp: each pair given together, at most one stress that sets the delay, every
    packet delay whole in ``[0, p]`` for every draw's p (and ``jitter_lo <= jitter_hi``)."""
    for first, second, meaning in _PAIRS:
        if (first in draws) != (second in draws):
            given, missing = (first, second) if first in draws else (second, first)
            raise ValueError(f"{draws.where(given)} needs stress.{missing}: {meaning}")
    setting = [name for name in ("d_after", "jitter_lo", "ramp_from") if name in draws]
    if len(setting) > 1:
        raise ValueError(
            f"{' and '.join(draws.where(n) for n in setting)}: a delay change, jitter and a delay ramp each set the "
            "plant's delay; give at most one"
        )
    if "jitter_lo" in draws and draws.largest("jitter_lo") > draws.smallest("jitter_hi"):
        raise ValueError(
            f"{draws.where('jitter_lo')} must be <= {draws.where('jitter_hi')} for every draw, but jitter_lo reaches "
            f"{draws.largest('jitter_lo')} and jitter_hi goes down to {draws.smallest('jitter_hi')}"
        )
    for name in ("jitter_hi", "ramp_from", "ramp_to"):
        if name in draws:
            _check_packet_delay(draws.where(name), draws.largest(name), draws.smallest("p"))


def _check_packet_delay(where: str, largest, p) -> None:
    """A packet delay must lie in ``[0, p]`` (whole numbers >= 0 are the quantity's support): the stress is a
    delay that varies inside the regulator's bound, Assumption 1 read per packet."""
    if largest > p:
        raise ValueError(
            f"{where} must be a whole number of steps in [0, p] for every draw, but it reaches {largest} and the "
            f"smallest p is {p}"
        )


def _disturbance_kind(stress: Mapping, draws: Draws) -> str | None:
    """``stress.disturbance_kind``: ``"input"`` (the default, left implicit) or ``"state"``: where the
    disturbance enters (``jaxdelay.loop.stresses``); it needs a disturbance."""
    if "disturbance_kind" not in stress:
        return None
    if not any(n in draws for n in _DISTURBANCES):
        raise ValueError(
            "stress.disturbance_kind needs a disturbance: stress.disturbance_const, disturbance_sine or "
            "disturbance_random"
        )
    kind = _validate.choice("stress.disturbance_kind", stress["disturbance_kind"], DISTURBANCE_KINDS)
    return None if kind == DISTURBANCE_KINDS[0] else kind


def _refuse_with_model(model: str, controller: str, draws: Draws, where: str = "controller") -> None:
    """What a higher-order plant cannot run with: jitter, a delay ramp and a disturbance (written for the scalar
    plant (5)), drift, which re-samples the first-order plant (4) each step, and an oracle (the controller at
    ``where``), which is told the true plant (5) the higher-order plant does not have."""
    if model == PLANT_MODELS[0]:
        return
    for name in ("jitter_lo", "ramp_from", *_DISTURBANCES):
        if name in draws:  # their receiver and disturbance are written for the plant (5)'s scalar state
            raise ValueError(
                f"{draws.where(name)} runs on the first-order plant (4) only; plant.model = {model!r}: remove one "
                "of them"
            )
    if "drift" in draws:
        raise ValueError(
            f"{draws.where('drift')} re-samples the first-order plant (4) each step; plant.model = {model!r} is not "
            "re-sampled: remove one of them"
        )
    if resolve_controller(controller).oracle:
        raise ValueError(
            f"{where} = {controller!r} is told the true plant (5), which plant.model = {model!r} does not have "
            "(its true theta of (6) is undefined); choose another controller"
        )


def _noise_draw(stress: Mapping, draws: Draws) -> int | None:
    """``stress.noise_draw``: absent (each draw sees its own random streams), or the draw index whose streams
    (measurement noise, jitter, a random disturbance) every draw sees; it needs one of them."""
    if "noise_draw" not in stress:
        return None
    if not any(n in draws for n in STREAM_STRESSES):
        raise ValueError(
            "stress.noise_draw needs stress.noise_std, jitter_lo / jitter_hi or disturbance_random: it chooses whose "
            "random streams every draw sees"
        )
    return whole("stress.noise_draw", stress["noise_draw"], 0, MAX_DRAWS - 1)


def _metrics(metrics: Mapping) -> dict:
    """The ``[metrics]`` table, defaulted; ``lyapunov`` (default true) appears only when false and ``after_bound``
    (default false) only when true, so that the specs written before they existed keep their fingerprints."""
    lyapunov = metrics.get("lyapunov", True)
    if not isinstance(lyapunov, bool):
        raise ValueError(f"metrics.lyapunov must be true or false, got {lyapunov!r}")
    after_bound = metrics.get("after_bound", False)
    if not isinstance(after_bound, bool):
        raise ValueError(f"metrics.after_bound must be true or false, got {after_bound!r}")
    bands = [k for k in ("settle_tol", "settle_pct", "settle_abs") if k in metrics]
    if len(bands) > 1:
        raise ValueError(f"metrics: give one settling band of settle_tol, settle_pct and settle_abs, got {bands}")
    metrics = {**METRIC_DEFAULTS, **metrics}
    if "settle_abs" in metrics:  # an absolute band |x| <= settle_abs, the same for every draw
        band = number("metrics.settle_abs", metrics["settle_abs"], "a finite number > 0 (an absolute band on |x|)")
        if not 0.0 < band < math.inf:
            raise ValueError(f"metrics.settle_abs must be a finite number > 0 (an absolute band on |x|), got {band!r}")
        settle = {"settle_abs": band}
    elif "settle_pct" in metrics:  # a percentage band of |x0|: settle_tol in percent, written back as settle_tol
        pct = number("metrics.settle_pct", metrics["settle_pct"], "in (0, 100) (percent of |x0|)")
        if not 0.0 < pct < 100.0:
            raise ValueError(f"metrics.settle_pct must be in (0, 100) (percent of |x0|), got {pct!r}")
        settle = {"settle_tol": pct / 100.0}
    else:
        settle_tol = number("metrics.settle_tol", metrics["settle_tol"], "in (0, 1)")
        if not 0.0 < settle_tol < 1.0:
            raise ValueError(f"metrics.settle_tol must be in (0, 1), got {settle_tol!r}")
        settle = {"settle_tol": settle_tol}
    bound = number("metrics.divergence_bound", metrics["divergence_bound"], "> 0")
    if bound <= 0:
        raise ValueError(f"metrics.divergence_bound must be > 0, got {bound!r}")
    return {
        **settle,
        "divergence_bound": bound,
        **({} if lyapunov else {"lyapunov": False}),
        **({"after_bound": True} if after_bound else {}),
    }


def _options_given(regulator: Mapping) -> dict:
    """The regulator's static options (``Options`` fields) that ``regulator`` gives, checked."""
    out = {}
    for name, allowed in REGULATOR_CHOICES.items():
        if name in regulator:
            out[name] = _validate.choice(f"regulator.{name}", regulator[name], allowed)
    if "project_theta0" in regulator:
        value = regulator["project_theta0"]
        if not isinstance(value, bool):
            raise ValueError(f"regulator.project_theta0 must be true or false, got {value!r}")
        out["project_theta0"] = value
    for name in NUMBER_OPTIONS:
        if name in regulator:
            out[name] = number_option(f"regulator.{name}", name, regulator[name])
    return out


def _choices(regulator: Mapping) -> dict:
    """The regulator's static options (``Options`` fields) that differ from their defaults (the defaults are
    left implicit)."""
    default = Options()
    return {name: value for name, value in _options_given(regulator).items() if value != getattr(default, name)}


def _sensitivity(table: Mapping) -> dict[str, float]:
    if "peak_ratio_above" not in table:
        raise ValueError("sensitivity.peak_ratio_above is required in a [sensitivity] table: a number > 0")
    above = number("sensitivity.peak_ratio_above", table["peak_ratio_above"], "> 0")
    if above <= 0:
        raise ValueError(f"sensitivity.peak_ratio_above must be > 0, got {above!r}")
    return {"peak_ratio_above": above}


def _draw_count(n_draws, grid: Mapping | None, n_cells: int) -> tuple[int, int]:
    """``(n_draws, replicates)``: from the grid, or the given ``n_draws`` (all one cell)."""
    if grid is None:
        if n_draws is None:
            raise ValueError(f"n_draws is required without a [grid]: a whole number in [1, {MAX_DRAWS}]")
        n_draws = whole("n_draws", n_draws, 1, MAX_DRAWS)
        return n_draws, n_draws
    if "replicates" not in grid:
        raise ValueError("grid.replicates is required with a [grid]: the number of draws per cell")
    replicates = whole("grid.replicates", grid["replicates"], 1, MAX_DRAWS)
    total = n_cells * replicates
    if n_draws is not None and whole("n_draws", n_draws, 1) != total:
        raise ValueError(
            f"n_draws = {n_draws!r} is inconsistent with the grid: n_cells * grid.replicates = "
            f"{n_cells} * {replicates} = {total}; omit n_draws or give {total}"
        )
    if total > MAX_DRAWS:
        raise ValueError(f"grid: n_cells * grid.replicates = {total} exceeds {MAX_DRAWS} draws")
    return total, replicates


def freeze(value):
    if isinstance(value, Mapping):
        return MappingProxyType({k: freeze(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(freeze(v) for v in value)
    return value


def thaw(value):
    if isinstance(value, Mapping):
        return {k: thaw(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [thaw(v) for v in value]
    return value


class Variant(NamedTuple):
    """One [[variants]] entry as the engine runs it: every draw of the spec, with these overrides."""

    name: str
    scenario: Scenario  # the base spec's, with the variant's controller and regulator options
    d_hat: object  # fixed_delay_rls's assumed delay: "p", "d" (the draw's true delay) or a whole number
    p: object  # None (the draw's own p), "d" (the draw's true delay) or a whole number
    theta0: object = None  # its initial estimate (``initial_estimate``): the spec's unless it sets its own
    sampled: tuple = ()  # ((name, Distribution), ...): P0 and the [stress] quantities it samples otherwise


def _variant_d_hat(key: str, d_hat, controller: str, draws: Draws, p):
    """A variant's canonical ``d_hat``: ``"p"``, ``"d"`` or a whole number <= the smallest p it runs with."""
    if not _told_d_hat(controller):
        if d_hat is not None:
            raise ValueError(
                f"{key}.d_hat applies to a controller told an assumed delay (fixed_delay_rls, adaptive_predictor), "
                f"got {controller!r}"
            )
        return None
    if d_hat is None or d_hat in ("p", "d"):
        return d_hat or "p"
    smallest = draws.smallest("p") if p is None else (draws.smallest("d") if p == "d" else p)
    if isinstance(d_hat, str) or whole(f"{key}.d_hat", d_hat, 0) > smallest:
        raise ValueError(
            f'{key}.d_hat must be "p", "d" or a whole number in [0, smallest p = {smallest}], got {d_hat!r}'
        )
    return int(d_hat)


def _variant_sampled(key: str, entry: Mapping, draws: Draws) -> tuple:
    """A variant's ``P0`` and ``[stress]`` overrides, ``((name, Distribution), ...)`` in ``QUANTITIES`` order.

    Only a stress the spec itself has can be overridden: every variant then compiles the same stresses in
    (a value that means "off", such as ``noise_std = 0``, runs bitwise as the unstressed loop) and every
    variant's rows have the same columns. A grid axis cannot be overridden: it defines the draw's cell."""
    out = []
    for name in (n for n in QUANTITIES if (QUANTITIES[n].section == "stress" or n == "P0") and n in entry):
        where, spec_key = f"{key}.{name}", QUANTITIES[name].key
        if name in draws.axes:
            raise ValueError(f"{where}: {spec_key} is a grid axis (it defines the cells); a variant cannot change it")
        if name not in draws.dists:
            raise ValueError(
                f"{where}: the spec has no {spec_key} to override; set one in [stress] (a value that is off, such "
                "as noise_std = 0, drift = 0 or a delay_change_step past the horizon, runs as without it)"
            )
        out.append((name, parse_quantity(QUANTITIES[name], where, entry[name])))
        if name == "d_after":
            _check_delay(where, out[-1][1].bounds()[1])
    return tuple(out)


def _variant_packet_delays(key: str, sampled: dict, draws: Draws, p, T: float) -> None:
    """A variant's packet delays (its own or the spec's) in ``[0, p]`` for the p it runs with, ``jitter_lo <=
    jitter_hi``."""
    if "jitter_lo" not in draws and "ramp_from" not in draws:
        return

    def bound(name, end):
        if name in sampled:
            return f"{key}.{name}", sampled[name].bounds()[end]
        return draws.where(name), (draws.smallest(name) if end == 0 else draws.largest(name))

    if p == "d":  # the smallest true delay: d, or tau's whole steps (zoh's)
        smallest_p = draws.smallest("d") if "d" in draws else int(delay_bound_steps(draws.smallest("tau"), T))
    else:
        smallest_p = draws.smallest("p") if p is None else p
    for name in ("jitter_hi", "ramp_from", "ramp_to"):
        if name in draws:
            _check_packet_delay(*bound(name, 1), smallest_p)
    if "jitter_lo" in draws and bound("jitter_lo", 1)[1] > bound("jitter_hi", 0)[1]:
        raise ValueError(
            f"{key}: {bound('jitter_lo', 1)[0]} must be <= {bound('jitter_hi', 0)[0]} for every draw, but they reach "
            f"{bound('jitter_lo', 1)[1]} and {bound('jitter_hi', 0)[1]}"
        )


def _variant_theta0(key: str, value, draws: Draws, p, T: float) -> list[float] | dict:
    """A variant's canonical ``theta0``: ``{ nominal = ... }`` (any p), or ``p + 3`` numbers for the one p it
    runs with (its own whole number, or the spec's fixed p)."""
    if isinstance(value, Mapping):
        return {"nominal": _nominal(key, value, T)}
    if p == "d" or (p is None and draws.smallest("p") != draws.largest("p")):
        runs = (
            'p = "d", the draw\'s own delay'
            if p == "d"
            else f"{draws.where('p')} ranging over {draws.smallest('p')}..{draws.largest('p')}"
        )
        raise ValueError(
            f"{key} as a vector needs the variant's p fixed (a whole-number p, or a fixed p in the spec), but it "
            f"runs with {runs}; give {{ nominal = {{ a = A, b = B }} }} instead"
        )
    return _theta0_vector(key, value, draws.largest("p") if p is None else p)


def _variants(variants, base: Scenario, base_d_hat, draws: Draws, theta0, T: float) -> tuple[list[dict], list[Variant]]:
    """Check a spec's ``[[variants]]``: ``(canonical tables, Variant s)``."""
    if isinstance(variants, (str, bytes, Mapping)) or not isinstance(variants, Sequence) or not variants:
        raise ValueError(f"variants must be a non-empty list of tables ([[variants]]), got {variants!r}")
    if len(variants) > MAX_VARIANTS:
        raise ValueError(f"variants: at most {MAX_VARIANTS} variants, got {len(variants)}")
    canonical, out = [], []
    for i, entry in enumerate(variants):
        key = f"variants[{i}]"
        if not isinstance(entry, Mapping):
            raise ValueError(f"{key} must be a table with a name, got {entry!r}")
        for name in entry:
            if name not in SECTION_KEYS["variants"]:
                raise ValueError(f"{key}.{name} is not a known key; allowed: {', '.join(SECTION_KEYS['variants'])}")
        name = entry.get("name")
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(
                f"{key}.name must be a name of letters, digits and _ (not starting with a digit), got {name!r}"
            )
        if name in (v.name for v in out):
            raise ValueError(f"{key}.name = {name!r} is already the name of another variant")
        p = entry.get("p")
        if p is not None and p != "d":
            p = whole(f"{key}.p", p, 0, MAX_P) if not isinstance(p, str) else p
            if isinstance(p, str):
                raise ValueError(
                    f'{key}.p must be "d" (the draw\'s true delay) or a whole number in [0, {MAX_P}], got {p!r}'
                )
        own_theta0 = None if "theta0" not in entry else _variant_theta0(f"{key}.theta0", entry["theta0"], draws, p, T)
        if p is not None and own_theta0 is None and theta0 is not None and not isinstance(theta0, Mapping):
            raise ValueError(
                f"{key}.p: a variant cannot change p with a fixed regulator.theta0 vector (it has p + 3 entries); "
                f"give it a {key}.theta0 of its own"
            )
        if "controller" in entry:  # a controller of its own, with its own options (none: its defaults)
            controller, own = controller_reference(f"{key}.controller", entry["controller"])
            own = tuple(own.items())
        else:
            controller, own = base.controller, base.controller_options
        try:
            # A variant may set an option back to its default (projection = "paper" for an oracle variant
            # of a spec with the metric projection); its canonical table holds what differs from the spec's.
            options = dataclasses.replace(base.options, **_options_given(entry))
            scenario = base.replace(controller=controller, options=options, controller_options=own)
        except ValueError as err:
            raise ValueError(f"{key}: {err}") from err
        changes = {
            f.name: getattr(options, f.name)
            for f in dataclasses.fields(options)
            if getattr(options, f.name) != getattr(base.options, f.name)
        }
        inherited = base_d_hat if controller == base.controller and "d_hat" not in entry else entry.get("d_hat")
        d_hat = _variant_d_hat(key, inherited, controller, draws, p)
        sampled = _variant_sampled(key, entry, draws)
        _variant_packet_delays(key, dict(sampled), draws, p, T)
        estimate = initial_estimate(theta0 if own_theta0 is None else own_theta0, T)
        out.append(Variant(name, scenario, d_hat, p, estimate, sampled))
        canonical.append(
            {
                k: v
                for k, v in {
                    "name": name,
                    "controller": controller_value(controller, scenario.controller_options) or controller,
                    "d_hat": d_hat,
                    "p": p,
                    **changes,
                    "theta0": own_theta0,
                    **{n: dist.to_value() for n, dist in sampled},
                }.items()
                if v is not None
            }
        )
    return canonical, out


class ParsedSpec(NamedTuple):
    """A spec's canonical fields and what is derived from them (``parse_spec``)."""

    canonical: dict  # the SweepSpec fields, fully defaulted, JSON-able (tuples and dicts)
    draws: Draws  # where each quantity comes from: a grid axis or a distribution
    form: str  # "continuous" or "discrete"
    replicates: int  # draws per grid cell (n_draws without a grid)
    scenario: Scenario  # the static kernel choices
    variants: tuple = ()  # the Variant s of [[variants]]; empty without
    model: str = PLANT_MODELS[0]  # plant.model: "first_order" (4), "actuator_lag" or "state_space"


def parse_spec(
    *, seed, n_steps, T, n_draws, x0, plant, regulator, metrics, sensitivity, grid, controller, d_hat, stress, variants
) -> ParsedSpec:
    """Check the fields of a ``SweepSpec`` (``None`` = absent) and return their canonical form."""
    seed_ = whole("seed", 0 if seed is None else seed, 0, 2**63 - 1)
    n_steps_ = whole("n_steps", 500 if n_steps is None else n_steps, 1, MAX_STEPS)
    T_ = number("T", 0.1 if T is None else T, "> 0 (the sampling period)")
    if T_ <= 0:
        raise ValueError(f"T must be > 0 (the sampling period), got {T!r}")
    if plant is None:
        raise ValueError("plant is required: a [plant] table with a, b and tau (or d), or phi, gamma1, gamma2, d")
    _refuse_extra_poles(plant)
    plant_, regulator_ = table("plant", plant), table("regulator", regulator)
    metrics_, grid_ = table("metrics", metrics), table("grid", grid)
    choices = _choices(regulator_)
    sensitivity_ = None if sensitivity is None else _sensitivity(table("sensitivity", sensitivity))

    stress_ = table("stress", stress)
    draws = _collect(plant_, regulator_, x0, grid_, stress_)
    form = _plant_form(draws)
    model = _plant_model(plant_, draws, form, T_)
    if form == "continuous" and draws.largest("a") * T_ >= 709.0:
        raise ValueError(
            f"{draws.where('a')}: a * T reaches {draws.largest('a') * T_}; phi = exp(a T) overflows (need a * T < 709)"
        )
    _check_delays(draws, T_)
    tau_p = _delay_bound(draws, regulator_, form, T_)  # first: with tau_p it sets p, which d_hat is checked against
    if draws.largest("p") > MAX_P:
        raise ValueError(_p_too_large(draws.where("p") if tau_p is None else "regulator.tau_p", draws.largest("p")))
    controller_, own_, d_hat_ = _controller(controller, d_hat, draws, form)
    _refuse_with_model(model, controller_, draws)
    noise_draw = _noise_draw(stress_, draws)
    disturbance_kind = _disturbance_kind(stress_, draws)
    if "x0" not in draws:
        raise ValueError("x0 is required: a number or a distribution, e.g. x0 = { uniform = [-5.0, 5.0] }")
    for name, default in REGULATOR_DEFAULTS.items():
        if name not in draws:
            draws.dists[name] = parse_quantity(QUANTITIES[name], QUANTITIES[name].key, default)
    theta0 = _theta0(draws, regulator_, T_)
    n_cells = math.prod(len(axis.params) for axis in draws.axes.values())
    n_draws_, replicates = _draw_count(n_draws, None if grid is None else grid_, n_cells)
    options = Options(**choices)
    metrics_out = _metrics(metrics_)
    scenario = Scenario(
        controller=controller_,
        controller_options=tuple(own_.items()),
        options=options,
        noise="noise_std" in draws,
        saturation="u_max" in draws,
        drift="drift" in draws,
        delay_change="d_after" in draws,
        jitter="jitter_lo" in draws,
        delay_ramp="ramp_from" in draws,
        disturbance=any(n in draws for n in _DISTURBANCES),
        lyapunov=metrics_out.get("lyapunov", True),
    )

    # The canonical fields, quantities in QUANTITIES order.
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
        "seed": seed_,
        "n_steps": n_steps_,
        "T": T_,
        "n_draws": n_draws_,
        "x0": draws.dists["x0"].to_value() if "x0" in draws.dists else None,
        # model only when not the default, so that the specs written before it existed keep their fingerprints
        "plant": {**({} if model == PLANT_MODELS[0] else {"model": model}), **section("plant")},
        "regulator": regulator_out,
        "metrics": metrics_out,
        "sensitivity": sensitivity_,
        "grid": None,
    }
    if grid is not None:
        canonical["grid"] = {"replicates": replicates, **{n: axis.params for n, axis in draws.axes.items()}}
    # Present only when not the defaults, so that older specs keep their fingerprints.
    canonical.update(
        controller=controller_value(controller_, scenario.controller_options),
        d_hat=d_hat_,
        stress={
            **section("stress"),
            **({} if noise_draw is None else {"noise_draw": noise_draw}),
            **({} if disturbance_kind is None else {"disturbance_kind": disturbance_kind}),
        }
        or None,
        variants=None,
    )
    parsed_variants = ()
    if variants is not None:
        canonical["variants"], parsed_variants = _variants(variants, scenario, d_hat_, draws, theta0, T_)
        for i, variant in enumerate(parsed_variants):
            _refuse_with_model(model, variant.scenario.controller, draws, f"variants[{i}].controller")
    return ParsedSpec(canonical, draws, form, replicates, scenario, tuple(parsed_variants), model)
