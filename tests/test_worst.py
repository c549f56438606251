"""The worst-case search (jaxdelay.falsify.worst): gradients through the scan against finite differences and
across modes, the traceable input path against the sweep's, the search against its confirming re-runs, and
its errors and command line."""

from __future__ import annotations

import dataclasses
import io
import json
import math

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
    assert set(reverse) == {"a", "b", "delay_fraction", "P0", "gamma_min"}  # x0 is held: it is not searched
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
    # The random batch: the spec's first 64 draws with x0 at the end of its range of largest magnitude.
    at_scale = SweepSpec.from_dict({**PAPER_P5, "x0": -5.0})
    random = jd.run_sweep(shrink.sample_region(at_scale, 64), None, devices=1, progress=False).columns
    np.testing.assert_array_equal(random["a"], sampled(spec, range(64))["a"])
    for plant in result.plants:
        params = plant.parameters
        start = {k: random[k][random["draw"] == plant.start_draw][0] for k in ("d", "p", "k0")}
        assert (params["d"], params["p"], params["k0"]) == (start["d"], start["p"], start["k0"]), "whole numbers held"
        assert 0.0 <= params["a"] < 1.0 and 5.0 <= params["b"] < 25.0 and params["x0"] == -5.0
        assert 0.0 <= params["delay_fraction"] < 1.0
        assert plant.start_value == pytest.approx(np.log(random["peak_ratio"][random["draw"] == plant.start_draw][0]))
    assert [p.engine_value for p in result.plants] == sorted((p.engine_value for p in result.plants), reverse=True)


def test_every_plant_found_is_confirmed_by_the_engine_and_the_reference(searched):
    spec, result, _ = searched
    for plant in result.plants:
        assert plant.confirmed and plant.confirmed_by == ("engine", "reference")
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
    assert "confirmed by the engine and the reference" in text


def test_the_settle_step_objective_counts_never_as_the_horizon():
    """A draw that does not settle (-1) scores the horizon, 50 steps here, worse than any that settles."""
    scores = worst.objective_scores("settle_step", {"settle_step": np.array([12, -1, 0])}, 50)
    assert scores.dtype == np.float64 and scores.tolist() == [12.0, 50.0, 0.0]
    assert worst.objective_scores("settle_step", {"settle_step": [-1]}, 7).tolist() == [7.0]  # as confirm passes it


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
        ({"stress": {"noise_std": 0.01}}, {}, "stress.noise_std: worst_case searches deterministic loops"),
        ({"variants": [{"name": "o", "controller": "oracle"}]}, {}, r"without \[\[variants\]\]"),
        ({}, {"budget": 20, "n_starts": 4, "n_random": 20}, "budget must be at least n_random \\+ n_starts = 24"),
        ({}, {"n_starts": 0}, "n_starts must be a whole number >= 1"),
        ({}, {"n_random": 2, "n_starts": 4}, "n_random must be a whole number >= n_starts = 4"),
        ({}, {"learning_rate": -1.0}, "learning_rate must be a finite number > 0"),
        ({"x0": 1.0, "plant": {"a": 0.5, "b": 10.0, "d": {"integers": [0, 3]}}}, {}, "nothing to search"),
        # x0 alone is drawn from a range, and x0 is not searched
        ({"plant": {"a": 0.5, "b": 10.0, "d": 5, "delay_fraction": 0.5}}, {}, "x0 runs at the spec's magnitude"),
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


# --- every setting the sweep accepts; x0 at the spec's magnitude; save ----------------------------------

#: A small box (p = 2, 100 steps) whose x0 range crosses zero: each search here compiles a kernel of its own.
SMALL = {
    "seed": 0,
    "n_draws": 16,
    "n_steps": 100,
    "T": 0.1,
    "x0": {"uniform": [-2.0, 2.0]},
    "plant": {
        "a": {"uniform": [0.0, 1.0]},
        "b": {"uniform": [5.0, 25.0]},
        "d": 2,
        "delay_fraction": {"uniform": [0.0, 1.0]},
    },
    "regulator": {"p": 2, "phi_min": 0.05},
}


def small(**changes) -> SweepSpec:
    mapping = {**SMALL, **changes}
    mapping["regulator"] = {**SMALL["regulator"], **changes.get("regulator", {})}
    return SweepSpec.from_dict(mapping)


