"""Per-draw metrics accumulated inside the scan, so a sweep's memory is bounded by its chunk.

The rules are those of ``jaxdelay.loop.metrics`` (the plain-numpy definitions on full trajectories), with
divergence handling on top. Step ``K``, the divergence step, is the first step whose ``x_K`` passes the
divergence bound or whose ``x_K``, ``u_K`` or ``theta_hat_K`` is not finite. From step ``K`` on the draw's
accumulators are frozen. Its loop state runs on (towards overflow and NaN), which harms nothing: every
draw is its own lane of the batch-last arrays, and no metric reads a draw's values past its step ``K``.
(Freezing the loop state too, a select over every state array each step, cost 10-15 % of a step.)

* Every accumulator runs over the steps ``k < K`` (all steps when the draw never diverges).
* ``peak_abs_x`` and ``final_abs_x`` also take ``|x_K|`` when it is finite: the over-bound value is the
  evidence of divergence.
* No metric is ever infinite or NaN, for any finite input. Values are finite by the rules above, but a
  finite input can still overflow a derived one: ``final_theta_error`` is computed with a rescaling where
  the plain sum of squares overflows (gains past 1e154, e.g. ``b = 1e308``), and a float metric whose true
  value exceeds float64's range is clamped to its largest finite value, about 1.8e308 (``peak_ratio`` of a
  draw with a tiny ``x0``, ``max_lyapunov_increase`` where V (24) overflows, ``final_theta_error`` where
  sampling (5) overflowed a gain to infinity).
* ``settle_step`` is -1 for a diverged draw; ``outcome`` indexes ``metrics.OUTCOMES``.
* Lyapunov metrics need the true theta, so they are only defined where the plant is representable
  (``d <= p``): elsewhere ``n_lyapunov_increase = -1``, ``max_lyapunov_increase = 0`` and
  ``final_theta_error = -1``. V (24) belongs to the paper's estimator: for the other controllers, and
  without ``Scenario.lyapunov``, the two Lyapunov columns are -1 / 0 as well.
* With saturation (``Scenario.saturation``) the extra column ``n_saturated`` counts the steps before
  divergence where the actuator clipped.
* With ``MetricSettings.after_bound`` two more columns say what the loop did after step ``K``, read from the
  loop state that runs on in float64 to the horizon (every column above stays as it was, bit for bit):
  ``after_bound`` indexes ``metrics.AFTER_BOUND`` (``metrics.after_bound`` is the plain-numpy rule on a full
  trajectory) and ``overflow_step`` is the first step whose x, u or theta_hat is not finite (-1: none by the
  horizon; ``K`` itself for a ``non_finite`` draw). Passing 1e12 is a practical failure; it is not yet
  evidence against Theorem 1, which is asymptotic: a draw can pass the bound and still converge, and one
  that overflows float64 says nothing about how the exact loop goes on. ``"unresolved"`` (finite, outside
  the settling band at the horizon) and ``"overflowed"`` are decided by ``jaxdelay.loop.divergence``, which
  continues the run without an exponent limit.
* With a disturbance (``Scenario.disturbance``) the extra column ``residual_x`` is ``max |x_k|`` over the last
  quarter of the run, the steps ``k >= ceil(RESIDUAL_WINDOW_START n_steps)`` before the divergence step (0
  where none is). A regulator without integral action holds a disturbed plant in a band, not at 0, so a band
  relative to ``|x0|`` may never hold and the draw reads ``not_settled`` however well it regulates. The
  band-settling rule is the absolute band ``[metrics] settle_abs``: a draw settles when ``|x|`` stays in it,
  and ``residual_x`` is the band its last quarter holds (a draw with ``residual_x <= settle_abs`` has settled
  by step ``ceil(3 n_steps / 4)`` at the latest). The quarter is a choice of this package.

Rates and costs (``MetricSettings.rates``, on by default):

* ``decay_rate``: the **asymptotic** rate, that of the loop with its final estimate frozen: about ``-log10``
  of that frozen loop's spectral radius (``jaxdelay.frozen_loop_margins``). The window below sees it only
  after the transient, far below any practical level (at step 150 of the Section 4 runs, x0 = 2, |x| is
  already 1e-11 to 1e-34 of |x0|), and where the window starts depends on the horizon. For the practical
  transient read ``transient_rate`` and the decade crossings below. It is minus the least-squares slope of
  ``log10 |x_k|`` against ``k``, in decades per step
  (positive: decaying), over the window of steps ``k >= ceil(RATE_WINDOW_START n_steps)`` (3/8 of the
  horizon: steps 150-399 of a 400-step run, past the transient of the paper's Section 4 runs) that ends
  before the first step with ``|x_k| <= RATE_FLOOR`` (1e-250, far above float64's subnormals, so the
  logarithm and the plant's arithmetic stay exact to rounding), at the divergence step or at the horizon.
  ``decay_defined`` is whether the window has at least ``RATE_MIN_STEPS`` (10) steps and the draw never
  diverged; elsewhere (diverged, ``x0 = 0``, a draw at the floor before the window, too short a horizon)
  ``decay_rate`` is 0. The window, floor and minimum are choices of this package, not the paper's.
  Steps are counted from the window's start and ``log10 |x|`` from its first value, so the sums stay small
  and the slope is the closed form ``(S_ky - (m - 1)/2 S_y) / (m (m^2 - 1) / 12)`` over ``m`` steps.
* ``decade1_step``, ``decade2_step``, ``decade3_step``, ``decade6_step``: the step from which ``|x|`` stays
  for good at or below ``1e-1``, ``1e-2``, ``1e-3``, ``1e-6`` times ``|x0|`` (``DECADES``), by the rule of
  ``settle_step`` (``jaxdelay.loop.metrics.settle_step`` with that tolerance: the last step ``k < K`` above
  the level, plus one; -1 where that is the horizon or the draw diverged; for ``x0 = 0`` the level is
  absolute). With ``settle_tol = 1e-3`` ``decade3_step`` is ``settle_step``.
* ``transient_rate``: decades per step over the practical range, ``5 / max(decade6_step - decade1_step, 1)``:
  the slope of ``log10 |x|`` between its falls for good below ``1e-1 |x0|`` and below ``1e-6 |x0|``. Crossings
  are resolved to whole steps, so where all five decades fall in one step (``decade1_step ==
  decade6_step``: ``|x|`` above ``1e-1 |x0|`` at one step, at or below ``1e-6 |x0|`` from the next on) the rate
  reads 5, what one step can show. ``transient_defined`` is whether ``decade6_step >= 0`` and ``x0 != 0``
  (the loop at rest has no transient); elsewhere ``transient_rate`` is 0, as ``decay_rate`` is where it
  is undefined (no metric is NaN).
* ``growing``: a ``not_settled`` draw whose decay rate is not positive (or undefined): a short horizon
  cannot pass a growing draw off as a slow one. A ``not_settled`` draw with ``growing`` false is decaying.
* ``control_effort``: ``sum u_k^2`` over the steps ``k < K``.
* ``psi_argmax``: the index ``j`` of the largest ``psi_hat_j`` (0 .. p + 1) of the last estimate, so a
  study can ask whether the estimate points at the true delay (``gamma1`` sits at ``psi_d``,
  ``gamma2`` at ``psi_{d+1}``).
* ``oracle_settle_step``: the settling step, to the same threshold, of the known-plant ``oracle`` controller
  (``jaxdelay.loop.controllers``) on the same draw's initial plant, in closed form: from a zero input
  history it applies ``u_0 = -phi^{d+2} x0 / (phi gamma1 + gamma2)`` only, so ``x_k = phi^k x0`` for
  ``k <= d``, ``x_{d+1} = phi^{d+1} x0 gamma2 / (phi gamma1 + gamma2)`` and ``x_k = 0`` after (in exact
  arithmetic; its run in floating point leaves rounding far below any settling threshold). Stresses
  (noise, drift, a delay change, saturation) are not in it: it is the ideal the draw is measured against.
* ``excess_settle``: ``settle_step - oracle_settle_step``, where a draw that does not settle by the horizon
  (or diverges) counts as settling at ``n_steps`` (as ``jaxdelay.study.sobol`` and the worst-case search
  count it), so the column is a lower bound there; it can be negative by a step or two (the oracle is
  deadbeat on the delay-free state (8), not on x).

The accumulator is ``init(x0, scenario, theta_true, settings)``, ``update(acc, info, k, threshold, params,
settings, clipped, rate_start)`` once per step, and ``finish(acc, x0, n_steps, params, scenario, threshold,
history_length)``: ``jaxdelay.loop.kernel.rollout_metrics``
folds them into the scan, and any other rollout can too.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdelay.loop.metrics import AFTER_BOUND, DECADES, OUTCOMES
from jaxdelay.loop.state import StepInfo
from jaxdelay.model.regulator import ordered_sum

__all__ = [
    "AFTER_OVERFLOWED",
    "AFTER_RETURNED",
    "AFTER_UNRESOLVED",
    "AFTER_WITHIN",
    "CONVERGED",
    "DECADES",
    "DIVERGED",
    "LYAPUNOV_RISE_RTOL",
    "NON_FINITE",
    "NOT_SETTLED",
    "RATE_FLOOR",
    "RATE_MIN_STEPS",
    "RATE_WINDOW_START",
    "RESIDUAL_WINDOW_START",
    "Accumulator",
    "AfterBound",
    "MetricSettings",
    "RateSums",
    "finish",
    "init",
    "oracle_settle_step",
    "rate_window_start",
    "residual_window_start",
    "settle_threshold",
    "theta_error",
    "update",
]

# V is a quadratic form in P^-1, accumulated over hundreds of steps: a rise smaller than this, relative
# to V, is rounding, not a failure of (27). Steps where L is inactive satisfy (32) to about 1e-13 here.
LYAPUNOV_RISE_RTOL = 1e-9
#: The decay-rate window (module docstring): from this fraction of the horizon, above this floor of |x|,
#: defined with at least this many steps. Choices of this package; the paper states no rate.
RATE_WINDOW_START = 3 / 8
RATE_FLOOR = 1e-250
RATE_MIN_STEPS = 10
#: The residual band's window (module docstring): the last quarter of the horizon.
RESIDUAL_WINDOW_START = 3 / 4
#: The levels of the decade crossings ``DECADES`` (module docstring): 1e-1, 1e-2, 1e-3, 1e-6.
_DECADE_LEVELS = tuple(10.0**-n for n in DECADES)

CONVERGED, NOT_SETTLED, DIVERGED, NON_FINITE = (
    OUTCOMES.index(name) for name in ("converged", "not_settled", "diverged", "non_finite")
)
AFTER_WITHIN, AFTER_RETURNED, AFTER_OVERFLOWED, AFTER_UNRESOLVED = (
    AFTER_BOUND.index(name) for name in ("within_bound", "returned", "overflowed", "unresolved")
)


class MetricSettings(NamedTuple):
    """Static metric settings of a sweep (closed over, not mapped)."""

    settle_tol: float | None  # relative settling tolerance, see metrics.settle_threshold (None with settle_abs)
    divergence_bound: float  # absolute bound on |x|
    rates: bool = True  # the rate and cost columns (module docstring); off only to measure what they cost
    settle_abs: float | None = None  # an absolute settling band |x| <= settle_abs, instead of settle_tol |x0|
    after_bound: bool = False  # the after_bound and overflow_step columns (module docstring)


class Accumulator(NamedTuple):
    """The running metrics of one draw, carried through the scan beside the loop state."""

    alive: jax.Array  # shape=(), bool: no divergence step yet
    diverge_step: jax.Array  # shape=(), int: K, or -1
    non_finite: jax.Array  # shape=(), bool: the divergence was a NaN or infinity
    last_violation: jax.Array  # shape=(), int: last k < K with |x_k| above the settling threshold, or -1
    peak_abs_x: jax.Array  # shape=(), float
    peak_abs_u: jax.Array  # shape=(), float
    final_abs_x: jax.Array  # shape=(), float
    n_projection: jax.Array  # shape=(), int
    n_lyapunov_increase: jax.Array  # shape=(), int
    max_lyapunov_increase: jax.Array  # shape=(), float
    V_prev: jax.Array  # shape=(), float: V_{k-1}
    theta_hat: jax.Array  # shape=(n,), float: theta_hat_k at the last step k < K (before any: the true theta)
    n_saturated: object = None  # shape=(), int: clipped steps k <= K; None without saturation
    rate: object = None  # RateSums, or None without MetricSettings.rates
    after: object = None  # AfterBound, or None without MetricSettings.after_bound
    residual: object = None  # shape=(), float: max |x_k| over the residual window so far; None without disturbance


class AfterBound(NamedTuple):
    """What the loop state does over every step, the divergence step and after included (module docstring)."""

    overflow_step: jax.Array  # shape=(), int: first k with x_k, u_k or theta_hat_k not finite, or -1
    last_outside: jax.Array  # shape=(), int: last k with |x_k| not within the settling threshold, or -1


class RateSums(NamedTuple):
    """The running sums of the decay rate, the control effort and the oracle's settling (module docstring)."""

    steps: jax.Array  # shape=(), int: m, steps in the decay-rate window so far
    closed: jax.Array  # shape=(), bool: |x| reached RATE_FLOOR inside the window (it ends there)
    y_first: jax.Array  # shape=(), float: log10 |x| at the window's first step
    s_y: jax.Array  # shape=(), float: sum of (log10 |x_k| - y_first) over the window
    s_ky: jax.Array  # shape=(), float: sum of (k - start) (log10 |x_k| - y_first)
    effort: jax.Array  # shape=(), float: sum of u_k^2
    levels: tuple = ()  # per DECADES: shape=(), float: 10^-n |x0| (10^-n for x0 = 0), constant
    decade_last: tuple = ()  # per DECADES: shape=(), int: last k < K with |x_k| above its level, or -1


