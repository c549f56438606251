"""The study warnings: each rule fires just past its threshold and not just inside it, none fires on the paper's
own settings, and the command line prints them on stderr without changing its exit code.

Expected numbers are worked out by hand in each test (the box's gamma1 + gamma2 from b (1 - exp(-|a| T)) / |a|
or b T, the psi sum from 0.4 (p + 2)), never read from the module under test."""

import io
import math

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import cli
from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study.sobol import analyze
from jaxdelay.study.warnings import results_warnings, sobol_warnings, study_warnings

CONVERGED, NOT_SETTLED = OUTCOMES.index("converged"), OUTCOMES.index("not_settled")

TELEOP = {
    "T": 0.01,
    "n_draws": 4,
    "n_steps": 20,
    "x0": 1.0,
    "plant": {"a": {"uniform": [-1.0, 2.0]}, "b": {"uniform": [5.0, 40.0]}, "tau": {"uniform": [0.005, 0.06]}},
    "regulator": {"p": 8},
}


def spec(**changes):
    """The teleoperation box with top-level fields or dotted keys changed."""
    base = jd.SweepSpec.from_dict(TELEOP)
    return base.evolve({k.replace("__", "."): v for k, v in changes.items()})


def codes(s):
    return [w.code for w in study_warnings(s)]


def discrete(gamma1, p=3, **regulator):
    return jd.SweepSpec(
        T=0.1,
        n_draws=2,
        x0=1.0,
        plant={"phi": 1.05, "gamma1": gamma1, "gamma2": 0.05, "d": 0},
        regulator={"p": p, **regulator},
    )


# --- no warning where the paper's settings are -------------------------------------------------------------


def test_no_warning_on_the_default_study():
    assert study_warnings(jd.default_spec()) == []


@pytest.mark.parametrize(("p", "ds"), [(5, [0, 5]), (10, [5, 10])])
def test_no_warning_on_the_papers_section_4_setting(p, ds):
    paper = jd.SweepSpec(
        n_draws=6, x0=2.0, plant={"phi": 1.05, "gamma1": 1.0, "gamma2": 1.1, "d": {"integers": ds}}, regulator={"p": p}
    )
    assert study_warnings(paper) == []


# --- theta0_scale ----------------------------------------------------------------------------------------------


def test_teleoperation_box_warns_with_the_psi_sum_the_box_and_its_centre():
    (warning,) = study_warnings(spec())
    assert warning.code == "theta0_scale"
    assert str(warning).startswith("warning: the paper's theta_hat_0")
    assert "0.4 (p + 2) = 4 (p = 8)" in warning.message  # 0.4 * 10
    low = 5.0 * (1 - math.exp(-0.01)) / 1.0  # a = -1, b = 5: b (1 - exp(-|a| T)) / |a|
    high = 40.0 * (math.exp(0.02) - 1) / 2.0  # a = 2, b = 40
    assert f"[{low:.3g}, {high:.3g}]" in warning.message
    assert f"up to {4.0 / low:.3g}x" in warning.message
    assert "nominal = { a = 0.5, b = 22.5 }" in warning.message  # the middle of [-1, 2] and [5, 40]


def test_the_suggested_nominal_start_silences_it():
    assert study_warnings(spec(regulator__theta0={"nominal": {"a": 0.5, "b": 22.5}})) == []


@pytest.mark.parametrize(("gamma1", "fires"), [(0.149, True), (0.151, False)])
def test_paper_start_too_big_at_the_boundary(gamma1, fires):
    # p = 3: psi sum 0.4 * 5 = 2.0; the smallest gamma1 + gamma2 is gamma1 + 0.05: 0.199 (10.05x) or 0.201 (9.95x).
    assert ("theta0_scale" in codes(discrete({"uniform": [gamma1, 1.0]}))) is fires


@pytest.mark.parametrize(("b_high", "fires"), [(10.1, True), (9.9, False)])
def test_nominal_start_too_small_at_the_boundary(b_high, fires):
    # a = 0: gamma1 + gamma2 = b T, in [0.1, 0.1 b_high]; the nominal b = 1 puts 0.1 in the psi entries.
    s = spec(plant__a=0.0, plant__b={"uniform": [1.0, b_high]}, T=0.1, plant__tau=0.05, regulator__p=1)
    s = s.evolve({"regulator.theta0": {"nominal": {"a": 0.0, "b": 1.0}}})
    assert ("theta0_scale" in codes(s)) is fires
    if fires:
        assert f"b = {(1.0 + b_high) / 2:.4g}" in study_warnings(s)[0].message


@pytest.mark.parametrize(("psi", "fires"), [(0.033, True), (0.034, False)])
def test_vector_start_at_the_boundary(psi, fires):
    # p = 1: three psi entries, summing to 0.099 (10.1x below 1.0) or 0.102 (9.8x).
    s = jd.SweepSpec(
        T=0.1,
        n_draws=2,
        x0=1.0,
        plant={"phi": 1.05, "gamma1": 0.5, "gamma2": 0.5, "d": 0},
        regulator={"p": 1, "theta0": [1.05, psi, psi, psi]},
    )
    assert ("theta0_scale" in codes(s)) is fires


def test_oracle_has_no_estimate_to_warn_about():
    assert study_warnings(spec(controller="oracle")) == []


def test_a_variant_running_the_paper_regulator_is_checked():
    s = spec(controller="oracle", variants=[{"name": "paper", "controller": "paper"}])
    assert codes(s) == ["theta0_scale"]


