"""The decade crossings (decade1_step .. decade6_step) and the transient rate, accumulated in the scan, against
plain loops over full jaxdelay.reference trajectories and against hand-computed geometric runs."""

import math

import jax
import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import reference
from jaxdelay.loop import kernel, metrics
from jaxdelay.loop.accumulate import MetricSettings
from jaxdelay.loop.inputs import build_draws

TOL, BOUND, STEPS = 1e-3, 1e6, 300
LEVELS = {1: 0.1, 2: 0.01, 3: 0.001, 6: 1e-6}  # written out here, not taken from the package


def metrics_of(plant, config, x0, steps=STEPS, bound=BOUND, controller="paper"):
    params, start, history, _ = build_draws(plant, config, np.atleast_1d(x0))
    settings, scenario = MetricSettings(TOL, bound), jd.Scenario(controller)
    return jax.device_get(
        kernel.batch_metrics(
            params, start, None, n_steps=steps, history_length=history, settings=settings, scenario=scenario
        )
    )


def crossings(x, x0, n_steps, bound=BOUND):
    """The documented rule as a plain loop: the step after the last one (before any divergence) where |x_k|
    is above the level, -1 if that is the horizon or the run diverges; then the transient rate."""
    bad = [not np.isfinite(v) or abs(v) > bound for v in x]
    diverged = any(bad)
    out = {}
    for n, level in LEVELS.items():
        threshold = level * abs(x0) if x0 != 0 else level
        last = -1
        for k, v in enumerate(x):
            if abs(v) > threshold:
                last = k
        out[f"decade{n}_step"] = -1 if diverged or last + 1 >= n_steps else last + 1
    first, final = out["decade1_step"], out["decade6_step"]
    defined = final >= 0 and x0 != 0
    out["transient_defined"] = defined
    out["transient_rate"] = (6 - 1) / max(final - first, 1) if defined else 0.0
    return out


@pytest.fixture(scope="module")
def draws():
    rng = np.random.default_rng(32)
    n, T = 60, 0.1
    plant = jd.discretize(rng.uniform(-1, 1.5, n), rng.uniform(0.5, 20, n), rng.uniform(0, 1.0, n), T)
    config = jd.RegulatorConfig(p=rng.integers(1, 9, n), phi_min=0.5, gamma_min=0.01, P0=rng.uniform(1, 10, n))
    x0 = rng.uniform(-5, 5, n)
    return plant, config, x0, metrics_of(plant, config, x0)


def test_decade_crossings_and_transient_rate_match_plain_loops_on_reference_trajectories(draws):
    plant, config, x0, got = draws
    compared = defined = censored = 0
    for i in range(x0.size):
        d, p = int(plant.d[i]), int(config.p[i])
        phi, g1, g2 = (float(v[i]) for v in (plant.phi, plant.gamma1, plant.gamma2))
        runs = [
            reference.simulate(phi, g1, g2, d, p, start, STEPS, phi_min=0.5, gamma_min=0.01, P0=config.P0[i])["x"]
            for start in (x0[i], np.nextafter(x0[i], np.inf))
        ]
        want, nudged = (crossings(x, x0[i], STEPS) for x in runs)
        if want != nudged:
            continue  # ill-conditioned: one ulp of x0 moves a crossing (test_scan_metrics counts these too)
        compared += 1
        for name, value in want.items():
            assert got[name][i] == value, (i, name, got[name][i], value)  # integers and 5 / int: exact
        # With settle_tol = 1e-3 the third decade is the settling step.
        assert got["decade3_step"][i] == got["settle_step"][i], i
        defined += want["transient_defined"]
        censored += want["decade6_step"] < 0
    assert compared >= 50 and defined >= 20 and censored >= 3, (compared, defined, censored)


def run_one(phi, x0, steps, k0=1000):
    """A plant without an input path (gamma1 = gamma2 = 0, adaptation held): x_k = phi^k x0 exactly."""
    out = metrics_of(jd.DiscretePlant(phi, 0.0, 0.0, 0), jd.RegulatorConfig(0, 0.5, 0.01, k0=k0), x0, steps)
    return {name: value[0] for name, value in out.items()}


def test_a_halving_run_crosses_each_decade_at_the_ceiling_of_n_log2_10():
    """x_k = 2^-k x0 (exact in floating point): below 10^-n |x0| from k = ceil(n / log10 2) on, and the rate is
    5 decades over ceil(6 / log10 2) - ceil(1 / log10 2) steps, near the true slope log10 2."""
    out = run_one(0.5, 3.0, 60)
    for n in (1, 2, 3, 6):
        assert out[f"decade{n}_step"] == math.ceil(n / math.log10(2.0)), n
    span = math.ceil(6 / math.log10(2.0)) - math.ceil(1 / math.log10(2.0))
    assert out["transient_defined"] and out["transient_rate"] == 5 / span
    assert abs(out["transient_rate"] - math.log10(2.0)) < 0.02