def settle_threshold(x0, settings: MetricSettings):
    """``settle_tol |x0|``, or the absolute ``settle_tol`` for ``x0 = 0``; with ``settle_abs``, that band
    (``metrics.settle_threshold``)."""
    if settings.settle_abs is not None:
        return jnp.full(jnp.shape(x0), settings.settle_abs, jnp.result_type(x0, float))
    return jnp.where(x0 != 0, settings.settle_tol * jnp.abs(x0), settings.settle_tol)


def init(x0, scenario, theta_true, settings: MetricSettings | None = None) -> Accumulator:
    """Accumulators of ``x0``'s shape: one per draw (``()`` for one draw, ``(B,)`` batch-last); ``theta_true``
    (``(n,)`` or ``(n, B)``) starts the last estimate, so a draw that diverges at step 0 has error 0. The
    rate sums are carried when ``settings.rates``."""
    zero_f, zero_i, false = jnp.zeros_like(x0), jnp.zeros(x0.shape, jnp.int64), jnp.zeros(x0.shape, bool)
    rate = None
    if settings is not None and settings.rates:
        x0 = jnp.asarray(x0, zero_f.dtype)
        scale = jnp.where(x0 != 0, jnp.abs(x0), 1.0)  # metrics.settle_threshold: absolute for x0 = 0
        levels = tuple(level * scale for level in _DECADE_LEVELS)
        rate = RateSums(zero_i, false, zero_f, zero_f, zero_f, zero_f, levels, tuple(zero_i - 1 for _ in DECADES))
    after = None
    if settings is not None and settings.after_bound:
        after = AfterBound(zero_i - 1, zero_i - 1)
    return Accumulator(
        alive=~false,
        diverge_step=zero_i - 1,
        non_finite=false,
        last_violation=zero_i - 1,
        peak_abs_x=zero_f,
        peak_abs_u=zero_f,
        final_abs_x=zero_f,
        n_projection=zero_i,
        n_lyapunov_increase=zero_i,
        max_lyapunov_increase=zero_f,
        V_prev=zero_f,
        theta_hat=theta_true,
        n_saturated=zero_i if scenario.saturation else None,
        rate=rate,
        after=after,
        residual=zero_f if scenario.disturbance else None,
    )


