"""Sobol' indices (issue 15): the pipeline end to end on the Ishigami function, whose indices are known, through
the same ``analyze``; a spec's factors, their mapping from SALib's sample, the engine path against a sweep of
the same draws; the command line.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import cli
from jaxdelay.study import sobol
from jaxdelay.study.spec import SweepSpec

#: Ishigami with a = 7, b = 0.1 on [-pi, pi]^3: S1 and ST in closed form (Ishigami & Homma 1990; Saltelli et
#: al., Global Sensitivity Analysis: The Primer, 2008, section 4.6).
ISHIGAMI_A, ISHIGAMI_B = 7.0, 0.1


def ishigami_indices():
    a, b, pi = ISHIGAMI_A, ISHIGAMI_B, math.pi
    v1 = 0.5 * (1 + b * pi**4 / 5) ** 2
    v2 = a**2 / 8
    v13 = b**2 * pi**8 * (1 / 18 - 1 / 50)
    total = v1 + v2 + v13
    return np.array([v1, v2, 0.0]) / total, np.array([v1 + v13, v2, v13]) / total


def ishigami(X):
    return {"y": np.sin(X[:, 0]) + ISHIGAMI_A * np.sin(X[:, 1]) ** 2 + ISHIGAMI_B * X[:, 2] ** 4 * np.sin(X[:, 0])}


def test_the_closed_form_is_the_published_one():
    S1, ST = ishigami_indices()
    np.testing.assert_allclose(S1, [0.3139, 0.4424, 0.0], atol=5e-5)
    np.testing.assert_allclose(ST, [0.5576, 0.4424, 0.2437], atol=5e-5)


def test_ishigami_indices_through_the_pipeline():
    """``analyze`` (Saltelli's sample, the model, SALib's estimators with bootstrap) recovers the known indices:
    each within its 95% bootstrap interval, and the intervals are tight enough (< 0.05) to mean something."""
    problem = {"num_vars": 3, "names": ["x1", "x2", "x3"], "bounds": [[-math.pi, math.pi]] * 3}
    result = sobol.analyze(problem, ishigami, 4096, seed=0)
    assert result.names == ("x1", "x2", "x3") and result.n_runs == 4096 * 5
    S1, ST = ishigami_indices()
    s = result.indices["y"]
    for key, truth in (("S1", S1), ("ST", ST)):
        assert np.all(s[f"{key}_conf"] < 0.05), (key, s[f"{key}_conf"])
        assert np.all(np.abs(s[key] - truth) <= s[f"{key}_conf"]), (key, s[key], truth, s[f"{key}_conf"])
    again = sobol.analyze(problem, ishigami, 4096, seed=0)
    for key in s:
        np.testing.assert_array_equal(again.indices["y"][key], s[key])  # the seed fixes sample and bootstrap


def test_a_constant_output_has_no_indices():
    problem = {"num_vars": 2, "names": ["u", "v"], "bounds": [[0.0, 1.0]] * 2}
    result = sobol.analyze(problem, lambda X: {"zero": np.zeros(len(X)), "u": X[:, 0]}, 16)
    assert result.constant == {"zero": 0.0} and list(result.indices) == ["u"]
    assert "constant (0) at every run" in result.table()


@pytest.mark.parametrize(
    "n, model, match",
    [
        (12, ishigami, r"n must be a power of 2 >= 4 .*, got 12"),
        (2, ishigami, r"n must be a power of 2 >= 4 .*, got 2"),
        (16, lambda X: {"y": np.full(len(X), np.nan)}, r"model output 'y' must be 80 finite values"),
    ],
)
def test_analyze_rejects_bad_input(n, model, match):
    problem = {"num_vars": 3, "names": ["x1", "x2", "x3"], "bounds": [[-math.pi, math.pi]] * 3}
    with pytest.raises(ValueError, match=match):
        sobol.analyze(problem, model, n)


#: A small study with failures (a T up to 2, d up to 3 > p = 2) and a factor that cannot matter: the delay
#: changes after the horizon, so the draw is bitwise the run without a change (tests/test_stresses.py).
SPEC = """
seed = 3
n_draws = 1
n_steps = 200
T = 0.1
x0 = { uniform = [-5.0, 5.0] }

