"""Tools for testing the regulator: hypothesis strategies, a full-state kernel trace, and a falsifier.

Three parts, usable on their own:

**Strategies** (need ``hypothesis``, which is only in the ``test`` extra, ``pip install 'jaxdelay[test]'``;
it is imported when a strategy is built, and its absence is an ``ImportError`` saying so):

* ``plants(...)``: a ``DiscretePlant`` (5), given directly (``form="discrete"``) or drawn in continuous
  time ``(a, b, tau, T)`` and sampled by zero-order hold as ``discretize`` does (``form="continuous"``);
  inside Assumptions 2-3 for
  given ``phi_min``, ``gamma_min`` (``assumptions=True``), outside them (``False``) or either (``None``);
  with a sampled zero ``-gamma2 / gamma1`` outside the unit circle (``unstable_zero=True``) or not; with
  ``nonnegative_gammas=False`` also a negative ``gamma2`` that the letter of Assumption 3 admits.
* ``regulator_configs(...)``: a ``RegulatorConfig``; by default it mixes the paper's settings with a tiny
  ``phi_min`` (a near-singular ``phi_hat``) and a large ``P0``.
* ``draws(...)``: a ``Draw(plant, config, x0)`` with the plant's delay inside the bound (``delay="within"``,
  ``d <= p``), beyond it (``"beyond"``, ``d > p``) or either; ``batches(size, ...)`` stacks ``size`` of them
  into one batch for a single kernel call (``stack``).

**Trace**: ``kernel_trace`` runs the JAX kernel (``kernel.step``, the code the sweeps run) and returns, per
step, the regulator's whole state (``beta_hat_k``, ``P_k``, ``P_k^-1``, ``zeta_k``) beside the ``Trajectory``
fields, so the paper's invariants can be checked on the kernel itself. ``in_assumptions`` says whether a
draw meets Assumptions 1-3 (in steps).

**Falsifier** (no hypothesis needed): ``falsify(spec, predicate)`` runs the draws of a ``SweepSpec`` region
through the sweep engine, evaluates the predicate (a requirement every draw must meet) on the per-draw
columns (a safe expression such as ``"settle_step >= 0 and peak_ratio < 1e3"``, see ``parse_predicate``, or
a callable), returns the draws that
violate it, and shrinks the first violation to a simpler one that still violates it (smaller ``d``, ``p``
and ``|x0|``, parameters with fewer significant digits) by re-running small fixed-value specs through the
same engine. ``spec_toml`` writes the single-draw spec that reproduces the counterexample.
``jaxdelay falsify CONFIG.toml --require EXPR`` is its command line (exit code 1 when a counterexample
exists, 0 when none does, 2 for a bad spec or requirement).
"""

from __future__ import annotations

import ast
import dataclasses
import math
import operator
from collections.abc import Callable, Mapping
from functools import partial
from typing import NamedTuple

import jax
import numpy as np

from jaxdelay import kernel, paper, scan_metrics
from jaxdelay.config import RegulatorConfig
from jaxdelay.metrics import OUTCOMES
from jaxdelay.plant import DiscretePlant, zoh
from jaxdelay.results import Results
from jaxdelay.simulation import build_draws
from jaxdelay.spec import QUANTITIES, SweepSpec

__all__ = [
    "Draw",
    "FalsifyResult",
    "KernelTrace",
    "Predicate",
    "batches",
    "draws",
    "falsify",
    "OUTCOME_CONSTANTS",
    "in_assumptions",
    "kernel_trace",
    "parse_predicate",
    "plants",
    "regulator_configs",
    "spec_toml",
    "stack",
]


# ====================================================================================================
# Strategies
# ====================================================================================================


