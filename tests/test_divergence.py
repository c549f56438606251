"""Past the divergence bound: the after-bound classes against the numpy reference, the exact rescaling, and the
extended-precision re-run (jaxdelay.loop.divergence, jaxdelay.loop.accumulate's after_bound columns)."""

from __future__ import annotations

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import reference
from jaxdelay.loop import divergence, metrics

SETTINGS = dict(phi_min=0.5, gamma_min=0.01)
WITHIN, RETURNED, OVERFLOWED, UNRESOLVED = range(4)
#: (plant, p, x0, P0, n_steps, divergence bound) and the class both the kernel and the reference reach.
#: The paper's example (45) at d = p = 5 undershoots to 4.16 (analyses section 1): past a bound of 3, then
#: converged. stable-gain-12 (tests/test_properties.py) overflows float64 near step 50 in both. The
#: integrator-gain-5 counterexample is finite and near 1e30 at step 75, outside the band at that horizon.
CASES = {
    "returned": (dict(phi=1.05, gamma1=1.0, gamma2=1.1, d=5), 5, 2.0, 5.0, 300, 3.0, RETURNED),
    "overflowed": (dict(phi=0.6, gamma1=12.0, gamma2=0.0, d=0), 0, 0.01, 30.0, 300, 1e12, OVERFLOWED),
    "grows, unresolved at the horizon": (dict(phi=1.0, gamma1=5.0, gamma2=0.0, d=0), 0, 5.0, 5.0, 75, 1e12, UNRESOLVED),
}


def spec(plant, p, x0, P0, n_steps, bound, after_bound=True, n_draws=1):
    return jd.SweepSpec.from_dict(
        {
            "seed": 0,
            "n_draws": n_draws,
            "n_steps": n_steps,
            "T": 0.1,
            "x0": x0,
            "plant": plant,
            "regulator": {"p": p, **SETTINGS, "P0": P0},
            "metrics": {"divergence_bound": bound, **({"after_bound": True} if after_bound else {})},
        }
    )


@pytest.mark.parametrize("name", list(CASES))
def test_the_kernels_after_bound_class_is_the_references(name):
    plant, p, x0, P0, n_steps, bound, expected = CASES[name]
    c = jd.run_sweep(spec(plant, p, x0, P0, n_steps, bound), progress=False).columns
    with np.errstate(all="ignore"):  # the overflowing case overflows in the reference too
        ref = reference.simulate(*plant.values(), p, x0, n_steps, P0=P0, **SETTINGS)
    assert c["outcome"][0] == jd.OUTCOMES.index("diverged")  # every case passed the bound first
    assert metrics.after_bound(ref["x"], ref["u"], ref["theta_hat"], 1e-3, bound) == expected
    assert c["after_bound"][0] == expected
    if expected == OVERFLOWED:
        assert c["overflow_step"][0] > c["diverge_step"][0]
    else:
        assert c["overflow_step"][0] == -1


def test_the_numpy_rule_on_hand_made_runs():
    theta = np.ones((4, 5, 3))
    x = np.array(
        [
            [1.0, 2.0, 0.5, 1e-4, 0.0],  # within the bound (10), settles
            [1.0, 20.0, 5.0, 1e-4, 1e-5],  # past it, then back in the band for good
            [1.0, 20.0, np.inf, np.nan, np.nan],  # past it, then not finite
            [1.0, 20.0, 30.0, 1e-4, 40.0],  # past it, finite, outside the band at the horizon
        ]
    )
    got = metrics.after_bound(x, np.zeros_like(x), theta, 1e-3, 10.0)
    assert got.tolist() == [WITHIN, RETURNED, OVERFLOWED, UNRESOLVED]
    theta[0, 3, 1] = np.nan  # a non-finite estimate alone is an overflow
    assert metrics.after_bound(x[:1], np.zeros((1, 5)), theta[:1], 1e-3, 10.0).tolist() == [OVERFLOWED]


def test_the_after_bound_columns_change_no_other_column():
    plant = {"a": {"uniform": [15.0, 25.0]}, "b": {"uniform": [5.0, 25.0]}, "tau": {"uniform": [0.0, 0.6]}}
    x0 = {"uniform": [-5.0, 5.0]}
    on = jd.run_sweep(spec(plant, 5, x0, 5.0, 200, 1e12, n_draws=64), progress=False).columns
    off = jd.run_sweep(spec(plant, 5, x0, 5.0, 200, 1e12, after_bound=False, n_draws=64), progress=False).columns
    assert set(on) - set(off) == {"after_bound", "overflow_step"}
    for name, column in off.items():
        np.testing.assert_array_equal(on[name], column, err_msg=name)
    # The region is strongly unstable: the sample holds every after-bound class but "within".
    assert {RETURNED, OVERFLOWED, UNRESOLVED} <= set(on["after_bound"].tolist())
    assert np.all((on["after_bound"] == WITHIN) == (on["outcome"] < jd.OUTCOMES.index("diverged")))