def rate_window_start(n_steps: int) -> int:
    """The first step of the decay-rate window, ``ceil(RATE_WINDOW_START n_steps)`` (150 for 400 steps)."""
    return math.ceil(RATE_WINDOW_START * n_steps)


def residual_window_start(n_steps: int) -> int:
    """The first step of the residual window, ``ceil(RESIDUAL_WINDOW_START n_steps)`` (300 for 400 steps)."""
    return math.ceil(RESIDUAL_WINDOW_START * n_steps)


def update(
    acc: Accumulator,
    info: StepInfo,
    k,
    threshold,
    params,
    settings: MetricSettings,
    clipped=None,
    rate_start=0,
    residual_start=0,
) -> Accumulator:
    """Fold step k's values into the accumulator (a no-op once the draw has diverged); ``clipped``: whether the
    actuator clipped ``u_k`` (with saturation); ``rate_start``: ``rate_window_start(n_steps)``;
    ``residual_start``: ``residual_window_start(n_steps)``."""
    abs_x = jnp.abs(info.x)
    x_finite = jnp.isfinite(info.x)
    finite = x_finite & jnp.isfinite(info.u) & jnp.all(jnp.isfinite(info.theta_hat), axis=0)
    diverges_now = acc.alive & (~finite | (abs_x > settings.divergence_bound))
    normal = acc.alive & ~diverges_now  # step k < K: every accumulator takes it
    shows_x = normal | (diverges_now & x_finite)  # peak and final also take a finite x_K
    rise = info.V - acc.V_prev
    rose = normal & params.representable & (k > 0) & (rise > LYAPUNOV_RISE_RTOL * acc.V_prev)
    alive = acc.alive & ~diverges_now
    return Accumulator(
        alive=alive,
        diverge_step=jnp.where(diverges_now, k, acc.diverge_step),
        non_finite=acc.non_finite | (diverges_now & ~finite),
        last_violation=jnp.where(normal & (abs_x > threshold), k, acc.last_violation),
        peak_abs_x=jnp.where(shows_x, jnp.maximum(acc.peak_abs_x, abs_x), acc.peak_abs_x),
        peak_abs_u=jnp.where(normal, jnp.maximum(acc.peak_abs_u, jnp.abs(info.u)), acc.peak_abs_u),
        final_abs_x=jnp.where(shows_x, abs_x, acc.final_abs_x),
        n_projection=acc.n_projection + (normal & info.projected),
        n_lyapunov_increase=acc.n_lyapunov_increase + rose,
        max_lyapunov_increase=jnp.where(rose, jnp.maximum(acc.max_lyapunov_increase, rise), acc.max_lyapunov_increase),
        V_prev=jnp.where(normal, info.V, acc.V_prev),
        theta_hat=jnp.where(normal, info.theta_hat, acc.theta_hat),
        n_saturated=None if acc.n_saturated is None else acc.n_saturated + (alive & clipped),
        rate=None if acc.rate is None else _update_rates(acc.rate, info, k, normal, abs_x, rate_start),
        after=None if acc.after is None else _update_after(acc.after, k, finite, abs_x, threshold),
        residual=None
        if acc.residual is None
        else jnp.where(normal & (k >= residual_start), jnp.maximum(acc.residual, abs_x), acc.residual),
    )


