"""Warnings about a study that its numbers alone would not give: plain Python on the spec or on results, no JAX.

``study_warnings(spec)`` reads the spec alone, before anything is computed, and flags settings that are
likely to decide the study's outcome without the user having chosen so:

* ``theta0_scale``: the initial estimate's psi entries sum to more than ``SCALE_RATIO`` times (or less than
  ``1 / SCALE_RATIO`` of) the ``gamma1 + gamma2`` (about ``b T``) of some plant of the box. The paper's
  ``[0.1, 0.4, ..., 0.4]`` sums to ``0.4 (p + 2)``, which fits its own example only.
* ``theta0_phi``: ``phi_hat_0`` below some draw's ``phi_min``, where that changes the start: L (19) lifts a
  given ``theta0``'s ``phi_hat_0`` at k = 0, or lifts the paper's to a ``phi_min`` that differs between draws;
  with ``project_theta0 = false`` the start stays outside L's set until k0 + 1. (A fixed ``phi_min`` above
  the paper's 0.1 with ``project_theta0 = true`` is the package's documented default reading and is not
  flagged: every draw starts from the same ``phi_hat_0 = phi_min``.)
* ``disturbance_band``: a disturbance with a settling band relative to ``|x0|`` (``settle_tol`` or
  ``settle_pct``): a regulator without integral action holds a disturbed plant in a band the disturbance
  sets, so such a band may never hold and draws read ``not_settled`` however well they regulate; the
  band-settling rule is ``settle_abs`` (``jaxdelay.loop.accumulate``, ``residual_x``).

``results_warnings(results)`` reads a sweep's results: ``horizon``, too many draws decaying but not settled
by ``n_steps``, or the slowest settling too close to it. ``sobol_warnings`` (carried by ``SobolResult``) flags
failure indices computed from too few failures (or successes) to mean anything.

The thresholds are choices the paper does not make; each constant says why it has its size.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.model.config import PAPER_THETA0_PHI, PAPER_THETA0_PSI, NominalTheta0
from jaxdelay.model.plant import zoh

__all__ = [
    "LATE_SETTLING_FRACTION",
    "MIN_SOBOL_CLASS",
    "NOT_SETTLED_RATE",
    "SCALE_RATIO",
    "StudyWarning",
    "results_warnings",
    "sobol_warnings",
    "study_warnings",
]

#: How far (as a factor, either way) the initial psi sum may be from a plant's gamma1 + gamma2. A decade: the
#: paper's example sits at 2.8 / 2.1 (p = 5) and the default study at most 4.8 / 0.5 = 9.6, while the valve box
#: of the README (7.6 against 0.04 to 0.24, 32x to 190x) makes 38% of its plants diverge and the teleoperation
#: box (a in [-1, 2], b in [5, 40], T = 10 ms, p = 8: 4.0 against 0.05 to 0.4, up to 80x) settles 10x slower.
SCALE_RATIO = 10.0
#: The fraction of draws that may be decaying but not settled by the horizon. 1%: a rate that small moves no
#: converged rate by more than its own Wilson interval at the default study's 100 draws per cell.
NOT_SETTLED_RATE = 0.01
#: The slowest settling step, as a fraction of n_steps, from which the horizon may be cutting settling off:
#: within the last 10% of the run a draw has had little time to show that it stays settled.
LATE_SETTLING_FRACTION = 0.9
#: The fewest runs of the rarer class (failed or converged) for the failure indices to mean anything. 50: the
#: indices apportion the variance of a 0/1 output, estimated from about that many ones (or zeros); with fewer
#: the bootstrap intervals are as wide as the indices themselves.
MIN_SOBOL_CLASS = 50

_NOT_SETTLED = OUTCOMES.index("not_settled")
_CONVERGED = OUTCOMES.index("converged")


class StudyWarning(NamedTuple):
    """One warning: a short ``code`` (``"theta0_scale"``, ``"theta0_phi"``, ``"disturbance_band"``, ``"horizon"``,
    ``"sobol_failures"``) and the ``message``; ``str()`` is the line the command line prints."""

    code: str
    message: str

    def __str__(self) -> str:
        return f"warning: {self.message}"


def _gamma(a: float, b: float, T: float) -> float:
    """gamma1 + gamma2 = b int_0^T exp(a s) ds of the continuous plant: the package's ZOH (5) with no delay
    (the delay only splits it between gamma1 and gamma2); infinite where exp(a T) overflows."""
    with np.errstate(over="ignore", invalid="ignore"):
        plant = zoh(a, b, 0.0, T, xp=np)
    gamma = float(plant.gamma1) + float(plant.gamma2)
    return gamma if math.isfinite(gamma) else math.inf


def _gamma_range(spec) -> tuple[float, float]:
    """The smallest and largest gamma1 + gamma2 the spec's plants can have (increasing in a and in b)."""
    s = spec.sources
    if spec.form == "discrete":
        return s.smallest("gamma1") + s.smallest("gamma2"), s.largest("gamma1") + s.largest("gamma2")
    return _gamma(s.smallest("a"), s.smallest("b"), spec.T), _gamma(s.largest("a"), s.largest("b"), spec.T)


