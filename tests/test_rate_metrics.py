"""The rate and cost columns (decay_rate, growing, control_effort, psi_argmax, oracle and excess settle)
against numpy computations on full jaxdelay.reference trajectories and a numpy loop of the oracle."""

import math

import jax
import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import reference
from jaxdelay.loop import kernel, metrics
from jaxdelay.loop.accumulate import MetricSettings
from jaxdelay.loop.inputs import build_draws

TOL, BOUND, STEPS = 1e-3, 1e6, 200
# The documented window (accumulate's docstring): from ceil(3/8 n_steps), above |x| = 1e-250, >= 10 steps.
START, FLOOR, MIN_STEPS = math.ceil(3 * STEPS / 8), 1e-250, 10


def numpy_oracle_x(phi, g1, g2, d, x0, n_steps):
    """The oracle controller as a plain loop: predict x_{k+d+1} with u_k = 0 by running the plant forward,
    then u_k = -phi z / (phi g1 + g2)."""
    u, x = {}, [float(x0)]

    def plant(x, k, inputs):
        return phi * x + g1 * inputs.get(k - d, 0.0) + g2 * inputs.get(k - d - 1, 0.0)

    for k in range(n_steps - 1):
        z, future = x[k], dict(u)
        for j in range(k, k + d + 1):
            z = plant(z, j, future)
        u[k] = -phi * z / (phi * g1 + g2)
        x.append(plant(x[k], k, u))
    return np.array(x)


def expected(run, x0, n_steps=STEPS, start=START):
    """The documented rules on a whole trajectory."""
    x, u = run["x"], run["u"]
    bad = ~np.isfinite(x) | ~np.isfinite(u) | (np.abs(x) > BOUND)
    K = int(np.argmax(bad)) if bad.any() else n_steps
    ok = slice(0, K)
    below = np.flatnonzero(np.abs(x[start:K]) <= FLOOR)
    end = start + below[0] if below.size else K
    y = np.log10(np.abs(x[start:end]))
    defined = K == n_steps and y.size >= MIN_STEPS
    rate = -np.polyfit(np.arange(y.size), y, 1)[0] if defined else 0.0
    settle = int(metrics.settle_step(x, TOL)) if K == n_steps else -1
    not_settled = K == n_steps and settle < 0
    return {
        "decay_rate": rate,
        "decay_defined": defined,
        "growing": not_settled and not (defined and rate > 0),
        "control_effort": float(np.sum(u[ok] ** 2)),
        "psi_argmax": int(np.argmax(run["theta_hat"][K - 1][1:])) if K > 0 else None,
        "censored_settle": settle if settle >= 0 else n_steps,
    }


def metrics_of(plant, config, x0, steps=STEPS, bound=BOUND, controller="paper"):
    """The kernel's metric columns (numpy) for these draws."""
    params, start, history, _ = build_draws(plant, config, np.atleast_1d(x0))
    settings, scenario = MetricSettings(TOL, bound), jd.Scenario(controller)
    return jax.device_get(
        kernel.batch_metrics(
            params, start, None, n_steps=steps, history_length=history, settings=settings, scenario=scenario
        )
    )


@pytest.fixture(scope="module")
def draws():
    rng = np.random.default_rng(14)
    n, T = 60, 0.1
    plant = jd.discretize(rng.uniform(-1, 1.5, n), rng.uniform(0.5, 20, n), rng.uniform(0, 1.0, n), T)
    config = jd.RegulatorConfig(p=rng.integers(1, 9, n), phi_min=0.5, gamma_min=0.01, P0=rng.uniform(1, 10, n))
    x0 = rng.uniform(-5, 5, n)
    return plant, config, x0, metrics_of(plant, config, x0)