def _update_after(a: AfterBound, k, finite, abs_x, threshold) -> AfterBound:
    """Fold step k into the after-bound record, on every step (the draw's own loop state, past K too)."""
    overflows_now = ~finite & (a.overflow_step < 0)
    outside = ~(abs_x <= threshold) | ~finite  # a NaN is outside every band (metrics.settle_step's rule)
    return AfterBound(
        overflow_step=jnp.where(overflows_now, k, a.overflow_step),
        last_outside=jnp.where(outside, k, a.last_outside),
    )


def _update_rates(r: RateSums, info: StepInfo, k, normal, abs_x, rate_start) -> RateSums:
    """Fold step k into the rate sums; ``normal``: the step is before the divergence step."""
    in_range = normal & (k >= rate_start)
    below = abs_x <= RATE_FLOOR
    counts = in_range & ~r.closed & ~below
    y = jnp.log10(jnp.where(counts, abs_x, 1.0))  # the where keeps log10(0) out of every branch
    y_first = jnp.where(counts & (r.steps == 0), y, r.y_first)
    dy = jnp.where(counts, y - y_first, 0.0)
    return RateSums(
        steps=r.steps + counts,
        closed=r.closed | (in_range & below),
        y_first=y_first,
        s_y=r.s_y + dy,
        s_ky=r.s_ky + r.steps * dy,
        effort=r.effort + jnp.where(normal, info.u * info.u, 0.0),
        levels=r.levels,
        decade_last=tuple(
            jnp.where(normal & (abs_x > level), k, last) for level, last in zip(r.levels, r.decade_last, strict=True)
        ),
    )