def test_x0_stays_at_the_spec_magnitude_where_the_search_drove_it_toward_zero():
    """On this box the search that moved x0 reported its non-settling plants at |x0| = 0.23 to 0.48 (a smaller
    |x0| is a smaller P0 x0^2, a slower adaptation): now every plant runs at x0 = -2, the end of the range of
    largest magnitude, and the random batch is the spec's draws with that x0."""
    spec = small()
    result = worst.worst_case(spec, "settle_step", budget=48, n_starts=4, n_random=16, n_report=4)
    assert result.x0 == -2.0 == -shrink.x0_scale(spec) and "x0" not in result.searched
    assert "x0 = -2.0 for every plant" in result.report()
    at_scale = SweepSpec.from_dict({**SMALL, "x0": -2.0})
    random = jd.run_sweep(at_scale, None, devices=1, progress=False).columns
    np.testing.assert_array_equal(random["b"], sampled(spec, range(16))["b"])  # the same draws but x0
    for plant in result.plants:
        assert plant.parameters["x0"] == -2.0 and plant.spec.sources.dists["x0"].params == (-2.0,)
        settle = random["settle_step"][plant.start_draw]
        assert plant.start_value == (settle if settle >= 0 else spec.n_steps)
    # The sign is no loss: the loop is odd in x0, so every metric is even in it, bit for bit.
    mirrored = jd.run_sweep(at_scale.replace(x0=2.0), None, devices=1, progress=False).columns
    for name in ("peak_ratio", "final_abs_x", "settle_step", "outcome"):
        np.testing.assert_array_equal(mirrored[name], random[name])


@pytest.mark.parametrize(
    "regulator,start",
    [
        # phi_hat_0 = exp(-0.3) = 0.74 lies below phi_min = 0.8: projecting theta0 or not are two loops
        (
            {"phi_min": 0.8, "theta0": {"nominal": {"a": -3.0, "b": 10.0}}, "project_theta0": False},
            {"nominal": (-3.0, 10.0, 0.1)},
        ),
        (
            {"phi_min": 0.8, "theta0": [0.5, 1.0, 0.2, 0.2, 0.2], "project_theta0": False, "rls": "ud"},
            {"theta0": [0.5, 1.0, 0.2, 0.2, 0.2]},
        ),
    ],
    ids=["nominal", "vector-ud"],
)
def test_the_reference_confirms_with_the_spec_own_theta0_and_options(regulator, start):
    spec = small(regulator=regulator)
    result = worst.worst_case(spec, "log_peak_ratio", budget=40, n_starts=4, n_random=16, n_report=2)
    rls = regulator.get("rls", "covariance")
    for plant in result.plants:
        assert plant.confirmed and plant.confirmed_by == ("engine", "reference")
        assert plant.reference_value == pytest.approx(plant.engine_value, rel=worst.CONFIRM_RTOL)
        assert plant.spec.options.project_theta0 is False and plant.spec.options.rls == rls
        e = plant.engine
        args = (e["phi"], e["gamma1"], e["gamma2"], e["d"], 2, e["x0"], spec.n_steps)
        kwargs = dict(phi_min=0.8, gamma_min=0.01, rls=rls, **start)
        ref = worst.reference_metrics(
            jd.reference.simulate(*args, project_theta0=False, **kwargs), e["x0"], spec.n_steps, 1e-3, 1e12
        )
        assert np.log(ref["peak_ratio"]) == pytest.approx(plant.reference_value, rel=1e-12)
        projected = worst.reference_metrics(
            jd.reference.simulate(*args, project_theta0=True, **kwargs), e["x0"], spec.n_steps, 1e-3, 1e12
        )
        assert abs(np.log(projected["peak_ratio"]) - plant.engine_value) > 1e-3, "the option decides the loop"


#: The settings the reference does not run, each with what it searches beyond the plant: the stresses
#: (saturation, drift and a delay change at once) under fixed_delay_rls told the true delay, the paper's
#: regulator saturated, multi_model with its own forgetting factor, the oracle.
ENGINE_ONLY = {
    "fixed_delay_rls+stresses": dict(
        controller="fixed_delay_rls",
        d_hat="d",
        stress={
            "u_max": {"uniform": [0.5, 3.0]},
            "drift": {"uniform": [-0.5, 0.5]},
            "delay_change_step": 40,
            "d_after": 1,
        },
    ),
    "paper+saturation": dict(stress={"u_max": {"log_uniform": [0.3, 3.0]}}),
    "multi_model": dict(controller="multi_model", regulator={"forgetting": 0.8}),
    "oracle": dict(controller="oracle"),
}


