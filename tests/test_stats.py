"""The exact McNemar test (jaxdelay.study.stats.mcnemar_exact) against values worked out by hand and against
the binomial distribution summed in floating point from its pmf recurrence."""

from __future__ import annotations

import numpy as np
import pytest

from jaxdelay.study.stats import mcnemar_exact


@pytest.mark.parametrize(
    ("b", "c", "expected"),
    [
        (0, 5, 2 / 32),  # P(X <= 0 | n = 5) = 1/32, two-sided
        (1, 9, 2 * (1 + 10) / 1024),  # C(10, 0) + C(10, 1) = 11
        (2, 2, 1.0),  # balanced: the doubled tail exceeds 1, capped
        (3, 0, 2 / 8),
        (0, 0, 1.0),  # no discordant pair: no evidence
    ],
)
def test_mcnemar_exact_by_hand(b, c, expected):
    assert mcnemar_exact(b, c) == pytest.approx(expected, rel=1e-15)


def binomial_two_sided(b, c):
    """min(1, 2 P(X <= min(b, c))) for X ~ Binomial(b + c, 1/2), from pmf(i+1) = pmf(i) (n - i) / (i + 1)."""
    n, m = b + c, min(b, c)
    pmf, total = 0.5**n, 0.0
    for i in range(m + 1):
        total += pmf
        pmf *= (n - i) / (i + 1)
    return min(1.0, 2 * total)


@pytest.mark.parametrize(("b", "c"), [(7, 19), (40, 55), (12, 12), (100, 60), (0, 30)])
def test_mcnemar_exact_matches_the_binomial_tail_and_is_symmetric(b, c):
    assert mcnemar_exact(b, c) == pytest.approx(binomial_two_sided(b, c), rel=1e-12)
    assert mcnemar_exact(b, c) == mcnemar_exact(c, b)


def test_mcnemar_exact_is_exact_for_large_counts():
    """A float pmf underflows at n = 3000 (0.5**3000 == 0); the integer sum does not."""
    assert 0.5**3000 == 0.0
    p = mcnemar_exact(1400, 1600)
    assert 0.0 < p < 1e-3 and np.isfinite(p)
    assert mcnemar_exact(1500, 1500) == 1.0


@pytest.mark.parametrize(("b", "c"), [(-1, 3), (2.5, 1), (1, float("nan"))])
def test_mcnemar_exact_rejects_non_counts(b, c):
    with pytest.raises(ValueError, match=r"^[bc] must be a whole number >= 0"):
        mcnemar_exact(b, c)
