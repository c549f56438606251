"""Paired statistics (jaxdelay.study.stats) against hand-computed cases, and Results.compare on a small
hand-made table of two variants."""

import json
from pathlib import Path

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import cli
from jaxdelay.study import compare as compare_module
from jaxdelay.study.columns import COLUMNS, comparable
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
    with pytest.raises(ValueError, match="metric 'nope' is not a column of these results"):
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


# --- censored and undefined metrics, pair by pair -------------------------------------------------------
# Each case lists per-draw values of the baseline and the variant and the comparison worked out by hand from
# the documented rule (jaxdelay.study.columns): -1 ("never by the horizon") read as the horizon, pairs with an
# undefined side left out, the shares in the metric's direction.

N_STEPS, T = 100, 0.25  # the horizon: 100 steps, 25.0 s


def two_variants(base: dict, new: dict) -> jd.Results:
    """Results of variants 'base' and 'new' on the same draws (one cell) from each one's per-draw columns;
    ``outcome`` is converged where ``settle_step`` >= 0, else not settled (diverged where a ``diverge_step``
    is given)."""
    n = len(base["settle_step"])
    columns = {name: np.concatenate([np.asarray(base[name]), np.asarray(new[name])]) for name in base}
    settled = columns["settle_step"] >= 0
    failed = 2 if "diverge_step" in columns else 1
    diverged = columns["diverge_step"] >= 0 if "diverge_step" in columns else ~settled
    columns["outcome"] = np.where(settled, 0, np.where(diverged, failed, 1)).astype(np.int8)
    columns.update(draw=np.tile(np.arange(n), 2), variant=np.repeat([0, 1], n), cell=np.zeros(2 * n, np.int64))
    spec = {"n_steps": N_STEPS, "T": T, "variants": [{"name": "base"}, {"name": "new"}]}
    return jd.Results(columns, spec=spec)


def only_row(results, metric):
    (row,) = results.compare(metric).rows
    return row


def shares(row):
    return row["better"], row["same"], row["worse"]


# settle_step per draw: both settle (20 -> 18), only the baseline never settles (-1 -> 30, 80, 90, 95), only
# the variant never does (40 -> -1), neither does.
SETTLE_BASE = [20, -1, 40, -1, -1, -1, -1]
SETTLE_NEW = [18, 30, -1, -1, 80, 90, 95]


def test_settle_step_is_censored_at_n_steps():
    # Differences: 18 - 20 = -2, 30 - 100 = -70, 100 - 40 = +60, 100 - 100 = 0, 80 - 100 = -20, -10, -5.
    row = only_row(two_variants({"settle_step": SETTLE_BASE}, {"settle_step": SETTLE_NEW}), "settle_step")
    assert row["n"] == row["n_compared"] == 7
    assert shares(row) == (5 / 7, 1 / 7, 1 / 7)
    assert row["median"] == -5.0  # sorted -70, -20, -10, -5, -2, 0, 60: 95 - 100


def test_settle_time_is_censored_at_n_steps_times_T():
    # settle_step T with -1.0 where never; the horizon is 100 * 0.25 = 25.0 s. Differences: 4.5 - 5 = -0.5,
    # 7.5 - 25 = -17.5, 25 - 10 = +15, 0, 20 - 25 = -5, 22.5 - 25 = -2.5, 23.75 - 25 = -1.25.
    seconds = {
        side: [-1.0 if s < 0 else s * T for s in steps] for side, steps in (("base", SETTLE_BASE), ("new", SETTLE_NEW))
    }
    base = {"settle_step": SETTLE_BASE, "settle_time": seconds["base"]}
    new = {"settle_step": SETTLE_NEW, "settle_time": seconds["new"]}
    row = only_row(two_variants(base, new), "settle_time")
    assert row["n_compared"] == 7 and shares(row) == (5 / 7, 1 / 7, 1 / 7)
    assert row["median"] == -1.25  # sorted -17.5, -5, -2.5, -1.25, -0.5, 0, 15


def test_excess_settle_is_read_as_it_holds_its_censoring():
    # excess = settle censored at 100 - oracle (the oracle's step is the draw's, the same under both variants);
    # draw 0's baseline settles a step before the oracle: -1 is a value here, not "never".
    oracle = [5, 5, 10, 3, 8]
    base_excess = [4 - 5, 100 - 5, 40 - 10, 100 - 3, 20 - 8]  # -1, 95, 30, 97, 12
    new_excess = [6 - 5, 30 - 5, 100 - 10, 100 - 3, 18 - 8]  # 1, 25, 90, 97, 10
    base = {"settle_step": [4, -1, 40, -1, 20], "excess_settle": base_excess, "oracle_settle_step": oracle}
    new = {"settle_step": [6, 30, -1, -1, 18], "excess_settle": new_excess, "oracle_settle_step": oracle}
    row = only_row(two_variants(base, new), "excess_settle")
    # Differences: +2, -70, +60, 0, -2.
    assert row["n_compared"] == 5 and shares(row) == (2 / 5, 1 / 5, 2 / 5)
    assert row["median"] == 0.0  # sorted -70, -2, 0, 2, 60


