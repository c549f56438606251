"""Hypothesis strategies for the regulator's inputs, for this package's tests and a user's own.

They need ``hypothesis``, which is in the ``test`` extra (``pip install 'jaxdelay[test]'``); it is imported
when a strategy is built, and its absence is an ``ImportError`` saying so.

* ``plants(...)``: a ``DiscretePlant`` (5), given directly (``form="discrete"``) or drawn in continuous
  time ``(a, b, tau, T)`` and sampled by zero-order hold as ``discretize`` does (``form="continuous"``);
  inside Assumptions 2-3 for given ``phi_min``, ``gamma_min`` (``assumptions=True``), outside them
  (``False``) or either (``None``); with a sampled zero ``-gamma2 / gamma1`` outside the unit circle
  (``unstable_zero=True``) or not; with ``nonnegative_gammas=False`` also a negative ``gamma2`` that the
  letter of Assumption 3 admits.
* ``regulator_configs(...)``: a ``RegulatorConfig``; by default it mixes the paper's settings with a tiny
  ``phi_min`` (a near-singular ``phi_hat``) and a large ``P0``.
* ``draws(...)``: a ``Draw(plant, config, x0)`` with the plant's delay inside the bound (``delay="within"``,
  ``d <= p``), beyond it (``"beyond"``, ``d > p``) or either; ``batches(size, ...)`` stacks ``size`` of them
  into one batch for a single kernel call (``stack``).
* ``in_assumptions``: whether a draw meets Assumptions 1-3 (in steps).
* ``sweep_specs(...)``: a valid ``SweepSpec`` anywhere in the schema: every plant form, ``p`` or ``tau_p``,
  every distribution kind, every controller with the regulator options it has and ``d_hat`` in each form,
  ``theta0`` absent, a vector or ``{ nominal = ... }``, the stresses (``noise_draw`` too), ``[metrics]``,
  ``[sensitivity]``, a ``[grid]`` in any axis order and ``[[variants]]`` (for the writer's round trip
  ``SweepSpec.to_toml``, and a user's own spec-level properties).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import numpy as np

from jaxdelay.model import paper
from jaxdelay.model.config import RegulatorConfig
from jaxdelay.model.plant import DiscretePlant, delay_bound_steps, zoh
from jaxdelay.options import CONTROLLERS, INITIAL_GAINS, PROJECTIONS, RLS_FORMS, Options
from jaxdelay.protocol import resolve_controller
from jaxdelay.study.schema import QUANTITIES
from jaxdelay.study.spec import SweepSpec

__all__ = ["Draw", "batches", "draws", "in_assumptions", "plants", "regulator_configs", "stack", "sweep_specs"]


def _hypothesis():
    """``(hypothesis, hypothesis.strategies)``, or an ImportError that says where hypothesis comes from."""
    try:
        import hypothesis
        from hypothesis import strategies
    except ImportError as err:  # pragma: no cover - exercised only without the test extra
        raise ImportError(
            "jaxdelay.testing's strategies need hypothesis, which is not a jaxdelay dependency: install the "
            "test extra, `pip install 'jaxdelay[test]'` (jaxdelay.falsify and kernel_trace work without it)"
        ) from err
    return hypothesis, strategies


class Draw(NamedTuple):
    """One closed-loop case (or, after ``stack``, a batch of them): plant (5), regulator and initial state."""

    plant: DiscretePlant
    config: RegulatorConfig
    x0: object  # float, or a 1-D array in a batch


def _strategy(st, value, default):
    """``value`` as a strategy: a strategy is used as it is, a plain value is fixed, ``None`` gives ``default``."""
    if value is None:
        return default
    if isinstance(value, st.SearchStrategy):
        return value
    return st.just(value)


def _log_uniform(st, lo: float, hi: float):
    """Floats spread evenly in log scale over ``[lo, hi]`` (both > 0), clipped so rounding stays inside."""
    return st.floats(math.log10(lo), math.log10(hi)).map(lambda e: float(min(max(10.0**e, lo), hi)))


_zoh = jax.jit(zoh)


def _exprel(z: float) -> float:
    return 1.0 + z / 2.0 if abs(z) < 1e-8 else math.expm1(z) / z


def plants(
    *,
    d=None,
    form: str = "either",
    assumptions: bool | None = True,
    phi_min: float = paper.PHI_MIN,
    gamma_min: float = paper.GAMMA_MIN,
    phi=None,
    gain=None,
    unstable_zero: bool | None = None,
    nonnegative_gammas: bool = True,
    T=None,
    max_d: int = 10,
):
    """A hypothesis strategy of scalar ``DiscretePlant`` s (5): ``x[k+1] = phi x[k] + gamma1 u[k-d] + gamma2 u[k-d-1]``.

    Args:
        d: the delay in steps: an int, a strategy, or ``None`` for ``integers(0, max_d)``.
        form: ``"discrete"`` (``phi, gamma1, gamma2`` drawn directly), ``"continuous"`` (``a, b, tau, T`` drawn
            so that the sampled plant has the requested ``phi`` and gain, then sampled by ZOH as
            ``discretize`` and the sweeps do (``jaxdelay.model.plant.zoh``, compiled once):
            ``tau = (d + fraction) T``, so ``gamma1, gamma2`` have the sign of ``b`` and their split is set by
            the fraction) or ``"either"``.
        assumptions: ``True``: Assumption 2 (``phi >= phi_min``) and 3 (``gamma1 + gamma2 >= gamma_min``)
            hold; ``False``: at least one of them fails (``phi`` in ``(0, phi_min)`` or a gain below
            ``gamma_min``, possibly negative); ``None``: either. Assumption 1 (``d <= p``) is a matter of
            the regulator: see ``draws(delay=...)``.
        phi_min, gamma_min: the bounds the assumptions refer to (the regulator's L uses the same ones).
        phi: override for ``phi`` (a float or strategy). By default, inside the assumptions, ``phi`` is
            uniform over ``[phi_min, max(1.6, 3 phi_min)]`` or (about half the time) within a relative
            ``1e-12 .. 1e-3`` above ``phi_min``, where L's clamp (19) sits right next to the truth; outside,
            in ``[1e-3 phi_min, phi_min)``. Overrides are not checked against ``assumptions``.
        gain: override for ``gamma1 + gamma2`` (a float or strategy). By default, inside, log-uniform over
            ``[gamma_min, max(20, 10 gamma_min)]``; outside, in ``[-5, gamma_min)`` (0 for a magnitude below
            ``1e-6 gamma_min``: no subnormal gains).
        unstable_zero: ``True``: ``|gamma2| > |gamma1|``, a sampled zero ``-gamma2 / gamma1`` outside the unit
            circle (the paper's example has -1.1; for a positive gain this is ``gamma2 > gamma1``);
            ``False``: ``|gamma2| <= |gamma1|``; ``None``: either.
        nonnegative_gammas: ``True`` (default): ``gamma1, gamma2 >= 0`` for a positive gain, as every sample of
            (4) has (L's clip (21) presumes it). ``False`` (discrete form only): ``gamma2`` may be negative
            while ``gamma1 + gamma2`` still meets Assumption 3 as the paper states it.
        T: the sampling period of the continuous form: a float, strategy, or ``None`` for ``[0.01, 0.5]``.
        max_d: the largest default ``d``.

    Returns:
        A strategy of ``DiscretePlant(phi, gamma1, gamma2, d)`` with Python ``float`` / ``int`` fields.
    """
    _, st = _hypothesis()
    draw_plant = _plant_drawer(
        form=form,
        assumptions=assumptions,
        phi_min=phi_min,
        gamma_min=gamma_min,
        phi=phi,
        gain=gain,
        unstable_zero=unstable_zero,
        nonnegative_gammas=nonnegative_gammas,
        T=T,
    )
    d_strategy = _strategy(st, d, st.integers(0, max_d))

    @st.composite
    def build(draw):
        return draw_plant(draw, d_strategy)

    return build()


def _plant_drawer(*, form, assumptions, phi_min, gamma_min, phi, gain, unstable_zero, nonnegative_gammas, T):
    """``draw_plant(draw, d_strategy) -> DiscretePlant``: the body of ``plants``, callable from another
    composite strategy (``draws``) without building a new composite strategy per example."""
    hypothesis, st = _hypothesis()
    if form not in ("discrete", "continuous", "either"):
        raise ValueError(f"form must be 'discrete', 'continuous' or 'either', got {form!r}")
    if assumptions not in (True, False, None):
        raise ValueError(f"assumptions must be True, False or None, got {assumptions!r}")
    if not (phi_min > 0 and gamma_min > 0):
        raise ValueError(f"phi_min and gamma_min must be > 0, got {phi_min!r}, {gamma_min!r}")
    if form == "continuous" and not nonnegative_gammas:
        raise ValueError("nonnegative_gammas=False needs form='discrete': a sampled (4) has gammas of one sign")
    T_strategy = _strategy(st, T, st.floats(0.01, 0.5))
    phi_hi = max(1.6, 3.0 * phi_min)
    phi_inside = st.one_of(
        st.floats(phi_min, phi_hi),
        st.floats(-12.0, -3.0).map(lambda e: phi_min * (1.0 + 10.0**e)),
    )
    phi_outside = st.floats(1e-3 * phi_min, phi_min, exclude_max=True)
    gain_inside = _log_uniform(st, gamma_min, max(20.0, 10.0 * gamma_min))
    gain_outside = st.floats(-5.0, gamma_min, exclude_max=True).map(lambda g: 0.0 if abs(g) < 1e-6 * gamma_min else g)
    if assumptions is False:
        broken = st.sampled_from(["phi", "gain", "both"])
    elif assumptions is None:
        phi_inside, gain_inside = st.one_of(phi_inside, phi_outside), st.one_of(gain_inside, gain_outside)
    if unstable_zero is None:
        split = st.floats(0.0, 1.0)
    elif unstable_zero:
        split = st.floats(0.5, 1.0, exclude_min=True)
    else:
        split = st.floats(0.0, 0.5)
    forms = st.sampled_from(["discrete", "continuous"]) if form == "either" else st.just(form)

    def draw_plant(draw, d_strategy):
        form_ = draw(forms)
        d_ = int(draw(d_strategy))
        phi_s, gain_s = phi_inside, gain_inside
        if assumptions is False:
            which = draw(broken)
            phi_s = phi_outside if which in ("phi", "both") else phi_inside
            gain_s = gain_outside if which in ("gain", "both") else gain_inside
        phi_ = float(draw(_strategy(st, phi, phi_s)))
        gain_ = float(draw(_strategy(st, gain, gain_s)))
        if form_ == "discrete":
            if nonnegative_gammas or gain_ <= 0:
                gamma2 = gain_ * draw(split)
            else:  # gamma2 in [-gain, gain]: negative half the time, gamma1 = gain - gamma2 takes the rest
                gamma2 = gain_ * draw(st.floats(-1.0, 1.0))
            plant = DiscretePlant(phi_, gain_ - gamma2, gamma2, d_)
        else:
            hypothesis.assume(phi_ > 0.0)
            T_ = float(draw(T_strategy))
            fraction = min(draw(split), 0.999)  # the share of the interval in which u[k-d-1] still acts
            a = math.log(phi_) / T_
            b = gain_ / (T_ * _exprel(a * T_))
            sampled = _zoh(a, b, (d_ + fraction) * T_, T_)
            plant = DiscretePlant(*(float(v) for v in sampled[:3]), int(sampled.d))
            hypothesis.assume(plant.d == d_)  # rounding of (d + fraction) T / T may cross an integer
            hypothesis.assume(all(math.isfinite(v) for v in plant[:3]))
        if unstable_zero is not None:
            hypothesis.assume((abs(plant.gamma2) > abs(plant.gamma1)) == unstable_zero)
        inside = plant.phi >= phi_min and plant.gamma1 + plant.gamma2 >= gamma_min
        if assumptions is not None and phi is None and gain is None:
            hypothesis.assume(inside == assumptions)  # exact float rounding at the bounds
        return plant

    return draw_plant


def regulator_configs(*, p=None, phi_min=None, gamma_min=None, P0=None, k0=0, max_p: int = 10):
    """A hypothesis strategy of ``RegulatorConfig`` s (scalar settings, the paper's ``theta0``).

    Each argument is a fixed value, a strategy, or ``None`` for the default strategy:

    * ``p``: ``integers(0, max_p)``;
    * ``phi_min``: the paper's 0.5 or log-uniform over ``[1e-6, 1]``: a tiny ``phi_min`` lets ``phi_hat`` and
      so ``beta_hat`` (13), which divides by powers of it, become near-singular;
    * ``gamma_min``: the paper's 0.01 or log-uniform over ``[1e-4, 1]``;
    * ``P0``: the paper's 5 or log-uniform over ``[1e-2, 1e8]`` (large initial covariance: large first gains);
    * ``k0``: fixed 0 unless given (``None`` means ``integers(0, 5)``).
    """
    _, st = _hypothesis()
    p_s = _strategy(st, p, st.integers(0, max_p))
    phi_min_s = _strategy(st, phi_min, st.one_of(st.just(paper.PHI_MIN), _log_uniform(st, 1e-6, 1.0)))
    gamma_min_s = _strategy(st, gamma_min, st.one_of(st.just(paper.GAMMA_MIN), _log_uniform(st, 1e-4, 1.0)))
    P0_s = _strategy(st, P0, st.one_of(st.just(paper.P0), _log_uniform(st, 1e-2, 1e8)))
    k0_s = _strategy(st, k0, st.integers(0, 5))
    return st.builds(
        lambda p_, a, b, c, k: RegulatorConfig(p=int(p_), phi_min=float(a), gamma_min=float(b), P0=float(c), k0=int(k)),
        p_s,
        phi_min_s,
        gamma_min_s,
        P0_s,
        k0_s,
    )


def draws(
    *,
    delay: str = "within",
    assumptions: bool | None = True,
    form: str = "either",
    p=None,
    phi_min=None,
    gamma_min=None,
    P0=None,
    k0=0,
    x0=None,
    phi=None,
    gain=None,
    unstable_zero: bool | None = None,
    nonnegative_gammas: bool = True,
    T=None,
    max_p: int = 10,
    max_excess: int = 3,
):
    """A hypothesis strategy of ``Draw(plant, config, x0)``: a regulator, then a plant for its bounds, then x0.

    Args:
        delay: ``"within"``: ``0 <= d <= p`` (Assumption 1); ``"beyond"``: ``p < d <= p + max_excess`` (the
            bound is wrong: the plant is not of the form (6) unless ``d = p + 1`` and ``gamma2 = 0``);
            ``"any"``: either.
        assumptions, form, phi, gain, unstable_zero, nonnegative_gammas, T: as in ``plants``, with the
            config's own ``phi_min`` and ``gamma_min``.
        p, phi_min, gamma_min, P0, k0, max_p: as in ``regulator_configs``.
        x0: a float, strategy, or ``None`` for 0 or a magnitude in ``[1e-3, 5]`` of either sign.

    The defaults cover the corners the paper's analysis is delicate about: ``d > p`` (``delay``), a tiny
    ``phi_min`` and a plant ``phi`` next to ``phi_min`` (near-singular ``phi_hat``), a large ``P0`` and
    unstable sampled zeros (``|gamma2| > |gamma1|``, about half the plants by default).
    """
    _, st = _hypothesis()
    if delay not in ("within", "beyond", "any"):
        raise ValueError(f"delay must be 'within', 'beyond' or 'any', got {delay!r}")
    configs = regulator_configs(p=p, phi_min=phi_min, gamma_min=gamma_min, P0=P0, k0=k0, max_p=max_p)
    x0_s = _strategy(st, x0, st.one_of(st.just(0.0), st.floats(1e-3, 5.0), st.floats(-5.0, -1e-3)))

    @st.composite
    def build(draw):
        config = draw(configs)
        within, beyond = st.integers(0, config.p), st.integers(config.p + 1, config.p + max_excess)
        d_s = {"within": within, "beyond": beyond, "any": st.one_of(within, beyond)}[delay]
        draw_plant = _plant_drawer(
            form=form,
            assumptions=assumptions,
            phi_min=config.phi_min,
            gamma_min=config.gamma_min,
            phi=phi,
            gain=gain,
            unstable_zero=unstable_zero,
            nonnegative_gammas=nonnegative_gammas,
            T=T,
        )
        plant = draw_plant(draw, d_s)
        return Draw(plant, config, float(draw(x0_s)))

    return build()


def stack(cases) -> Draw:
    """Many scalar ``Draw`` s as one batch ``Draw`` (1-D arrays), for a single kernel call.

    Every config must have ``theta0=None`` (the paper's initial estimate) and a scalar ``P0``.
    """
    cases = list(cases)
    if not cases:
        raise ValueError("stack needs at least one Draw")
    if any(c.config.theta0 is not None or np.ndim(c.config.P0) != 0 for c in cases):
        raise ValueError("stack needs configs with theta0=None and a scalar P0")
    plant = DiscretePlant(*(np.array([getattr(c.plant, f) for c in cases]) for f in DiscretePlant._fields))
    plant = plant._replace(
        phi=plant.phi.astype(np.float64),
        gamma1=plant.gamma1.astype(np.float64),
        gamma2=plant.gamma2.astype(np.float64),
        d=plant.d.astype(np.int64),
    )
    fields = {f: np.array([getattr(c.config, f) for c in cases]) for f in ("p", "phi_min", "gamma_min", "P0", "k0")}
    return Draw(plant, RegulatorConfig(**fields), np.array([float(c.x0) for c in cases]))


def batches(size: int, **kwargs):
    """A strategy of ``stack`` ed batches of ``size`` draws (keyword arguments as for ``draws``)."""
    _, st = _hypothesis()
    return st.lists(draws(**kwargs), min_size=size, max_size=size).map(stack)


def in_assumptions(plant: DiscretePlant, config: RegulatorConfig):
    """Whether Assumptions 1-3 hold, in steps: ``d <= p``, ``phi >= phi_min``, ``gamma1 + gamma2 >= gamma_min``.

    Element-wise for batches (a boolean array), a ``bool`` for one draw.
    """
    ok = (
        (np.asarray(plant.d) <= np.asarray(config.p))
        & (np.asarray(plant.phi) >= np.asarray(config.phi_min))
        & (np.asarray(plant.gamma1) + np.asarray(plant.gamma2) >= np.asarray(config.gamma_min))
    )
    return bool(ok) if ok.ndim == 0 else ok


#: Where ``sweep_specs`` draws each quantity's values (inside its support; ``tau`` in units of T).
_SPEC_RANGES = {
    "a": (-1.0, 1.0),
    "b": (0.5, 20.0),
    "tau": (0.0, 4.0),
    "d": (0, 4),
    "delay_fraction": (0.0, 0.99),
    "phi": (0.5, 1.5),
    "gamma1": (0.0, 2.0),
    "gamma2": (0.0, 2.0),
    "x0": (-5.0, 5.0),
    "phi_min": (1e-3, 1.0),
    "gamma_min": (1e-4, 0.5),
    "P0": (0.1, 100.0),
    "k0": (0, 3),
    "noise_std": (0.0, 0.1),
    "u_max": (0.5, 20.0),
    "drift": (-0.5, 0.5),
    "delay_change_step": (0, 60),
    "d_after": (0, 4),
}


#: Names ``sweep_specs`` gives its variants: identifiers, one of them not ASCII (the writer's escapes).
_VARIANT_NAMES = ("base", "other", "v_2", "\u00fcn\u00efc\u00f6de")


def _largest(setting) -> float:
    """The largest value a quantity's setting can take: a number, a distribution or a grid axis's list."""
    if isinstance(setting, list):
        return max(setting)
    if isinstance(setting, dict):
        return max(next(iter(setting.values())))
    return setting


def _smallest(setting) -> float:
    if isinstance(setting, list):
        return min(setting)
    if isinstance(setting, dict):
        return min(next(iter(setting.values())))
    return setting


def sweep_specs(
    *, max_draws: int = 64, max_steps: int = 500, max_p: int = 6, variants: bool = True, controllers=CONTROLLERS
):
    """A hypothesis strategy of valid ``SweepSpec`` s, anywhere in the schema (``jaxdelay.study.spec``).

    Each spec has one plant form (``a, b, tau``; ``a, b, d`` with or without ``delay_fraction``; ``phi,
    gamma1, gamma2, d``), ``regulator.p`` or ``tau_p``, quantities fixed or drawn from every distribution kind
    (floats of every digit count), some regulator settings given and others defaulted, a controller with any
    of the options it has (``projection``, ``rls``, ``project_theta0``, ``initial_gain``, ``forgetting``,
    ``hysteresis``) and,
    for ``fixed_delay_rls``, ``d_hat`` absent, ``"p"``, ``"d"`` or a whole number; ``theta0`` absent, a
    vector (a fixed p) or ``{ nominal = ... }``; any of the stresses (``noise_draw`` with noise), ``[metrics]``
    (``lyapunov`` too), ``[sensitivity]``, up to two grid axes in either order, and ``[[variants]]`` (with
    ``variants``) overriding controller, options, ``d_hat``, ``p`` and stress values.

    Args:
        max_draws: the most draws (``n_draws``, or grid cells times replicates).
        max_steps: the longest horizon.
        max_p: the largest delay bound a given ``p`` takes (one from ``tau_p`` follows the delays).
        variants: whether specs may have ``[[variants]]``.
        controllers: the controllers the specs (and their variants) name: built-in names by default; your own
            as names ``jaxdelay.resolve_controller`` resolves (a registered name, ``"module:attribute"``), each
            run at its default options with the ``[regulator]`` options it declares drawn.
    """
    hypothesis, st = _hypothesis()
    controllers = tuple(controllers)
    declared = {c: resolve_controller(c) for c in controllers}  # a name that names nothing fails here

    def real(lo, hi):
        return st.floats(lo, hi, allow_nan=False, allow_infinity=False)

    def fixed(name, lo, hi):
        return st.integers(lo, hi) if QUANTITIES[name].integer else real(lo, hi)

    def setting(draw, name, lo, hi):
        """A fixed value of ``name`` in ``[lo, hi]`` or a distribution inside it."""
        values = fixed(name, lo, hi)
        kinds = ["integers", "choice"] if QUANTITIES[name].integer else ["uniform", "log_uniform", "choice"]
        kind = draw(st.sampled_from(["fixed", *kinds]))
        if kind == "fixed":
            return draw(values)
        if kind == "choice":
            return {"choice": draw(st.lists(values, min_size=1, max_size=3))}
        if kind == "log_uniform":
            lo = max(lo, hi * 1e-3)
            values = real(lo, hi)
        ends = sorted(draw(st.tuples(values, values)))
        hypothesis.assume(kind == "integers" or ends[0] < ends[1])
        return {kind: ends}

    option_values = {
        "projection": st.sampled_from(PROJECTIONS),
        "rls": st.sampled_from(RLS_FORMS),
        "project_theta0": st.booleans(),
        "initial_gain": st.sampled_from(INITIAL_GAINS),
        "forgetting": real(1e-3, 1.0),
        "hysteresis": real(0.0, 5.0),
    }

    @st.composite
    def build(draw):
        T = draw(real(0.01, 0.5))
        ranges = {**_SPEC_RANGES, "tau": (0.0, 4.0 * T), "delay_change_step": (0, max_steps + 5)}
        form = draw(st.sampled_from(["tau", "d", "d_fraction", "discrete"]))
        names = {
            "tau": ["a", "b", "tau"],
            "d": ["a", "b", "d"],
            "d_fraction": ["a", "b", "d", "delay_fraction"],
            "discrete": ["phi", "gamma1", "gamma2", "d"],
        }[form]
        names += [n for n in ("phi_min", "gamma_min", "P0", "k0") if draw(st.booleans())]
        stresses = [n for n in ("noise_std", "u_max") if draw(st.booleans())]
        if form != "discrete" and draw(st.booleans()):
            stresses.append("drift")
        if draw(st.booleans()):
            stresses += ["delay_change_step", "d_after"]
        bound = draw(st.sampled_from(["p", "tau_p"]))
        names += ["x0", *stresses, *(["p"] if bound == "p" else [])]
        q = {n: setting(draw, n, *ranges[n]) if n != "p" else setting(draw, n, 0, max_p) for n in names}

        # Up to two grid axes, in any order, each a list of fixed values (as many cells as max_draws allows).
        axes = draw(st.permutations(names))[: draw(st.integers(0, 2))]
        cells = 1
        for name in axes:
            lo, hi = (0, max_p) if name == "p" else ranges[name]
            q[name] = draw(st.lists(fixed(name, lo, hi), min_size=1, max_size=max(1, min(3, max_draws // cells))))
            cells *= len(q[name])
        hypothesis.assume(cells <= max_draws)

        regulator = {}
        if bound == "tau_p":  # no delay beyond it
            if form == "tau":
                largest = _largest(q["tau"])
            elif form == "discrete":
                largest = (_largest(q["d"]) + 0.5) * T
            else:
                largest = (_largest(q["d"]) + _largest(q.get("delay_fraction", 0.0))) * T
            regulator["tau_p"] = largest + draw(real(0.0, 2.0 * T))
            smallest_p = int(delay_bound_steps(regulator["tau_p"], T))
        else:
            smallest_p = _smallest(q["p"])
        fixed_p = bound == "tau_p" or isinstance(q["p"], int)

        controller = draw(st.sampled_from(controllers))
        has = declared[controller].regulator_options
        options = {n: draw(option_values[n]) for n in has if draw(st.booleans())}
        regulator.update(options)
        theta0 = draw(st.sampled_from(["absent", "nominal", "vector"] if fixed_p else ["absent", "nominal"]))
        if theta0 == "nominal":
            regulator["theta0"] = {"nominal": {"a": draw(real(-1.0, 1.0)), "b": draw(real(0.1, 20.0))}}
        elif theta0 == "vector":
            p = smallest_p if bound == "tau_p" else q["p"]
            regulator["theta0"] = draw(st.lists(real(-1.0, 2.0), min_size=p + 3, max_size=p + 3))

        mapping = {"seed": draw(st.integers(0, 2**53)), "n_steps": draw(st.integers(1, max_steps)), "T": T}
        if controller != "paper" or draw(st.booleans()):
            mapping["controller"] = controller
        if "d_hat" in declared[controller].told:
            d_hat = draw(st.sampled_from(["absent", "p", "d", "whole"]))
            if d_hat != "absent":
                mapping["d_hat"] = draw(st.integers(0, smallest_p)) if d_hat == "whole" else d_hat
        tables = {"plant": {}, "regulator": regulator, "stress": {}, "": mapping}
        for name, value in q.items():
            if name not in axes:
                tables[QUANTITIES[name].section][name] = value
        mapping.update(plant=tables["plant"], regulator=regulator)
        if stresses:
            mapping["stress"] = tables["stress"]
            if "noise_std" in stresses and draw(st.booleans()):
                mapping["stress"]["noise_draw"] = draw(st.integers(0, 2**32 - 1))
        if draw(st.booleans()):
            metrics = {
                "settle_tol": draw(real(1e-9, 0.5)),
                "divergence_bound": draw(real(1.0, 1e15)),
                "lyapunov": draw(st.booleans()),
            }
            mapping["metrics"] = {k: v for k, v in metrics.items() if draw(st.booleans())}
        if draw(st.booleans()):
            mapping["sensitivity"] = {"peak_ratio_above": draw(real(1e-3, 1e6))}
        if axes:
            replicates = draw(st.integers(1, max(1, max_draws // cells)))
            mapping["grid"] = {"replicates": replicates, **{n: q[n] for n in axes}}
        else:
            mapping["n_draws"] = draw(st.integers(1, max_draws))
        if variants and draw(st.booleans()):
            spec_options = Options(**options)
            entries = []
            for name in draw(st.lists(st.sampled_from(_VARIANT_NAMES), min_size=1, unique=True)):
                entry = {"name": name}
                if draw(st.booleans()):
                    entry["controller"] = draw(st.sampled_from(controllers))
                own = entry.get("controller", controller)
                has = declared[own].regulator_options
                for option in spec_options.changed():  # the spec's options its controller does not have
                    if option not in has:
                        entry[option] = getattr(Options(), option)
                entry.update({n: draw(option_values[n]) for n in has if draw(st.booleans())})
                if theta0 != "vector" and draw(st.booleans()):
                    entry["p"] = draw(st.one_of(st.just("d"), st.integers(0, max_p)))
                if "d_hat" in declared[own].told:
                    d_hat = draw(st.sampled_from([None, "p", "d", 0]))
                    if d_hat is not None or "p" in entry or own != controller:
                        entry["d_hat"] = d_hat or "p"
                for stress in stresses:
                    if stress not in axes and draw(st.booleans()):
                        entry[stress] = setting(draw, stress, *ranges[stress])
                entries.append(entry)
            mapping["variants"] = entries
        return SweepSpec.from_dict(mapping)

    return build()
