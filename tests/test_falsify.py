"""The falsifier (jaxdelay.falsify): finds and shrinks a planted failure, reports none on the paper's
own cases, parses requirements safely, and its command line exits 0 / 1 / 2."""

from __future__ import annotations

import io
import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings

import jaxdelay as jd
from jaxdelay import cli, falsify
from jaxdelay.falsify import shrink
from jaxdelay.study.spec import SweepSpec
from jaxdelay.testing import sweep_specs

#: Every draw has d > p on an unstable plant: the regulator's model (6) cannot describe it.
PLANTED = """
seed = 2
n_draws = 64
n_steps = 300
x0 = { uniform = [-5.0, 5.0] }

[plant]
phi = { uniform = [1.1, 1.3] }
gamma1 = { uniform = [0.5, 2.0] }
gamma2 = { uniform = [0.0, 1.0] }
d = { integers = [4, 6] }

[regulator]
p = { integers = [0, 2] }
"""

#: The paper's Section 4 example: plant (45) from x0 = 2, P0 = 5 I, theta0 = [0.1, 0.4, ..., 0.4].
PAPER = """
seed = 0
n_steps = 400
x0 = 2.0

[plant]
phi = 1.05
gamma1 = 1.0
gamma2 = 1.1

[regulator]
p = {p}
phi_min = 0.5
gamma_min = 0.01
P0 = 5.0

[metrics]
settle_tol = 1e-8

[grid]
replicates = 1
d = {ds}
"""


@pytest.fixture(scope="module")
def planted():
    return falsify.falsify(SweepSpec.from_toml_text(PLANTED), "outcome == converged")


def test_planted_failure_is_found_in_every_draw(planted):
    assert planted.found and planted.n_draws == 64 and planted.n_failures == 64
    failing = planted.failures.columns
    assert np.all(failing["d"] > failing["p"]) and np.all(failing["outcome"] != jd.OUTCOMES.index("converged"))
    assert planted.first_failure["draw"] == 0


def test_planted_failure_is_shrunk_to_a_simpler_one_that_still_fails(planted):
    first, small = planted.first_failure, planted.counterexample
    assert planted.shrink_runs >= 1 and planted.reproduced
    assert small["outcome_name"] != "converged"
    assert small["d"] + small["p"] < first["d"] + first["p"] and small["d"] > small["p"]
    # x0 rounder but not smaller (beyond rounding to one digit): a tiny x0 is a huge P0 (shrink.x0_scale).
    assert abs(small["x0"]) >= abs(first["x0"]) / 2
    for name in ("phi", "gamma1", "gamma2", "x0"):  # rounder: at most two significant digits (first has 16)
        assert float(f"{small[name]:.1e}") == small[name], (name, small[name])
    # The reported spec reproduces it through the engine, on its own.
    again = jd.run_sweep(planted.counterexample_spec, None, chunk_size=1, devices=1, progress=False)
    assert again.columns["outcome"][0] == small["outcome"]
    assert planted.parameters() == {k: small[k] for k in planted.parameters()}
    text = planted.report()
    assert "64 of 64 draws violate 'outcome == converged'" in text and "[plant]" in text


@pytest.mark.parametrize("spec", [jd.default_spec(), SweepSpec.from_toml_text(PLANTED)], ids=["default", "planted"])
def test_the_printed_spec_reads_back_to_the_same_spec(spec):
    assert SweepSpec.from_toml_text(spec.to_toml()) == spec


@pytest.mark.parametrize("p,ds", [(5, list(range(0, 6))), (10, list(range(5, 11)))])
def test_no_counterexample_on_the_papers_twelve_cases(p, ds):
    spec = SweepSpec.from_toml_text(PAPER.format(p=p, ds=ds))
    result = falsify.falsify(spec, "outcome == converged and final_abs_x < 1e-8 and peak_ratio < 1e6")
    assert not result.found and result.n_draws == len(ds) and result.counterexample is None
    assert "no counterexample" in result.report()


