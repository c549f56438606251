"""Settling as engineers define it: besides the relative tolerance (``|x| <= settle_tol |x0|``), a percentage band
(``settle_pct``, percent of ``|x0|``) and an absolute band (``settle_abs``: ``|x| <= settle_abs``) in [metrics],
one of the three; the scan's ``settle_step`` is the numpy rule's on the same trajectories."""

from __future__ import annotations

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay.loop import metrics


def test_an_absolute_band_by_hand():
    x = [2.0, 0.5, -0.05, 0.2, 0.01, 0.0]
    # |x| <= 0.1 from step 4 on (0.2 at step 3 is the last sample outside); |x| <= 0.3 from step 3 on.
    assert int(metrics.settle_step(x, None, absolute=0.1)) == 4
    assert int(metrics.settle_step(x, None, absolute=0.3)) == 2
    assert int(metrics.settle_step(x, None, absolute=0.2)) == 2  # the band is closed: |x| = 0.2 is inside
    assert int(metrics.settle_step([0.0, 0.5, 0.0], None, absolute=0.1)) == 2  # x0 = 0 changes nothing
    assert int(metrics.settle_step(x, None, absolute=1e-3)) == 5
    with pytest.raises(ValueError, match="absolute must be a finite number > 0"):
        metrics.settle_step(x, None, absolute=0.0)


def _spec(**band):
    return jd.SweepSpec.from_dict(
        dict(
            seed=5,
            n_draws=24,
            n_steps=150,
            T=0.1,
            x0={"uniform": [-3.0, 3.0]},
            plant={"a": {"uniform": [0.0, 0.8]}, "b": {"uniform": [5.0, 20.0]}, "tau": {"uniform": [0.0, 0.3]}},
            regulator={"p": 3, "theta0": {"nominal": {"a": 0.4, "b": 12.0}}},
            metrics=band,
        )
    )


@pytest.mark.parametrize("band", [{"settle_abs": 1e-3}, {"settle_abs": 0.05}, {"settle_pct": 2.0}])
def test_the_scan_settles_by_the_band_as_the_numpy_rule_does(band):
    spec = _spec(**band)
    results = jd.run_sweep(spec, progress=False, devices=1, keep_trajectories=list(range(spec.n_draws)))
    x = results.trajectories["x"]
    if "settle_abs" in band:
        expected = metrics.settle_step(x, None, absolute=band["settle_abs"])
    else:
        expected = metrics.settle_step(x, band["settle_pct"] / 100.0)
    converged = results.columns["outcome"] == jd.OUTCOMES.index("converged")
    assert converged.sum() >= 12
    np.testing.assert_array_equal(results.columns["settle_step"][converged], expected[converged])


def test_a_percentage_band_is_the_relative_tolerance_in_percent():
    assert _spec(settle_pct=2.0) == _spec(settle_tol=0.02)
    assert _spec(settle_abs=0.05).settle_tol is None and _spec(settle_abs=0.05).settle_abs == 0.05
    again = jd.SweepSpec.from_toml_text(_spec(settle_abs=0.05).to_toml())
    assert again == _spec(settle_abs=0.05)


@pytest.mark.parametrize(
    "band, message",
    [
        ({"settle_abs": 0.0}, "metrics.settle_abs must be a finite number > 0"),
        ({"settle_abs": float("inf")}, "metrics.settle_abs must be a finite number > 0"),
        ({"settle_pct": 100.0}, r"metrics.settle_pct must be in \(0, 100\)"),
        ({"settle_pct": 0.0}, r"metrics.settle_pct must be in \(0, 100\)"),
        ({"settle_abs": 0.1, "settle_tol": 1e-3}, "give one settling band"),
        ({"settle_pct": 2.0, "settle_abs": 0.1}, "give one settling band"),
    ],
)
def test_a_bad_band_is_a_value_error_naming_it(band, message):
    with pytest.raises(ValueError, match=message):
        _spec(**band)


def test_the_summary_gives_settling_in_seconds_with_the_spec_T():
    spec = _spec(settle_pct=2.0).evolve({"T": 0.05, "n_draws": 12})
    summary = jd.run_sweep(spec, progress=False, devices=1).summary()
    row = summary.rows[0]
    assert row["settle_median"] is not None
    assert row["settle_time_median"] == pytest.approx(0.05 * row["settle_median"], rel=1e-12)
    assert row["settle_time_p90"] == pytest.approx(0.05 * row["settle_p90"], rel=1e-12)
    assert "settle med (s)" in str(summary)
