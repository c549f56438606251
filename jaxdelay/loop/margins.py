"""Stability margins of the closed loop with the regulator's estimate frozen: a linear system, read exactly from
its characteristic polynomial.

With ``theta_hat = [phi_hat, psi_hat_0 .. psi_hat_{p+1}]`` held fixed, the regulator is the linear law (15)
``u_k = -phi_hat eta_hat_k / beta_hat_0`` on the substituted state (9) ``eta_hat_k = x_k + sum_{i=1}^{p+1}
beta_hat_i u_{k-i}``, with ``beta_hat`` from ``theta_hat`` by (13), and the plant is (5) ``x_{k+1} = phi x_k +
gamma1 u_{k-d} + gamma2 u_{k-d-1}``. In the backward shift ``q = z^-1``, (15) reads ``B(q) u = -phi_hat x`` with
``B(q) = beta_hat_0 + phi_hat sum_i beta_hat_i q^i`` and (5) reads ``(1 - phi q) x = q^{d+1} (gamma1 + gamma2 q) u``,
so the loop's characteristic polynomial is

    A(q) + kappa q^D C(q),   A(q) = (1 - phi q) B(q),   C(q) = phi_hat q^{d+1} (gamma1 + gamma2 q),

at the nominal loop ``kappa = 1`` (the true input gains) and ``D = 0`` (the true delay). Its roots in ``z`` are
the loop's poles (and a pole at 0 for each power of ``q`` it lacks); the loop is stable when every one is
inside the unit circle.

* ``spectral_radius``: the largest pole magnitude of the nominal loop. Once the estimate has settled, ``|x|``
  falls by about ``-log10(spectral_radius)`` decades per step: the asymptotic rate that ``decay_rate`` measures
  late in a run.
* ``gain_margin_upper`` / ``gain_margin_lower``: the factors ``kappa`` on both true input gains
  (``gamma1``, ``gamma2`` together) nearest above and below 1 at which a pole reaches the unit circle: the loop
  is stable for every ``kappa`` strictly between them. They are found exactly: on ``|z| = 1``, ``kappa =
  -A / C`` is real where ``A(z) C(1/z) - A(1/z) C(z)`` vanishes, a polynomial whose unit-circle roots give every
  candidate, each kept only where the loop at that ``kappa`` has its largest pole on the circle. ``inf``: no
  gain above 1 destabilises; ``0``: none below 1 does (the loop is stable down to no input at all, possible
  only for a stable plant, ``|phi| < 1``, and a stable regulator).
* ``delay_margin``: how many extra whole steps of input delay (``D = 1, 2, ...``, the same gains) the loop
  tolerates: the largest ``D`` such that the loops with ``0 .. D`` extra steps are all stable, checked one by one
  up to ``max_extra_delay`` (a value of ``max_extra_delay`` means at least that many).

Where the nominal loop is not stable the margins are not defined: NaN gains and a delay margin of -1.
Plain numpy: run it after a sweep or a simulation on the final estimate (``Trajectory.theta_hat[-1]``).
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import numpy as np

__all__ = ["FrozenLoopMargins", "characteristic_polynomial", "frozen_loop_margins", "regulator_betas"]

#: A candidate gain margin is kept where the loop at that gain has its largest pole within this of the circle.
_ON_CIRCLE = 1e-6


class FrozenLoopMargins(NamedTuple):
    """The margins of one frozen loop, or arrays of them (module docstring)."""

    spectral_radius: object
    stable: object
    gain_margin_upper: object
    gain_margin_lower: object
    delay_margin: object


def regulator_betas(theta_hat) -> np.ndarray:
    """``beta_hat_0 .. beta_hat_{p+1}`` from ``theta_hat`` by (13), through the recurrence that inverts (12):
    ``beta_{p+1} = psi_{p+1} / phi``, ``beta_i = (psi_i + beta_{i+1}) / phi``, ``beta_0 = psi_0 + beta_1``."""
    theta = np.asarray(theta_hat, np.float64)
    phi, psi = theta[0], theta[1:]
    beta = np.zeros(psi.size)
    beta[-1] = psi[-1] / phi
    for i in range(psi.size - 2, 0, -1):
        beta[i] = (psi[i] + beta[i + 1]) / phi
    beta[0] = psi[0] + beta[1]
    return beta


def characteristic_polynomial(phi, gamma1, gamma2, d, theta_hat, *, gain=1.0, extra_delay=0) -> np.ndarray:
    """The coefficients of ``A(q) + gain q^extra_delay C(q)`` (module docstring) in ascending powers of ``q``,
    which are the descending powers of ``z`` (``numpy.roots`` takes them so): one frozen loop, checked inputs."""
    phi, gamma1, gamma2, d, theta, gain, extra_delay = _check(phi, gamma1, gamma2, d, theta_hat, gain, extra_delay)
    A, C = _parts(phi, gamma1, gamma2, d, theta)
    return _combine(A, C, gain, extra_delay)


def _parts(phi, gamma1, gamma2, d, theta):
    """``A(q)`` and ``C(q)`` in ascending powers of ``q``."""
    beta = regulator_betas(theta)
    phi_hat = theta[0]
    B = np.concatenate([[beta[0]], phi_hat * beta[1:]])  # (15) with (9): beta_0 u_k + phi_hat sum beta_i u_{k-i}
    A = np.convolve([1.0, -phi], B)  # (5): (1 - phi q) x_{k+1} ...
    C = np.zeros(d + 3)
    C[d + 1], C[d + 2] = phi_hat * gamma1, phi_hat * gamma2  # ... = q^{d+1} (gamma1 + gamma2 q) u, times phi_hat
    return A, C


def _combine(A, C, gain, extra_delay):
    n = max(A.size, C.size + extra_delay)
    out = np.zeros(n)
    out[: A.size] += A
    out[extra_delay : extra_delay + C.size] += gain * C
    return out


def _radius(coefficients) -> float:
    roots = np.roots(coefficients)  # strips the leading zeros of q^k's powers: poles at 0
    return float(np.max(np.abs(roots))) if roots.size else 0.0


def _gain_candidates(A, C) -> np.ndarray:
    """Every real ``kappa > 0`` at which ``A + kappa C`` can have a pole on the unit circle, sorted (unchecked:
    ``_first_crossing`` checks them)."""
    n = max(A.size, C.size)
    a, c = np.pad(A, (0, n - A.size)), np.pad(C, (0, n - C.size))  # descending powers of z, degree n - 1
    # On |z| = 1, kappa = -a(z) / c(z) is real where a(z) c(1/z) - a(1/z) c(z) = 0; times z^(n-1) a polynomial.
    R = np.polysub(np.polymul(a, c[::-1]), np.polymul(a[::-1], c))
    if not np.any(R):
        return np.zeros(0)
    found = []
    for z in np.roots(R):
        if abs(abs(z) - 1.0) > 1e-5:
            continue
        z = z / abs(z)
        denominator = np.polyval(c, z)
        if denominator == 0:
            continue
        kappa = -np.polyval(a, z) / denominator
        if kappa.real > 0 and abs(kappa.imag) <= 1e-6 * abs(kappa):
            found.append(kappa.real)
    return np.unique(np.asarray(found, np.float64))


def _first_crossing(A, C, candidates):
    """The first of ``candidates`` (in their order) at which the loop's largest pole is on the unit circle."""
    for kappa in candidates:
        if abs(_radius(_combine(A, C, kappa, 0)) - 1.0) <= _ON_CIRCLE:
            return float(kappa)
    return None