def test_a_callable_requirement_works_and_is_checked():
    spec = SweepSpec.from_toml_text(PAPER.format(p=5, ds=[0, 5]))
    result = falsify.falsify(spec, lambda c: c["d"] < 5, shrink=False)
    assert result.found and result.n_failures == 1 and result.counterexample["d"] == 5
    assert result.counterexample["outcome_name"] == "converged"  # the requirement decides, not the outcome


def test_a_requirement_in_seconds_finds_the_draws_the_same_one_in_steps_finds():
    """settle_time is settle_step T: a bound of s steps is a bound of s T seconds (T = 0.05 here)."""
    spec = SweepSpec.from_toml_text(PAPER.format(p=10, ds=list(range(0, 11))).replace("seed = 0", "T = 0.05"))
    steps = jd.run_sweep(spec, None, chunk_size=11, devices=1, progress=False).columns["settle_step"]
    s = int(np.median(steps[steps >= 0]))
    in_steps = falsify.falsify(spec, f"settle_step >= 0 and settle_step <= {s}", shrink=False)
    in_seconds = falsify.falsify(spec, f"settle_time >= 0 and settle_time <= {s} * 0.05", shrink=False)
    assert 0 < in_seconds.n_failures < len(steps)
    np.testing.assert_array_equal(in_seconds.failures.columns["draw"], in_steps.failures.columns["draw"])
    np.testing.assert_array_equal(
        in_seconds.failures.columns["settle_time"], in_seconds.failures.columns["settle_step"] * 0.05
    )


COLUMNS = {
    "settle_step": np.array([10, 350, -1]),
    "d": np.array([0, 2, 5]),
    "p": np.array([5, 5, 2]),
    "outcome": np.array([0, 0, 2]),
    "x0": np.array([2.0, -1.0, 0.5]),
}


@pytest.mark.parametrize(
    "text,expected",
    [
        ("settle_step <= 300 and settle_step >= 0", [True, False, False]),
        ("0 <= settle_step <= 300", [True, False, False]),
        ("d > p or outcome == converged", [True, True, True]),
        ("not (outcome == diverged)", [True, True, False]),
        ("x0 * x0 < 2 ** 2 and -x0 != 1", [False, False, True]),
        ("(d + 1) // 2 % 2 == 1 or settle_step / 10 > 30", [False, True, True]),
        ("True", [True, True, True]),
    ],
)
def test_predicates_evaluate_elementwise_on_columns(text, expected):
    predicate = falsify.parse_predicate(text, COLUMNS)
    np.testing.assert_array_equal(predicate(COLUMNS), expected)


@pytest.mark.parametrize(
    "text,match",
    [
        ("settle_step.real > 0", "attribute access"),
        ("abs(x0) < 1", "function calls"),
        ("__import__('os').system('true') == 0", "function calls"),
        ("().__class__.__bases__[0] == 1", "subscripts"),
        ("().__class__ == 1", "attribute access"),
        ("COLUMNS['d'] > 0", "subscripts"),
        ("unknown_column > 1", "unknown name 'unknown_column'"),
        ("d > 'a'", "only numbers"),
        ("(lambda: 1)() == 1", "function calls"),
        ("d in p", "'in' / 'is'"),
        ("settle_step + 1", "must be a comparison"),
        ("settle_step and d > 1", "each side of and/or"),
        ("not d", "'not' must apply"),
        ("[d for d in p] == 1", "comprehensions"),
        ("d >", "not a valid expression"),
        ("1 if d else 0 == 1", "conditional"),
    ],
)
def test_predicate_parser_rejects_unsafe_or_unknown_expressions(text, match):
    with pytest.raises(ValueError, match=match):
        falsify.parse_predicate(text, COLUMNS)