def test_rate_columns_match_numpy_on_reference_trajectories(draws):
    plant, config, x0, got = draws
    seen_defined = seen_undefined = compared = 0
    for i in range(x0.size):
        d, p = int(plant.d[i]), int(config.p[i])
        phi, g1, g2 = (float(v[i]) for v in (plant.phi, plant.gamma1, plant.gamma2))
        run = reference.simulate(phi, g1, g2, d, p, x0[i], STEPS, phi_min=0.5, gamma_min=0.01, P0=config.P0[i])
        nudged = reference.simulate(
            phi, g1, g2, d, p, np.nextafter(x0[i], np.inf), STEPS, phi_min=0.5, gamma_min=0.01, P0=config.P0[i]
        )
        want, want_nudged = expected(run, x0[i]), expected(nudged, x0[i])
        if not all(np.allclose(want[k], want_nudged[k], rtol=1e-10, atol=1e-12) for k in want if k != "psi_argmax"):
            continue  # ill-conditioned: one ulp of x0 moves the metrics (test_scan_metrics counts these too)
        compared += 1
        assert bool(got["decay_defined"][i]) == want["decay_defined"], i
        assert bool(got["growing"][i]) == want["growing"], i
        np.testing.assert_allclose(got["decay_rate"][i], want["decay_rate"], rtol=1e-7, atol=1e-9, err_msg=str(i))
        np.testing.assert_allclose(got["control_effort"][i], want["control_effort"], rtol=1e-7, err_msg=str(i))
        if want["psi_argmax"] is not None:
            assert got["psi_argmax"][i] == want["psi_argmax"], i
        seen_defined += want["decay_defined"]
        seen_undefined += not want["decay_defined"]
        # The oracle's settling step from its own numpy loop, and the excess over it.
        oracle_settle = int(metrics.settle_step(numpy_oracle_x(phi, g1, g2, d, x0[i], STEPS), TOL))
        assert got["oracle_settle_step"][i] == oracle_settle, i
        assert got["excess_settle"][i] == want["censored_settle"] - oracle_settle, i
    assert compared >= 50 and seen_defined >= 20 and seen_undefined >= 3, (compared, seen_defined, seen_undefined)


def test_rate_columns_are_finite(draws):
    *_, got = draws
    for name in ("decay_rate", "control_effort", "excess_settle", "oracle_settle_step"):
        assert np.all(np.isfinite(got[name])), name


def run_one(plant, config, x0, steps, bound=1e12):
    return {name: value[0] for name, value in metrics_of(plant, config, x0, steps, bound).items()}


@pytest.mark.parametrize("p, d, rate", [(5, 0, 0.126), (5, 5, 0.247), (10, 5, 0.077), (10, 10, 0.096)])
def test_section4_decay_rates_are_the_issues_slopes(p, d, rate):
    """Issue 14: the slope of log10 |x_k| over steps 150-399 of the Section 4 runs (x0 = 2), to 3 digits:
    "convergence speed increases as d and p approach each other"."""
    out = run_one(jd.paper.plant(d), jd.paper.config(p), 2.0, 400)
    assert out["decay_defined"] and round(float(out["decay_rate"]), 3) == rate


def test_undefined_rates_and_growing_draws():
    rest = run_one(jd.paper.plant(3), jd.paper.config(5), 0.0, 50)
    assert not rest["decay_defined"] and rest["decay_rate"] == 0.0 and rest["control_effort"] == 0.0
    assert rest["oracle_settle_step"] == 0 and rest["excess_settle"] == 0
    # No input path, adaptation held: x_k = 1.01^k grows slowly within the bound; not settled and growing.
    slow = run_one(jd.DiscretePlant(1.01, 0.0, 0.0, 0), jd.RegulatorConfig(0, 0.5, 0.01, k0=1000), 1.0, 100)
    assert metrics.OUTCOMES[slow["outcome"]] == "not_settled" and slow["growing"]
    np.testing.assert_allclose(slow["decay_rate"], -np.log10(1.01), rtol=1e-12)
    # A 0.99^k decay, too slow to settle to 1e-3 in 100 steps: not settled and not growing.
    decaying = run_one(jd.DiscretePlant(0.99, 0.0, 0.0, 0), jd.RegulatorConfig(0, 0.5, 0.01, k0=1000), 1.0, 100)
    assert metrics.OUTCOMES[decaying["outcome"]] == "not_settled" and not decaying["growing"]
    # Diverged: no rate.
    diverged = run_one(jd.DiscretePlant(1.3, 1.0, 0.5, 9), jd.RegulatorConfig(2, 0.5, 0.01), 1.0, 2000)
    assert metrics.OUTCOMES[diverged["outcome"]] == "diverged" and not diverged["decay_defined"]
    assert not diverged["growing"] and diverged["excess_settle"] == 2000 - diverged["oracle_settle_step"]


def test_the_oracle_controller_settles_exactly_when_the_closed_form_says(draws):
    """The kernel's own oracle, run on the same draws: its settling step is the closed form's, excess 0."""
    plant, config, x0, _ = draws
    got = metrics_of(plant, config, x0, controller="oracle")
    np.testing.assert_array_equal(got["settle_step"], got["oracle_settle_step"])
    assert np.all(got["excess_settle"] == 0) and np.all(got["oracle_settle_step"] >= 0)


