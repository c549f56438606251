"""jaxdelay.plots sweep figures on a hand-built Results (no sweep): image arrays, missing cells,
annotations, the d = p bound line, outcome-rate bars against hand counts, errors, PNG output."""

import math

import numpy as np
import pytest
from matplotlib.collections import LineCollection
from matplotlib.colors import LogNorm
from matplotlib.container import BarContainer, ErrorbarContainer
from matplotlib.figure import Figure

from jaxdelay import plots
from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study.results import Results
from jaxdelay.study.stats import wilson_interval

CONV, NOT_SETTLED, DIV, NON_FINITE = range(4)
P_VALUES, D_VALUES = (1, 2, 3), (0, 1, 2, 3)
GRID = [("p", P_VALUES), ("d", D_VALUES)]  # 3 x 4, cell = 4 * i_p + i_d
# Outcomes per cell, chosen so that some cells have no converged draw (no settling step) and cell 11
# has no draws at all (no rate either).
CELL_OUTCOMES = {
    0: [CONV, CONV, CONV],
    1: [CONV, CONV, NOT_SETTLED],
    2: [CONV, DIV, DIV],
    3: [DIV, DIV, DIV],
    4: [CONV, CONV, CONV],
    5: [CONV, CONV, CONV],
    6: [CONV, NOT_SETTLED, DIV],
    7: [NON_FINITE, DIV, NOT_SETTLED],
    8: [CONV, CONV, CONV],
    9: [CONV, CONV],
    10: [CONV, CONV, CONV, DIV],
    11: [],
}


def make_results(grid=GRID, cell_outcomes=CELL_OUTCOMES, seed=0, pd_columns=True):
    rng = np.random.default_rng(seed)
    cell = np.array([c for c, outs in cell_outcomes.items() for _ in outs], dtype=np.int64)
    outcome = np.array([o for outs in cell_outcomes.values() for o in outs], dtype=np.int8)
    n = cell.size
    settle = np.where(outcome == CONV, rng.integers(0, 400, n), -1).astype(np.int64)
    # Ratios near 1 for converged draws, huge for the rest, so the log colour scale is exercised.
    peak_ratio = np.where(outcome == CONV, 1.0 + rng.random(n), 10.0 ** rng.uniform(8, 12, n))
    # A rate for the draws that did not fail (some negative: growing), none for the failed ones; an excess
    # over the oracle's settling that can be negative by a step or two.
    decay_defined = (outcome == CONV) | (outcome == NOT_SETTLED)
    columns = {
        "draw": np.arange(n, dtype=np.int64),
        "cell": cell,
        "outcome": outcome,
        "settle_step": settle,
        "peak_ratio": peak_ratio,
        "decay_defined": decay_defined,
        "decay_rate": np.where(decay_defined, rng.uniform(-0.05, 0.3, n), 0.0),
        "excess_settle": np.where(outcome == CONV, rng.integers(-2, 60, n), 400).astype(np.int64),
        # A transient rate for the converged draws only (the others did not fall six decades).
        "transient_defined": outcome == CONV,
        "transient_rate": np.where(outcome == CONV, rng.uniform(0.05, 5.0, n), 0.0),
    }
    if pd_columns:  # the p and d of each draw, as on the 3 x 4 GRID
        i_p, i_d = np.unravel_index(cell, (len(P_VALUES), len(D_VALUES)))
        columns["p"] = np.asarray(P_VALUES, dtype=np.int64)[i_p]
        columns["d"] = np.asarray(D_VALUES, dtype=np.int64)[i_d]
    return Results(columns, grid_axes=grid)


@pytest.fixture(scope="module")
def results():
    return make_results()


def expected_grid(results, value):
    """The summary value per (i_p, i_d), NaN where the summary has none."""
    out = np.full((len(P_VALUES), len(D_VALUES)), np.nan)
    for row in results.summary().rows[1:]:
        i, j = divmod(row["cell"], len(D_VALUES))
        if value == "failure_rate":
            v = None if row["converged_rate"] is None else 1.0 - row["converged_rate"]
        else:
            v = row[value]
        if v is not None:
            out[i, j] = v
    return out


