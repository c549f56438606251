"""Scalar summaries of closed-loop runs: settling step, peak and final magnitude.

Plain numpy, no JAX: these are the reference definitions. A JAX sweep engine that accumulates the
same quantities inside a ``lax.scan`` is meant to be tested against them, so every rule below is
exact and stated in terms a running accumulator can reproduce.

Conventions shared by every function:

* The **last axis is the step** ``k = 0 .. n-1``; any leading axes (draws, cases, grids) are kept, so
  ``x`` of shape ``(B, n)`` gives results of shape ``(B,)`` and a single run of shape ``(n,)`` gives a
  0-d numpy scalar.
* A **non-finite sample** (NaN, +inf, -inf) is the worst possible value: it violates every settling
  threshold and its magnitude counts as ``+inf``.
* ``x`` must have at least one axis and at least one step; anything else raises ``ValueError``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "AFTER_BOUND",
    "DECADES",
    "OUTCOMES",
    "after_bound",
    "final_abs",
    "peak_abs",
    "settle_step",
    "settle_threshold",
]

#: A draw's outcome class; the ``outcome`` column of a sweep holds the index into this tuple.
#: ``converged``: settled by the horizon (``settle_step >= 0``) and never diverged. ``not_settled``: finite
#: and within the divergence bound throughout, but not settled by the horizon. ``diverged``: ``|x|`` passed
#: the divergence bound. ``non_finite``: a NaN or infinity appeared in x, u or theta_hat first.
OUTCOMES = ("converged", "not_settled", "diverged", "non_finite")
#: What a draw did after it passed the divergence bound (the ``after_bound`` column, ``after_bound`` below):
#: ``within_bound``: it never did (outcome converged or not_settled). ``returned``: it passed the bound,
#: stayed finite and was back within the settling band for good before the horizon ("exceeded the bound,
#: then converged"). ``overflowed``: x, u or theta_hat
#: became NaN or infinite in float64 at some step. ``unresolved``: finite throughout but outside the band at
#: the horizon. Neither of the last two says whether the exact loop grows without bound:
#: ``jaxdelay.loop.divergence`` decides that on a continuation without float64's exponent limit.
AFTER_BOUND = ("within_bound", "returned", "overflowed", "unresolved")
#: The decade crossings of a sweep (``jaxdelay.loop.accumulate``): column ``decade{n}_step`` is
#: ``settle_step(x, 10.0**-n)`` for each ``n`` here, and the transient rate is over the first and the last.
DECADES = (1, 2, 3, 6)


def _as_runs(name: str, x) -> np.ndarray:
    """``x`` as a float64 array with a non-empty last (step) axis."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be an array of real numbers, got {type(x).__name__}") from err
    if arr.ndim == 0:
        raise ValueError(f"{name} must have a step axis (its last axis), got a scalar")
    if arr.shape[-1] == 0:
        raise ValueError(f"{name} must have at least one step, got shape {arr.shape}")
    return arr


def _magnitude(arr: np.ndarray) -> np.ndarray:
    """``|arr|`` with every non-finite entry (NaN included) mapped to ``+inf``."""
    return np.where(np.isfinite(arr), np.abs(arr), np.inf)


def _check_tol(tol) -> float:
    try:
        value = float(tol)
    except (TypeError, ValueError) as err:
        raise ValueError(f"tol must be a real number >= 0, got {tol!r}") from err
    if not (np.isfinite(value) and value >= 0.0):
        raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")
    return value


def settle_threshold(x, tol, absolute=None) -> np.ndarray:
    """The bound a run must stay within to count as settled: ``tol * |x_0|``, or ``tol`` if ``x_0 == 0``;
    with ``absolute``, that band (``|x| <= absolute``, a spec's ``settle_abs``) whatever ``x_0`` is.

    Args:
        x: runs, last axis = step.
        tol: relative tolerance, finite and ``>= 0`` (not read with ``absolute``).
        absolute: an absolute band, finite and ``> 0``, or None.

    Returns:
        float64 array of shape ``x.shape[:-1]``:

        * ``tol * |x_0|`` (computed as exactly that float64 product) when ``x_0`` is finite and non-zero;
        * ``tol`` itself when ``x_0 == 0`` (a relative bound would be 0, i.e. "exactly zero forever",
          which rounding alone defeats; the tolerance is then read as absolute);
        * NaN when ``x_0`` is not finite: no sample satisfies ``|x_j| <= NaN``, so such a run never
          settles.
    """
    arr = _as_runs("x", x)
    x0 = arr[..., 0]
    if absolute is not None:
        band = _check_tol(absolute)
        if band <= 0:
            raise ValueError(f"absolute must be a finite number > 0, got {absolute!r}")
        return np.where(np.isfinite(x0), band, np.nan)
    tol = _check_tol(tol)
    with np.errstate(invalid="ignore"):
        threshold = np.where(x0 == 0.0, tol, tol * np.abs(x0))
    return np.where(np.isfinite(x0), threshold, np.nan)


