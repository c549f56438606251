"""The worst-case search (jaxdelay.falsify.worst): gradients through the scan against finite differences and
across modes, the traceable input path against the sweep's, the search against its confirming re-runs, and
its errors and command line."""

from __future__ import annotations

import io

import jax
import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import cli
from jaxdelay.falsify import shrink, worst
from jaxdelay.loop.inputs import draw_inputs, with_values
from jaxdelay.study.spec import SweepSpec

#: Around the paper's example (a, b, sub-sample delay fraction, x0 ranges), phi_min below the paper's
#: phi_hat_0 = 0.1, P0 and gamma_min searched too; short horizon, small p.
AROUND = {
    "seed": 0,
    "n_draws": 6,
    "n_steps": 150,
    "T": 0.1,
    "x0": {"uniform": [-5.0, 5.0]},
    "plant": {
        "a": {"uniform": [0.0, 1.0]},
        "b": {"uniform": [5.0, 25.0]},
        "d": 3,
        "delay_fraction": {"uniform": [0.0, 1.0]},
    },
    "regulator": {"p": 3, "phi_min": 0.05, "P0": {"log_uniform": [1.0, 10.0]}, "gamma_min": {"uniform": [0.005, 0.02]}},
}


def around(**changes) -> SweepSpec:
    mapping = {**AROUND, **changes}
    mapping["regulator"] = {**AROUND["regulator"], **changes.get("regulator", {})}
    return SweepSpec.from_dict(mapping)


def sampled(spec: SweepSpec, indices) -> dict:
    return jax.device_get(spec.sample(np.asarray(indices)))


@pytest.mark.parametrize("rls", ["covariance", "ud"])
def test_with_values_builds_the_inputs_draw_inputs_builds_bit_for_bit(rls):
    """The search's traceable path from values to (DrawParams, Start) against the sweep's host path: inputs built
    for some draws, then given other draws' values (the same p and k0), equal those built for the other draws."""
    spec = around(regulator={"rls": rls}, plant={**AROUND["plant"], "d": {"integers": [0, 4]}})
    first, other = sampled(spec, range(8)), sampled(spec, range(8, 16))
    assert np.any(first["d"] != other["d"]) and np.all(first["P0"] != other["P0"])
    structure = draw_inputs(first, n=spec.p_max + 3, rls=rls, theta0=None)
    traced = jax.jit(with_values)(*structure, {k: np.asarray(v) for k, v in other.items()})
    expected = draw_inputs(other, n=spec.p_max + 3, rls=rls, theta0=None)
    for got, want in zip(jax.tree.leaves(jax.device_get(traced)), jax.tree.leaves(expected), strict=True):
        np.testing.assert_array_equal(got, want)


def test_the_searched_value_is_the_engines_column():
    spec = around()
    results = jd.run_sweep(spec, None, devices=1, progress=False)
    value, _ = worst.objective_gradient(spec, "log_peak_ratio", sampled(spec, range(spec.n_draws)))
    np.testing.assert_allclose(value, np.log(results.columns["peak_ratio"]), rtol=1e-13, atol=0)


def central_differences(spec, objective, columns, name, h):
    plus = {k: np.array(v) for k, v in columns.items()}
    minus = {k: np.array(v) for k, v in columns.items()}
    plus[name] = plus[name] + h
    minus[name] = minus[name] - h
    f = worst.objective_gradient
    return (f(spec, objective, plus)[0] - f(spec, objective, minus)[0]) / (2 * h)


@pytest.mark.parametrize("objective", ["log_peak_ratio", "settle_step"])  # settle_step climbs log(final / |x0|)
def test_the_gradient_through_the_scan_matches_central_differences_on_smooth_stretches(objective):
    """Each searched quantity's derivative against central differences at two step sizes: where the two
    differences agree the objective is smooth between the points (no L switch, no new peak step in between),
    and there reverse mode (and, for the peak ratio, forward mode) and the differences must agree."""
    spec = around()
    columns = sampled(spec, range(spec.n_draws))
    _, reverse = worst.objective_gradient(spec, objective, columns)
    if objective == "log_peak_ratio":
        _, forward = worst.objective_gradient(spec, objective, columns, forward=True)
        for name in reverse:
            np.testing.assert_allclose(forward[name], reverse[name], rtol=1e-9, atol=1e-12)
    checked = 0
    for name in worst.SEARCHED:
        if name not in reverse:
            continue
        h = 1e-6 * np.maximum(1.0, np.abs(columns[name]))
        coarse = central_differences(spec, objective, columns, name, h)
        fine = central_differences(spec, objective, columns, name, h / 4)
        scale = np.maximum(np.abs(coarse), 1e-6)
        smooth = np.abs(coarse - fine) <= 1e-5 * scale
        assert smooth.mean() >= 0.5, (name, coarse, fine)
        np.testing.assert_allclose(reverse[name][smooth], coarse[smooth], rtol=1e-5, atol=1e-9)
        checked += int(np.sum(smooth & (np.abs(coarse) > 1e-6)))
    assert set(reverse) == {"a", "b", "delay_fraction", "x0", "P0", "gamma_min"}
    assert checked >= 12, "most derivatives are non-zero and were compared"