def test_falsify_rejects_a_bad_requirement_before_running_anything(monkeypatch):
    def no_runs(*args, **kwargs):
        raise AssertionError("the engine ran")

    monkeypatch.setattr(shrink, "run_sweep", no_runs)
    spec = SweepSpec.from_toml_text(PAPER.format(p=5, ds=[0]))
    for bad in ("settle_steps >= 0", "outcome.real == 0", "open('x') == 1"):
        with pytest.raises(ValueError):
            falsify.falsify(spec, bad)
    with pytest.raises(ValueError, match="max_draws"):
        falsify.falsify(spec, "d >= 0", max_draws=0)
    with pytest.raises(ValueError, match="boolean array"):  # tried on empty columns first
        falsify.falsify(spec, lambda c: c["d"] * 1.0)
    with pytest.raises(ValueError, match="string expression or a callable"):
        falsify.falsify(spec, 42)


# --- the command line -----------------------------------------------------------------------------------


def run_cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    code = cli.main(["falsify", *argv], out=out, err=err)
    return code, out.getvalue(), err.getvalue()


def test_cli_exits_0_when_every_draw_satisfies_the_requirement(tmp_path):
    config = tmp_path / "paper.toml"
    config.write_text(PAPER.format(p=5, ds=list(range(6))))
    code, out, err = run_cli(config, "--require", "outcome == converged and settle_step <= 300")
    assert (code, err) == (0, "")
    assert "no counterexample: all 6 draws satisfy" in out


def test_cli_exits_1_and_prints_the_minimal_counterexample(tmp_path):
    config = tmp_path / "planted.toml"
    config.write_text(PLANTED.replace("n_draws = 64", "n_draws = 8"))
    code, out, err = run_cli(config, "--require", "settle_step <= 300 and settle_step >= 0", "--max-shrink-runs", "1")
    assert (code, err) == (1, "")
    assert "8 of 8 draws violate" in out and "minimal counterexample" in out
    spec_text = out.split("reproduce it with this spec:\n", 1)[1]
    spec = SweepSpec.from_toml_text("\n".join(line[2:] for line in spec_text.splitlines()))
    assert spec.n_draws == 1 and spec.plant["d"] > spec.regulator["p"]


@pytest.mark.parametrize(
    "argv,match",
    [
        (["--require", "abs(x0) < 1"], "function calls"),
        (["--require", "nonexistent >= 0"], "unknown name 'nonexistent'"),
        ([], "the following arguments are required: --require"),
        (["--require", "d >= 0", "--max-draws", "0"], "must be a whole number >= 1"),
    ],
)
def test_cli_exits_2_on_a_bad_requirement(tmp_path, argv, match):
    config = tmp_path / "paper.toml"
    config.write_text(PAPER.format(p=5, ds=[0]))
    code, out, err = run_cli(config, *argv)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and match in err, err


@pytest.mark.parametrize(
    "text,match",
    [
        (PAPER.format(p=5, ds=[0]) + "\n[surprise]\nx = 1\n", "surprise is not a known key"),
        ("seed = 0\nn_draws = [\n", "invalid TOML"),
        (None, "cannot read"),
    ],
)
def test_cli_exits_2_on_a_bad_spec(tmp_path, text, match):
    config = tmp_path / "spec.toml"
    if text is not None:
        config.write_text(text)
    code, out, err = run_cli(config, "--require", "d >= 0")
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and match in err and err.startswith("jaxdelay falsify: error:"), err


NO_HYPOTHESIS = """
import sys
sys.modules["hypothesis"] = None  # as if the test extra were not installed
import jaxdelay.falsify as falsify
import jaxdelay.testing as testing
assert falsify.parse_predicate("d <= p")({"d": [1], "p": [2]}).tolist() == [True]
try:
    testing.plants()
except ImportError as err:
    assert "pip install 'jaxdelay[test]'" in str(err), err
else:
    raise SystemExit("plants() worked without hypothesis")
"""