def _hypothesis():
    """``(hypothesis, hypothesis.strategies)``, or an ImportError that says where hypothesis comes from."""
    try:
        import hypothesis
        from hypothesis import strategies
    except ImportError as err:  # pragma: no cover - exercised only without the test extra
        raise ImportError(
            "jaxdelay.testing's strategies need hypothesis, which is not a jaxdelay dependency: install the "
            "test extra, `pip install 'jaxdelay[test]'` (the falsifier and kernel_trace work without it)"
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
            ``discretize`` and the sweeps do (``jaxdelay.plant.zoh``, compiled once):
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
    draw_plant = _plant_drawer(form=form, assumptions=assumptions, phi_min=phi_min, gamma_min=gamma_min, phi=phi,
                               gain=gain, unstable_zero=unstable_zero, nonnegative_gammas=nonnegative_gammas, T=T)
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
        p_s, phi_min_s, gamma_min_s, P0_s, k0_s,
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
            form=form, assumptions=assumptions, phi_min=config.phi_min, gamma_min=config.gamma_min, phi=phi,
            gain=gain, unstable_zero=unstable_zero, nonnegative_gammas=nonnegative_gammas, T=T,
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
    plant = plant._replace(phi=plant.phi.astype(np.float64), gamma1=plant.gamma1.astype(np.float64),
                           gamma2=plant.gamma2.astype(np.float64), d=plant.d.astype(np.int64))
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


# ====================================================================================================
# Kernel trace
# ====================================================================================================


class KernelTrace(NamedTuple):
    """A kernel run with the regulator's whole state per step (numpy; a leading draw axis in a batch).

    The ``Trajectory`` fields (``x, u, eta, eta_hat, theta_hat, V, projected``, see ``jaxdelay.Trajectory``)
    and, indexed by step k, the regulator's state after step k: ``beta`` (``beta_hat_k`` of (13), length
    ``n - 1``), ``P`` (``P_k`` of (18), ``n x n``), ``P_inv`` (``P_k^-1`` as the kernel accumulates it for V)
    and ``zeta`` (``zeta_k`` of (6)); for ``rls="ud"`` ``P`` is reassembled from the factors. Vectors are padded to ``n`` (default ``p_max + 3``); ``mask`` marks each
    draw's own ``p + 3`` entries, ``theta_true`` is the true theta of (6)-(7) (meaningful where
    ``representable``) and ``P0`` is the (padded) initial covariance.
    """

    x: np.ndarray
    u: np.ndarray
    eta: np.ndarray
    eta_hat: np.ndarray
    theta_hat: np.ndarray
    V: np.ndarray
    projected: np.ndarray
    beta: np.ndarray
    P: np.ndarray
    P_inv: np.ndarray
    zeta: np.ndarray
    mask: np.ndarray
    theta_true: np.ndarray
    representable: np.ndarray
    P0: np.ndarray


@partial(jax.jit, static_argnames=("n_steps", "history_length", "options"))
def _trace_batch(params, start, *, n_steps, history_length, options):
    covariance = kernel.RLS_FORMS[options.rls].covariance

    def one(params, start):
        def body(state, _):
            new, info = kernel.step(params, state, options)
            return new, (info, new.regulator._replace(P=covariance(new.regulator.P)))

        init = kernel.initial_state(params, start, history_length, options)
        _, out = jax.lax.scan(body, init, None, length=n_steps)
        return out

    return kernel.batched(one)(params, start)


def kernel_trace(plant: DiscretePlant, config: RegulatorConfig, x0, n_steps: int, *, n: int | None = None,
                 history_length: int | None = None) -> KernelTrace:
    """Run the JAX kernel like ``simulate`` and keep the regulator's state at every step.

    ``n`` (padded vector length, ``>= p_max + 3``) and ``history_length`` (``>= max d + 2``) default to the
    smallest that fit; fixing them across calls (as a sweep does) lets one compiled kernel serve every
    call with the same batch size and horizon. Under ``jax.disable_jit()`` the kernel runs op by op, so a
    monkeypatched ``jaxdelay.regulator`` function takes effect (the mutation tests use this).
    """
    if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 1):
        raise ValueError(f"n_steps must be a whole number >= 1, got {n_steps!r}")
    params, start, history_length, batch = build_draws(plant, config, x0, n=n, history_length=history_length)
    with np.errstate(all="ignore"):
        info, state = jax.device_get(
            _trace_batch(params, start, n_steps=int(n_steps), history_length=history_length, options=config.options)
        )
    out = KernelTrace(
        x=info.x, u=info.u, eta=info.eta, eta_hat=info.eta_hat, theta_hat=info.theta_hat, V=info.V,
        projected=info.projected, beta=state.beta, P=state.P, P_inv=state.P_inv, zeta=state.zeta,
        mask=np.asarray(params.mask), theta_true=np.asarray(params.theta_true),
        representable=np.asarray(params.representable), P0=np.asarray(start.P0),
    )
    if batch is None:
        out = KernelTrace(*(np.asarray(field)[0] for field in out))
    return out