def oracle_settle_step(x0, params, threshold, n_steps: int, history_length: int):
    """The oracle's settling step on the draw's plant, from its trajectory in closed form (module docstring):
    the last of the steps ``k <= d + 1`` above ``threshold``, plus one (``-1`` if that is the horizon). Run once
    per draw after the scan (inside it, the same arithmetic cost 15-20 % of a step at p = 5), over the
    ``min(history_length, n_steps)`` steps that can hold a violation (``history_length >= d + 2``); a NaN
    (``phi gamma1 + gamma2 = 0``) violates."""
    d = params.d
    denominator = params.phi * params.gamma1 + params.gamma2

    def body(k, carry):
        power, last = carry  # power = phi^min(k, d + 1) x0
        x = jnp.where(k <= d, power, jnp.where(k == d + 1, power * params.gamma2 / denominator, 0.0))
        last = jnp.where(~(jnp.abs(x) <= threshold), k, last)
        return jnp.where(k <= d, power * params.phi, power), last

    start = (jnp.asarray(x0, threshold.dtype), jnp.zeros(threshold.shape, jnp.int64) - 1)
    _, last = jax.lax.fori_loop(0, min(history_length, n_steps), body, start)
    return jnp.where(last + 1 < n_steps, last + 1, -1)


def finish(
    acc: Accumulator, x0, n_steps: int, params, scenario, threshold=None, history_length: int = 0
) -> dict[str, jax.Array]:
    """The per-draw metric columns from the final accumulator; with the rate sums, ``threshold`` (the settling
    threshold) and ``history_length`` (the plant's, ``>= d + 2``) give the oracle's settling step."""
    settled_from = acc.last_violation + 1
    settle_step = jnp.where(acc.alive & (settled_from < n_steps), settled_from, -1)
    outcome = jnp.where(
        acc.alive,
        jnp.where(settle_step >= 0, CONVERGED, NOT_SETTLED),
        jnp.where(acc.non_finite, NON_FINITE, DIVERGED),
    )
    abs_x0 = jnp.abs(x0)
    # x0 = 0: the loop stays at rest (u = 0, x = 0), so the ratio is defined as 0.
    peak_ratio = jnp.where(abs_x0 > 0, acc.peak_abs_x / jnp.where(abs_x0 > 0, abs_x0, 1.0), 0.0)
    defined = params.representable
    out = {
        "settle_step": settle_step,
        "peak_abs_x": acc.peak_abs_x,
        "peak_abs_u": acc.peak_abs_u,
        "final_abs_x": acc.final_abs_x,
        "peak_ratio": peak_ratio,
        "diverge_step": acc.diverge_step,
        "outcome": outcome.astype(jnp.int8),
        "n_projection": acc.n_projection,
    }
    if scenario.records_lyapunov:
        out["n_lyapunov_increase"] = jnp.where(defined, acc.n_lyapunov_increase, -1)
        out["max_lyapunov_increase"] = jnp.where(defined, acc.max_lyapunov_increase, 0.0)
    else:  # the controller has no V (24) (the paper's estimator has), or it was not evaluated
        out["n_lyapunov_increase"] = jnp.zeros(x0.shape, jnp.int64) - 1
        out["max_lyapunov_increase"] = jnp.zeros_like(x0)
    estimates = scenario.control.estimate  # a controller that reports no estimate of theta (6) has no error
    out["final_theta_error"] = jnp.where(defined & estimates, theta_error(params.theta_true, acc.theta_hat), -1.0)
    out["representable"] = defined
    if acc.n_saturated is not None:
        out["n_saturated"] = acc.n_saturated
    if acc.residual is not None:
        out["residual_x"] = acc.residual
    if acc.rate is not None:
        oracle = oracle_settle_step(x0, params, threshold, n_steps, history_length)
        out.update(_finish_rates(acc, x0, settle_step, outcome, n_steps, params, oracle, estimates))
    if acc.after is not None:
        out.update(_finish_after(acc, n_steps))
    return {name: _finite(value) for name, value in out.items()}