def _centre(spec) -> tuple[float, float] | None:
    """The nominal ``(a, b)`` at the box's centre (for the discrete form, the ``(a, b)`` whose ZOH gives the
    centre's phi and gamma1 + gamma2), or None where there is none (a centre with phi <= 0 or gamma <= 0)."""
    s = spec.sources

    def mid(name):
        return (s.smallest(name) + s.largest(name)) / 2

    if spec.form == "continuous":
        return (mid("a"), mid("b")) if mid("b") > 0 else None
    phi, gamma = mid("phi"), mid("gamma1") + mid("gamma2")
    if phi <= 0 or gamma <= 0:
        return None
    a = math.log(phi) / spec.T
    return a, gamma / _gamma(a, 1.0, spec.T)


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def _theta0_scale(spec) -> StudyWarning | None:
    theta0 = spec.theta0
    p_lo, p_hi = int(spec.sources.smallest("p")), int(spec.sources.largest("p"))
    if theta0 is None:
        psi_lo, psi_hi = PAPER_THETA0_PSI * (p_lo + 2), PAPER_THETA0_PSI * (p_hi + 2)
        ps = f"p = {p_lo}" if p_lo == p_hi else f"p = {p_lo} to {p_hi}"
        values = _fmt(psi_lo) if p_lo == p_hi else f"{_fmt(psi_lo)} to {_fmt(psi_hi)}"
        what = f"the paper's theta_hat_0 fits its own example's scale: its psi entries sum to 0.4 (p + 2) = {values}"
        what += f" ({ps})"
    elif isinstance(theta0, NominalTheta0):
        psi_lo = psi_hi = theta0.gamma
        what = f"regulator.theta0's nominal model (a = {theta0.a:g}, b = {theta0.b:g}) puts gamma1 + gamma2 = "
        what += f"{_fmt(theta0.gamma)} in its psi entries"
    else:
        psi_lo = psi_hi = float(sum(theta0[1:]))
        what = f"regulator.theta0's psi entries sum to {_fmt(psi_lo)}"
    g_lo, g_hi = _gamma_range(spec)
    too_big = g_lo > 0 and psi_hi > SCALE_RATIO * g_lo
    too_small = g_hi > 0 and psi_lo * SCALE_RATIO < g_hi
    if not (too_big or too_small):
        return None
    about = " (about b T)" if spec.form == "continuous" else ""
    message = f"{what}, while this box's gamma1 + gamma2{about} is in [{_fmt(g_lo)}, {_fmt(g_hi)}]"
    ratio = max(psi_hi / g_lo if g_lo > 0 else 0.0, g_hi / psi_lo if psi_lo > 0 else math.inf)
    message += f", up to {ratio:.3g}x away (more than {SCALE_RATIO:g}x)"
    centre = _centre(spec)
    if centre is not None:
        a, b = centre
        message += f"; consider regulator.theta0 = {{ nominal = {{ a = {a:.4g}, b = {b:.4g} }} }} (the box's centre)"
    return StudyWarning("theta0_scale", message)


def _theta0_phi(spec, project_theta0: bool) -> StudyWarning | None:
    theta0 = spec.theta0
    if theta0 is None:
        phi0, name = PAPER_THETA0_PHI, "the paper's phi_hat_0"
    else:
        phi0 = theta0.phi if isinstance(theta0, NominalTheta0) else float(theta0[0])
        name = "regulator.theta0's phi_hat_0"
    lo, hi = spec.sources.smallest("phi_min"), spec.sources.largest("phi_min")
    if not hi > phi0:
        return None
    where = f"phi_min = {hi:g}" if lo == hi else f"phi_min up to {hi:g}"
    if not project_theta0:
        return StudyWarning(
            "theta0_phi",
            f"{name} = {phi0:g} is outside L (19)'s set for {where}: with project_theta0 = false the regulator "
            "starts from it as (17) writes it and L acts only from k = k0 + 1, so until then the estimate is outside "
            "the set Lemma 1 assumes",
        )
    if theta0 is not None:
        return StudyWarning(
            "theta0_phi",
            f"{name} = {phi0:g} is below {where} (Assumption 2 says phi >= phi_min): L (19) lifts it to phi_min at "
            "k = 0 (project_theta0 = true), so the run does not start from the estimate given",
        )
    if lo != hi:
        return StudyWarning(
            "theta0_phi",
            f"phi_min varies over [{lo:g}, {hi:g}] and L (19) lifts {name} = {phi0:g} to each draw's phi_min above "
            "it at k = 0 (project_theta0 = true): an effect of phi_min includes that of the start",
        )
    return None


