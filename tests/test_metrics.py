"""jaxdelay.metrics on hand-made runs with known answers, and against a brute-force definition."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jaxdelay.loop.metrics import final_abs, peak_abs, settle_step, settle_threshold

NAN, INF = np.nan, np.inf


def brute_force_settle(x, tol):
    """The definition, literally: the first k with every |x_j| (j >= k) within the bound, else -1."""
    x = [float(v) for v in x]
    if not np.isfinite(x[0]):
        return -1
    bound = tol if x[0] == 0.0 else tol * abs(x[0])
    for k in range(len(x)):
        if all(np.isfinite(v) and abs(v) <= bound for v in x[k:]):
            return k
    return -1


# --- settle_step ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("x", "tol", "expected"),
    [
        ([2.0, 1.0, 0.5, 0.01, 0.001, 0.0], 0.01, 3),  # bound 0.02, first met at k = 3 and kept
        ([4.0, 2.0, 1.0, 1.0], 0.25, 2),  # |x_j| == tol |x0| exactly counts as within
        ([4.0, 2.0, 1.0000000000000002], 0.25, -1),  # one ulp above the bound at the last step
        ([2.0, -1e-9, 1e-9, -1e-10], 1e-8, 1),  # sign does not matter
        ([1.0, 2.0, 3.0], 0.5, -1),  # never settled (diverging)
        ([2.0, 0.0, 0.0, 1.0], 0.01, -1),  # settled, then violated at the last step
        ([2.0, 0.0, 1.0, 0.0, 0.0], 0.01, 3),  # judged by the last excursion only
        ([2.0, 3.0], 2.0, 0),  # tol >= 1: x0 is inside its own band
        ([2.0], 0.01, -1),  # one step, x0 outside tol |x0| (tol < 1): the last sample violates
        ([2.0], 1.0, 0),
        ([-2.0, 0.1, 0.0], 0.1, 1),  # the bound uses |x0|
    ],
)
def test_settle_step_known_answers(x, tol, expected):
    assert settle_step(x, tol) == expected
    assert brute_force_settle(x, tol) == expected


@pytest.mark.parametrize(
    ("x", "tol", "expected"),
    [
        ([0.0, 0.5, 1e-9, 0.0], 1e-8, 2),  # x0 = 0: tol is an absolute bound
        ([0.0, 0.0, 0.0], 1e-8, 0),
        ([0.0, 2e-8, 0.0], 1e-8, 2),
        ([0.0, 1e-300, 0.0], 0.0, 2),  # tol = 0 with x0 = 0: exactly zero from k on
        ([0.0, 0.0, 1e-300], 0.0, -1),
        ([-0.0, 1e-9], 1e-8, 0),  # -0.0 is zero
    ],
)
def test_settle_step_zero_initial_state_uses_absolute_tol(x, tol, expected):
    assert settle_step(x, tol) == expected
    assert settle_threshold(x, tol) == tol


@pytest.mark.parametrize(
    ("x", "expected"),
    [
        ([2.0, NAN, 0.0, 0.0], 2),  # a NaN violates
        ([2.0, INF, -INF, 0.0], 3),  # so do +-inf
        ([2.0, 0.0, NAN], -1),  # a NaN at the last step: never settled
        ([2.0, 0.0, INF], -1),
        ([NAN, 0.0, 0.0], -1),  # non-finite x0: no bound, never settled
        ([INF, 0.0, 0.0], -1),
        ([-INF, 0.0], -1),
        ([NAN], -1),
    ],
)
def test_settle_step_non_finite_samples_violate(x, expected):
    assert settle_step(x, 0.01) == expected
    assert brute_force_settle(x, 0.01) == expected


def test_settle_threshold_values():
    np.testing.assert_array_equal(
        settle_threshold([[2.0, 0.0], [-4.0, 1.0], [0.0, 1.0], [NAN, 0.0], [INF, 0.0]], 0.25),
        [0.5, 1.0, 0.25, NAN, NAN],
    )


def test_settle_step_batch_axes_match_one_run_at_a_time():
    rng = np.random.default_rng(0)
    decay = 2.0 * 0.5 ** np.arange(30)
    x = decay * rng.choice([-1.0, 1.0], size=(2, 3, 30))
    x[0, 1, 25] = 1.0  # a late excursion
    x[1, 2, -1] = NAN  # violated at the last step
    x[1, 0, 0] = 0.0  # x0 = 0: absolute tol
    result = settle_step(x, 1e-3)
    assert result.shape == (2, 3)
    assert result.dtype == np.int64
    for index in np.ndindex(2, 3):
        assert result[index] == settle_step(x[index], 1e-3) == brute_force_settle(x[index], 1e-3)
    assert result[0, 0] == 10  # 2 * 0.5**10 = 1.95e-3 <= 2e-3 < 2 * 0.5**9
    assert result[0, 1] == 26
    assert result[1, 2] == -1


def test_settle_step_single_run_gives_a_scalar():
    result = settle_step([2.0, 0.0], 0.1)
    assert np.ndim(result) == 0 and isinstance(result, np.integer)


@given(
    x=hnp.arrays(
        np.float64,
        hnp.array_shapes(min_dims=1, max_dims=3, min_side=1, max_side=6),
        elements=st.one_of(
            st.sampled_from([0.0, -0.0, 1.0, -1.0, 1e-3, 2.0, NAN, INF, -INF]),
            st.floats(-3.0, 3.0, allow_nan=False),
        ),
    ),
    tol=st.sampled_from([0.0, 1e-3, 0.1, 0.5, 1.0, 2.0]),
)
def test_settle_step_matches_the_brute_force_definition(x, tol):
    result = np.asarray(settle_step(x, tol))
    assert result.shape == x.shape[:-1]
    for index in np.ndindex(x.shape[:-1]):
        assert result[index] == brute_force_settle(x[index], tol)
        # The scan form a running accumulator uses: one past the last violating step, -1 if that is
        # the last step.
        run = x[index]
        bound = settle_threshold(run, tol)
        last = max((j for j, v in enumerate(run) if not (np.isfinite(v) and abs(v) <= bound)), default=-1)
        assert result[index] == (last + 1 if last < len(run) - 1 else -1)


@pytest.mark.parametrize("tol", [-1.0, NAN, INF, "abc", None])
def test_settle_step_rejects_bad_tol(tol):
    with pytest.raises(ValueError, match="tol"):
        settle_step([1.0, 0.0], tol)


@pytest.mark.parametrize("func", [settle_step, peak_abs, final_abs])
@pytest.mark.parametrize("x", [2.0, [], np.zeros((3, 0)), "abc"])
def test_metrics_reject_runs_without_steps(func, x):
    args = (x, 0.1) if func is settle_step else (x,)
    with pytest.raises(ValueError):
        func(*args)


# --- peak_abs and final_abs ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("x", "peak", "final"),
    [
        ([1.0, -3.0, 2.0], 3.0, 2.0),
        ([-1.0, 0.5, -0.25], 1.0, 0.25),
        ([0.0], 0.0, 0.0),
        ([1.0, NAN, 2.0], INF, 2.0),  # a NaN anywhere makes the peak inf
        ([1.0, -INF, 2.0], INF, 2.0),
        ([1.0, 2.0, NAN], INF, INF),  # a NaN at the end makes the final magnitude inf
        ([1.0, 2.0, -INF], INF, INF),
        ([1e308, -1e308], 1e308, 1e308),
    ],
)
def test_peak_and_final_known_answers(x, peak, final):
    assert peak_abs(x) == peak
    assert final_abs(x) == final


def test_peak_and_final_batch_axes():
    x = np.array([[[1.0, -5.0, 2.0], [0.0, 0.0, -1.0]], [[NAN, 1.0, 1.0], [3.0, 2.0, INF]]])
    np.testing.assert_array_equal(peak_abs(x), [[5.0, 1.0], [INF, INF]])
    np.testing.assert_array_equal(final_abs(x), [[2.0, 1.0], [1.0, INF]])
    assert peak_abs(x).dtype == final_abs(x).dtype == np.float64
    assert np.ndim(peak_abs([1.0, 2.0])) == 0 and np.ndim(final_abs([1.0, 2.0])) == 0