def cell_texts(ax, gid="cell-value"):
    """{(row, column): text} of the annotations."""
    out = {}
    for t in ax.texts:
        if t.get_gid() == gid:
            x, y = t.get_position()
            out[(round(y), round(x))] = t.get_text()
    return out


# --- plot_grid_heatmap ------------------------------------------------------------------------------------


def test_heatmap_returns_figure_with_map_and_colourbar(results):
    fig, axes = plots.plot_grid_heatmap(results)
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 2 and list(axes) == fig.axes
    assert axes[0].get_xlabel().startswith("d") and axes[0].get_ylabel().startswith("p")
    assert "settling step" in axes[1].get_ylabel()


@pytest.mark.parametrize("value", plots.HEATMAP_VALUES)
def test_heatmap_image_is_the_summary_masked_where_missing(results, value):
    fig, axes = plots.plot_grid_heatmap(results, value)
    image = axes[0].images[0].get_array()
    expected = expected_grid(results, value)
    assert image.shape == (3, 4)
    missing = np.isnan(expected)
    assert missing.any() and not missing.all()  # the fixture really has missing cells for every value
    np.testing.assert_array_equal(np.ma.getmaskarray(image), missing)
    np.testing.assert_allclose(np.asarray(image[~missing]), expected[~missing], rtol=1e-12)


def test_decay_rate_and_excess_settle_maps_are_medians_of_their_draws(results):
    """Computed here from the columns: the decay rate over the draws with one, the excess over converged draws."""
    c = results.columns
    for value, column, use in (
        ("decay_rate_median", "decay_rate", c["decay_defined"]),
        ("transient_rate_median", "transient_rate", c["transient_defined"]),
        ("excess_settle_median", "excess_settle", c["outcome"] == CONV),
    ):
        image = plots.plot_grid_heatmap(results, value)[1][0].images[0].get_array()
        for cell in range(len(P_VALUES) * len(D_VALUES)):
            i, j = divmod(cell, len(D_VALUES))
            chosen = c[column][(c["cell"] == cell) & use]
            if chosen.size:
                assert image[i, j] == pytest.approx(float(np.median(chosen)), rel=1e-12)
            else:
                assert np.ma.getmaskarray(image)[i, j]


def test_missing_cells_are_not_zero_and_are_explained(results):
    fig, axes = plots.plot_grid_heatmap(results, "settle_median")
    expected = expected_grid(results, "settle_median")
    assert np.isnan(expected[0, 3]) and np.isnan(expected[2, 3])  # all diverged; no draws
    legend_text = " ".join(t.get_text() for t in fig.legends[0].get_texts())
    assert "no converged draw" in legend_text
    # The rate map's only missing cell is the empty one, and says so.
    fig, axes = plots.plot_grid_heatmap(results, "converged_rate")
    assert np.ma.getmaskarray(axes[0].images[0].get_array()).sum() == 1
    assert "no draws" in " ".join(t.get_text() for t in fig.legends[0].get_texts())


@pytest.mark.parametrize("value", plots.HEATMAP_VALUES)
def test_annotations_match_the_summary(results, value):
    fig, axes = plots.plot_grid_heatmap(results, value)
    expected = expected_grid(results, value)
    texts = cell_texts(axes[0])
    assert set(texts) == {(int(i), int(j)) for i, j in zip(*np.nonzero(~np.isnan(expected)), strict=True)}
    for (i, j), text in texts.items():
        # 3-4 significant figures (2 for ratios >= 1e4, written like 6.4e11)
        assert float(text) == pytest.approx(expected[i, j], rel=0.05 if float(text) >= 1e4 else 5e-3, abs=5e-4)


def test_settling_annotations_show_how_many_draws_converged(results):
    fig, axes = plots.plot_grid_heatmap(results, "settle_median")
    counts = cell_texts(axes[0], "cell-count")
    assert counts[(0, 1)] == "2/3" and counts[(1, 2)] == "1/3" and counts[(2, 2)] == "3/4"
    assert (0, 0) not in counts  # all converged: nothing to add
    assert not cell_texts(plots.plot_grid_heatmap(results, "converged_rate")[1][0], "cell-count")