# --- theta0_phi ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("high", "fires"), [(0.11, True), (0.1, False)])
def test_varying_phi_min_above_the_papers_start_at_the_boundary(high, fires):
    s = discrete(1.0, phi_min={"uniform": [0.05, high]})  # phi_min draws below high, up to it
    assert ("theta0_phi" in codes(s)) is fires


@pytest.mark.parametrize(("phi_min", "fires"), [(0.11, True), (0.1, False)])
def test_unprojected_start_outside_ls_set_at_the_boundary(phi_min, fires):
    s = discrete(1.0, phi_min=phi_min, project_theta0=False)
    assert ("theta0_phi" in codes(s)) is fires
    if fires:
        assert "project_theta0 = false" in study_warnings(s)[0].message


def test_a_fixed_phi_min_lifting_the_papers_start_is_the_documented_default():
    assert codes(discrete(1.0, phi_min=0.9)) == []


@pytest.mark.parametrize(("phi_min", "fires"), [(1.01, True), (1.0, False)])
def test_nominal_start_below_phi_min_at_the_boundary(phi_min, fires):
    # a = 0: phi_hat_0 = exp(0) = 1.
    s = spec(regulator__theta0={"nominal": {"a": 0.0, "b": 22.5}}, regulator__phi_min=phi_min)
    assert codes(s) == (["theta0_phi"] if fires else [])


# --- horizon ---------------------------------------------------------------------------------------------------


def results(n_not_settled, slowest, n=200, n_steps=100, growing=None):
    outcome = np.full(n, CONVERGED)
    outcome[:n_not_settled] = NOT_SETTLED
    settle = np.where(outcome == CONVERGED, 10, -1)
    settle[-1] = slowest
    columns = {"outcome": outcome, "settle_step": settle}
    if growing is not None:
        columns["growing"] = np.arange(n) < growing
    return jd.Results(columns, spec={"n_steps": n_steps})


@pytest.mark.parametrize(("k", "fires"), [(3, True), (2, False)])
def test_not_settled_rate_at_the_boundary(k, fires):
    # 1% of 200 draws is 2.
    found = results_warnings(results(k, slowest=50))
    assert [w.code for w in found] == (["horizon"] if fires else [])
    if fires:
        assert "n_steps = 100" in found[0].message and "3 of 200 draws (1.5%)" in found[0].message


def test_growing_draws_are_not_a_horizon_problem():
    assert results_warnings(results(3, slowest=50, growing=1)) == []  # 2 decaying of 200


@pytest.mark.parametrize(("slowest", "fires"), [(90, True), (89, False)])
def test_late_settling_at_the_boundary(slowest, fires):
    found = results_warnings(results(0, slowest=slowest))
    assert [w.code for w in found] == (["horizon"] if fires else [])
    if fires:
        assert "step 90, in the last 10%" in found[0].message


def test_a_tiny_sweep_stopped_just_after_settling(tmp_path):
    # The paper's plant with d = p = 1 settles near step 10: a horizon of 11 steps leaves it in the last 10%.
    s = jd.SweepSpec(
        n_draws=4,
        n_steps=11,
        x0={"uniform": [1.0, 2.0]},
        plant={"phi": 1.05, "gamma1": 1.0, "gamma2": 1.1, "d": 1},
        regulator={"p": 1},
    )
    r = jd.run_sweep(s, tmp_path / "out", progress=False, devices=1)
    settled = r.columns["settle_step"][r.columns["outcome"] == CONVERGED]
    assert settled.size and settled.max() >= 0.9 * 11  # the case this test needs
    (warning,) = results_warnings(r)
    assert f"n_steps = 11 may be too short: the slowest draw settled at step {settled.max()}" in warning.message


# --- sobol_failures ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("failures", "expected"), [(49, "49 failures"), (50, None), (0, None), (151, "49 converged")])
def test_sobol_failures_at_the_boundary(failures, expected):
    found = sobol_warnings(200, failures / 200)
    assert [w.message.split(" rest on ")[1][: len(expected)] for w in found] == ([expected] if expected else [])


def test_sobol_result_carries_the_warning():
    pytest.importorskip("SALib")
    seen = {}

    def model(X):
        seen["failure"] = (X[:, 0] > 0.9).astype(float)
        return {"failure": seen["failure"], "other": X[:, 0]}

    result = analyze({"num_vars": 1, "names": ["x"], "bounds": [[0.0, 1.0]]}, model, 16)
    k = int(seen["failure"].sum())
    assert 0 < k < 50  # 48 runs
    assert [w.code for w in result.warnings] == ["sobol_failures"]
    assert f"{k} failures of 48 runs" in result.warnings[0].message
    assert result.to_dict()["warnings"][0]["code"] == "sobol_failures"


# --- the command line ----------------------------------------------------------------------------------------------


def run_falsify(tmp_path, s, require):
    config = tmp_path / "box.toml"
    config.write_text(s.to_toml())
    out, err = io.StringIO(), io.StringIO()
    code = cli.main(["falsify", str(config), "--require", require, "--no-shrink"], out=out, err=err)
    return code, err.getvalue()


@pytest.mark.parametrize(("require", "code"), [("d >= 0", 0), ("d < 0", 1)])
def test_cli_prints_the_warning_on_stderr_and_keeps_the_exit_code(tmp_path, require, code):
    got, err = run_falsify(tmp_path, spec(), require)
    lines = err.splitlines()
    assert got == code
    assert len(lines) == 1 and lines[0].startswith("warning: the paper's theta_hat_0")
    quiet = spec(regulator__theta0={"nominal": {"a": 0.5, "b": 22.5}})
    assert run_falsify(tmp_path, quiet, require) == (code, "")
