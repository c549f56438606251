"""The figures of a study without a grid (``jaxdelay.plots.study``) against hand counts, and ``ax=`` on every
plot function with its legend kept inside those axes."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
from matplotlib.figure import Figure

import jaxdelay as jd
from jaxdelay import cli, plots
from jaxdelay.report import study_figures
from jaxdelay.study import profiles
from jaxdelay.study.sobol import SobolResult


def two_variants() -> jd.Results:
    """20 draws under two variants at T = 0.1, 50 steps; 'base' settles 14 (2 diverge, 4 never settle), 'new' 18."""
    n = 20
    a = np.linspace(-1.0, 1.0, n)
    b = np.linspace(1.0, 10.0, n)[::-1]
    settle_base = np.where(np.arange(n) < 14, np.arange(n) + 5, -1)
    outcome_base = np.where(np.arange(n) < 14, 0, np.where(np.arange(n) < 16, 2, 1)).astype(np.int8)
    settle_new = np.where(np.arange(n) < 18, np.arange(n) + 2, -1)
    outcome_new = np.where(np.arange(n) < 18, 0, 1).astype(np.int8)
    return jd.Results(
        {
            "draw": np.tile(np.arange(n), 2),
            "variant": np.repeat([0, 1], n),
            "a": np.tile(a, 2),
            "b": np.tile(b, 2),
            "p": np.full(2 * n, 3),
            "d": np.full(2 * n, 1),
            "settle_step": np.concatenate([settle_base, settle_new]),
            "outcome": np.concatenate([outcome_base, outcome_new]),
        },
        spec={
            "T": 0.1,
            "n_steps": 50,
            "a": {"uniform": [-1.0, 1.0]},
            "plant": {"b": {"uniform": [1.0, 10.0]}},
            "variants": [{"name": "base"}, {"name": "new"}],
        },
    )


def axes_of_my_own():
    fig = Figure(figsize=(10, 4))
    return fig, fig.subplots(1, 2)


def test_every_plot_function_takes_ax():
    for name in plots.__all__:
        if name.startswith("plot_"):
            assert "ax" in inspect.signature(getattr(plots, name)).parameters, name


def test_the_paper_figures_draw_into_two_given_axes():
    fig = Figure()
    axes = fig.subplots(2, 1)
    x = np.exp(-0.1 * np.arange(50))[None] * np.array([[1.0], [2.0]])
    got, drawn = plots.plot_states(x, [0, 1], title="mine", ax=axes)
    assert got is fig and list(drawn) == list(axes) and axes[0].get_legend() is not None and not fig.legends
    assert axes[0].get_title().startswith("mine\n") and not fig.get_suptitle()
    got, _ = plots.plot_eta(x[0], x[1], ax=fig.subplots(1, 2))
    assert got is fig
    with pytest.raises(ValueError, match="two axes"):
        plots.plot_inputs(x, [0, 1], ax=axes[0])


def test_settling_cdf_ends_at_the_settled_fraction_and_marks_the_censored():
    results = two_variants()
    fig, (ax, other) = axes_of_my_own()
    got, drawn = plots.plot_settling_cdf(results, ax=ax)
    assert got is fig and drawn is ax and not other.lines
    curves = [line for line in ax.lines if line.get_gid() == "cdf"]
    assert len(curves) == 2
    base = profiles.settling(results.variant("base"))
    assert base.n_censored == 6 and base.n_failed == 2
    x, y = curves[0].get_data()
    assert y[-1] == pytest.approx(14 / 20) and x[-1] == pytest.approx(5.0)  # ends below 1, at the horizon
    assert np.all(np.diff(y) >= 0) and x[1] == pytest.approx(0.5)  # the first draw settles at step 5 = 0.5 s
    marks = [line for line in ax.lines if line.get_gid() == "censored"]
    assert len(marks) == 2 and marks[0].get_ydata()[0] == pytest.approx(0.7)
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("6/20 (30.0%) not settled by the horizon, 2 diverged" in t for t in legend), legend
    assert not fig.legends, "the legend stays inside the axes"
    assert ax.get_xlabel() == "settling time (s)"


def test_failure_by_a_parameter_is_the_binned_rate_with_wilson_intervals():
    results = two_variants()
    fig, ax = plots.plot_failure_by(results, "a", bins=4)
    profile = profiles.parameter_profile(results.variant("base"), "a", bins=4)
    assert list(profile.n) == [5, 5, 5, 5] and list(profile.failures) == [0, 0, 1, 5]
    series = [line for line in ax.lines if line.get_gid() == "failure"]
    np.testing.assert_allclose(series[0].get_ydata(), profile.fail_rate)
    low, high = jd.study.stats.wilson_interval(profile.failures, profile.n)
    np.testing.assert_allclose(profile.fail_low, low)
    np.testing.assert_allclose(profile.fail_high, high)
    assert ax.get_legend() is not None and not fig.legends


def test_settling_by_a_parameter_marks_censored_quantiles_at_the_horizon():
    results = two_variants()
    fig, ax = plots.plot_settling_by(results, "a", bins=4)
    profile = profiles.parameter_profile(results.variant("base"), "a", bins=4)
    # The last bin: all 5 draws failed, so its median is beyond the horizon; the third: 4 of 5 settled, so
    # its 90th percentile is (ceil(0.9 * 5) = 5th draw never settled).
    assert list(profile.settle_median_censored) == [False, False, False, True]
    assert list(profile.settle_p90_censored) == [False, False, True, True]
    assert profile.settle_median[0] == pytest.approx(0.7)  # steps 5..9: the 3rd is 7, 0.7 s
    marks = [line for line in ax.lines if line.get_gid() == "censored"]
    assert marks and np.all(marks[0].get_ydata() == 5.0)


def test_failure_map_is_the_rate_over_two_parameters():
    results = two_variants().variant("base")
    fig, ax = plots.plot_failure_map(results, "a", "b", bins=2)
    m = profiles.failure_map(results, "a", "b", bins=2)
    # a rises and b falls with the draw: the low-a bin is the high-b bin; failures are the last 6 draws.
    np.testing.assert_array_equal(m.n, [[0, 10], [10, 0]])
    np.testing.assert_array_equal(m.failures, [[0, 6], [0, 0]])
    shown = ax.collections[0].get_array()
    np.testing.assert_allclose(np.ma.filled(shown, np.nan).ravel(), m.rate.ravel(), equal_nan=True)
    texts = sorted(t.get_text() for t in ax.texts if t.get_gid() == "bin-count")
    assert texts == ["0/10", "6/10"]


def test_sampled_parameters_are_the_spec_s_distributions_that_vary():
    assert profiles.sampled_parameters(two_variants()) == ["a", "b"]


def test_heatmap_outcome_rates_and_sobol_keep_their_legends_in_given_axes():
    cell = np.repeat(np.arange(4), 3)
    outcome = np.array([0, 0, 1, 0, 0, 0, 2, 2, 2, 0, 1, 1], np.int8)
    grid = jd.Results(
        {"cell": cell, "outcome": outcome, "settle_step": np.where(outcome == 0, 5, -1)},
        grid_axes=[("p", [1, 2]), ("d", [0, 1])],
    )
    fig, (left, right) = axes_of_my_own()
    plots.plot_grid_heatmap(grid, "settle_median", ax=left)  # a cell with no converged draw: a legend entry
    plots.plot_outcome_rates(grid, by="p", ax=right)
    assert not fig.legends and left.get_legend() is not None and right.get_legend() is not None
    sobol = SobolResult(
        names=("a", "b"),
        n=8,
        n_runs=32,
        seed=1,
        indices={
            out: {
                "S1": np.array([0.1, 0.5]),
                "S1_conf": np.full(2, 0.1),
                "ST": np.array([0.2, 0.7]),
                "ST_conf": np.full(2, 0.1),
            }
            for out in ("failure", "log10_settle")
        },
        constant={},
        means={"failure": 0.3, "log10_settle": 1.2},
        outputs={"failure": "not converged", "log10_settle": "log10(1 + settle step)"},
    )
    fig, axes = axes_of_my_own()
    got, drawn = plots.plot_sobol(sobol, ax=axes)
    assert got is fig and list(drawn) == list(axes) and not fig.legends and not fig.get_suptitle()
    assert all(len(ax.patches) == 4 and ax.get_legend() is not None for ax in axes)
    with pytest.raises(ValueError, match="one per output"):
        plots.plot_sobol(sobol, ax=axes[0])


def test_show_figures_draws_a_no_grid_study_s_figures(tmp_path, capsys):
    results = two_variants()
    results.save(tmp_path / "results.npz")
    assert cli.main(["show", tmp_path, "--figures"]) == 0
    wrote = [line.removeprefix("wrote ") for line in capsys.readouterr().out.splitlines() if line.startswith("wrote")]
    expected = [f.file for f in study_figures(results)]
    assert expected == ["settle_cdf.png", "parameter_a.png", "parameter_b.png", "failure_map_a_b.png"]
    assert [str(tmp_path / name) for name in expected] == wrote[-len(expected) :]
    for name in expected:
        assert (tmp_path / name).read_bytes().startswith(b"\x89PNG"), name
