"""Past the divergence bound: continue a run without float64's exponent limit, and say whether it grows.

A sweep calls a draw diverged when ``|x|`` passes 1e12 (``metrics.divergence_bound``). That is a practical
failure; Theorem 1 is asymptotic, so only a run that grows without bound refutes it. In float64 a run that
goes on past 1e12 overflows (``x^2`` in ``zeta' P zeta`` passes 1.8e308 near ``|x| = 1e154``) whether or not the
exact loop would come back. This module continues the paper's closed loop where float64 cannot.

**The scaling that is exact.** The loop (5), (6), (8), (9), (15), (17), (18), L (19), (21), (22) is homogeneous
in the signals and the covariance together: with ``x, u, zeta, eta -> c x, c u, c zeta, c eta`` and ``P -> P /
c^2``, ``zeta' P zeta`` is unchanged, so (18) maps ``P_k`` to ``P_k / c^2``; the gain ``P_k zeta`` scales as
``1 / c`` and the update ``P_k zeta eta`` of (17) is unchanged, so ``theta_hat``, ``beta_hat`` (13) and what L
does are the same; (15) and (5) are linear. Scaling x alone would not be exact: the regulator is not scale
invariant (``P0 x0^2`` sets the first steps, analyses section 3 C). With ``c`` a power of two every product
by ``c`` is exact, so the rescaled run is, bit for bit, the unscaled one in a floating point with the same
mantissa and an unbounded exponent, for as long as no entry of the scaled ``P`` leaves the format's range.
That can happen: a direction the regressor no longer excites keeps its ``P`` entry while the scale grows,
so its scaled entry grows as ``c^2``. ``numpy.longdouble`` (x87 extended on x86-64: 64-bit mantissa,
exponent to about 1e4932) leaves room for ``c`` up to about 1e2400 of such growth, float64 for 1e154.

**The rounding check.** The same code runs on ``mpmath`` numbers (object arrays), at a given number of
decimal digits and with mpmath's unbounded exponent. Past the bound the run is very sensitive to rounding
(probably the covariance form (18): the directions the growing regressor no longer excites keep their ``P``
entries): float64 parts from the exact run within a few steps, and 30 digits within a few hundred.
``resolve`` climbs a precision ladder (50, 100, 200, 400 digits by default) until two successive precisions
agree, and says on how many steps.

**Growth.** ``classify`` reads the continued ``log10 |x_k|``: ``grows`` where the run has a sustained positive
growth rate over a long tail (the rule in ``classify``), ``returned`` where it is back within the settling
band for good, ``undecided`` otherwise. "Grows" is evidence over the steps run, not a proof of unbounded
growth; the classes and the rule are this package's, not the paper's.

Plain numpy (mpmath only for ``dtype="mpmath"``), no JAX; like ``jaxdelay.reference`` it uses only the
paper's regulator: the paper's L and the covariance form of (18).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["GROWTH_CLASSES", "agreed_steps", "classify", "continue_runs", "resolve"]

#: ``classify``'s classes.
GROWTH_CLASSES = ("grows", "returned", "undecided")
#: Rescale down when the largest signal magnitude passes 2^_HIGH (well inside every format's range, so the
#: ``x^2`` terms of (18) never come near its end), and back up only while the run is scaled down: scaling a
#: converging run up would push its scaled ``P``, which does not shrink with x, out of range without need.
_HIGH = 64


def _two(dtype):
    """``m -> 2^m`` in ``dtype`` (numpy float64 / longdouble, or mpmath): exact."""
    if dtype == "mpmath":
        import mpmath

        return lambda m: mpmath.ldexp(1, m)
    kind = np.dtype(dtype)
    return lambda m: np.ldexp(kind.type(1), m)


def _to(dtype, values):
    """``values`` (floats) as an array of ``dtype``; mpmath numbers from the floats' exact values."""
    if dtype == "mpmath":
        import mpmath

        return np.vectorize(mpmath.mpf, otypes=[object])(np.asarray(values, np.float64))
    return np.asarray(values, np.float64).astype(dtype)