def _one(phi, gamma1, gamma2, d, theta, max_extra_delay):
    A, C = _parts(phi, gamma1, gamma2, d, theta)
    radius = _radius(_combine(A, C, 1.0, 0))
    if not radius < 1.0:
        return radius, False, np.nan, np.nan, -1
    kappas = _gain_candidates(A, C)
    upper = _first_crossing(A, C, kappas[kappas > 1.0])  # nearest above 1 first
    lower = _first_crossing(A, C, kappas[kappas < 1.0][::-1])  # nearest below 1 first
    upper, lower = np.inf if upper is None else upper, 0.0 if lower is None else lower
    margin = 0
    while margin < max_extra_delay and _radius(_combine(A, C, 1.0, margin + 1)) < 1.0:
        margin += 1
    return radius, True, upper, lower, margin


def frozen_loop_margins(phi, gamma1, gamma2, d, theta_hat, *, max_extra_delay: int = 50) -> FrozenLoopMargins:
    """The spectral radius, gain margins and delay margin of the loop with ``theta_hat`` frozen (module
    docstring), for one draw or a batch.

    Args:
        phi, gamma1, gamma2, d: the plant (5): scalars, or arrays of shape ``(B,)`` (``d`` whole numbers >= 0).
        theta_hat: the frozen estimate ``[phi_hat, psi_hat_0 .. psi_hat_{p+1}]`` of shape ``(p + 3,)`` or
            ``(B, n)``; entries past a draw's own ``p + 1`` may be zero padding (``Trajectory.theta_hat[-1]``
            of a batch), which changes nothing. ``phi_hat`` must be > 0 (as L (19) keeps it) and
            ``beta_hat_0`` (13) non-zero, or (15) is not defined.
        max_extra_delay: the most extra steps of delay checked (>= 0).

    Returns:
        ``FrozenLoopMargins`` of floats (``delay_margin`` and ``stable`` an int and a bool) for one draw, of
        arrays of shape ``(B,)`` for a batch.
    """
    if isinstance(max_extra_delay, bool) or not isinstance(max_extra_delay, numbers.Integral) or max_extra_delay < 0:
        raise ValueError(f"max_extra_delay must be a whole number >= 0, got {max_extra_delay!r}")
    theta = np.asarray(theta_hat, dtype=np.float64) if _is_numeric(theta_hat) else None
    if theta is None or theta.ndim not in (1, 2):
        raise ValueError(f"theta_hat must be a vector of p + 3 numbers or a (B, n) array, got {theta_hat!r}")
    single = theta.ndim == 1
    theta = np.atleast_2d(theta)
    batch = theta.shape[0]
    fields = {}
    for name, value in (("phi", phi), ("gamma1", gamma1), ("gamma2", gamma2), ("d", d)):
        arr = np.asarray(value) if _is_numeric(value) else None
        if arr is None or arr.ndim > 1 or (arr.ndim == 1 and arr.size != batch) or (single and arr.ndim == 1):
            raise ValueError(f"{name} must be a number or an array of one per row of theta_hat, got {value!r}")
        fields[name] = np.broadcast_to(arr, (batch,))
    rows = [
        _one(
            *_check(fields["phi"][b], fields["gamma1"][b], fields["gamma2"][b], fields["d"][b], theta[b], 1.0, 0)[:5],
            int(max_extra_delay),
        )
        for b in range(batch)
    ]
    columns = [np.array(col) for col in zip(*rows, strict=True)]
    columns[1], columns[4] = columns[1].astype(bool), columns[4].astype(np.int64)
    if single:
        return FrozenLoopMargins(*(col[0].item() for col in columns))
    return FrozenLoopMargins(*columns)