def settle_step(x, tol, absolute=None):
    """The first step from which the run stays within ``tol`` of zero, relative to ``|x_0|``.

    ``settle_step(x, tol)`` is the smallest ``k`` such that ``|x_j| <= settle_threshold(x, tol)`` for
    every ``j = k .. n-1`` (the whole recorded horizon), and ``-1`` when no such ``k`` exists, which is
    exactly when the last sample ``x_{n-1}`` violates the bound. The threshold is ``tol * |x_0|``, or the
    absolute ``tol`` when ``x_0 == 0`` (see ``settle_threshold``). Non-finite samples always violate,
    and a run with a non-finite ``x_0`` never settles.

    Equivalently, with ``last`` the index of the last violating sample (``-1`` if none):
    ``settle_step = last + 1`` if ``last < n - 1`` else ``-1``. A scan only needs to carry ``last``.

    Consequences worth knowing: the result can be ``0`` only if ``x_0`` itself is within the bound,
    which it always is when ``tol >= 1`` or ``x_0 == 0``; and a run that enters the band, leaves it and
    comes back is judged by its last excursion only.

    Args:
        x: runs, last axis = step, shape ``(..., n)`` with ``n >= 1``.
        tol: relative tolerance, a finite float ``>= 0``.
        absolute: an absolute band instead (``settle_threshold``), or None.

    Returns:
        int64, shape ``x.shape[:-1]`` (a numpy scalar for a single run).

    >>> int(settle_step([2.0, 1.0, 0.01, -0.001, 0.0], 0.01))
    2
    >>> int(settle_step([2.0, 0.0, 1.0], 0.01))
    -1
    """
    arr = _as_runs("x", x)
    threshold = settle_threshold(arr, tol, absolute)
    with np.errstate(invalid="ignore"):
        ok = _magnitude(arr) <= threshold[..., None]  # NaN threshold or inf magnitude -> False
    n = arr.shape[-1]
    # Trailing run of satisfied samples: logical-and accumulated from the end backwards.
    trailing = np.logical_and.accumulate(ok[..., ::-1], axis=-1).sum(axis=-1)
    result = np.where(trailing > 0, n - trailing, -1).astype(np.int64)
    return result[()]


def peak_abs(x):
    """The largest magnitude over the steps: ``max_k |x_k|``, ``+inf`` if any sample is non-finite.

    Args:
        x: runs, last axis = step, shape ``(..., n)`` with ``n >= 1``.

    Returns:
        float64, shape ``x.shape[:-1]`` (a numpy scalar for a single run).
    """
    arr = _as_runs("x", x)
    return _magnitude(arr).max(axis=-1)[()]


def final_abs(x):
    """The magnitude at the last step, ``|x_{n-1}|``, ``+inf`` if that sample is non-finite.

    Args:
        x: runs, last axis = step, shape ``(..., n)`` with ``n >= 1``.

    Returns:
        float64, shape ``x.shape[:-1]`` (a numpy scalar for a single run).
    """
    arr = _as_runs("x", x)
    return _magnitude(arr[..., -1])[()]


def after_bound(x, u, theta_hat, tol, bound, absolute=None):
    """The ``AFTER_BOUND`` index of each run from its full trajectory, run on past the divergence bound.

    ``within_bound`` where every ``x_k``, ``u_k`` and ``theta_hat_k`` is finite and ``|x_k| <= bound``;
    otherwise ``overflowed`` where some step is not finite, ``returned`` where ``settle_step(x, tol,
    absolute) >= 0`` (within the band for good before the horizon) and ``unresolved`` elsewhere.

    Args:
        x, u: runs, last axis = step, shape ``(..., n)``.
        theta_hat: shape ``(..., n, p + 3)`` (the estimate's entries on the last axis).
        tol, absolute: the settling band (``settle_threshold``).
        bound: the divergence bound on ``|x|``.

    Returns:
        int8, shape ``x.shape[:-1]``.
    """
    arr = _as_runs("x", x)
    u, theta_hat = np.asarray(u, np.float64), np.asarray(theta_hat, np.float64)
    finite = np.isfinite(arr).all(-1) & np.isfinite(u).all(-1) & np.isfinite(theta_hat).all((-1, -2))
    with np.errstate(invalid="ignore"):
        passed = ~finite | (_magnitude(arr) > bound).any(-1)
    back = settle_step(arr, tol, absolute) >= 0
    index = np.where(
        ~passed,
        AFTER_BOUND.index("within_bound"),
        np.where(
            ~finite,
            AFTER_BOUND.index("overflowed"),
            np.where(back, AFTER_BOUND.index("returned"), AFTER_BOUND.index("unresolved")),
        ),
    )
    return index.astype(np.int8)[()]