def test_a_run_that_does_not_fall_six_decades_has_no_transient_rate():
    """0.9^k: 1e-3 |x0| at k = 66, but 0.9^99 = 3e-5 > 1e-6: the sixth decade is censored, no rate."""
    out = run_one(0.9, 1.0, 100)
    assert out["decade3_step"] == math.ceil(3 / -math.log10(0.9)) and out["decade6_step"] == -1
    assert not out["transient_defined"] and out["transient_rate"] == 0.0


def test_the_loop_at_rest_and_a_diverged_draw_have_no_transient_rate():
    rest = {k: v[0] for k, v in metrics_of(jd.paper.plant(3), jd.paper.config(5), 0.0, 50).items()}
    assert all(rest[f"decade{n}_step"] == 0 for n in (1, 2, 3, 6))  # the absolute levels, as settle_step
    assert not rest["transient_defined"] and rest["transient_rate"] == 0.0
    diverged = metrics_of(jd.DiscretePlant(1.3, 1.0, 0.5, 9), jd.RegulatorConfig(2, 0.5, 0.01), 1.0, 2000, 1e12)
    assert metrics.OUTCOMES[diverged["outcome"][0]] == "diverged"
    assert all(diverged[f"decade{n}_step"][0] == -1 for n in (1, 2, 3, 6))
    assert not diverged["transient_defined"][0]


def test_five_decades_in_one_step_read_five_decades_per_step():
    """The oracle on a whole-step delay: x_k = phi^k x0 up to k = d, then exactly 0, so every decade falls
    between steps d and d + 1."""
    d = 3
    out = metrics_of(jd.DiscretePlant(1.05, 1.0, 0.0, d), jd.RegulatorConfig(5, 0.5, 0.01), 2.0, 20, 1e12, "oracle")
    assert all(out[f"decade{n}_step"][0] == d + 1 for n in (1, 2, 3, 6))
    assert out["transient_defined"][0] and out["transient_rate"][0] == 5.0


def test_the_section4_crossings_are_those_of_the_reference_run():
    """The paper's Section 4 run (plant (45), d = 3, p = 5, x0 = 2) over 400 steps, as the plain loop reads it."""
    out = {k: v[0] for k, v in metrics_of(jd.paper.plant(3), jd.paper.config(5), 2.0, 400, 1e12).items()}
    x = reference.simulate(1.05, 1.0, 1.1, 3, 5, 2.0, 400, phi_min=0.5, gamma_min=0.01, P0=5.0)["x"]
    want = crossings(x, 2.0, 400, 1e12)
    assert {k: out[k] for k in want} == want


SWEEP = """
seed = 7
n_draws = 24
n_steps = 150
T = 0.1
x0 = { uniform = [-5.0, 5.0] }

[plant]
a = { uniform = [-1.0, 1.0] }
b = { uniform = [0.5, 20.0] }
tau = { uniform = [0.0, 0.45] }

[regulator]
p = 5

[[variants]]
name = "bound"
[[variants]]
name = "told_d"
p = "d"
"""


def test_the_new_columns_go_through_a_sweep_its_file_its_summary_and_compare(tmp_path):
    results = jd.run_sweep(jd.SweepSpec.from_toml_text(SWEEP), progress=False)
    results.save(tmp_path / "results.npz")
    loaded = jd.load_results(tmp_path / "results.npz")
    c = loaded.columns
    for name in ("decade1_step", "decade2_step", "decade3_step", "decade6_step", "transient_rate"):
        np.testing.assert_array_equal(c[name], results.columns[name])
    np.testing.assert_array_equal(c["decade3_step"], c["settle_step"])  # settle_tol 1e-3, the default
    defined = c["transient_defined"]
    assert defined.any() and not defined.all()
    row = loaded.summary(variant="bound").rows[0]
    bound = c["variant"] == 0
    assert row["transient_rate_median"] == pytest.approx(float(np.median(c["transient_rate"][bound & defined])))
    comparison = loaded.compare("transient_rate", baseline="bound")
    pairs = int(np.sum(defined[bound] & defined[~bound]))  # the two variants' rows are in draw order
    assert comparison.rows[0]["n_compared"] == pairs
    assert loaded.compare("decade6_step", baseline="bound").rows[0]["n_compared"] == c["draw"][bound].size
