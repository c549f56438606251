"""Small statistics for sweep summaries: Wilson score intervals, a quantile that admits "no data", and the
exact McNemar test of paired outcomes.

Plain numpy and the standard library (no scipy). Neither function ever returns NaN or emits a numpy
warning: an undefined quantity is reported as ``None`` (quantile of no values) or by the documented
convention (Wilson interval of 0 trials is ``(0, 1)``, i.e. nothing is known).
"""

from __future__ import annotations

from math import comb
from statistics import NormalDist

import numpy as np

from jaxdelay._validate import non_negative_int

__all__ = ["mcnemar_exact", "quantile", "wilson_interval"]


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


def mcnemar_exact(only_first, only_second) -> float:
    """Two-sided exact McNemar test of paired binary outcomes: the p-value of the discordant pairs.

    Each pair is one draw run twice (for example a plant and its mirror image). ``only_first`` pairs
    succeeded in the first run only, ``only_second`` in the second only; concordant pairs carry no information
    about a difference. Under the null hypothesis (no difference) a discordant pair is ``only_first`` with
    probability 1/2, so with ``n = only_first + only_second`` and ``m = min(only_first, only_second)``::

        p = min(1, 2 * sum_{i=0..m} C(n, i) / 2**n)

    the binomial sign test (McNemar, 1947, exact form). Integer arithmetic up to the final division, so
    it is exact for any ``n``; ``n == 0`` gives ``1.0`` (no evidence of a difference).

    Args:
        only_first: whole number ``>= 0``.
        only_second: whole number ``>= 0``.
    """
    b = int(non_negative_int("only_first", only_first))
    c = int(non_negative_int("only_second", only_second))
    n, m = b + c, min(b, c)
    if n == 0:
        return 1.0
    tail = sum(comb(n, i) for i in range(m + 1))
    return min(1.0, 2 * tail / 2**n)
