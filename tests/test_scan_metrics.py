"""In-scan metrics against a plain-numpy computation on full reference trajectories."""

import jax
import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import reference
from jaxdelay.loop import kernel, metrics
from jaxdelay.loop.accumulate import MetricSettings
from jaxdelay.loop.inputs import build_draws

from truth import true_theta

TOL, BOUND, STEPS = 1e-3, 1e6, 200
# The documented rule (README, "Per-draw columns"): V rose when it grew by more than 1e-9 relative.
RISE_RTOL = 1e-9


def oracle(run, x0, theta_true, representable, rise_rtol=RISE_RTOL):
    """The metric rules of jaxdelay.loop.accumulate, computed on a whole trajectory (numpy, obvious)."""
    x, u, theta = run["x"], run["u"], run["theta_hat"]
    finite = np.isfinite(x) & np.isfinite(u) & np.all(np.isfinite(theta), axis=1)
    bad = ~finite | (np.abs(x) > BOUND)
    K = int(np.argmax(bad)) if bad.any() else None
    ok = slice(0, K)
    shown = np.abs(x[: K if K is None or not np.isfinite(x[K]) else K + 1])
    # V (24) with P_k^-1 = P_{k-1}^-1 + zeta_{k-1} zeta_{k-1}' (k0 = 0): P itself turns singular in
    # floating point once zeta is huge, its inverse form does not.
    P_inv = np.linalg.inv(run["P"][0]) + np.concatenate(
        [
            np.zeros((1, theta.shape[1], theta.shape[1])),
            np.cumsum(np.einsum("ki,kj->kij", run["zeta"], run["zeta"]), 0)[:-1],
        ]
    )
    V = np.einsum("ki,kij,kj->k", theta_true - theta, P_inv, theta_true - theta)
    rises = np.diff(V[ok]) > rise_rtol * V[ok][:-1]
    settle = int(metrics.settle_step(x[ok], TOL)) if K is None else -1
    if K is None:
        outcome = "converged" if settle >= 0 else "not_settled"
    else:
        outcome = "diverged" if finite[K] else "non_finite"
    return {
        "settle_step": settle,
        "peak_abs_x": shown.max(initial=0.0),
        "final_abs_x": shown[-1] if shown.size else 0.0,
        "peak_abs_u": np.abs(u[ok]).max(initial=0.0),
        "peak_ratio": shown.max(initial=0.0) / abs(x0),
        "diverge_step": -1 if K is None else K,
        "outcome": metrics.OUTCOMES.index(outcome),
        "n_projection": int(run["projected"][ok].sum()),
        "n_lyapunov_increase": int(rises.sum()) if representable else -1,
        "max_lyapunov_increase": np.diff(V[ok])[rises].max(initial=0.0) if representable else 0.0,
        "final_theta_error": np.linalg.norm(theta_true - theta[ok][-1]) if representable else -1.0,
    }


@pytest.fixture(scope="module")
def draws():
    rng = np.random.default_rng(5)
    n, T = 200, 0.1
    plant = jd.discretize(rng.uniform(-1, 1, n), rng.uniform(0.5, 20, n), rng.uniform(0, 1.0, n), T)
    config = jd.RegulatorConfig(p=rng.integers(1, 9, n), phi_min=0.5, gamma_min=0.01, P0=rng.uniform(1, 10, n))
    x0 = rng.uniform(-5, 5, n)
    params, start, history, _ = build_draws(plant, config, x0)
    settings = MetricSettings(TOL, BOUND)
    got = jax.device_get(
        jax.jit(
            lambda *a: kernel.batch_metrics(
                *a, None, n_steps=STEPS, history_length=history, settings=settings, scenario=jd.Scenario()
            )
        )(params, start)
    )
    return plant, config, x0, got


def agree(a, b, rtol):
    return all(np.allclose(a[name], b[name], rtol=rtol, atol=1e-12) for name in a)