@pytest.mark.parametrize("name", list(ENGINE_ONLY))
def test_settings_without_a_reference_are_searched_and_confirmed_by_the_engine_alone(name):
    spec = small(**ENGINE_ONLY[name])
    result = worst.worst_case(spec, "log_peak_ratio", budget=40, n_starts=4, n_random=16, n_report=3)
    stress = spec.to_dict().get("stress", {})
    assert {"a", "b", "delay_fraction"} | {k for k, v in stress.items() if isinstance(v, dict)} == set(result.searched)
    random = jd.run_sweep(SweepSpec.from_dict({**spec.to_dict(), "x0": -2.0}), None, devices=1, progress=False)
    moved = 0
    for plant in result.plants:
        assert plant.confirmed and plant.confirmed_by == ("engine",)
        assert plant.reference_value is None and plant.reference is None
        # The engine's run of the reproducing spec is the search's own value: the plant, its controller, options
        # and stresses all reached the kernel (drift re-samples the plant from the searched a, b, tau).
        assert plant.engine_value == pytest.approx(plant.value, rel=1e-9)
        assert plant.spec.scenario == spec.scenario and plant.spec.d_hat == spec.d_hat
        assert plant.spec.options == spec.options
        assert set(stress) <= set(plant.parameters) and plant.spec.n_draws == 1
        moved += plant.parameters["a"] != random.columns["a"][plant.start_draw]
    # Some plant's a left its start, so the check above is not of the random draws alone (a stale a in drift's
    # StressParams, say, would have failed it).
    assert moved >= 1
    assert "confirmed by the engine alone" in result.report()


@pytest.mark.parametrize("name", ["fixed_delay_rls+stresses", "multi_model"])
def test_the_gradient_of_other_controllers_and_stresses_matches_central_differences(name):
    """fixed_delay_rls' guards, the saturating actuator, drift and a delay change; multi_model's switching: all
    piecewise smooth, so between switches the derivative is the central differences'."""
    spec = small(n_steps=60, **ENGINE_ONLY[name])
    columns = sampled(spec, range(8))
    _, grad = worst.objective_gradient(spec, "log_peak_ratio", columns)
    for quantity, derivative in grad.items():
        h = 1e-6 * np.maximum(1.0, np.abs(columns[quantity]))
        coarse = central_differences(spec, "log_peak_ratio", columns, quantity, h)
        fine = central_differences(spec, "log_peak_ratio", columns, quantity, h / 4)
        smooth = np.abs(coarse - fine) <= 1e-5 * np.maximum(np.abs(coarse), 1e-6)
        assert smooth.mean() >= 0.75 and np.any(np.abs(coarse[smooth]) > 1e-6), (quantity, coarse, fine)
        np.testing.assert_allclose(derivative[smooth], coarse[smooth], rtol=1e-5, atol=1e-9)


def test_measurement_noise_is_refused_by_name_before_anything_runs(monkeypatch):
    monkeypatch.setattr(worst, "run_sweep", lambda *a, **k: pytest.fail("the engine ran"))
    spec = small(stress={"noise_std": {"uniform": [0.0, 0.1]}}, controller="fixed_delay_rls")
    for call in (
        lambda: worst.worst_case(spec, budget=40, n_starts=4, n_random=16),
        lambda: worst.objective_gradient(spec, "log_peak_ratio", sampled(spec, range(2))),
    ):
        with pytest.raises(ValueError, match=r"^stress.noise_std: .*remove noise_std from \[stress\]"):
            call()


