"""Outputs that fit a user's report (issue 14): the compact p x d summary, --long, grouping by any column,
figures drawn into given axes, --help without doubled defaults."""

import io

import numpy as np
import pytest
from matplotlib.figure import Figure

import jaxdelay as jd
from jaxdelay import cli, plots
from jaxdelay.study.summary import compact, group_keys


def grid_results():
    """A hand-made 2 x 2 (p, d) grid: cell (p=1, d=2) has d > p; cell (p=3, d=0) has nothing converged."""
    cell = np.repeat(np.arange(4), 4)
    outcome = np.array([0, 0, 0, 0, 0, 0, 2, 2, 1, 1, 1, 1, 0, 0, 0, 1], np.int8)
    settle = np.where(outcome == 0, np.array([10, 12, 14, 16, 30, 32, 0, 0, 0, 0, 0, 0, 5, 7, 9, 0]), -1)
    p = np.array([1, 1, 3, 3])[cell]
    d = np.array([0, 2, 0, 2])[cell]
    columns = {"draw": np.arange(16), "cell": cell, "outcome": outcome, "settle_step": settle, "p": p, "d": d}
    columns["x0"] = np.linspace(-5.0, 5.0, 16)
    return jd.Results(columns, grid_axes=[("p", (1, 3)), ("d", (0, 2))])


def test_compact_summary_is_the_p_by_d_table():
    text = compact(grid_results().summary())
    lines = text.splitlines()
    assert lines[1].split() == ["p", "\\", "d", "0", "2"]
    assert lines[2].split() == ["1", "100%", "/", "13", "50%", "/", "31*"]  # medians of 10..16 and of 30, 32
    assert lines[3].split() == ["3", "0%", "/", "-", "75%", "/", "7"]
    assert "* = d > p" in lines[0]


def test_show_is_compact_and_long_is_the_cell_table(tmp_path):
    grid_results().save(tmp_path / "results.npz")
    short, long = io.StringIO(), io.StringIO()
    assert cli.main(["show", tmp_path], out=short) == 0
    assert cli.main(["show", tmp_path, "--long"], out=long) == 0
    assert "31*" in short.getvalue() and "Wilson" not in short.getvalue()
    assert "Wilson" in long.getvalue() and "31*" not in long.getvalue()


def test_grouping_by_a_column_bins_many_values():
    by, key = group_keys(grid_results(), "x0")
    assert by == "x0" and np.unique(key).size == 8  # 16 distinct values -> 8 quantile bins
    assert np.all(key <= grid_results().columns["x0"])  # keyed by the lower edge of the bin
    with pytest.raises(ValueError, match="numeric column"):
        group_keys(grid_results(), "nope")


def test_plots_draw_into_given_axes():
    fig = Figure()
    left, right = fig.subplots(1, 2)
    got, axes = plots.plot_outcome_rates(grid_results(), by="x0", ax=left)
    assert got is fig and axes[0] is left
    got, axes = plots.plot_grid_heatmap(grid_results(), "failure_rate", ax=right)
    assert got is fig and axes[0] is right


def test_help_states_each_default_once(capsys):
    for command in ("sweep", "falsify", "worst", "sobol", "paper"):
        assert cli.main([command, "--help"]) == 0
        text = capsys.readouterr().out
        for line in " ".join(text.split()).split("--"):
            assert line.count("(default") <= 1, line
