"""Paired statistics (jaxdelay.study.stats) against hand-computed cases, and Results.compare on a small
hand-made table of two variants."""

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import cli
from jaxdelay.study.stats import binomial_cdf_half, mcnemar_exact, median_interval


def test_binomial_cdf_half_by_hand():
    assert binomial_cdf_half(0, 5) == 1 / 32
    assert binomial_cdf_half(1, 10) == 11 / 1024
    assert binomial_cdf_half(-1, 3) == 0.0 and binomial_cdf_half(3, 3) == 1.0


@pytest.mark.parametrize(
    "b, c, p",
    [(0, 5, 2 / 32), (5, 0, 2 / 32), (1, 9, 22 / 1024), (3, 3, 1.0), (0, 0, 1.0), (0, 1, 1.0), (2, 8, 112 / 1024)],
)
def test_mcnemar_exact_by_hand(b, c, p):
    assert mcnemar_exact(b, c) == pytest.approx(p, rel=1e-15)


def test_median_interval_uses_the_sign_test_order_statistics():
    # n = 10 at 95 %: P(B <= 1) = 11/1024 <= 0.025 < P(B <= 2) = 56/1024, so ranks 2 and 9 (tables agree).
    low, high, coverage = median_interval(np.array([7.0, 1, 3, 10, 2, 9, 5, 4, 8, 6]))
    assert (low, high) == (2.0, 9.0) and coverage == pytest.approx(1 - 22 / 1024, rel=1e-15)
    # n = 6: only the extremes (P(B <= 0) = 1/64); n = 5: none (1/32 > 0.025).
    assert median_interval(np.arange(6.0))[:2] == (0.0, 5.0)
    assert median_interval(np.arange(5.0)) == (None, None, 0.0)
    # n = 100: ranks 40 and 61.
    assert median_interval(np.arange(100.0))[:2] == (39.0, 60.0)


def hand_made():
    """Two variants on 10 draws in one cell: 'new' settles 1 step earlier on 7 draws, equal on 2, 2 later on 1;
    it fails on draw 0 only, the baseline on draws 1, 2 and 3."""
    n = 10
    base = np.array([20, 30, 30, 30, 20, 20, 20, 20, 20, 20])
    new = base + np.array([0, -1, -1, -1, -1, -1, -1, -1, 0, 2])
    base_outcome = np.array([0, 2, 2, 2, 0, 0, 0, 0, 0, 0])
    new_outcome = np.array([2, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    columns = {
        "draw": np.tile(np.arange(n), 2),
        "variant": np.repeat([0, 1], n),
        "cell": np.zeros(2 * n, np.int64),
        "outcome": np.concatenate([base_outcome, new_outcome]).astype(np.int8),
        "settle_step": np.concatenate([np.where(base_outcome == 0, 5, -1), np.where(new_outcome == 0, 5, -1)]),
        "excess_settle": np.concatenate([base, new]),
    }
    spec = {"n_steps": 100, "variants": [{"name": "base"}, {"name": "new"}]}
    return jd.Results(columns, spec=spec)


def test_compare_on_a_hand_made_table():
    comparison = hand_made().compare()
    (row,) = comparison.rows  # no grid: one row for the one other variant
    assert row["variant"] == "new" and row["n"] == 10 and row["n_compared"] == 10
    assert row["median"] == -1.0 and (row["better"], row["same"], row["worse"]) == (0.7, 0.2, 0.1)
    assert (row["low"], row["high"]) == (-1.0, 0.0)  # sorted diffs -1 x7, 0, 0, 2: ranks 2 and 9
    assert (row["b"], row["c"]) == (1, 3) and row["mcnemar_p"] == pytest.approx(2 * 5 / 16)
    assert row["fail"] == 0.1 and row["fail_baseline"] == 0.3
    against_new = hand_made().compare(baseline="new").rows[0]
    assert against_new["median"] == 1.0 and (against_new["b"], against_new["c"]) == (3, 1)


def test_a_p_value_below_the_float_range_is_printed_as_such():
    """1100 draws where only the baseline fails: p = 2 / 2**1100 ~ 1.5e-331, 0.0 as a float, not "0"."""
    n = 1100
    columns = {
        "draw": np.tile(np.arange(n), 2),
        "variant": np.repeat([0, 1], n),
        "cell": np.zeros(2 * n, np.int64),
        "outcome": np.repeat(np.array([2, 0], np.int8), n),
        "settle_step": np.repeat([-1, 5], n),
        "excess_settle": np.repeat([100, 5], n),
    }
    comparison = jd.Results(columns, spec={"n_steps": 100, "variants": [{"name": "a"}, {"name": "b"}]}).compare()
    (row,) = comparison.rows
    assert (row["b"], row["c"]) == (0, n) and row["mcnemar_p"] == 0.0
    assert f"<1e-300 (0/{n})" in str(comparison)


def test_compare_rejects_bad_arguments():
    with pytest.raises(ValueError, match="baseline must be one of"):
        hand_made().compare(baseline="nope")
    with pytest.raises(ValueError, match="metric must be a numeric column"):
        hand_made().compare("nope")


def test_the_compare_command_writes_table_json_and_figure(tmp_path):
    hand_made().save(tmp_path / "results.npz")
    import io

    out, err = io.StringIO(), io.StringIO()
    assert cli.main(["compare", tmp_path], out=out, err=err) == 0, err.getvalue()
    assert "McNemar" in out.getvalue()
    assert (tmp_path / "compare_excess_settle.json").exists() and (tmp_path / "compare_excess_settle.png").exists()
    assert cli.main(["compare", tmp_path, "--baseline", "x"], out=out, err=err) == 2
    assert err.getvalue().count("\n") == 1