def test_save_writes_the_worst_spec_and_every_plant_as_json(searched, tmp_path):
    _, result, _ = searched
    out = tmp_path / "out"
    paths = result.save(out)
    assert paths == [out / "worst.toml", out / "worst.json"] and sorted(p.name for p in out.iterdir()) == [
        "worst.json",
        "worst.toml",
    ]
    again = SweepSpec.from_toml(paths[0])
    assert again == result.worst.spec
    swept = jd.run_sweep(again, None, devices=1, progress=False).columns
    assert {k: v[0].item() for k, v in swept.items()} == result.worst.engine  # every column, bit for bit

    def no_constants(name):
        raise AssertionError(f"worst.json holds the non-JSON constant {name}")

    saved = json.loads(paths[1].read_text(), parse_constant=no_constants)
    assert (saved["objective"], saved["budget"], saved["simulations"]) == ("log_peak_ratio", 160, 160)
    assert saved["x0"] == -5.0 and saved["history"] == result.history.tolist()
    assert len(saved["plants"]) == len(result.plants)
    for record, plant in zip(saved["plants"], result.plants, strict=True):
        assert record["parameters"] == plant.parameters and record["start_draw"] == plant.start_draw
        assert (record["value"], record["engine_value"], record["reference_value"]) == (
            plant.value,
            plant.engine_value,
            plant.reference_value,
        )
        assert record["confirmed"] is True and record["confirmed_by"] == ["engine", "reference"]
        assert record["outcome"] == plant.outcome and SweepSpec.from_toml_text(record["toml"]) == plant.spec

    # Non-finite floats are strings, absent values null; a second save replaces the files it wrote.
    odd = dataclasses.replace(result, random_best=-math.inf, first_failure_at=None)
    (out / ".worst.json.0123456789ab.tmp").write_text("left by a killed save")
    assert odd.save(out) == paths and sorted(p.name for p in out.iterdir()) == ["worst.json", "worst.toml"]
    saved = json.loads(paths[1].read_text(), parse_constant=no_constants)
    assert saved["random_best"] == "-inf" and saved["first_failure_at"] is None


def test_save_refuses_a_directory_with_files_it_did_not_write(searched, tmp_path):
    _, result, _ = searched
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=f"holds {tmp_path / 'notes.txt'}, which WorstCaseResult.save did not"):
        result.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
    with pytest.raises(ValueError, match="is not a directory"):
        result.save(tmp_path / "notes.txt")


# --- the command line -----------------------------------------------------------------------------------


def run_cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    code = cli.main(["worst", *argv], out=out, err=err)
    return code, out.getvalue(), err.getvalue()


def test_cli_prints_the_worst_plants_and_a_spec_that_reproduces_the_worst(tmp_path):
    config = tmp_path / "box.toml"
    config.write_text(SweepSpec.from_dict(PAPER_P5).to_toml())
    # The fixture's search at a smaller budget: the same compiled kernels (its starts may climb to one corner,
    # and duplicates are dropped, so fewer plants than --report can be printed).
    code, out, err = run_cli(config, "--budget", "80", "--starts", "4", "--report", "2")
    assert code == 0, err
    assert "worst log_peak_ratio" in out and "#1:" in out and "#3:" not in out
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
    config.write_text(SweepSpec.from_dict(PAPER_P5).to_toml())
    code, out, err = run_cli(config, "--no-progress", *argv)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and match in err, err


# --- the projection onto the box ------------------------------------------------------------------------------
#: A stable plant, phi in [0.5, 1), under the paper's regulator from x0 = 2: |x| at the horizon is largest near
#: phi = 0.78 (e^-58) and much smaller at both ends of the box (e^-100 at 0.5, e^-108 just below 1), where the
#: loop decays fast by itself or the regulator's model fits it at once: the worst case is interior. Draw 0 of
#: seed 0, the one start, has phi = 0.58.
INTERIOR = {
    "seed": 0,
    "n_draws": 1,
    "n_steps": 150,
    "T": 0.1,
    "x0": 2.0,
    "plant": {"phi": {"uniform": [0.5, 1.0]}, "gamma1": 1.0, "gamma2": 1.1, "d": 3},
    "regulator": {"p": 3, "phi_min": 0.05},
}


def test_a_coordinate_pushed_past_a_bound_is_projected_back_and_the_interior_worst_case_is_found():
    """Adam's first step is the learning rate in unit coordinates of the range: at 0.9 it carries phi from 0.58
    past the maximum and past the upper bound. Projected onto the box, phi sits on the bound, where the gradient
    points back in, and the ascent comes back to the maximum. A coordinate left outside the box would get zero
    gradient from the clipped values and never come back: the search would report its start."""
    spec = SweepSpec.from_dict(INTERIOR)
    result = worst.worst_case(spec, "final_abs_x", budget=21, n_starts=1, n_random=1, learning_rate=0.9, n_report=1)
    found = result.worst
    assert found.confirmed and 0.7 < found.parameters["phi"] < 0.85
    assert np.log(found.value) > np.log(result.random_best) + 15  # the start, phi = 0.58: e^-80
    for end in (0.5, np.nextafter(1.0, 0.0)):  # the box's ends, in the engine: far below what was found
        at_end = jd.run_sweep(spec.replace(plant={**INTERIOR["plant"], "phi": end}), None, devices=1, progress=False)
        assert np.log(at_end.columns["final_abs_x"][0]) < np.log(found.value) - 30, end