@pytest.mark.parametrize("value", ["settle_median", "settle_p90"])
def test_settling_maps_use_a_log_scale_spanning_the_cells(results, value):
    """A linear scale set by the slow d > p cells makes the fast d <= p ones one shade: the scale is log,
    from the smallest positive cell value to the largest."""
    _, axes = plots.plot_grid_heatmap(results, value)
    norm = axes[0].images[0].norm
    expected = expected_grid(results, value)
    positive = expected[np.isfinite(expected) & (expected > 0)]
    assert isinstance(norm, LogNorm)
    assert (norm.vmin, norm.vmax) == (positive.min(), positive.max())


def test_censored_settling_cells_are_outlined_even_without_annotations(results):
    """Cells where some draws did not converge (0,1), (0,2), (1,2), (2,2) of CELL_OUTCOMES are outlined; fully
    converged and empty cells are not; rate maps outline nothing."""
    for annotate in (True, False):
        fig, axes = plots.plot_grid_heatmap(results, "settle_median", annotate=annotate)
        outlined = {
            (round(p.get_y() + 0.45), round(p.get_x() + 0.45)) for p in axes[0].patches if p.get_gid() == "censored"
        }
        assert outlined == {(0, 1), (0, 2), (1, 2), (2, 2)}
        assert "censored" in " ".join(t.get_text() for t in fig.legends[0].get_texts())
    _, axes = plots.plot_grid_heatmap(results, "failure_rate")
    assert not [p for p in axes[0].patches if p.get_gid() == "censored"]


def test_annotation_can_be_switched_off_and_is_off_on_big_grids(results):
    assert not cell_texts(plots.plot_grid_heatmap(results, annotate=False)[1][0])
    big = make_results(
        grid=[("a", tuple(range(16))), ("b", tuple(range(16)))],
        cell_outcomes={c: [CONV] for c in range(256)},
        pd_columns=False,
    )
    fig, axes = plots.plot_grid_heatmap(big, "converged_rate")
    assert axes[0].images[0].get_array().shape == (16, 16)
    assert not cell_texts(axes[0])


def test_heatmap_axes_can_be_swapped(results):
    _, axes = plots.plot_grid_heatmap(results, "settle_p90")
    _, swapped = plots.plot_grid_heatmap(results, "settle_p90", x="p", y="d")
    a, b = axes[0].images[0].get_array(), swapped[0].images[0].get_array()
    assert b.shape == (4, 3)
    np.testing.assert_array_equal(np.ma.getmaskarray(b), np.ma.getmaskarray(a).T)
    np.testing.assert_array_equal(b.filled(-1.0), a.filled(-1.0).T)
    assert swapped[0].get_xlabel().startswith("p")
    # Only one of x, y given: the other is the first remaining grid axis.
    _, only_x = plots.plot_grid_heatmap(results, "settle_p90", x="p")
    assert only_x[0].get_ylabel().startswith("d")


def test_bound_line_runs_between_d_le_p_and_d_gt_p(results):
    fig, axes = plots.plot_grid_heatmap(results, "converged_rate")
    lines = [c for c in axes[0].collections if isinstance(c, LineCollection)]
    assert len(lines) == 1
    segments = {tuple(map(tuple, np.round(s, 6))) for s in lines[0].get_segments()}
    # d > p in (p=1, d=2..3) and (p=2, d=3): two vertical edges, two horizontal ones.
    assert segments == {
        ((1.5, -0.5), (1.5, 0.5)),
        ((2.5, 0.5), (2.5, 1.5)),
        ((1.5, 0.5), (2.5, 0.5)),
        ((2.5, 1.5), (3.5, 1.5)),
    }
    assert "d > p" in " ".join(t.get_text() for t in fig.legends[0].get_texts())
    # Other axis names: no bound line.
    other = make_results(grid=[("gain", P_VALUES), ("tau", D_VALUES)])
    _, axes = plots.plot_grid_heatmap(other, "converged_rate")
    assert not [c for c in axes[0].collections if isinstance(c, LineCollection)]