# --- the rules at their boundaries, on hand-computed oracle runs (README, "Rates, effort and the oracle") ---------
#: A 17-step horizon, not a multiple of 8: the decay-rate window starts at ceil(3/8 17) = ceil(6.375) = 7 (the
#: floor would be 6) and holds steps 7..16, exactly the minimum of 10. The oracle from rest applies u_0 only, so
#: x_k = phi^k x0 for k <= d, x_{d+1} = phi^{d+1} x0 gamma2 / (phi gamma1 + gamma2) and x_k = 0 after.
EDGE_STEPS, EDGE_X0 = 17, 2.0
EDGE_START = 7
EDGES = {  # name: (phi, gamma1, gamma2, d); "paper" is the paper's plant (45)
    "paper_d15": (1.05, 1.0, 1.1, 15),  # horizon d + 2: x_16 off the geometric line, last in the window
    "paper_d16": (1.05, 1.0, 1.1, 16),  # horizon d + 1: x_k = 1.05^k x0 on every step
    "halving_d15": (0.5, 1.0, 0.0, 15),  # x_16 = 0 exactly (powers of 2): the window ends there, 9 steps
    "whole_step_d3": (1.05, 1.0, 0.0, 3),  # gamma2 = 0: x_4 = 0
    "tiny_gamma2_d3": (1.05, 1.0, 1e-6, 3),  # x_4 = 1.05^4 x0 1e-6 / 1.050001, below 1e-3 |x0|
    "paper_d3": (1.05, 1.0, 1.1, 3),  # x_4 = 1.05^4 x0 1.1 / 2.15 = 1.24, above it
}


@pytest.fixture(scope="module")
def edges():
    phi, g1, g2, d = (np.array(v) for v in zip(*EDGES.values(), strict=True))
    config = jd.RegulatorConfig(p=5, phi_min=0.5, gamma_min=0.01)
    x0 = np.full(len(EDGES), EDGE_X0)
    got = metrics_of(jd.DiscretePlant(phi, g1, g2, d), config, x0, steps=EDGE_STEPS, controller="oracle")
    return {name: {k: v[i] for k, v in got.items()} for i, name in enumerate(EDGES)}


def test_the_decay_window_starts_at_the_ceiling_of_three_eighths_of_the_horizon(edges):
    """Over steps 7..16 (m = 10) y_j = log10 |x| lies on a line of slope log10 1.05, except the last, which is
    log10(1.1 / 2.15) lower: the least-squares slope is log10 1.05 + 6 log10(1.1 / 2.15) / (m (m + 1))."""
    assert EDGE_START == math.ceil(3 * EDGE_STEPS / 8) != 3 * EDGE_STEPS // 8
    m = EDGE_STEPS - EDGE_START
    out = edges["paper_d15"]
    assert out["decay_defined"]
    slope = np.log10(1.05) + 6 * np.log10(1.1 / 2.15) / (m * (m + 1))
    np.testing.assert_allclose(out["decay_rate"], -slope, rtol=1e-10)
    # Steps 7..15 before x_16 = 0: nine steps, one short of the minimum (from step 6 there would be ten).
    halving = edges["halving_d15"]
    assert not halving["decay_defined"] and halving["decay_rate"] == 0.0


def test_the_decay_rate_is_defined_on_a_window_of_exactly_the_minimum_ten_steps(edges):
    out = edges["paper_d16"]
    assert EDGE_STEPS - EDGE_START == 10 and out["decay_defined"]
    np.testing.assert_allclose(out["decay_rate"], -np.log10(1.05), rtol=1e-12)


@pytest.mark.parametrize("name, settles", [("whole_step_d3", 4), ("tiny_gamma2_d3", 4), ("paper_d3", 5)])
def test_the_oracle_settles_at_d_plus_1_where_x_d_plus_1_is_within_the_band_else_at_d_plus_2(edges, name, settles):
    """A whole-step delay (gamma2 = 0) leaves x_{d+1} = 0; a small gamma2 leaves it within 1e-3 |x0|; the paper's
    plant (45) leaves it outside. The kernel's own oracle run settles on the same step."""
    out = edges[name]
    assert out["oracle_settle_step"] == settles and out["settle_step"] == settles
    assert out["excess_settle"] == 0


@pytest.mark.parametrize("name", ["paper_d15", "paper_d16"])
def test_the_oracle_does_not_settle_within_a_horizon_of_d_plus_2_steps_or_fewer(edges, name):
    """x_{d+1} (or x_d) is outside the band at the last step, 16: not settled (-1), as settle_step says."""
    out = edges[name]
    assert out["oracle_settle_step"] == -1 and out["settle_step"] == -1
    assert out["excess_settle"] == 0  # both count as settling at the horizon