def test_metrics_match_numpy_on_reference_trajectories(draws):
    """Every metric, on every well-conditioned draw, equals the numpy rules on the reference's trajectory.

    A draw is ill-conditioned when the reference's own metrics move if x0 moves by one ulp (large
    transients amplify rounding, see test_kernel); no implementation can be held to 1e-7 there, so those
    draws are counted, not compared, and must stay a small minority.
    """
    plant, config, x0, got = draws
    outcomes, ill_conditioned, tolerance_matters = [], 0, 0
    for i in range(x0.size):
        d, p = int(plant.d[i]), int(config.p[i])
        phi, g1, g2 = (float(v[i]) for v in (plant.phi, plant.gamma1, plant.gamma2))
        theta_true = true_theta(phi, g1, g2, d, p)
        representable = theta_true is not None
        if not representable:
            theta_true = np.zeros(p + 3)  # the oracle reports the Lyapunov metrics as undefined
        expected, nudged = (
            oracle(
                reference.simulate(phi, g1, g2, d, p, start, STEPS, phi_min=0.5, gamma_min=0.01, P0=config.P0[i]),
                x0[i],
                theta_true,
                representable,
            )
            for start in (x0[i], np.nextafter(x0[i], np.inf))
        )
        assert bool(got["representable"][i]) == representable
        if not agree(expected, nudged, rtol=1e-10):
            ill_conditioned += 1
            continue
        for name, value in expected.items():
            np.testing.assert_allclose(got[name][i], value, rtol=1e-7, atol=1e-12, err_msg=f"draw {i}: {name}")
        outcomes.append(expected["outcome"])
        run = reference.simulate(phi, g1, g2, d, p, x0[i], STEPS, phi_min=0.5, gamma_min=0.01, P0=config.P0[i])
        coarser = oracle(run, x0[i], theta_true, representable, rise_rtol=1e-6)["n_lyapunov_increase"]
        tolerance_matters += coarser != expected["n_lyapunov_increase"]
    assert ill_conditioned <= 0.15 * x0.size, ill_conditioned
    counts = np.bincount(outcomes, minlength=4)
    assert counts[metrics.OUTCOMES.index("converged")] > 50 and counts[metrics.OUTCOMES.index("diverged")] > 10, counts
    assert (got["n_lyapunov_increase"] > 0).sum() > 5, "the sample must exercise V rising under L"
    # Rises between 1e-9 and 1e-6 relative occur, so the comparison pins the documented 1e-9 itself.
    assert tolerance_matters >= 3, tolerance_matters


def test_metrics_are_finite_even_for_diverging_draws(draws):
    *_, got = draws
    for name, column in got.items():
        assert np.all(np.isfinite(column)), name


def run_one(plant, config, x0, steps, bound=1e12, tol=TOL):
    params, start, history, _ = build_draws(plant, config, np.atleast_1d(x0))
    settings = MetricSettings(tol, bound)
    out = kernel.batch_metrics(
        params, start, None, n_steps=steps, history_length=history, settings=settings, scenario=jd.Scenario()
    )
    return {name: np.asarray(value)[0] for name, value in out.items()}


def test_constructed_cases_land_in_their_outcome():
    converged = run_one(jd.paper.plant(5), jd.paper.config(5), 2.0, 400)
    assert metrics.OUTCOMES[converged["outcome"]] == "converged" and 0 < converged["settle_step"] < 400
    # Unstable plant, delay far beyond the bound: the model cannot describe it and it blows up.
    diverged = run_one(jd.DiscretePlant(1.3, 1.0, 0.5, 9), jd.RegulatorConfig(2, 0.5, 0.01), 1.0, 2000)
    assert metrics.OUTCOMES[diverged["outcome"]] == "diverged"
    assert diverged["diverge_step"] > 0 and diverged["peak_abs_x"] > 1e12 and diverged["settle_step"] == -1
    assert diverged["n_lyapunov_increase"] == -1 and diverged["final_theta_error"] == -1.0
    # The paper's p = 10 case is still on its way down after 40 steps (it settles to 1e-3 at about 55).
    settling = run_one(jd.paper.plant(10), jd.paper.config(10), 2.0, 40)
    assert metrics.OUTCOMES[settling["outcome"]] == "not_settled" and settling["settle_step"] == -1


def test_non_finite_is_its_own_outcome():
    # gamma_min = 1e-300 with all psi reset makes beta_0 ~ 1e-300 and u overflow to inf within a few steps.
    out = run_one(
        jd.DiscretePlant(1.0, -1.0, 0.0, 0),
        jd.RegulatorConfig(0, 1.0, 1e-300, theta0=[1.0, -1.0, -1.0]),
        1.0,
        50,
        bound=np.inf,
    )
    assert metrics.OUTCOMES[out["outcome"]] == "non_finite"
    assert np.isfinite(out["peak_abs_x"]) and out["diverge_step"] >= 0


def test_x0_zero_stays_at_rest_and_counts_as_converged():
    out = run_one(jd.paper.plant(3), jd.paper.config(5), 0.0, 50)
    assert out["settle_step"] == 0 and out["peak_ratio"] == 0.0 and metrics.OUTCOMES[out["outcome"]] == "converged"


def test_a_state_exactly_on_the_divergence_bound_has_not_diverged():
    """ "|x| beyond the bound: diverged" (README): |x| equal to the bound is still inside. With no input path
    (gamma1 = gamma2 = 0) and adaptation held, x_k = 2^k exactly: x_10 = 1024 sits on a bound of 1024, x_11 is
    the first beyond it."""
    plant = jd.DiscretePlant(2.0, 0.0, 0.0, 0)
    out = run_one(plant, jd.RegulatorConfig(0, 0.5, 0.01, k0=100), 1.0, 20, bound=1024.0)
    assert out["diverge_step"] == 11 and metrics.OUTCOMES[out["outcome"]] == "diverged"
    assert out["peak_abs_x"] == 2048.0 and out["final_abs_x"] == 2048.0  # the evidence: the first x beyond it
    inside = run_one(plant, jd.RegulatorConfig(0, 0.5, 0.01, k0=100), 1.0, 11, bound=1024.0)
    assert inside["diverge_step"] == -1 and metrics.OUTCOMES[inside["outcome"]] == "not_settled"
    assert inside["peak_abs_x"] == 1024.0