def test_more_than_two_axes_pool_the_others(results):
    # Split every cell's draws over a third axis q: pooling over q gives back the 2-axis summary.
    cols = results.columns
    q = np.arange(len(results)) % 2
    three = Results({**cols, "cell": (q * 12 + cols["cell"]).astype(np.int64)}, grid_axes=[("q", (0, 1)), *GRID])
    for value in ("settle_median", "failure_rate", "peak_ratio_p90"):
        _, axes = plots.plot_grid_heatmap(three, value, x="d", y="p")
        _, ref = plots.plot_grid_heatmap(results, value)
        a, b = axes[0].images[0].get_array(), ref[0].images[0].get_array()
        np.testing.assert_array_equal(np.ma.getmaskarray(a), np.ma.getmaskarray(b))
        np.testing.assert_allclose(a.filled(-1.0), b.filled(-1.0), rtol=1e-12)
        assert "pooled over q" in axes[0].get_title()


def test_heatmap_rejects_bad_arguments(results):
    with pytest.raises(ValueError, match="value must be one of .*settle_median.*failure_rate.*peak_ratio_median"):
        plots.plot_grid_heatmap(results, "settle_mean")
    with pytest.raises(ValueError, match=r"x must be one of the grid axes \['p', 'd'\]"):
        plots.plot_grid_heatmap(results, x="tau")
    with pytest.raises(ValueError, match="two different grid axes"):
        plots.plot_grid_heatmap(results, x="p", y="p")
    one_axis = make_results(grid=[("p", tuple(range(12)))])
    with pytest.raises(ValueError, match="at least two axes"):
        plots.plot_grid_heatmap(one_axis)


# --- plot_outcome_rates -----------------------------------------------------------------------------------


def hand_rates(results, key):
    groups = np.unique(key)
    counts = np.array([[np.sum((key == g) & (results.columns["outcome"] == o)) for o in range(4)] for g in groups])
    return groups, counts


def test_outcome_rates_by_p_minus_d_against_hand_counts(results):
    fig, axes = plots.plot_outcome_rates(results)
    assert isinstance(fig, Figure) and len(fig.axes) == 1 and list(axes) == fig.axes
    ax = axes[0]
    groups, counts = hand_rates(results, results.columns["p"] - results.columns["d"])
    assert groups.tolist() == [-2, -1, 0, 1, 2, 3]  # cell 11 (p - d = 0) is empty but p - d = 0 is not
    n = counts.sum(axis=1)
    bars = [c for c in ax.containers if isinstance(c, BarContainer)]
    assert len(bars) == len(OUTCOMES)
    bottom = np.zeros(len(groups))
    for o, container in enumerate(bars):
        heights = np.array([patch.get_height() for patch in container.patches])
        np.testing.assert_allclose(heights, counts[:, o] / n, rtol=1e-12)
        np.testing.assert_allclose([patch.get_y() for patch in container.patches], bottom, atol=1e-12)
        bottom += heights
    np.testing.assert_allclose(bottom, 1.0)
    # Wilson interval on the converged share.
    (errorbar,) = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    low, high = wilson_interval(counts[:, 0], n)
    segments = errorbar.lines[2][0].get_segments()
    np.testing.assert_allclose([s[0][1] for s in segments], low, atol=1e-12)
    np.testing.assert_allclose([s[1][1] for s in segments], high, atol=1e-12)
    # n per bar, tick labels, legend.
    assert [t.get_text() for t in ax.texts if t.get_gid() == "group-n"] == [f"n={k}" for k in n]
    assert [t.get_text() for t in ax.get_xticklabels()] == [str(g) for g in groups]
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert all(name in legend for name in OUTCOMES)
    assert any("Wilson" in t for t in legend) and any("beyond the bound" in t for t in legend)
    assert ax.get_xlabel().startswith("p - d") and ax.get_ylabel() == "fraction of draws"