# ====================================================================================================
# Predicates
# ====================================================================================================

_BINARY = {
    ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply, ast.Div: np.true_divide,
    ast.FloorDiv: np.floor_divide, ast.Mod: np.mod, ast.Pow: np.power,
}
_COMPARE = {
    ast.Lt: operator.lt, ast.LtE: operator.le, ast.Gt: operator.gt, ast.GtE: operator.ge,
    ast.Eq: operator.eq, ast.NotEq: operator.ne,
}
_UNARY = {ast.USub: np.negative, ast.UAdd: np.positive, ast.Not: np.logical_not}
#: Names a predicate may use besides the columns: each outcome's index (``outcome == diverged``).
OUTCOME_CONSTANTS = {name: i for i, name in enumerate(OUTCOMES)}
_MAX_EXPRESSION = 2000
_MAX_DEPTH = 50


def _describe(node: ast.AST) -> str:
    kinds = {
        ast.Attribute: "attribute access", ast.Call: "function calls", ast.Subscript: "subscripts",
        ast.Lambda: "lambdas", ast.IfExp: "conditional expressions", ast.NamedExpr: "assignments",
        ast.Starred: "starred expressions",
    }
    for kind, text in kinds.items():
        if isinstance(node, kind):
            return text
    if isinstance(node, (ast.ListComp, ast.SetComp, ast.DictComp, ast.GeneratorExp)):
        return "comprehensions"
    if isinstance(node, ast.Compare):
        return "'in' / 'is' comparisons"
    return f"{type(node).__name__} nodes"


class Predicate:
    """A parsed, checked requirement over per-draw columns; call it on a columns dict for a boolean array.

    Build it with ``parse_predicate``. ``names`` is the set of column names it reads, ``text`` its source.
    """

    def __init__(self, text: str, tree: ast.Expression, names: frozenset[str]):
        self.text = text
        self._tree = tree
        self.names = names

    def __repr__(self) -> str:
        return f"Predicate({self.text!r})"

    def __call__(self, columns: Mapping[str, np.ndarray]) -> np.ndarray:
        missing = sorted(self.names - set(columns))
        if missing:
            raise ValueError(f"requirement {self.text!r} uses unknown column(s) {', '.join(missing)}")
        n = len(next(iter(columns.values()))) if columns else 0
        with np.errstate(all="ignore"):
            value = np.asarray(self._eval(self._tree.body, columns))
        return np.broadcast_to(value.astype(bool), (n,)).copy()

    def _eval(self, node, columns):
        if isinstance(node, ast.BoolOp):
            combine = np.logical_and if isinstance(node.op, ast.And) else np.logical_or
            values = [np.asarray(self._eval(v, columns), dtype=bool) for v in node.values]
            out = values[0]
            for v in values[1:]:
                out = combine(out, v)
            return out
        if isinstance(node, ast.UnaryOp):
            return _UNARY[type(node.op)](self._eval(node.operand, columns))
        if isinstance(node, ast.BinOp):
            return _BINARY[type(node.op)](self._eval(node.left, columns), self._eval(node.right, columns))
        if isinstance(node, ast.Compare):
            left = self._eval(node.left, columns)
            out = None
            for op, comparator in zip(node.ops, node.comparators, strict=True):
                right = self._eval(comparator, columns)
                part = _COMPARE[type(op)](left, right)
                out = part if out is None else np.logical_and(out, part)
                left = right
            return out
        if isinstance(node, ast.Name):
            if node.id in columns:
                return np.asarray(columns[node.id])
            return np.int64(OUTCOME_CONSTANTS[node.id])
        return np.float64(node.value) if not isinstance(node.value, bool) else np.bool_(node.value)


def _boolean(node) -> bool:
    """Whether a node yields truth values (comparisons and their and/or/not combinations, True/False)."""
    if isinstance(node, ast.Compare):
        return True
    if isinstance(node, ast.BoolOp):
        return all(_boolean(v) for v in node.values)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
        return _boolean(node.operand)
    return isinstance(node, ast.Constant) and isinstance(node.value, bool)