[plant]
a = { uniform = [0.0, 20.0] }
b = { log_uniform = [5.0, 25.0] }
d = { integers = [0, 3] }
delay_fraction = { choice = [0.0, 0.5] }

[regulator]
p = 2

[stress]
delay_change_step = { integers = [500, 900] }
d_after = 0
"""


@pytest.fixture(scope="module")
def spec():
    return SweepSpec.from_toml_text(SPEC, "test")


def test_the_factors_are_the_random_quantities_with_their_bounds(spec):
    problem = sobol.problem(spec)
    assert problem["names"] == ["a", "b", "d", "delay_fraction", "x0", "delay_change_step"]
    assert problem["bounds"] == [
        [0.0, 20.0],
        [math.log(5.0), math.log(25.0)],
        [-0.5, 3.5],
        [0.0, 2.0],
        [-5.0, 5.0],
        [499.5, 900.5],
    ]


def test_a_sample_maps_into_each_distribution(spec):
    """Hand-made rows: integers round to the nearest whole number in [lo, hi], a choice is an index rounded
    down, log_uniform is exp of its column, every value stays in its support ([lo, hi) for the reals)."""
    X = np.array(
        [
            [0.0, math.log(5.0), -0.5, 0.0, -5.0, 499.5],
            [20.0, math.log(25.0), 3.5, 2.0, 5.0, 900.5],
            [7.5, math.log(10.0), 1.49, 1.2, 0.25, 700.51],
        ]
    )
    v = sobol.draws_from_sample(spec, X)
    np.testing.assert_array_equal(v["d"], [0, 3, 1])
    np.testing.assert_array_equal(v["delay_change_step"], [500, 900, 701])
    np.testing.assert_array_equal(v["delay_fraction"], [0.0, 0.5, 0.5])
    assert v["d"].dtype == np.int64 and v["delay_fraction"].dtype == np.float64
    assert v["a"][0] == 0.0 and v["a"][1] < 20.0 and v["a"][2] == 7.5
    np.testing.assert_allclose(v["b"], [5.0, 25.0, 10.0], rtol=1e-15)
    assert v["b"][1] < 25.0 and v["x0"][1] < 5.0
    with pytest.raises(ValueError, match=r"X must have one column per random quantity \(6"):
        sobol.draws_from_sample(spec, X[:, :5])
    with pytest.raises(ValueError, match=r"draws\['d'\] must lie in the spec's \{'integers': \[0, 3\]\}, got 4"):
        sobol.run_values(spec, {**v, "d": np.array([0, 4, 1])})
    with pytest.raises(ValueError, match=r"draws\['delay_fraction'\] must lie in the spec's \{'choice'"):
        sobol.run_values(spec, {**v, "delay_fraction": np.array([0.0, 0.25, 0.5])})


def test_the_outputs_by_hand(spec):
    """``failure`` is 1 off convergence; ``log10_settle`` reads a settling step of -1 (never, by the horizon)
    as the horizon, n_steps = 200 here: log10(1 + 200); and log10(1 + 9) = 1, log10(1 + 0) = 0."""
    columns = {"outcome": np.array([0, 1, 2, 0], np.int8), "settle_step": np.array([9, -1, -1, 0])}
    failure, log10_settle = (sobol.SPEC_OUTPUTS[name][0] for name in ("failure", "log10_settle"))
    assert failure(columns, spec).tolist() == [0.0, 1.0, 1.0, 0.0]
    assert log10_settle(columns, spec).tolist() == [1.0, np.log10(201.0), np.log10(201.0), 0.0]


def test_the_engine_path_is_the_sweep_of_the_same_draws(spec):
    """A sweep's own draws, fed back as explicit values, give the sweep's results: the Sobol' path samples the
    plant and runs the kernel exactly as ``run_sweep`` does (to 1e-12; integers exactly)."""
    region = spec.replace(n_draws=70)
    swept = jd.run_sweep(region, progress=False).columns
    names = sobol.problem(region)["names"]
    ran = sobol.run_values(region, {n: swept[n] for n in names}, chunk_size=64)
    assert ran.keys() == swept.keys()
    for name, column in swept.items():
        if name == "cell":
            continue
        if np.issubdtype(column.dtype, np.floating):
            np.testing.assert_allclose(ran[name], column, rtol=1e-12, atol=0, err_msg=name)
        else:
            np.testing.assert_array_equal(ran[name], column, err_msg=name)


def test_spec_indices_find_the_factor_that_cannot_matter(spec):
    """The whole pipeline on a spec: the delay change after the horizon has indices exactly 0 for both
    outputs, and a T, which carries the plant from stable to strongly unstable, has a large total index
    for failure."""
    result = sobol.sobol(spec, 32, chunk_size=64)
    assert result.n_runs == 32 * 8 and set(result.indices) == {"failure", "log10_settle"}
    assert 0.05 < result.means["failure"] < 0.95
    dummy = result.names.index("delay_change_step")
    for out in ("failure", "log10_settle"):
        s = result.indices[out]
        assert s["S1"][dummy] == 0.0 and s["ST"][dummy] == 0.0 and s["ST_conf"][dummy] == 0.0, out
    assert result.indices["failure"]["ST"][result.names.index("a")] > 0.2
    assert "delay_change_step" in result.table() and json.dumps(result.to_dict())


@pytest.mark.parametrize(
    "change, match",
    [
        ({"grid": {"replicates": 2, "p": [1, 2]}}, r"grid: Sobol' indices need distributions"),
        ({"sensitivity": {"peak_ratio_above": 10.0}}, r"sensitivity: the rounding-sensitivity re-runs"),
    ],
)
def test_specs_without_a_meaning_for_indices_are_refused(spec, change, match):
    d = {**spec.to_dict(), **change}
    if "grid" in change:
        d["regulator"] = {k: v for k, v in d["regulator"].items() if k != "p"}
        d.pop("n_draws")
    with pytest.raises(ValueError, match=match):
        sobol.problem(SweepSpec.from_dict(d))
    fixed = SweepSpec.from_dict({**spec.to_dict(), "x0": 1.0, "plant": {"a": 1.0, "b": 5.0, "d": 1}, "stress": None})
    with pytest.raises(ValueError, match="no quantity with a distribution"):
        sobol.sobol(fixed, 8)


def test_the_command_prints_the_table_and_writes_the_chart(tmp_path, capsys):
    config = tmp_path / "study.toml"
    config.write_text(SPEC)
    out = tmp_path / "out"
    code = cli.main(["sobol", config, "--n", "8", "--out", out, "--devices", "2", "--no-compile-cache"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "failure (1 where the outcome is not converged)" in printed and "delay_change_step" in printed
    assert (out / "sobol.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((out / "sobol.json").read_text())
    assert data["n"] == 8 and data["names"][0] == "a" and set(data["indices"]) == {"failure", "log10_settle"}
    assert cli.main(["sobol", config, "--n", "12"]) == 2
    assert "must be a power of 2 >= 4, got '12'" in capsys.readouterr().err


def test_without_salib_the_command_says_how_to_get_it(tmp_path, capsys, monkeypatch):
    config = tmp_path / "study.toml"
    config.write_text(SPEC)
    for name in ("SALib", "SALib.analyze", "SALib.sample"):  # importing SALib now raises ImportError
        monkeypatch.setitem(sys.modules, name, None)
    assert cli.main(["sobol", config, "--n", "8", "--out", tmp_path, "--no-compile-cache"]) == 2  # bad input
    err = capsys.readouterr().err.strip()
    assert err == "jaxdelay sobol: error: Sobol' indices need SALib, an optional extra: pip install 'jaxdelay[gsa]'"