def _finish_after(acc: Accumulator, n_steps: int) -> dict[str, jax.Array]:
    """The after-bound columns (module docstring; ``metrics.after_bound`` is the same rule in numpy)."""
    a = acc.after
    overflowed = a.overflow_step >= 0
    back = a.last_outside + 1 < n_steps  # within the band from some step before the horizon on, finite
    after = jnp.where(
        acc.alive,
        AFTER_WITHIN,
        jnp.where(overflowed, AFTER_OVERFLOWED, jnp.where(back, AFTER_RETURNED, AFTER_UNRESOLVED)),
    )
    return {"after_bound": after.astype(jnp.int8), "overflow_step": a.overflow_step}


def _finish_rates(
    acc: Accumulator, x0, settle_step, outcome, n_steps: int, params, oracle_settle, estimates: bool
) -> dict[str, jax.Array]:
    """The rate and cost columns (module docstring)."""
    r = acc.rate
    m = r.steps.astype(r.s_y.dtype)
    defined = acc.alive & (r.steps >= RATE_MIN_STEPS)
    spread = jnp.where(defined, m * (m * m - 1.0) / 12.0, 1.0)  # sum of (k - mean k)^2 over the window
    slope = (r.s_ky - 0.5 * (m - 1.0) * r.s_y) / spread
    decay_rate = jnp.where(defined, -slope, 0.0)
    censored = jnp.where(settle_step >= 0, settle_step, n_steps)
    psi = jnp.where(params.mask[1:] > 0, acc.theta_hat[1:], -jnp.inf)
    # The decade crossings, each by settle_step's rule (module docstring).
    crossings = {
        f"decade{n}_step": jnp.where(acc.alive & (last + 1 < n_steps), last + 1, -1)
        for n, last in zip(DECADES, r.decade_last, strict=True)
    }
    first, final = crossings[f"decade{DECADES[0]}_step"], crossings[f"decade{DECADES[-1]}_step"]
    transient_defined = (final >= 0) & (x0 != 0)
    span = jnp.maximum(final - first, 1).astype(r.s_y.dtype)
    transient_rate = jnp.where(transient_defined, (DECADES[-1] - DECADES[0]) / span, 0.0)
    return {
        "decay_rate": decay_rate,
        "decay_defined": defined,
        "growing": (outcome == NOT_SETTLED) & ~(defined & (decay_rate > 0)),
        "control_effort": r.effort,
        "psi_argmax": jnp.argmax(psi, axis=0).astype(jnp.int64)
        if estimates
        else jnp.full(psi.shape[1:], -1, jnp.int64),
        "oracle_settle_step": oracle_settle,
        "excess_settle": censored - jnp.where(oracle_settle >= 0, oracle_settle, n_steps),
        **crossings,
        "transient_rate": transient_rate,
        "transient_defined": transient_defined,
    }