def parse_predicate(text: str, names=None) -> Predicate:
    """Parse a requirement such as ``"settle_step <= 300 and settle_step >= 0"`` without evaluating any code.

    Allowed: column names (``names``, when given, is the set of known ones) and the outcome names of
    ``jaxdelay.OUTCOMES`` (``converged`` = 0, ...) as constants; numbers and ``True``/``False``; the
    arithmetic ``+ - * / // % **`` and unary ``- +``; comparisons ``< <= > >= == !=`` (chains included);
    ``and``, ``or``, ``not``. The whole expression and every operand of ``and``/``or``/``not`` must be a
    truth value (a comparison or a combination of comparisons). It is evaluated element-wise on numpy
    columns (``and`` is ``numpy.logical_and``); a NaN makes a comparison false, so the draw fails.

    Anything else (attribute access, calls, subscripts, strings, lambdas, ``in``, ``is``, unknown names) is a
    ``ValueError`` naming it: the expression is parsed with ``ast`` and walked, never passed to ``eval``.
    """
    if not isinstance(text, str):
        raise ValueError(f"a requirement must be a string expression, got {type(text).__name__}")
    if len(text) > _MAX_EXPRESSION:
        raise ValueError(f"requirement is too long ({len(text)} characters, at most {_MAX_EXPRESSION})")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as err:
        raise ValueError(f"requirement {text!r} is not a valid expression: {err.msg}") from None
    known = None if names is None else set(names)
    used: set[str] = set()

    def check(node, depth):
        if depth > _MAX_DEPTH:
            raise ValueError(f"requirement {text!r} is nested too deeply")
        if isinstance(node, ast.Expression):
            return check(node.body, depth + 1)
        if isinstance(node, ast.BoolOp):
            for v in node.values:
                if not _boolean(v):
                    raise ValueError(f"requirement {text!r}: each side of and/or must be a comparison")
                check(v, depth + 1)
            return None
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
            if isinstance(node.op, ast.Not) and not _boolean(node.operand):
                raise ValueError(f"requirement {text!r}: 'not' must apply to a comparison")
            return check(node.operand, depth + 1)
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            check(node.left, depth + 1)
            return check(node.right, depth + 1)
        if isinstance(node, ast.Compare) and all(type(op) in _COMPARE for op in node.ops):
            check(node.left, depth + 1)
            for c in node.comparators:
                check(c, depth + 1)
            return None
        if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load):
            if known is not None and node.id not in known and node.id not in OUTCOME_CONSTANTS:
                raise ValueError(
                    f"requirement {text!r} uses unknown name {node.id!r}; known columns: {', '.join(sorted(known))}"
                )
            if node.id not in OUTCOME_CONSTANTS or (known is not None and node.id in known):
                used.add(node.id)
            return None
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):  # bool is an int: True/False
            return None
        if isinstance(node, ast.Constant):
            raise ValueError(f"requirement {text!r}: only numbers are allowed as constants, got {node.value!r}")
        raise ValueError(f"requirement {text!r}: {_describe(node)} are not allowed (only column names, numbers, "
                         "arithmetic, comparisons and and/or/not)")

    check(tree, 0)
    if not _boolean(tree.body):
        raise ValueError(f"requirement {text!r} must be a comparison (or comparisons joined by and/or/not), "
                         "not a number")
    return Predicate(text.strip(), tree, frozenset(used))


# ====================================================================================================
# Falsifier
# ====================================================================================================

#: The per-draw settings a fixed-value spec needs, per plant form (``theta0`` travels separately).
_REGULATOR_NAMES = ("p", "phi_min", "gamma_min", "P0", "k0")


def _plant_names(spec: SweepSpec) -> tuple[str, ...]:
    if spec.form == "discrete":
        return ("phi", "gamma1", "gamma2", "d")
    if "tau" in spec.plant:
        return ("a", "b", "tau")
    return ("a", "b", "d", "delay_fraction")


def _column_types(spec: SweepSpec) -> dict[str, np.dtype]:
    """Every column a sweep of ``spec`` produces (sampled parameters, ``draw``, metrics) and its dtype.

    Found by tracing (``jax.eval_shape``), without compiling or running anything.
    """
    sampled = jax.eval_shape(spec.sample, jax.ShapeDtypeStruct((1,), np.int64))
    plant, config = DiscretePlant(1.0, 1.0, 0.0, 0), RegulatorConfig(p=0, phi_min=0.5, gamma_min=0.01)
    params, start, history_length, _ = build_draws(plant, config, 1.0)
    settings = scan_metrics.MetricSettings(spec.settle_tol, spec.divergence_bound)
    metric_shapes = jax.eval_shape(
        partial(scan_metrics.batch_metrics, n_steps=1, history_length=history_length, settings=settings),
        params, start,
    )
    return {"draw": np.dtype(np.int64), **{k: np.dtype(v.dtype) for k, v in {**sampled, **metric_shapes}.items()}}