def test_outcome_rates_by_a_grid_axis(results):
    fig, axes = plots.plot_outcome_rates(results, by="d")
    groups, counts = hand_rates(results, results.columns["d"])
    bars = [c for c in axes[0].containers if isinstance(c, BarContainer)]
    heights = np.array([patch.get_height() for patch in bars[CONV].patches])
    np.testing.assert_allclose(heights, counts[:, CONV] / counts.sum(axis=1))
    assert [t.get_text() for t in axes[0].get_xticklabels()] == ["0", "1", "2", "3"]
    # Without p and d columns the default is the first grid axis, taken from the cell index.
    other = make_results(grid=[("gain", (10, 20, 30)), ("tau", D_VALUES)], pd_columns=False)
    fig, axes = plots.plot_outcome_rates(other)
    assert axes[0].get_xlabel() == "gain"
    assert [t.get_text() for t in axes[0].texts if t.get_gid() == "group-n"] == ["n=12", "n=12", "n=9"]


def test_outcome_rates_split_not_settled_into_decaying_and_growing():
    plain = make_results()
    columns = dict(plain.columns)
    columns["growing"] = (columns["outcome"] == NOT_SETTLED) & (columns["decay_rate"] <= 0.0)
    columns["growing"][np.flatnonzero(columns["outcome"] == NOT_SETTLED)[0]] = True  # at least one growing
    fig, axes = plots.plot_outcome_rates(Results(columns, grid_axes=GRID), by="d")
    key = columns["d"]
    groups = np.unique(key)
    n = np.array([np.sum(key == g) for g in groups])
    not_settled = columns["outcome"] == NOT_SETTLED
    expected = {
        "not_settled, decaying": [np.sum((key == g) & not_settled & ~columns["growing"]) for g in groups],
        "not_settled, growing": [np.sum((key == g) & columns["growing"]) for g in groups],
    }
    bars = {c.get_label(): c for c in axes[0].containers if isinstance(c, BarContainer)}
    assert list(bars) == ["converged", "not_settled, decaying", "not_settled, growing", "diverged", "non_finite"]
    for label, count in expected.items():
        np.testing.assert_allclose([patch.get_height() for patch in bars[label].patches], np.array(count) / n)
    assert sum(expected["not_settled, growing"]) >= 1 and bars["not_settled, growing"].patches[0].get_hatch() == "///"
    tops = [bars["non_finite"].patches[i].get_y() + bars["non_finite"].patches[i].get_height() for i in range(4)]
    np.testing.assert_allclose(tops, 1.0)
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "not_settled, growing" in legend and "not_settled" not in legend


def test_step_axes_give_a_step_in_seconds_where_the_spec_has_T(results):
    timed = Results(results.columns, spec={"T": 0.02}, grid_axes=GRID)
    _, axes = plots.plot_grid_heatmap(timed)
    assert axes[0].get_xlabel() == "d (plant delay, steps); 1 step = 0.02 s"
    assert axes[0].get_ylabel() == "p (regulator's delay bound, steps); 1 step = 0.02 s"
    _, axes = plots.plot_outcome_rates(timed)
    assert axes[0].get_xlabel().endswith("steps); 1 step = 0.02 s")
    _, axes = plots.plot_outcome_rates(timed, by="settle_step")
    assert axes[0].get_xlabel() == "settle_step; 1 step = 0.02 s"
    _, axes = plots.plot_outcome_rates(timed, by="peak_ratio")  # not in steps
    assert axes[0].get_xlabel() == "peak_ratio"
    _, axes = plots.plot_grid_heatmap(results)  # no spec, no T
    assert "1 step" not in axes[0].get_xlabel()


def test_outcome_rates_rejects_bad_by(results):
    with pytest.raises(ValueError, match=r"by must be one of \['p - d', 'p', 'd'\] or a numeric column, got 'q'"):
        plots.plot_outcome_rates(results, by="q")
    bare = Results({"outcome": np.array([0, 2], dtype=np.int8), "settle_step": np.array([3, -1])})
    with pytest.raises(ValueError, match="grid axis or 'p' and 'd' columns"):
        plots.plot_outcome_rates(bare)


# --- saving -----------------------------------------------------------------------------------------------


def test_save_writes_non_empty_pngs(results, tmp_path):
    for name, (fig, _) in {
        "heatmap.png": plots.plot_grid_heatmap(results, "peak_ratio_median", title="synthetic"),
        "rates.png": plots.plot_outcome_rates(results, title="synthetic"),
    }.items():
        path = plots.save(fig, tmp_path / name)
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
        assert math.isclose(fig.get_size_inches()[0] * 120, 900)
