"""The regulator's options of issue 7: projection="metric" keeps Lemma 1, rls="ud" equals (18), their
validation, and the rounding-sensitivity columns of a sweep.

The kernel against the independent reference for every option is in tests/test_kernel.py; the
metric projection alone against brute force and KKT in tests/test_metric_projection.py, and the U-D
update alone in tests/test_rls_factored.py.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given
from test_properties import BATCH, IN_ASSUMPTIONS, STEPS, kernel_runs
from test_sweep import assert_same_columns, small_spec

import jaxdelay as jd
from jaxdelay import paper, testing
from jaxdelay.study.engine import X0_NUDGE
from jaxdelay.study.spec import SweepSpec


def with_options(batch: testing.Draw, **options) -> testing.Draw:
    return batch._replace(config=dataclasses.replace(batch.config, **options))


def lyapunov_rises(run) -> np.ndarray:
    """Steps of a run (within its checked horizon) where V (24) rose by more than rounding, 1e-9 relative
    (the sweep's documented ``n_lyapunov_increase`` rule)."""
    V, V_prev = run.V[1 : run.horizon], run.V[: run.horizon - 1]
    return np.flatnonzero(V - V_prev > 1e-9 * V_prev) + 1


@given(testing.batches(BATCH, **IN_ASSUMPTIONS))
def test_metric_projection_never_lets_V_rise(batch):
    """Lemma 1 with (27) made true: inside Assumptions 1-3 (true theta in the feasible set), V is
    non-increasing on every step, projected or not, up to rounding."""
    for run in kernel_runs(with_options(batch, projection="metric"), STEPS):
        assert lyapunov_rises(run).size == 0, f"V rose at steps {lyapunov_rises(run)} in {run!r}"


def test_metric_projection_fixes_the_27_counterexample():
    """The delay-free integrator where the paper's L lets V rise and x diverge (tests/test_properties.py):
    with the metric projection V never rises (L acts on one step here) and the loop converges."""
    draw = testing.Draw(jd.DiscretePlant(1.0, 5.0, 0.0, 0), paper.config(0), 5.0)
    paper_run = kernel_runs(testing.stack([draw] * BATCH), STEPS)[0]
    assert lyapunov_rises(paper_run).size > 5
    run = kernel_runs(with_options(testing.stack([draw] * BATCH), projection="metric"), STEPS)[0]
    assert lyapunov_rises(run).size == 0 and run.projected.sum() >= 1
    traj = jd.simulate(draw.plant, dataclasses.replace(draw.config, projection="metric"), 5.0, 1500)
    assert abs(traj.x[-1]) < 1e-8


def test_ud_equals_covariance_form_on_well_conditioned_runs():
    """The paper's 12 cases (well conditioned: |x| stays below 5): x, theta_hat and P_k of the two forms
    of (18) agree to 1e-10 of their magnitude over all 400 steps (with the metric projection too: see
    tests/test_kernel.py, where both agree with the reference)."""
    for p, ds in ((5, np.arange(0, 6)), (10, np.arange(5, 11))):
        traces = [
            testing.kernel_trace(paper.plant(ds), jd.RegulatorConfig(p, 0.5, 0.01, rls=rls), paper.X0, 400)
            for rls in ("covariance", "ud")
        ]
        for name in ("x", "u", "theta_hat", "P"):
            a, b = getattr(traces[0], name), getattr(traces[1], name)
            scale = np.abs(a).reshape(len(ds), -1).max(axis=1).reshape((-1,) + (1,) * (a.ndim - 1))
            assert np.all(np.abs(a - b) <= 1e-10 * scale), name


def test_config_rejects_unknown_options():
    with pytest.raises(ValueError, match="projection must be one of 'paper', 'metric', got 'euclid'"):
        jd.RegulatorConfig(2, 0.5, 0.01, projection="euclid")
    with pytest.raises(ValueError, match="rls must be one of 'covariance', 'ud', got 'qr'"):
        jd.RegulatorConfig(2, 0.5, 0.01, rls="qr")


def spec_with(**sections) -> SweepSpec:
    d = small_spec().to_dict()
    for name, table in sections.items():
        d[name] = {**d.get(name, {}), **table}
    return SweepSpec.from_dict(d)


@pytest.mark.parametrize(
    "sections,match",
    [
        ({"regulator": {"projection": "clip"}}, "regulator.projection must be one of 'paper', 'metric', got 'clip'"),
        ({"regulator": {"rls": 3}}, "regulator.rls must be one of 'covariance', 'ud', got 3"),
        ({"regulator": {"projection": {"choice": ["paper", "metric"]}}}, "regulator.projection must be one of"),
        ({"sensitivity": {}}, "sensitivity.peak_ratio_above is required"),
        ({"sensitivity": {"peak_ratio_above": 0.0}}, "sensitivity.peak_ratio_above must be > 0"),
        ({"sensitivity": {"peak_ratio_above": 10.0, "x0": 1}}, "sensitivity.x0 is not a known key"),
    ],
    ids=repr,
)
def test_spec_rejects_bad_options(sections, match):
    with pytest.raises(ValueError, match=match):
        spec_with(**sections)


def test_spec_options_are_in_the_fingerprint_and_defaults_are_implicit():
    base = small_spec()
    assert spec_with(regulator={"projection": "paper", "rls": "covariance"}).fingerprint() == base.fingerprint()
    variants = [
        spec_with(regulator={"projection": "metric"}),
        spec_with(regulator={"rls": "ud"}),
        spec_with(sensitivity={"peak_ratio_above": 10.0}),
    ]
    assert len({base.fingerprint(), *(v.fingerprint() for v in variants)}) == 4
    assert variants[0].options == jd.Options("metric", "covariance") and base.options == jd.Options()
    assert SweepSpec.from_dict(variants[2].to_dict()) == variants[2] and variants[2].sensitivity_threshold == 10.0


#: A study inside Assumptions 1-3 (p = 10, long horizon) where draw 31 changes outcome class under
#: x0 (1 + 1e-12) or the other form of (18): found by running 200 draws of it.
SENSITIVE_SPEC = dict(
    seed=0,
    n_draws=40,
    n_steps=1500,
    T=0.1,
    x0={"uniform": [-5.0, 5.0]},
    plant={
        "a": {"uniform": [-2.0, 2.0]},
        "b": {"uniform": [0.1, 3.0]},
        "d": {"integers": [0, 10]},
        "delay_fraction": {"uniform": [0.0, 1.0]},
    },
    regulator={"p": 10},
    sensitivity={"peak_ratio_above": 100.0},
)
PLANTED = 31


@pytest.fixture(scope="module")
def sensitive_run():
    return jd.run_sweep(SweepSpec.from_dict(SENSITIVE_SPEC), chunk_size=16, devices=1, progress=False)


def test_sensitivity_columns(sensitive_run):
    cols = sensitive_run.columns
    np.testing.assert_array_equal(cols["sensitivity_checked"], cols["peak_ratio"] > 100.0)
    assert not np.any(cols["sensitive"] & ~cols["sensitivity_checked"]), "only re-run draws can be sensitive"
    assert cols["sensitive"][PLANTED] and cols["sensitive"].sum() < cols["sensitivity_checked"].sum()
    # The planted draw's re-runs, by hand: one of them lands in another outcome class.
    spec = SweepSpec.from_dict(SENSITIVE_SPEC)
    row = {name: cols[name][PLANTED] for name in ("phi", "gamma1", "gamma2", "d", "x0")}
    plant = jd.DiscretePlant(row["phi"], row["gamma1"], row["gamma2"], row["d"])
    classes = set()
    for rls, x0 in (("covariance", row["x0"]), ("covariance", row["x0"] * (1 + X0_NUDGE)), ("ud", row["x0"])):
        traj = jd.simulate(plant, jd.RegulatorConfig(10, 0.5, 0.01, rls=rls), x0, spec.n_steps)
        with np.errstate(invalid="ignore"):
            failed = not np.all(np.abs(traj.x) <= spec.divergence_bound)
        classes.add("failed" if failed else "converged" if abs(traj.x[-1]) <= 1e-3 * abs(x0) else "not_settled")
    assert len(classes) > 1, classes
    summary = sensitive_run.summary().rows[0]
    assert (
        summary["sensitive_count"] == cols["sensitive"].sum() and summary["sensitive_low"] <= summary["sensitive_rate"]
    )
    assert "sensitive" in str(sensitive_run.summary())


def test_sensitivity_columns_only_when_switched_on():
    results = jd.run_sweep(small_spec(n_draws=8), chunk_size=8, devices=1, progress=False)
    assert "sensitive" not in results.columns and "sensitivity_checked" not in results.columns
    assert "sensitive_count" not in results.summary().rows[0] and "sensitive" not in str(results.summary())


@pytest.fixture(scope="module")
def options_baseline():
    spec = spec_with(regulator={"projection": "metric", "rls": "ud"}, sensitivity={"peak_ratio_above": 2.0})
    return spec, jd.run_sweep(spec, chunk_size=7, devices=1, progress=False)


@pytest.mark.parametrize("chunk_size", [1, 256])
def test_chunk_size_does_not_change_any_draw_with_the_options(options_baseline, chunk_size):
    """Bitwise batch invariance holds for the metric projection, the U-D form and the re-runs."""
    spec, baseline = options_baseline
    assert baseline.columns["sensitivity_checked"].any()
    assert_same_columns(jd.run_sweep(spec, chunk_size=chunk_size, devices=1, progress=False), baseline)