def _log10_abs(values, dtype) -> np.ndarray:
    """``log10 |v|`` as float64 (``-inf`` at 0, NaN where v is not finite)."""
    if dtype == "mpmath":
        import mpmath

        return np.array(
            [
                float(mpmath.log10(abs(v))) if mpmath.isfinite(v) and v != 0 else (-np.inf if v == 0 else np.nan)
                for v in values
            ]
        )
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.log10(np.abs(values)).astype(np.float64)
    return np.where(np.isfinite(values), out, np.nan)


def _L(theta, phi_min, gamma_min):
    """L of (19), (21), (22) on a batch ``(B, p + 3)``."""
    phi = np.where(theta[:, 0] <= phi_min, phi_min, theta[:, 0])  # (19)
    psi = theta[:, 1:]
    none_positive = np.all(psi <= 0, axis=1, keepdims=True)
    reset = np.ones_like(psi) * (gamma_min / psi.shape[1])  # (22)
    psi = np.where(none_positive, reset, np.where(psi <= 0, psi * 0, psi))  # (21)
    return np.concatenate([phi[:, None], psi], axis=1)


def _betas(theta):
    """beta_hat_0 .. beta_hat_{p+1} of (13), by solving (12) backwards: ``beta_{p+1} = psi_{p+1} / phi``,
    ``beta_i = (psi_i + beta_{i+1}) / phi`` for ``1 <= i <= p``, ``beta_0 = psi_0 + beta_1``."""
    phi, psi = theta[:, 0], theta[:, 1:]
    top = psi.shape[1] - 1
    beta = [None] * (top + 1)
    beta[top] = psi[:, top] / phi
    for i in range(top - 1, 0, -1):
        beta[i] = (psi[:, i] + beta[i + 1]) / phi
    beta[0] = psi[:, 0] + beta[1] if top >= 1 else psi[:, 0]
    return np.stack(beta, axis=1)