def test_checkpoint_changes_the_memory_not_the_gradient():
    spec = around()
    columns = sampled(spec, range(spec.n_draws))
    value, plain = worst.objective_gradient(spec, "log_peak_ratio", columns, checkpoint=False)
    value_cp, remat = worst.objective_gradient(spec, "log_peak_ratio", columns, checkpoint=True)
    np.testing.assert_allclose(value_cp, value, rtol=1e-13, atol=0)  # XLA fuses the recomputed step its own way
    for name in plain:
        np.testing.assert_allclose(remat[name], plain[name], rtol=1e-9, atol=0)


def test_the_metric_projection_is_differentiated_in_forward_mode():
    """lax.while_loop has no reverse-mode derivative: forward mode is the default there and reverse is refused."""
    plant = {"a": {"uniform": [0.0, 1.0]}, "b": 10.0, "d": 1, "delay_fraction": 0.5}
    spec = around(n_steps=40, plant=plant, regulator={"p": 1, "projection": "metric", "P0": 5.0, "gamma_min": 0.01})
    columns = sampled(spec, range(4))
    value, grad = worst.objective_gradient(spec, "log_peak_ratio", columns)
    assert np.all(np.isfinite(value)) and all(np.all(np.isfinite(g)) for g in grad.values())
    h = 1e-6
    differences = central_differences(spec, "log_peak_ratio", columns, "a", h)
    np.testing.assert_allclose(grad["a"], differences, rtol=1e-5, atol=1e-9)
    with pytest.raises(ValueError, match="while_loop has no reverse-mode derivative"):
        worst.objective_gradient(spec, "log_peak_ratio", columns, forward=False)


#: The paper-consistent neighbourhood at p = 5 (phi_min = 0.05 below phi_hat_0 = 0.1, theta_hat_0 and P0 = 5 I
#: the paper's) with d = p: one delay, so the confirming re-runs share one compiled kernel.
PAPER_P5 = {
    "seed": 0,
    "n_draws": 100,
    "n_steps": 300,
    "T": 0.1,
    "x0": {"uniform": [-5.0, 5.0]},
    "plant": {
        "a": {"uniform": [0.0, 1.0]},
        "b": {"uniform": [5.0, 25.0]},
        "d": 5,
        "delay_fraction": {"uniform": [0.0, 1.0]},
    },
    "regulator": {"p": 5, "phi_min": 0.05},
}


@pytest.fixture(scope="module")
def searched():
    spec = SweepSpec.from_dict(PAPER_P5)
    steps = []
    result = worst.worst_case(
        spec, "log_peak_ratio", budget=160, n_starts=4, n_random=64, n_report=3, progress=lambda *a: steps.append(a)
    )
    return spec, result, steps


def test_the_search_climbs_above_the_random_batch_and_stays_in_the_box(searched):
    spec, result, steps = searched
    assert result.n_random == 64 and result.n_iterations == 24 and result.simulations == 160 <= result.budget
    assert [s[0] for s in steps] == list(range(1, 25)) and steps[-1][2] == result.history[-1]
    assert np.all(np.diff(result.history) >= 0) and result.history[0] == result.random_best
    assert result.worst.value > result.random_best + 0.5  # e^0.5: 65% larger peak ratio than any random draw
    random = jd.run_sweep(shrink.sample_region(spec, 64), None, devices=1, progress=False).columns
    for plant in result.plants:
        params = plant.parameters
        start = {k: random[k][random["draw"] == plant.start_draw][0] for k in ("d", "p", "k0")}
        assert (params["d"], params["p"], params["k0"]) == (start["d"], start["p"], start["k0"]), "whole numbers held"
        assert 0.0 <= params["a"] < 1.0 and 5.0 <= params["b"] < 25.0 and -5.0 <= params["x0"] < 5.0
        assert 0.0 <= params["delay_fraction"] < 1.0
        assert plant.start_value == pytest.approx(np.log(random["peak_ratio"][random["draw"] == plant.start_draw][0]))
    assert [p.engine_value for p in result.plants] == sorted((p.engine_value for p in result.plants), reverse=True)