def test_testing_imports_and_parses_without_hypothesis():
    """hypothesis is only in the test extra: jaxdelay.testing and jaxdelay.falsify import without it (the
    falsifier and the CLI need none of it), and the strategies say where to get it."""
    done = subprocess.run([sys.executable, "-c", NO_HYPOTHESIS], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


#: A fixed bound p = 3 with delays up to 9 steps: the first draws with d > p fail; every simpler case the
#: shrinker tries must still be one this spec could draw (p stays 3, tau inside [0, 0.9], x0 inside its range).
FIXED_BOUND = """
seed = 0
n_draws = 32
n_steps = 300
x0 = { uniform = [1.0, 5.0] }

[plant]
a = 0.5
b = { uniform = [5.0, 20.0] }
tau = { uniform = [0.0, 0.9] }

[regulator]
p = 3
"""


def test_shrinking_stays_inside_the_spec_region():
    result = falsify.falsify(SweepSpec.from_toml_text(FIXED_BOUND), "outcome == converged", max_shrink_runs=4)
    assert result.found and result.shrink_runs >= 1 and result.reproduced
    small = result.counterexample
    assert small["p"] == 3, "p is fixed by the spec"
    assert 0.0 <= small["tau"] <= 0.9 and 5.0 <= small["b"] <= 20.0 and 1.0 <= small["x0"] <= 5.0
    assert small["a"] == 0.5 and small["d"] > small["p"]


#: A valve-like box (T = 20 ms, p = 17): the paper's theta_hat_0 fits it badly, and most draws fail.
VALVE = """
seed = 0
n_draws = 64
n_steps = 400
T = 0.02
x0 = { uniform = [-1.0, 1.0] }

[plant]
a = { uniform = [0.0, 1.0] }
b = { uniform = [1.0, 10.0] }
tau = { uniform = [0.0, 0.35] }

[regulator]
tau_p = 0.35
"""


def test_shrinking_keeps_x0_at_the_spec_magnitude_on_a_valve_box():
    """Shrinking toward small states ended at x0 = 0.001 here (u about 1e-7), a failure only because the loop is
    not scale invariant; the counterexample must keep the spec's unit magnitude."""
    result = falsify.falsify(SweepSpec.from_toml_text(VALVE), "outcome == converged", max_shrink_runs=4)
    assert result.found and result.reproduced and result.shrink_runs >= 1
    small = result.counterexample
    assert small["p"] == 17 and small["outcome_name"] != "converged"
    assert shrink.x0_scale(result.counterexample_spec) == abs(small["x0"])
    assert 0.5 <= abs(small["x0"]) <= 1.0, small["x0"]
    assert float(f"{small['x0']:.0e}") == small["x0"]  # and rounder: one significant digit


def test_scaling_x0_by_c_is_scaling_P0_by_c_squared():
    """Why a tiny x0 is no simpler (shrink.x0_scale): (x0 c, P0 / c^2) runs the loop of (x0, P0) scaled by c.
    With c a power of two every product and quotient of (6)-(18) scales exactly, so the trajectories are equal
    bit for bit after scaling."""
    c = 2.0**-10
    plant = jd.discretize(0.5, 10.0, np.array([0.05, 0.23, 0.41]), 0.1)
    config = jd.RegulatorConfig(p=5, phi_min=0.05, gamma_min=0.01, P0=5.0)
    small = jd.RegulatorConfig(p=5, phi_min=0.05, gamma_min=0.01, P0=5.0 / c**2)
    base = jd.simulate(plant, config, x0=2.0, n_steps=200)
    scaled = jd.simulate(plant, small, x0=2.0 * c, n_steps=200)
    np.testing.assert_array_equal(scaled.x, base.x * c)
    np.testing.assert_array_equal(scaled.theta_hat, base.theta_hat)
    shrunk_x0 = jd.simulate(plant, config, x0=2.0 * c, n_steps=200)  # the same x0 with the spec's P0: another loop
    assert not np.allclose(shrunk_x0.x, base.x * c, rtol=1e-3)


def test_the_counterexample_spec_keeps_the_controller_its_options_and_the_stresses():
    """The single-draw spec is derived from the region's own canonical form: a counterexample of
    fixed_delay_rls under saturation and a delay change reproduces under those, with the draw's stress values
    (a spec rebuilt from the plant and regulator tables alone ran the paper's regulator unstressed)."""
    spec = SweepSpec.from_dict(
        {
            "seed": 0,
            "n_draws": 16,
            "n_steps": 60,
            "x0": 2.0,
            "controller": "fixed_delay_rls",
            "d_hat": 1,
            "plant": {"phi": {"uniform": [1.0, 1.2]}, "gamma1": 1.0, "gamma2": 0.5, "d": 2},
            "regulator": {"p": 2, "phi_min": 0.5, "rls": "ud", "project_theta0": False},
            "stress": {"u_max": {"uniform": [0.2, 1.0]}, "delay_change_step": 20, "d_after": 1},
        }
    )
    result = falsify.falsify(spec, "settle_step >= 0 and settle_step <= 10", max_shrink_runs=1)
    assert result.found and result.reproduced
    fixed = result.counterexample_spec
    assert fixed.scenario == spec.scenario and fixed.d_hat == 1 and fixed.n_draws == 1
    params = result.parameters()
    assert {"u_max", "delay_change_step", "d_after"} <= set(params) and 0.2 <= params["u_max"] < 1.0
    assert fixed.to_dict()["stress"] == {k: params[k] for k in ("u_max", "delay_change_step", "d_after")}
    again = jd.run_sweep(fixed, None, devices=1, progress=False).columns
    assert again["settle_step"][0] == result.counterexample["settle_step"]


# --- every controller, option and stress: the shrink runs and the printed spec carry them ----------------


def printed_spec(result) -> tuple[str, SweepSpec]:
    """The spec text of a report (indented under its heading) and the spec it reads back to."""
    text = "\n".join(line[2:] for line in re.split(r"(?:this|single-draw) spec:\n", result.report())[1].splitlines())
    return text, SweepSpec.from_toml_text(text)


def assert_replays(result):
    """The printed spec's own sweep gives the reported counterexample: every column bit for bit."""
    text, spec = printed_spec(result)
    assert spec == result.counterexample_spec and spec.n_draws == 1
    again = jd.run_sweep(spec, None, progress=False).columns
    for name, value in result.counterexample.items():
        if name != "outcome_name":
            column = again[name]
            assert column[0].tobytes() == np.asarray(value, column.dtype).tobytes(), (name, column[0], value)
    return text, spec


def recording(monkeypatch) -> list:
    """Every spec the falsifier runs (the region, each shrink grid, the confirming runs), in order."""
    ran = []

    def record(spec, *args, **kwargs):
        ran.append(spec)
        return jd.run_sweep(spec, *args, **kwargs)

    monkeypatch.setattr(shrink, "run_sweep", record)
    return ran


#: multi_model with a forgetting factor, measurement noise and a saturating actuator.
MULTI_MODEL = """
seed = 1
n_draws = 32
n_steps = 150
controller = "multi_model"
x0 = { uniform = [-5.0, 5.0] }

[plant]
a = { uniform = [0.0, 1.0] }
b = { uniform = [5.0, 25.0] }
d = { integers = [0, 4] }
delay_fraction = { uniform = [0.0, 1.0] }

[regulator]
p = 4
forgetting = 0.7

[stress]
noise_std = 0.01
u_max = 5.0
"""


def test_falsify_runs_and_prints_multi_model_with_its_options_and_stresses(monkeypatch):
    ran = recording(monkeypatch)
    spec = SweepSpec.from_toml_text(MULTI_MODEL)
    result = falsify.falsify(spec, "peak_ratio < 10", max_shrink_runs=2)
    assert result.found and 0 < result.n_failures < 32 and result.shrink_runs >= 1
    assert result.reproduced and result.rounding_sensitive is None
    for run in ran:  # every run is the loop the region ran, with the first failure's noise
        assert run.scenario == spec.scenario and run.options.forgetting == 0.7
        assert run.stress["noise_std"] == 0.01 and run.stress["u_max"] == 5.0
    assert all(run.noise_draw == result.first_failure["draw"] for run in ran[1:]) and ran[0].noise_draw is None
    text, printed = assert_replays(result)
    assert 'controller = "multi_model"' in text and "forgetting = 0.7" in text and "[stress]" in text
    assert printed.stress == {"noise_std": 0.01, "u_max": 5.0, "noise_draw": result.first_failure["draw"]}
    assert result.parameters()["noise_std"] == 0.01 and result.parameters()["u_max"] == 5.0


def test_an_unshrunk_counterexample_spec_replays_the_failing_draw_noise_included():
    """Without shrinking the single-draw spec is the first failing draw itself: with noise_draw it sees the noise
    that draw saw, so its columns are the region's row (to rounding: constants and sampled values may round
    the ZOH differently), where the same spec measuring draw 0's noise is another run."""
    result = falsify.falsify(SweepSpec.from_toml_text(MULTI_MODEL), "peak_ratio < 10", shrink=False)
    assert result.reproduced and result.first_failure["draw"] > 0
    first, names = result.first_failure, ("peak_abs_x", "final_abs_x", "control_effort", "peak_abs_u")
    own_noise = jd.run_sweep(result.counterexample_spec.evolve({"stress.noise_draw": None}), None, progress=False)
    for name in names:
        np.testing.assert_allclose(result.replay[name], first[name], rtol=1e-9, err_msg=name)
    assert max(abs(own_noise.columns[n][0] / first[n] - 1) for n in names) > 1e-6
    assert (result.replay["outcome"], result.replay["n_saturated"]) == (first["outcome"], first["n_saturated"])
    assert_replays(result)


#: fixed_delay_rls told a delay of 2 steps, on bounds p >= 2: shrinking p must not go below d_hat.
FIXED_DELAY = """
seed = 3
n_draws = 32
n_steps = 150
controller = "fixed_delay_rls"
d_hat = 2
x0 = { uniform = [1.0, 5.0] }

[plant]
a = { uniform = [0.0, 1.0] }
b = { uniform = [5.0, 25.0] }
d = { integers = [0, 6] }

[regulator]
p = { integers = [2, 5] }
rls = "ud"
"""


def test_falsify_keeps_fixed_delay_rls_and_its_whole_number_d_hat(monkeypatch):
    ran = recording(monkeypatch)
    result = falsify.falsify(SweepSpec.from_toml_text(FIXED_DELAY), "outcome == converged", max_shrink_runs=2)
    assert result.found and result.reproduced and result.shrink_runs >= 1
    assert all(run.d_hat == 2 and run.scenario.controller == "fixed_delay_rls" for run in ran)
    assert all(run.options.rls == "ud" for run in ran)
    assert result.counterexample["p"] >= 2
    text, printed = assert_replays(result)
    assert 'controller = "fixed_delay_rls"' in text and "d_hat = 2" in text and 'rls = "ud"' in text
    # A value the spec does not accept with its d_hat is refused, naming the setting, before anything runs.
    with pytest.raises(ValueError, match=r"d_hat must be .* smallest p = 1"):
        shrink.fixed_spec(printed, {**result.parameters(), "p": 1})


#: The paper's regulator from a nominal theta0, not projected at the start (phi_hat_0 may be below phi_min).
NOMINAL = """
seed = 4
n_draws = 32
n_steps = 150
x0 = { uniform = [-5.0, 5.0] }

[plant]
a = { uniform = [0.0, 1.0] }
b = { uniform = [5.0, 25.0] }
tau = { uniform = [0.0, 0.6] }

[regulator]
p = { integers = [1, 4] }
phi_min = 0.05
project_theta0 = false
theta0 = { nominal = { a = 0.5, b = 10.0 } }

[metrics]
lyapunov = false
"""


def test_falsify_keeps_a_nominal_theta0_unprojected_and_the_metrics(monkeypatch):
    ran = recording(monkeypatch)
    spec = SweepSpec.from_toml_text(NOMINAL)
    result = falsify.falsify(spec, "outcome == converged", max_shrink_runs=2)
    assert result.found and result.reproduced and result.shrink_runs >= 1
    for run in ran:
        assert run.theta0 == spec.theta0 and run.options.project_theta0 is False and run.metrics == spec.metrics
    text, printed = assert_replays(result)
    assert "project_theta0 = false" in text and "[regulator.theta0.nominal]" in text and "lyapunov = false" in text
    assert printed.regulator["theta0"] == {"nominal": {"a": 0.5, "b": 10.0}}


@settings(max_examples=100, deadline=None)
@given(sweep_specs(max_draws=8, variants=False))
def test_a_fixed_value_spec_carries_everything_it_does_not_fix(spec):
    """fixed_spec sets the quantities a draw has (fixed_names) and nothing else: every other setting of any spec
    (controller, d_hat, options, theta0, stresses and noise_draw, metrics, sensitivity) is the spec's."""
    names = shrink.fixed_names(spec)
    row = {name: spec.sources.smallest(name) for name in names}  # a value the spec draws
    single = shrink.fixed_spec(spec, row)
    assert single.n_draws == 1 and single.grid is None
    assert {n: single.sources.dists[n].params for n in names} == {n: (row[n],) for n in names}

    def unfixed(s):
        d = s.to_dict()
        for key in ("n_draws", "grid", "x0"):
            d.pop(key, None)
        for table in ("plant", "regulator", "stress"):
            for name in (*names, "tau_p"):
                d.get(table, {}).pop(name, None)
        return {key: value for key, value in d.items() if value != {}}

    assert unfixed(single) == unfixed(spec) and single.scenario == spec.scenario


# --- a single-draw spec that does not replay its draw is reported as what it is ---------------------------


def tampered(monkeypatch, change_single, change_nudged):
    """Run the falsifier's engine runs as they are, except the confirming run of the single-draw spec
    (``change_single``) and of its one-ulp x0 nudges (``change_nudged``), whose columns are changed."""

    def fake(spec, *args, **kwargs):
        results = jd.run_sweep(spec, *args, **kwargs)
        if spec.n_draws == 1:
            change_single(results.columns)
        elif spec.grid_axes and spec.grid_axes[0][0] == "x0" and len(spec.grid_axes) == 1 and spec.n_draws == 2:
            change_nudged(results.columns)
        return results

    monkeypatch.setattr(shrink, "run_sweep", fake)


def planted_without_shrinking():
    return falsify.falsify(
        SweepSpec.from_toml_text(PLANTED.replace("n_draws = 64", "n_draws = 4")), "outcome == 0", shrink=False
    )


CONVERGED = jd.OUTCOMES.index("converged")


def test_a_spec_that_does_not_replay_its_case_is_reported_as_a_bug(monkeypatch):
    def converged(columns):
        columns["outcome"][:] = CONVERGED

    tampered(monkeypatch, converged, converged)
    result = planted_without_shrinking()
    assert not result.reproduced and result.rounding_sensitive is False
    assert result.replay["outcome"] == CONVERGED
    assert result.counterexample["outcome"] == result.first_failure["outcome"] != CONVERGED  # the case as found
    text = result.report()
    assert "NOT reproduced" in text and "a bug in jaxdelay" in text and "it is rounding-sensitive" not in text
    assert "satisfies the requirement with" in text and "outcome = 0" in text.split("NOT reproduced")[1]
    assert printed_spec(result)[1] == result.counterexample_spec


def test_a_spec_whose_outcome_hinges_on_one_ulp_of_x0_is_reported_rounding_sensitive(monkeypatch):
    def converged(columns):
        columns["outcome"][0] = CONVERGED

    def one_nudge_diverges(columns):
        columns["outcome"][:] = [CONVERGED, jd.OUTCOMES.index("diverged")]

    tampered(monkeypatch, converged, one_nudge_diverges)
    result = planted_without_shrinking()
    assert not result.reproduced and result.rounding_sensitive is True
    text = result.report()
    assert "NOT reproduced" in text and "it is rounding-sensitive" in text and "a bug" not in text