def test_diverge_step_is_censored_at_n_steps_and_later_is_better():
    # -1: no divergence by the horizon, read as 100. Differences (variant - baseline): 100 - 100 = 0,
    # 100 - 70 = +30, 30 - 100 = -70, 100 - 60 = +40, 100 - 80 = +20, 5 - 10 = -5; higher is better.
    base = {"diverge_step": [-1, 70, -1, 60, 80, 10], "settle_step": [7, -1, 7, -1, -1, -1]}
    new = {"diverge_step": [-1, -1, 30, -1, -1, 5], "settle_step": [7, 7, -1, 7, 7, -1]}
    row = only_row(two_variants(base, new), "diverge_step")
    assert row["n_compared"] == 6 and shares(row) == (3 / 6, 1 / 6, 2 / 6)
    assert row["median"] == 10.0  # sorted -70, -5, 0, 20, 30, 40: (0 + 20) / 2


def test_an_infinite_control_effort_is_a_value_not_a_crash():
    """A draw whose input overflowed has control_effort = inf: it compares as worse than any finite effort, two
    infinite efforts as the same, and the median and its interval are order statistics of the extended reals."""
    inf = np.inf
    base = {"settle_step": [5] * 8, "control_effort": [1.0, 2.0, 3.0, inf, inf, 4.0, 5.0, 6.0]}
    new = {"settle_step": [5] * 8, "control_effort": [2.0, 2.0, inf, inf, 1.0, 5.0, 7.0, 9.0]}
    row = only_row(two_variants(base, new), "control_effort")
    # Differences: +1, 0, +inf, 0 (both overflowed), -inf, +1, +2, +3; lower is better.
    assert row["n_compared"] == 8 and shares(row) == (1 / 8, 2 / 8, 5 / 8)
    assert row["median"] == 1.0  # sorted -inf, 0, 0, 1, 1, 2, 3, inf: (1 + 1) / 2
    assert (row["low"], row["high"]) == (-inf, inf)  # n = 8 at 95 %: only the extremes
    assert median_interval(np.array([-inf, 1.0, 2.0, 3.0, 4.0, 5.0, inf]))[:2] == (-inf, inf)
    with pytest.raises(ValueError, match="NaN"):
        median_interval(np.array([1.0, np.nan, 2.0]))


@pytest.mark.parametrize(
    "base, new, median",
    [
        ([np.inf, 1.0], [1.0, np.inf], -np.inf),  # differences -inf, +inf: the lower middle value
        ([0.0, 0.0], [1.0, np.inf], np.inf),  # 1, +inf: their mean
        ([0.0, 0.0, 0.0, 0.0], [1.0, 2.0, 4.0, 8.0], 3.0),
    ],
)
def test_the_median_of_an_even_count_with_infinities(base, new, median):
    row = only_row(
        two_variants(
            {"settle_step": [5] * len(base), "control_effort": base},
            {"settle_step": [5] * len(new), "control_effort": new},
        ),
        "control_effort",
    )
    assert row["median"] == median


def test_decay_rate_compares_only_pairs_defined_on_both_sides():
    # Draws 1, 2, 3: the baseline's, the variant's or both rates undefined (there 0.0): left out. The rest:
    # +0.25, -0.125, +0.5, 0; higher is better.
    base = {
        "settle_step": [5] * 7,
        "decay_rate": [0.125, 0.0, 0.5, 0.0, 0.25, 0.25, 0.5],
        "decay_defined": [True, False, True, False, True, True, True],
    }
    new = {
        "settle_step": [5] * 7,
        "decay_rate": [0.375, 0.5, 0.0, 0.0, 0.125, 0.75, 0.5],
        "decay_defined": [True, True, False, False, True, True, True],
    }
    row = only_row(two_variants(base, new), "decay_rate")
    assert row["n"] == 7 and row["n_compared"] == 4
    assert shares(row) == (2 / 4, 1 / 4, 1 / 4)
    assert row["median"] == 0.125  # sorted -0.125, 0, 0.25, 0.5: (0 + 0.25) / 2