def test_every_plant_found_is_confirmed_by_the_engine_and_the_reference(searched):
    spec, result, _ = searched
    for plant in result.plants:
        assert plant.confirmed
        assert plant.engine_value == pytest.approx(plant.value, rel=1e-9)
        assert plant.reference_value == pytest.approx(plant.engine_value, rel=worst.CONFIRM_RTOL)
        assert SweepSpec.from_toml_text(plant.toml) == plant.spec and plant.spec.n_draws == 1
        again = jd.run_sweep(plant.spec, None, devices=1, progress=False).columns
        assert np.log(again["peak_ratio"][0]) == plant.engine_value
    run = jd.reference.simulate(
        plant.engine["phi"],
        plant.engine["gamma1"],
        plant.engine["gamma2"],
        plant.engine["d"],
        5,
        plant.engine["x0"],
        spec.n_steps,
        phi_min=0.05,
        gamma_min=0.01,
    )
    assert np.log(np.abs(run["x"]).max() / abs(run["x"][0])) == pytest.approx(plant.reference_value, rel=1e-12)
    text = result.report()
    assert "reproduce the worst with this spec:" in text and "NOT confirmed" not in text


def test_reference_metrics_follow_the_sweep_rules_on_a_diverging_draw():
    """A plant beyond the bound (d > p) diverges: the reference's metrics stop at the divergence step, as the
    kernel's do, so the two agree on a failure too."""
    spec = SweepSpec.from_dict(
        {
            **PAPER_P5,
            "n_draws": 1,
            "x0": 2.0,
            "plant": {"phi": 1.2, "gamma1": 1.0, "gamma2": 0.5, "d": 4},
            "regulator": {"p": 1},
        }
    )
    engine = jd.run_sweep(spec, None, devices=1, progress=False).columns
    with np.errstate(all="ignore"):
        run = jd.reference.simulate(1.2, 1.0, 0.5, 4, 1, 2.0, spec.n_steps, phi_min=0.5, gamma_min=0.01)
    ref = worst.reference_metrics(run, 2.0, spec.n_steps, spec.settle_tol, spec.divergence_bound)
    assert engine["outcome"][0] == ref["outcome"] == jd.OUTCOMES.index("diverged")
    assert ref["final_abs_x"] > spec.divergence_bound and ref["settle_step"] == -1
    np.testing.assert_allclose(ref["peak_ratio"], engine["peak_ratio"][0], rtol=1e-6)


@pytest.mark.parametrize(
    "change,kwargs,match",
    [
        ({}, {"objective": "peak"}, "objective must be one of log_peak_ratio, final_abs_x, settle_step"),
        ({"controller": "oracle"}, {}, "controller = 'oracle'"),
        ({"stress": {"u_max": 2.0}}, {}, r"\[stress\] \(saturation\)"),
        ({}, {"budget": 20, "n_starts": 4, "n_random": 20}, "budget must be at least n_random \\+ n_starts = 24"),
        ({}, {"n_starts": 0}, "n_starts must be a whole number >= 1"),
        ({}, {"n_random": 2, "n_starts": 4}, "n_random must be a whole number >= n_starts = 4"),
        ({}, {"learning_rate": -1.0}, "learning_rate must be a finite number > 0"),
        ({"x0": 1.0, "plant": {"a": 0.5, "b": 10.0, "d": {"integers": [0, 3]}}}, {}, "nothing to search"),
    ],
)
def test_bad_arguments_are_refused_before_anything_runs(monkeypatch, change, kwargs, match):
    def no_runs(*args, **kw):
        raise AssertionError("the engine ran")

    monkeypatch.setattr(worst, "run_sweep", no_runs)
    spec = SweepSpec.from_dict({**PAPER_P5, **change})
    with pytest.raises(ValueError, match=match):
        worst.worst_case(spec, **{"budget": 100, **kwargs})
    with pytest.raises(ValueError, match="objective must be one of"):
        worst.objective_gradient(spec, "peak", {})


# --- the command line -----------------------------------------------------------------------------------


def run_cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    code = cli.main(["worst", *argv], out=out, err=err)
    return code, out.getvalue(), err.getvalue()


def test_cli_prints_the_worst_plants_and_a_spec_that_reproduces_the_worst(tmp_path):
    config = tmp_path / "box.toml"
    config.write_text(shrink.spec_toml(SweepSpec.from_dict(PAPER_P5)))
    # The fixture's search at a smaller budget: the same compiled kernels.
    code, out, err = run_cli(config, "--budget", "80", "--starts", "4", "--report", "2")
    assert code == 0, err
    assert "worst log_peak_ratio" in out and "#2:" in out and "#3:" not in out
    assert "ascent steps" in err  # the progress bar
    spec = SweepSpec.from_toml_text("\n".join(line[2:] for line in out.split("this spec:\n", 1)[1].splitlines()))
    assert spec.n_draws == 1 and spec.regulator["phi_min"] == 0.05


@pytest.mark.parametrize(
    "argv,match",
    [
        (["--objective", "peak"], "invalid choice: 'peak'"),
        (["--budget", "1"], "must be a whole number >= 2"),
        (["--budget", "10", "--starts", "8"], "budget must be at least"),
    ],
)
def test_cli_exits_2_on_a_bad_argument(tmp_path, argv, match):
    config = tmp_path / "box.toml"
    config.write_text(shrink.spec_toml(SweepSpec.from_dict(PAPER_P5)))
    code, out, err = run_cli(config, "--no-progress", *argv)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and match in err, err