def _run(spec: SweepSpec, devices: int) -> Results:
    from jaxdelay.sweep import run_sweep

    return run_sweep(spec, None, devices=devices, progress=False)


def _row(columns: Mapping[str, np.ndarray], i: int) -> dict:
    return {name: col[i].item() for name, col in columns.items()}


def _fixed_spec(base: SweepSpec, values: Mapping, axes: Mapping[str, list] | None = None) -> SweepSpec:
    """A spec with every quantity fixed at ``values``, except ``axes`` (name -> candidate list) as a grid."""
    axes = dict(axes or {})
    plant_names = _plant_names(base)
    plant = {k: values[k] for k in plant_names if k not in axes}
    regulator = {k: values[k] for k in _REGULATOR_NAMES if k not in axes}
    if base.theta0 is not None:
        regulator["theta0"] = list(base.theta0)
    mapping = {"seed": base.seed, "n_steps": base.n_steps, "T": base.T, "plant": plant, "regulator": regulator,
               "metrics": dict(base.metrics)}
    if "x0" not in axes:
        mapping["x0"] = values["x0"]
    if axes:
        mapping["grid"] = {"replicates": 1, **axes}
    else:
        mapping["n_draws"] = 1
    return SweepSpec.from_dict(mapping)


def _sig_digits(v: float) -> int:
    """How many significant decimal digits ``v`` needs to be written exactly (0 for 0)."""
    if v == 0 or not math.isfinite(v):
        return 0
    return next(digits for digits in range(1, 18) if float(f"{v:.{digits - 1}e}") == v)


def _rounded(v: float, max_digits: int = 6) -> list[float]:
    out = []
    for digits in range(1, max_digits + 1):
        r = float(f"{v:.{digits - 1}e}")
        if r != v and r not in out:
            out.append(r)
    return out


def _admits(name: str, v) -> bool:
    q = QUANTITIES[name]
    if not math.isfinite(float(v)):
        return False
    return q.support.admits(float(v), float(v), True)


#: Settings whose paper default counts as simpler than any other value while shrinking.
_DEFAULTS = {"phi_min": paper.PHI_MIN, "gamma_min": paper.GAMMA_MIN, "P0": paper.P0, "gamma2": 0.0,
             "delay_fraction": 0.0}


def _float_candidates(name: str, v: float) -> list[float]:
    """Simpler values for one real parameter, simplest first: its default or zero, then fewer digits."""
    out = [v]
    if name in _DEFAULTS and _DEFAULTS[name] != v:
        out.append(_DEFAULTS[name])
    out += [r for r in _rounded(v) if r not in out]
    return [c for c in out if _admits(name, c)]