@pytest.mark.parametrize(
    "metric, base, new",
    [
        # -1: V (24) not evaluated (d > p, another controller, lyapunov = false). Draw 0 left out; then
        # 0 - 2 = -2, 4 - 1 = +3, 0 - 0 = 0.
        ("n_lyapunov_increase", {"n_lyapunov_increase": [-1, 2, 1, 0]}, {"n_lyapunov_increase": [3, 0, 4, 0]}),
        # -1 where the plant is not representable: draw 0 left out by the variant's side alone.
        (
            "final_theta_error",
            {"final_theta_error": [0.5, 2.0, 1.0, 0.25], "representable": [True, True, True, True]},
            {"final_theta_error": [-1.0, 0.0, 4.0, 0.25], "representable": [False, True, True, True]},
        ),
    ],
)
def test_a_column_not_computed_on_a_draw_leaves_the_pair_out(metric, base, new):
    base, new = {"settle_step": [5] * 4, **base}, {"settle_step": [5] * 4, **new}
    row = only_row(two_variants(base, new), metric)
    assert row["n_compared"] == 3 and shares(row) == (1 / 3, 1 / 3, 1 / 3)
    assert row["median"] == 0.0  # sorted -2, 0, 3 (-2, 0, 3 for the errors too)


def test_compare_names_the_metric_and_lists_the_comparable_ones():
    results = two_variants(
        {"settle_step": SETTLE_BASE, "a": [1.0] * len(SETTLE_BASE)},
        {"settle_step": SETTLE_NEW, "a": [1.0] * len(SETTLE_BASE)},
    )
    for metric, why in (
        ("a", "has no better direction"),
        ("outcome", "has no better direction"),
        ("nope", "is not a column"),
    ):
        with pytest.raises(ValueError, match=f"metric '{metric}' {why}") as error:
            results.compare(metric)
        # Only the results' own comparable columns, each with its rule.
        assert str(error.value).endswith(
            "one of settle_step (lower is better; never (settle_step = -1) counts as n_steps)"
        )


def test_a_censored_metric_needs_its_horizon_in_the_spec():
    columns = two_variants({"settle_step": SETTLE_BASE}, {"settle_step": SETTLE_NEW}).columns
    spec = {"variants": [{"name": "base"}, {"name": "new"}]}
    with pytest.raises(ValueError, match="censored at n_steps: n_steps must be a whole number"):
        jd.Results(columns, spec=spec).compare("settle_step")
    seconds = {**columns, "settle_time": np.where(columns["settle_step"] >= 0, columns["settle_step"] * T, -1.0)}
    with pytest.raises(ValueError, match=r"censored at n_steps \* T: T must be a number > 0"):
        jd.Results(seconds, spec={**spec, "n_steps": N_STEPS}).compare("settle_time")


def test_the_compare_command_lists_the_comparable_metrics_with_their_rule(tmp_path, capsys):
    two_variants({"settle_step": SETTLE_BASE}, {"settle_step": SETTLE_NEW}).save(tmp_path / "results.npz")
    import io

    out, err = io.StringIO(), io.StringIO()
    assert cli.main(["compare", tmp_path, "--metric", "outcome"], out=out, err=err) == 2
    assert err.getvalue().count("\n") == 1
    assert "metric 'outcome' has no better direction" in err.getvalue()
    assert "settle_step (lower is better; never (settle_step = -1) counts as n_steps)" in err.getvalue()
    assert cli.main(["compare", tmp_path, "--metric", "settle_step"], out=out, err=err) == 0
    assert "lower is better; never (settle_step = -1) counts as n_steps" in out.getvalue()
    written = json.loads((tmp_path / "compare_settle_step.json").read_text())
    assert written["reading"] == "lower is better; never (settle_step = -1) counts as n_steps"
    assert cli.main(["compare", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for name in (
        "settle_time (lower is better; never (settle_time = -1) counts as n_steps * T)",
        "decay_rate (higher is better; undefined where decay_defined = false)",
    ):
        assert name in text


def test_the_docs_say_how_each_censored_or_undefined_metric_is_read():
    """compare's module docstring and the README's compare section name every comparable column that is
    censored or sometimes undefined."""
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    section = readme[readme.index("`jaxdelay compare DIR [--metric M]") : readme.index("**In your own report.**")]
    special = [n for n in comparable(COLUMNS) if COLUMNS[n].censored_where or COLUMNS[n].undefined_where]
    assert len(special) == 13
    for name in special:
        assert f"``{name}``" in compare_module.__doc__ and f"`{name}`" in section, name