def test_rescaling_by_powers_of_two_changes_no_bit():
    """integrator-gain-5 passes 2^64 (where the rescaling starts) near step 70: the rescaled float64 run is the
    plain one, bit for bit, while the plain one is finite; and it is the reference loop's, to rounding."""
    args = (1.0, 5.0, 0.0, 0, 0, 5.0, 90)
    plain = divergence.continue_runs(*args, dtype="float64", rescale=False, **SETTINGS)
    scaled = divergence.continue_runs(*args, dtype="float64", **SETTINGS)
    assert np.all(plain["bits"] == 0) and scaled["bits"][0].max() > 0  # the run was rescaled
    finite = np.isfinite(plain["x"][0])
    assert finite.sum() > 75
    unscaled = np.ldexp(scaled["x"][0], scaled["bits"][0])
    np.testing.assert_array_equal(unscaled[finite], plain["x"][0][finite])
    ref = np.log10(np.abs(reference.simulate(*args, **SETTINGS)["x"][:60]))
    np.testing.assert_allclose(scaled["log10_abs_x"][0][:60], ref, rtol=0, atol=1e-9)
    wide = divergence.continue_runs(*args, dtype="longdouble", **SETTINGS)  # x87 extended where numpy has it
    np.testing.assert_allclose(wide["log10_abs_x"][0][:60], ref, rtol=0, atol=1e-9)


def test_the_extended_precision_rerun_decides_what_float64_cannot():
    """integrator-gain-5 for 150 steps: 50 and 100 digits agree on every step (the exact run), the float64 run
    parts from it once past the bound, and the exact run has passed 1e40 and started back down."""
    args = (1.0, 5.0, 0.0, 0, 0, 5.0, 150)
    exact = divergence.resolve(*args, **SETTINGS, P0=5.0, digits=(50, 100))
    assert (exact["digits"], exact["checked_against"], exact["agreed_steps"]) == (100, 50, 150)
    y = exact["log10_abs_x"]
    fast = divergence.continue_runs(*args, dtype="float64", **SETTINGS)["log10_abs_x"][0]
    assert 60 < divergence.agreed_steps(fast, y, 0.01) < 100
    np.testing.assert_allclose(y[:50], fast[:50], rtol=0, atol=1e-9)  # before the bound they are one run
    assert y.max() > 40 and y[-1] < y.max() - 5


def test_classify_reads_growth_return_and_neither():
    k = np.arange(1000.0)
    wiggle = 0.5 * np.sin(k)
    assert divergence.classify(12.0 + 0.3 * k + wiggle, -3.0)[0] == "grows"
    rate = divergence.classify(12.0 + 0.3 * k + wiggle, -3.0)[1]
    assert rate == pytest.approx(0.3, abs=0.01)
    peak_then_back = np.where(k < 300, 0.3 * k, 90.0 - 0.3 * (k - 300))
    assert divergence.classify(peak_then_back, -3.0) == ("returned", pytest.approx(-0.3))  # the rate as it is
    assert divergence.classify(np.r_[peak_then_back[:-1], -np.inf], -3.0)[0] == "returned"  # x = 0 exactly
    assert divergence.classify(np.full(1000, 20.0) + wiggle, -3.0)[0] == "undecided"
    # Growth over too few steps is not called growth: a region-A run rose for 270 steps, to 1e216, and came back.
    assert divergence.classify(12.0 + 0.3 * k[:300], -3.0)[0] == "undecided"
    assert divergence.classify(12.0 + 0.3 * k[:300], -3.0, min_steps=200)[0] == "grows"


def test_after_bound_in_a_spec_is_held_only_when_true():
    plant = dict(phi=1.05, gamma1=1.0, gamma2=1.1, d=5)
    off, on = spec(plant, 5, 2.0, 5.0, 50, 3.0, after_bound=False), spec(plant, 5, 2.0, 5.0, 50, 3.0)
    explicit = off.to_dict()
    explicit["metrics"]["after_bound"] = False
    assert jd.SweepSpec.from_dict(explicit) == off  # the same fingerprint as a spec written before the key
    assert "after_bound" not in off.to_dict()["metrics"] and on.to_dict()["metrics"]["after_bound"] is True
    assert jd.SweepSpec.from_toml_text(on.to_toml()) == on and on.after_bound and not off.after_bound
    explicit["metrics"]["after_bound"] = "yes"
    with pytest.raises(ValueError, match="metrics.after_bound must be true or false"):
        jd.SweepSpec.from_dict(explicit)