def theta_error(theta_true, theta_hat):
    """``|theta_true - theta_hat|`` (Euclidean, over the leading axis), finite for finite arguments.

    The plain ``sqrt`` of the ordered sum of squares wherever that is finite; where the squares overflow
    (components past about 1.3e154) the same norm of the halved difference, scaled by its largest
    component, and doubled; infinite where that passes float64's range or the true theta itself is not
    finite (a gain that overflowed in sampling (5)), which ``finish`` clamps.
    """
    plain = jnp.sqrt(ordered_sum((theta_true - theta_hat) ** 2))
    half = theta_true * 0.5 - theta_hat * 0.5  # the difference itself can overflow
    scale = jnp.max(jnp.abs(half), axis=0)
    scaled = 2.0 * scale * jnp.sqrt(ordered_sum((half / jnp.where(scale > 0, scale, 1.0)) ** 2))
    return jnp.where(jnp.isfinite(plain), plain, jnp.where(jnp.isfinite(scale), scaled, jnp.inf))


def _finite(value):
    """A float metric clamped to float64's finite range (no-op on every value that is already finite)."""
    if not jnp.issubdtype(value.dtype, jnp.floating):
        return value
    largest = jnp.finfo(value.dtype).max
    return jnp.clip(value, -largest, largest)