def continue_runs(
    phi,
    gamma1,
    gamma2,
    d,
    p: int,
    x0,
    n_steps: int,
    *,
    phi_min: float,
    gamma_min: float,
    P0=5.0,
    project_theta0: bool = True,
    dtype="float64",
    digits: int = 50,
    rescale: bool = True,
) -> dict:
    """Run a batch of draws with one bound ``p`` for ``n_steps`` steps, rescaled (module docstring).

    The draws' ``phi, gamma1, gamma2, d, x0`` and ``P0`` (each a number or one per draw) as in
    ``jaxdelay.reference.simulate``, with the paper's ``theta0 = [0.1, 0.4, ..., 0.4]`` and ``k0 = 0``;
    ``dtype``: ``"float64"``, ``"longdouble"`` or ``"mpmath"`` (at ``digits`` decimal digits); ``rescale=False``
    runs the plain loop (for the test that rescaling changes no bit).

    Returns ``log10_abs_x`` (float64, ``(B, n_steps)``: ``log10 |x_k|`` of the unscaled run, NaN from the first
    step at which a value of the scaled run is not finite), ``x`` (``(B, n_steps)``, of ``dtype``: the scaled
    ``x_k``) and ``bits`` (``(B, n_steps)``: the scale exponent at step k, so that ``x_k = x * 2^bits``).
    """
    arrays = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(v, np.float64)) for v in (phi, gamma1, gamma2, x0, P0)), np.atleast_1d(d)
    )
    phi_, g1_, g2_, x0_, P0_, d_ = arrays
    B, n = phi_.size, p + 3
    d_ = d_.astype(np.int64)
    if dtype == "mpmath":
        import mpmath

        mpmath.mp.dps = digits
    two = _two(dtype)
    phi_t, g1, g2 = _to(dtype, phi_), _to(dtype, g1_), _to(dtype, g2_)
    phi_min_t, gamma_min_t = _to(dtype, phi_min)[()], _to(dtype, gamma_min)[()]
    depth = max(p + 2, int(d_.max()) + 2)  # u_{k-1} .. u_{k-depth}: what (8), (9), (6) and (5) read
    u_hist = _to(dtype, np.zeros((B, depth)))  # u_hist[:, i - 1] = u_{k-i}, scaled
    x = _to(dtype, x0_)
    P = _to(dtype, P0_[:, None, None] * np.eye(n))
    theta = _to(dtype, np.tile(np.r_[0.1, np.full(p + 2, 0.4)], (B, 1)))
    if project_theta0:
        theta = _L(theta, phi_min_t, gamma_min_t)
    beta = _betas(theta)
    zeta_prev = _to(dtype, np.zeros((B, n)))
    bits = np.zeros(B, np.int64)  # the scale: true signal = scaled signal * 2^bits, true P = P * 2^-2bits
    rows = np.arange(B)
    log_x = np.full((B, n_steps), np.nan)
    scaled_x, bits_at = np.empty((B, n_steps), dtype=x.dtype), np.zeros((B, n_steps), np.int64)
    alive = np.ones(B, bool)
    for k in range(n_steps):
        log_x[:, k] = np.where(alive, _log10_abs(x, dtype) + bits * math.log10(2.0), np.nan)
        scaled_x[:, k], bits_at[:, k] = x, bits
        past = u_hist[:, : p + 1]  # u_{k-1} .. u_{k-p-1}
        eta = x + np.sum(beta[:, 1:] * past, axis=1)  # (8) with beta_hat_{k-1}
        if k > 0:
            Pz = (P @ zeta_prev[:, :, None])[:, :, 0]
            denominator = 1 + np.sum(zeta_prev * Pz, axis=1)
            P = P - Pz[:, :, None] * Pz[:, None, :] / denominator[:, None, None]  # (18)
            gain = (P @ zeta_prev[:, :, None])[:, :, 0]
            theta = _L(theta + gain * eta[:, None], phi_min_t, gamma_min_t)  # (17) through L
            beta = _betas(theta)
        eta_hat = x + np.sum(beta[:, 1:] * past, axis=1)  # (9)
        u = -theta[:, 0] * eta_hat / beta[:, 0]  # (15)
        u_hist = np.concatenate([u[:, None], u_hist[:, :-1]], axis=1)  # now u_hist[:, i] = u_{k-i}
        zeta_prev = np.concatenate([x[:, None], u_hist[:, : p + 2]], axis=1)  # zeta_k (6)
        x = phi_t * x + g1 * u_hist[rows, d_] + g2 * u_hist[rows, d_ + 1]  # plant (5)
        if dtype == "mpmath":
            import mpmath

            values = np.c_[x, u_hist, theta, P.reshape(B, -1)]
            ok = np.array([all(mpmath.isfinite(v) for v in row) for row in values])
        else:
            ok = np.isfinite(x) & np.isfinite(u_hist).all(1) & np.isfinite(P).all((1, 2)) & np.isfinite(theta).all(1)
        alive &= ok
        if rescale:
            x, u_hist, zeta_prev, P, bits = _rescale(x, u_hist, zeta_prev, P, bits, alive, dtype, two)
    return {"log10_abs_x": log_x, "x": scaled_x, "bits": bits_at}


def _rescale(x, u_hist, zeta_prev, P, bits, alive, dtype, two):
    """Scale each live draw by a power of two ``2^-m`` (signals) and ``2^2m`` (P) where its largest signal
    passes ``2^_HIGH`` (m > 0), or falls below 1 while it is scaled down (m < 0, never past the unscaled run)."""
    size = np.max(np.abs(np.c_[x, u_hist]), axis=1)
    for b in np.flatnonzero(alive):
        m = int(math.frexp(float(size[b]))[1]) if size[b] != 0 else 0
        if not (m > _HIGH or (bits[b] > 0 and m < 0)):
            continue
        m = max(m, -int(bits[b]))
        down, up = two(-m), two(2 * m)
        x[b], u_hist[b], zeta_prev[b], P[b] = x[b] * down, u_hist[b] * down, zeta_prev[b] * down, P[b] * up
        bits[b] += m
    return x, u_hist, zeta_prev, P, bits