def _int_candidates(v: int, limit: int = 12) -> list[int]:
    """Whole numbers 0..v, thinned to about ``limit`` (always 0, 1, 2, v - 1 and v)."""
    if v + 1 <= limit:
        return list(range(v + 1))
    keep = {0, 1, 2, 3, v // 4, v // 2, (3 * v) // 4, v - 2, v - 1, v}
    return sorted(k for k in keep if 0 <= k <= v)


def _x0_candidates(v: float) -> list[float]:
    """Smaller or rounder initial states of the same sign, and v itself."""
    sign = -1.0 if v < 0 else 1.0
    magnitude = abs(v)
    out = {v, 0.0}
    for m in (1e-3, 1e-2, 0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 100.0):
        if m < magnitude:
            out.add(sign * m)
    out.update(_rounded(v, 2))
    return sorted(out, key=lambda c: (abs(c), _sig_digits(c)))


@dataclasses.dataclass(frozen=True)
class FalsifyResult:
    """What ``falsify`` found.

    Attributes:
        predicate: the requirement's text (or the callable's name).
        n_draws: draws run; ``n_failures`` of them violate the requirement.
        results: every draw run (a ``Results``); ``failures`` is its selection of the violating draws.
        first_failure: parameters and metrics of the lowest-index violating draw, or ``None``.
        counterexample: the shrunk, simplest violating case found: a dict of its parameters (the spec's
            own plant form, ``x0``, ``p``, ``phi_min``, ``gamma_min``, ``P0``, ``k0``) followed by its metrics;
            ``None`` when nothing fails. Without shrinking it is ``first_failure``.
        counterexample_spec: a single-draw ``SweepSpec`` with those fixed values, which reproduces it.
        shrink_runs: engine runs spent shrinking.
        reproduced: whether the single-draw spec still violates the requirement (a draw past a large
            transient can hinge on rounding, and the shrink runs pad vectors differently from the region).
    """

    predicate: str
    n_draws: int
    results: Results
    failures: Results
    first_failure: dict | None
    counterexample: dict | None
    counterexample_spec: SweepSpec | None
    shrink_runs: int
    reproduced: bool

    @property
    def found(self) -> bool:
        """Whether any draw violates the requirement."""
        return self.first_failure is not None

    @property
    def n_failures(self) -> int:
        return len(self.failures)

    def parameters(self) -> dict | None:
        """The counterexample's parameters alone (what ``counterexample_spec`` fixes)."""
        if self.counterexample_spec is None:
            return None
        names = (*_plant_names(self.counterexample_spec), "x0", *_REGULATOR_NAMES)
        return {k: self.counterexample[k] for k in names}

    def report(self) -> str:
        """A human-readable account: how many draws fail and the minimal counterexample."""
        if not self.found:
            return f"no counterexample: all {self.n_draws} draws satisfy {self.predicate!r}"
        lines = [f"{self.n_failures} of {self.n_draws} draws violate {self.predicate!r}"]
        params = self.parameters()
        lines.append(
            f"minimal counterexample ({self.shrink_runs} shrink runs"
            f"{'' if self.reproduced else '; NOT reproduced by its single-draw spec: rounding-sensitive'}):"
        )
        lines.append("  " + ", ".join(f"{k} = {v!r}" for k, v in params.items()))
        metrics = {k: v for k, v in self.counterexample.items() if k not in params}
        lines.append("  " + ", ".join(f"{k} = {_short(v)}" for k, v in metrics.items()))
        lines.append("reproduce it with this spec:")
        lines.extend(("  " + line).rstrip() for line in spec_toml(self.counterexample_spec).splitlines())
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.report()


def _short(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else repr(v)


def spec_toml(spec: SweepSpec) -> str:
    """A spec as TOML text that ``SweepSpec.from_toml_text`` reads back to an equal spec (used to print
    ``counterexample_spec``)."""
    data = spec.to_dict()
    lines = [f"{k} = {_toml_value(data[k])}" for k in ("seed", "n_draws", "n_steps", "T", "x0") if k in data]
    for table in ("plant", "regulator", "metrics", "grid"):
        if data.get(table):
            lines += ["", f"[{table}]"] + [f"{k} = {_toml_value(v)}" for k, v in data[table].items()]
    return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    return repr(v)


def _as_predicate(requirement, column_types: Mapping[str, np.dtype]) -> tuple[Callable, str]:
    if isinstance(requirement, str):
        predicate = parse_predicate(requirement, column_types)
        return predicate, predicate.text
    if callable(requirement):
        name = getattr(requirement, "__name__", type(requirement).__name__)

        def checked(columns):
            value = np.asarray(requirement(dict(columns)))
            n = len(next(iter(columns.values())))
            if value.shape not in ((n,), ()) or value.dtype != np.bool_:
                raise ValueError(f"requirement {name} must return a boolean array of shape ({n},), got "
                                 f"{value.dtype} of shape {value.shape}")
            return np.broadcast_to(value, (n,))

        # A first check on empty columns of the right names and dtypes, before anything runs; a callable
        # that cannot take empty columns (np.max, say) is checked on the real ones only.
        try:
            with np.errstate(all="ignore"):
                empty = requirement({k: np.zeros(0, dtype) for k, dtype in column_types.items()})
        except Exception:  # noqa: BLE001 - any failure here is deferred to the real columns
            empty = None
        if empty is not None:
            checked({k: np.zeros(0, dtype) for k, dtype in column_types.items()})
        return checked, name
    raise ValueError(f"requirement must be a string expression or a callable, got {type(requirement).__name__}")


def _region(spec: SweepSpec, max_draws: int) -> SweepSpec:
    """``spec``, or a smaller sample of the same region when it has more than ``max_draws`` draws."""
    if spec.n_draws <= max_draws:
        return spec
    if not spec.grid_axes:
        return spec.replace(n_draws=max_draws)  # the same first draws: draw i depends only on (seed, i)
    replicates = max_draws // spec.n_cells
    if replicates < 1:
        raise ValueError(f"max_draws = {max_draws} is smaller than the spec's {spec.n_cells} grid cells")
    mapping = spec.to_dict()
    mapping.pop("n_draws")
    mapping["grid"] = {**mapping["grid"], "replicates": replicates}
    return SweepSpec.from_dict(mapping)


class _Shrinker:
    """Greedy shrinking by grids of fixed-value candidates, one engine run per group of parameters."""

    def __init__(self, spec: SweepSpec, predicate, devices: int, max_runs: int):
        self.spec, self.predicate, self.devices, self.max_runs = spec, predicate, devices, max_runs
        self.runs = 0
        self.plant_names = _plant_names(spec)

    def _try(self, values: dict, axes: dict, score) -> tuple[dict, dict] | None:
        """Run the grid of ``axes`` around ``values``; the best-scoring violating candidate, or None."""
        if self.runs >= self.max_runs:
            return None
        self.runs += 1
        results = _run(_fixed_spec(self.spec, values, axes), self.devices)
        failing = np.flatnonzero(~self.predicate(results.columns))
        if failing.size == 0:
            return None
        rows = [_row(results.columns, int(i)) for i in failing]
        for row in rows:  # the candidate's own values, as set in the grid
            row["_values"] = {**values, **{name: row[name] for name in axes}}
        best = min(rows, key=score)
        return best.pop("_values"), best

    def _group(self, group: str, values: dict, row: dict):
        """The candidate axes of one group of parameters, and the score (lower is simpler) of a case."""
        if group == "delay":  # delay and bound jointly (d + p smallest), with x0 toward zero and round numbers
            axes = {"x0": _x0_candidates(values["x0"])}
            if "d" in values:
                axes["d"] = _int_candidates(int(values["d"]))
            else:  # tau: the same sub-sample fraction, fewer whole steps
                steps = _int_candidates(int(row["d"]))
                axes["tau"] = sorted({max(0.0, values["tau"] - k * self.spec.T) for k in steps})
            if self.spec.theta0 is None:  # a fixed theta0 vector fixes p
                axes["p"] = _int_candidates(int(values["p"]))

            def score(case):
                return (case["d"] + case["p"], case["p"], abs(case["x0"]), _sig_digits(case["x0"]))
        else:
            if group == "plant":  # the plant's real parameters (and k0): defaults, zero, fewer digits
                names = [n for n in self.plant_names if n != "d"]
            else:  # the regulator's real settings
                names = ["phi_min", "gamma_min", "P0"]
            axes = {name: _float_candidates(name, float(values[name])) for name in names}
            if group == "plant" and int(values["k0"]) > 0:
                axes["k0"] = sorted({0, 1, int(values["k0"]) // 2, int(values["k0"])})

            def score(case, names=tuple(names)):
                return (sum(_simplicity(name, case[name]) for name in names), case["k0"])
        axes = {name: [c for c in candidates if _in_region(self.spec, name, c)] for name, candidates in axes.items()}
        return {k: v for k, v in axes.items() if len(v) > 1}, score

    def shrink(self, values: dict, row: dict) -> tuple[dict, dict]:
        """Shrink to a fixed point: a group is retried only after another group changed the case."""
        groups = ("delay", "plant", "regulator")
        dirty = set(groups)
        while dirty and self.runs < self.max_runs:
            for group in groups:
                if group not in dirty or self.runs >= self.max_runs:
                    continue
                dirty.discard(group)
                axes, score = self._group(group, values, row)
                found = self._try(values, axes, score) if axes else None
                if found is not None and score({**found[1], **found[0]}) < score({**row, **values}):
                    values, row = found
                    dirty = set(groups) - {group}
        return values, row


def _in_region(spec: SweepSpec, name: str, value) -> bool:
    """Whether ``value`` of quantity ``name`` is one the spec itself could draw: a counterexample outside the
    searched region (a smaller p than the spec's fixed one, say) would answer another question."""
    data = spec.to_dict()
    grid = data.get("grid") or {}
    if name in grid:
        return value in grid[name]
    regulator = data.get("regulator", {})
    if name == "p" and "tau_p" in regulator:  # p follows from tau_p (Assumption 1): no other value
        return value == spec.p_max
    table = data if name == "x0" else data["plant"] if name in data.get("plant", {}) else regulator
    if name not in table:  # derived (d from tau): its own source quantity is checked
        return True
    setting = table[name]
    if not isinstance(setting, Mapping):
        return value == setting
    (kind, args), = setting.items()
    if kind == "choice":
        return value in args
    return args[0] <= value <= args[1]


def _simplicity(name: str, v) -> float:
    """Lower is simpler: a default or zero counts 0, otherwise the number of significant digits."""
    if name in _DEFAULTS and v == _DEFAULTS[name]:
        return 0.0
    return float(_sig_digits(float(v)))


def falsify(spec: SweepSpec, predicate, *, max_draws: int = 10_000, shrink: bool = True,
            max_shrink_runs: int = 8, devices: int = 1) -> FalsifyResult:
    """Search a spec's region for draws that violate ``predicate``, and shrink the first one found.

    Args:
        spec: the region: every draw of the ``SweepSpec`` (plants, regulators, initial states).
        predicate: what every draw must satisfy: an expression over the per-draw columns (parameters such
            as ``d``, ``p``, ``x0``, ``phi`` and metrics such as ``settle_step``, ``outcome``, ``peak_ratio``;
            see ``parse_predicate``), e.g. ``"outcome == converged and settle_step <= 300"``, or a callable
            taking the columns dict and returning a boolean array (True where the draw is acceptable).
        max_draws: at most this many draws are run: without a grid the spec's first ``max_draws`` draws
            (the same draws, since draw i depends only on the seed and i); with a grid,
            ``max_draws // n_cells`` replicates of every cell.
        shrink: shrink the lowest-index violating draw: fixed-value specs with grids of simpler candidates
            (``d`` and ``p`` down to 0 jointly with ``|x0|`` toward 0 and round numbers, then the plant's
            and the regulator's real parameters toward the paper's defaults and fewer significant digits)
            are run through the same engine, keeping the simplest candidate that still violates, until a
            pass changes nothing or ``max_shrink_runs`` runs are spent. The counterexample's own single-draw
            spec is then run once more, to confirm it (``reproduced``).
        devices: local JAX devices for each run.

    Returns:
        A ``FalsifyResult``; ``result.found`` says whether anything violated the requirement.

    Raises:
        ValueError: a bad spec, an unsafe or unknown-name expression (before anything runs), or a callable
            that does not return one boolean per draw.
    """
    if not isinstance(spec, SweepSpec):
        raise ValueError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    if isinstance(max_draws, bool) or not isinstance(max_draws, (int, np.integer)) or max_draws < 1:
        raise ValueError(f"max_draws must be a whole number >= 1, got {max_draws!r}")
    if isinstance(max_shrink_runs, bool) or not isinstance(max_shrink_runs, (int, np.integer)) or max_shrink_runs < 0:
        raise ValueError(f"max_shrink_runs must be a whole number >= 0, got {max_shrink_runs!r}")
    predicate, text = _as_predicate(predicate, _column_types(spec))
    region = _region(spec, int(max_draws))
    results = _run(region, devices)
    holds = predicate(results.columns)
    failures = results.select(~holds)
    if len(failures) == 0:
        return FalsifyResult(text, len(results), results, failures, None, None, None, 0, True)
    first = _row(failures.columns, int(np.argmin(failures.columns["draw"])))
    values = {k: first[k] for k in (*_plant_names(region), "x0", *_REGULATOR_NAMES)}
    row, runs = first, 0
    if shrink and max_shrink_runs > 0:
        shrinker = _Shrinker(region, predicate, devices, int(max_shrink_runs))
        values, row = shrinker.shrink(values, first)
        runs = shrinker.runs
    counterexample_spec = _fixed_spec(region, values)
    check = _run(counterexample_spec, devices)
    reproduced = not bool(predicate(check.columns)[0])
    if reproduced:
        row = _row(check.columns, 0)
    metric_names = [k for k in row if k not in values and k not in ("draw", "cell")]
    counterexample = {**values, **{k: row[k] for k in metric_names}}
    counterexample["outcome_name"] = OUTCOMES[int(row["outcome"])]
    return FalsifyResult(text, len(results), results, failures, first, counterexample, counterexample_spec, runs,
                         reproduced)