def _is_numeric(value) -> bool:
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        return False
    return arr.dtype != np.bool_ and np.issubdtype(arr.dtype, np.number)


def _check(phi, gamma1, gamma2, d, theta_hat, gain, extra_delay):
    """The inputs of one frozen loop as floats / ints; a ``ValueError`` naming the field otherwise."""
    values = {}
    for name, value in (("phi", phi), ("gamma1", gamma1), ("gamma2", gamma2), ("gain", gain)):
        if not _is_numeric(value) or np.ndim(value) != 0 or not np.isfinite(float(value)):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
        values[name] = float(value)
    for name, value in (("d", d), ("extra_delay", extra_delay)):
        if not _is_numeric(value) or np.ndim(value) != 0 or not np.isfinite(float(value)):
            raise ValueError(f"{name} must be a whole number >= 0, got {value!r}")
        if float(value) != int(value) or int(value) < 0:
            raise ValueError(f"{name} must be a whole number >= 0, got {value!r}")
        values[name] = int(value)
    theta = np.asarray(theta_hat, np.float64) if _is_numeric(theta_hat) else None
    if theta is None or theta.ndim != 1 or theta.size < 3 or not np.all(np.isfinite(theta)):
        raise ValueError(f"theta_hat must be a vector of p + 3 >= 3 finite numbers, got {theta_hat!r}")
    if not theta[0] > 0:
        raise ValueError(f"theta_hat[0] (phi_hat) must be > 0, as L (19) keeps it, got {theta[0]!r}")
    theta = np.trim_zeros(theta, "b") if np.any(theta[1:]) else theta  # zero padding past p + 1 changes nothing
    if theta.size < 3:
        theta = np.pad(theta, (0, 3 - theta.size))
    if regulator_betas(theta)[0] == 0:
        raise ValueError("theta_hat gives beta_hat_0 = 0 (13): the control law (15) divides by it")
    v = values
    return v["phi"], v["gamma1"], v["gamma2"], v["d"], theta, v["gain"], v["extra_delay"]