def classify(
    log10_abs_x,
    settle_level: float,
    *,
    bound_level: float = 12.0,
    windows: int = 4,
    min_back: int = 50,
    min_steps: int = 400,
) -> tuple[str, float]:
    """``(class, rate)`` of one run from its ``log10 |x_k|`` over the steps it is known on (``resolve``'s agreed
    steps); the rule is this package's.

    ``rate``: the least-squares slope of ``log10 |x_k|`` over the second half of the steps, in decades per
    step (positive: growing). ``returned``: ``log10 |x_k| <= settle_level`` (``log10`` of the settling
    threshold) on each of the last ``max(min_back, 10 %)`` steps or more, falling over them. ``grows``: the
    second half cut into ``windows`` equal windows, every window's slope is positive and its lowest decile is
    above the previous window's highest decile (the run does not fall back to where it was; a dip of |x| at a
    zero crossing, a step or two, does not count), the last window's lowest decile is past the divergence
    bound (``bound_level``), on at least ``min_steps`` steps: a region-A run of
    ``analyses/divergence_evidence.py`` (draw 6) passed the bound at step 14, rose to 1e216 at step 286 and was
    back within the settling band from step 374.
    ``undecided``: neither, or fewer than ``4 windows`` steps.
    """
    y = np.asarray(log10_abs_x, np.float64)
    if y.size < 4 * windows or not np.all(np.isfinite(y) | (y == -np.inf)):
        return "undecided", 0.0
    if np.isinf(y).any():  # an exact 0 (x stays 0 after it): the smallest value seen stands in for the slopes
        y = np.where(np.isinf(y), np.min(y[np.isfinite(y)], initial=settle_level), y)
    tail = y[y.size // 2 :]
    rate = _slope(tail)
    back = max(min_back, y.size // 10)
    if y.size > back and np.all(y[-back:] <= settle_level) and _slope(y[-back:]) < 0:
        return "returned", rate
    parts = np.array_split(tail, windows)
    rising = all(_slope(w) > 0 for w in parts)
    low, high = [np.quantile(w, 0.1) for w in parts], [np.quantile(w, 0.9) for w in parts]
    separated = all(lo > hi for lo, hi in zip(low[1:], high[:-1], strict=True))
    if rising and separated and low[-1] > bound_level and y.size >= min_steps:
        return "grows", rate
    return "undecided", rate


def _slope(y) -> float:
    k = np.arange(y.size, dtype=np.float64)
    return float(np.polyfit(k, y, 1)[0]) if y.size >= 2 else 0.0


def agreed_steps(a, b, tolerance: float) -> int:
    """How many leading steps two continuations of one draw (``log10 |x_k|`` each) agree on: the first step at
    which they differ by more than ``tolerance`` decades, or one is not finite and the other is (their
    length where none)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    same = (a == b) | (np.abs(a - b) <= tolerance)  # equal infinities (an exact 0 in both) agree
    return int(np.argmin(same)) if not same.all() else a.size


def resolve(
    phi,
    gamma1,
    gamma2,
    d: int,
    p: int,
    x0: float,
    n_steps: int,
    *,
    phi_min: float,
    gamma_min: float,
    P0: float = 5.0,
    project_theta0: bool = True,
    digits=(50, 100, 200, 400),
    tolerance: float = 0.01,
) -> dict:
    """One draw's exact run, by a precision ladder: ``continue_runs`` in mpmath at ``digits[0]``, then at each
    next entry, until two successive runs agree (``agreed_steps``, within ``tolerance`` decades) on every one
    of the ``n_steps`` steps or the ladder ends. Where they agree, rounding at the lower precision did not
    change ``log10 |x|`` by ``tolerance``, so neither did it at the higher: those steps are the exact loop's
    to that tolerance.

    Returns ``log10_abs_x`` (the last run's), ``digits`` (its precision), ``checked_against`` (the run before)
    and ``agreed_steps``.
    """
    kwargs = dict(phi_min=phi_min, gamma_min=gamma_min, P0=P0, project_theta0=project_theta0, dtype="mpmath")
    args = (phi, gamma1, gamma2, d, p, x0, n_steps)
    previous = continue_runs(*args, digits=digits[0], **kwargs)["log10_abs_x"][0]
    for lower, higher in zip(digits, digits[1:], strict=False):
        current = continue_runs(*args, digits=higher, **kwargs)["log10_abs_x"][0]
        agreed = agreed_steps(previous, current, tolerance)
        checked_against = lower
        if agreed == n_steps:
            break
        previous = current
    return {"log10_abs_x": current, "digits": higher, "checked_against": checked_against, "agreed_steps": agreed}