def study_warnings(spec) -> list[StudyWarning]:
    """The warnings the spec alone gives (module docstring), in a fixed order; empty for the default study.

    The theta0 rules read the spec's own controller and options and each variant's: ``theta0_scale`` where
    the paper's regulator runs (``fixed_delay_rls`` uses three entries of theta0 only), ``theta0_phi`` where
    any estimating controller runs, once per ``project_theta0`` value. The p range is the spec's.
    """
    scenarios = [spec.scenario, *(v.scenario for v in spec.parsed_variants)]
    warnings = []
    if any(s.controller == "paper" for s in scenarios):
        scale = _theta0_scale(spec)
        if scale is not None:
            warnings.append(scale)
    # The controllers that start from theta0 through L or its guard are those with project_theta0.
    starts = [s for s in scenarios if "project_theta0" in s.control.regulator_options]
    projects = sorted({s.options.project_theta0 for s in starts}, reverse=True)
    for project in projects:
        phi = _theta0_phi(spec, project)
        if phi is not None:
            warnings.append(phi)
    if spec.scenario.disturbance and spec.settle_abs is None:
        warnings.append(
            StudyWarning(
                "disturbance_band",
                f"a disturbance with the relative settling band settle_tol = {spec.settle_tol:g} |x0|: a disturbed "
                "plant settles into a band the disturbance sets, not to 0, so draws may read not_settled however "
                "well they regulate; give [metrics] settle_abs (compare the residual_x column) to settle them into "
                "a band",
            )
        )
    return warnings


def results_warnings(results) -> list[StudyWarning]:
    """The warnings a sweep's results give: ``horizon`` where more than ``NOT_SETTLED_RATE`` of the rows are
    not settled by ``n_steps`` yet not growing (``growing`` column; every not-settled row without it), or the
    slowest converged row settled at or after ``LATE_SETTLING_FRACTION`` of ``n_steps``. Both say a longer
    horizon may change the converged rate."""
    n_steps = results.spec.get("n_steps")
    outcome = np.asarray(results.columns["outcome"])
    if n_steps is None or outcome.size == 0:
        return []
    reasons = []
    waiting = outcome == _NOT_SETTLED
    if "growing" in results.columns:
        waiting &= ~np.asarray(results.columns["growing"], dtype=bool)
    k = int(np.count_nonzero(waiting))
    if k > NOT_SETTLED_RATE * outcome.size:
        reasons.append(
            f"{k} of {outcome.size} draws ({100 * k / outcome.size:.2g}%) are finite, within bounds and not growing "
            "but not settled by the horizon"
        )
    settle = np.asarray(results.columns["settle_step"])[outcome == _CONVERGED]
    if settle.size and settle.max() >= LATE_SETTLING_FRACTION * n_steps:
        last = 100 * (1 - LATE_SETTLING_FRACTION)
        reasons.append(f"the slowest draw settled at step {int(settle.max())}, in the last {last:.0f}% of the run")
    if not reasons:
        return []
    return [StudyWarning("horizon", f"the horizon n_steps = {n_steps} may be too short: {'; '.join(reasons)}")]


def sobol_warnings(n_runs: int, failure_mean: float) -> list[StudyWarning]:
    """``sobol_failures`` where the rarer of failed and converged runs is fewer than ``MIN_SOBOL_CLASS`` but not
    zero (an output that is the same at every run has no indices: the table says so)."""
    failures = round(failure_mean * n_runs)
    rarer, name = min((failures, "failures"), (n_runs - failures, "converged runs"))
    if rarer == 0 or rarer >= MIN_SOBOL_CLASS:
        return []
    return [
        StudyWarning(
            "sobol_failures",
            f"the failure indices rest on {rarer} {name} of {n_runs} runs (fewer than {MIN_SOBOL_CLASS}): read them "
            "as noise; a larger --n or a box with more failures gives indices that mean something",
        )
    ]
