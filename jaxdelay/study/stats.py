"""Small statistics for sweep summaries: Wilson score intervals, a quantile that admits "no data", and the
exact paired tests of a comparison on common draws (the sign-test interval of a median, McNemar's test).

Plain numpy and the standard library (no scipy). Neither function ever returns NaN or emits a numpy
warning: an undefined quantity is reported as ``None`` (quantile of no values) or by the documented
convention (Wilson interval of 0 trials is ``(0, 1)``, i.e. nothing is known).
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

from jaxdelay._validate import non_negative_int

__all__ = ["binomial_cdf_half", "mcnemar_exact", "median_interval", "quantile", "wilson_interval"]


def wilson_interval(successes, n, confidence=0.95):
    """Wilson score interval for a binomial proportion ``successes / n``.

    With ``p = successes / n`` and ``z`` the ``(1 + confidence) / 2`` quantile of the standard normal::

        centre = (p + z**2 / (2 n)) / (1 + z**2 / n)
        half   = z / (1 + z**2 / n) * sqrt(p (1 - p) / n + z**2 / (4 n**2))
        (low, high) = (centre - half, centre + half)

    Args:
        successes: whole number(s) ``>= 0``; broadcast against ``n``.
        n: number(s) of trials, whole and ``>= successes``. ``n == 0`` gives ``(0.0, 1.0)``.
        confidence: in ``(0, 1)``.

    Returns:
        ``(low, high)``: Python floats when both inputs are scalars, else float64 arrays of the broadcast
        shape. ``low`` is exactly 0 when ``successes == 0`` and ``high`` exactly 1 when ``successes == n``
        (true of the formula; pinned so rounding cannot leave ``1e-17`` or ``0.9999999999999999``).
    """
    k = non_negative_int("successes", successes)
    n_arr = non_negative_int("n", n)
    try:
        k, n_arr = np.broadcast_arrays(k, n_arr)
    except ValueError as err:
        raise ValueError(f"successes of shape {k.shape} and n of shape {n_arr.shape} do not broadcast") from err
    if np.any(k > n_arr):
        raise ValueError(f"successes must be <= n, got successes={successes!r}, n={n!r}")
    conf = float(confidence)
    if not 0.0 < conf < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")

    z = NormalDist().inv_cdf(0.5 + conf / 2.0)
    trials = np.where(n_arr > 0, n_arr, 1).astype(np.float64)  # n = 0 is overwritten below; avoid 0/0
    p = k / trials
    z2 = z * z
    denom = 1.0 + z2 / trials
    centre = (p + z2 / (2.0 * trials)) / denom
    half = z / denom * np.sqrt(p * (1.0 - p) / trials + z2 / (4.0 * trials * trials))
    low = np.where((n_arr == 0) | (k == 0), 0.0, np.clip(centre - half, 0.0, 1.0))
    high = np.where((n_arr == 0) | (k == n_arr), 1.0, np.clip(centre + half, 0.0, 1.0))
    if low.ndim == 0:
        return float(low), float(high)
    return low, high


def quantile(values, q) -> float | None:
    """The ``q``-quantile (numpy's default linear interpolation) of ``values``, ``None`` if there are none.

    Args:
        values: 1-D array-like of finite real numbers, possibly empty.
        q: in ``[0, 1]``.

    Raises:
        ValueError: ``values`` not 1-D or not all finite (a NaN would silently poison the result), or ``q``
            out of range.
    """
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise ValueError(f"values must be 1-D, got shape {arr.shape}")
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"values must be real numbers, got dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("values must be finite, got NaN or infinity")
    q = float(q)
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"q must be in [0, 1], got {q!r}")
    if arr.size == 0:
        return None
    return float(np.quantile(arr, q))


def binomial_cdf_half(k: int, n: int) -> float:
    """``P(B <= k)`` for ``B ~ Binomial(n, 1/2)``, exactly (integer sums of binomial coefficients); 0 for
    ``k < 0``, 1 for ``k >= n``."""
    n = int(non_negative_int("n", n))
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    return sum(math.comb(n, i) for i in range(int(k) + 1)) / 2**n


def mcnemar_exact(b: int, c: int) -> float:
    """McNemar's exact test (two-sided) of paired binary outcomes (McNemar, 1947, exact form: the binomial
    sign test on the discordant pairs). Each pair is one draw run twice (two variants on common draws, or a
    plant and its mirror image); ``b`` pairs have the outcome in the first run only, ``c`` in the second
    only; concordant pairs carry no information about a difference. Under "no difference" each of the
    ``b + c`` discordant pairs falls either way with probability 1/2, so the p-value is
    ``min(1, 2 P(B <= min(b, c)))``, ``B ~ Binomial(b + c, 1/2)``, in integer arithmetic up to the final
    division (exact for any count); 1 when there is no discordant pair."""
    b, c = int(non_negative_int("b", b)), int(non_negative_int("c", c))
    return min(1.0, 2.0 * binomial_cdf_half(min(b, c), b + c)) if b + c else 1.0


def median_interval(values, confidence: float = 0.95) -> tuple[float | None, float | None, float]:
    """The distribution-free interval for the median of ``values`` from order statistics (the sign test's
    interval): ``(x_(k), x_(n+1-k))`` in 1-based sorted order with the largest ``k`` such that
    ``P(B <= k - 1) <= (1 - confidence) / 2`` for ``B ~ Binomial(n, 1/2)``.

    ``values`` may hold +-inf (they sort to the ends), not NaN. Returns ``(low, high, achieved)``:
    ``achieved = 1 - 2 P(B <= k - 1)`` is the exact coverage, at least ``confidence`` (discreteness makes it
    larger). With too few values for any such ``k`` (n <= 5 at 95 %)
    the interval is ``(None, None)`` with ``achieved`` 0: nothing is known at that confidence.
    """
    arr = np.sort(np.asarray(values, dtype=np.float64))
    # Order statistics are defined on the extended reals: an infinite value (the control effort of a draw whose
    # input overflowed) is a value like any other here; only NaN has no place in the order.
    if arr.ndim != 1 or np.any(np.isnan(arr)):
        raise ValueError("values must be a 1-D array of numbers (+-inf allowed), without NaN")
    conf = float(confidence)
    if not 0.0 < conf < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    n, alpha = arr.size, (1.0 - conf) / 2.0
    # P(B <= k) accumulated exactly in integers (one binomial coefficient per step, not a sum per k).
    k, term, below, total = 0, 1, 1, 2**n  # term = C(n, k), below = sum_{i <= k} C(n, i)
    while k + 1 <= n // 2 and below / total <= alpha:  # P(B <= k) <= alpha: k + 1 is admissible
        k += 1
        term = term * (n - k + 1) // k
        below += term
    if k == 0:
        return None, None, 0.0
    return float(arr[k - 1]), float(arr[n - k]), 1.0 - 2 * (below - term) / total
