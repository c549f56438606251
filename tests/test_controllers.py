"""The baseline controllers: oracle and fixed_delay_rls (in both forms of (18)) against independent numpy loops."""

from __future__ import annotations

import numpy as np
import pytest

import jaxdelay as jd


def numpy_oracle(phi, gamma1, gamma2, d, x0, n_steps):
    """Predict x_{k+d+1} by running the model (5) forward with u_k = 0, then u_k = -phi z / (phi g1 + g2)."""
    u, xs, x = {}, [], float(x0)
    for k in range(n_steps):
        z = x
        for j in range(k, k + d + 1):  # x_{j+1} = phi x_j + g1 u_{j-d} + g2 u_{j-d-1}, future inputs 0
            z = phi * z + gamma1 * u.get(j - d, 0.0) * (j - d < k) + gamma2 * u.get(j - d - 1, 0.0) * (j - d - 1 < k)
        u[k] = -phi * z / (phi * gamma1 + gamma2)
        xs.append(x)
        x = phi * x + gamma1 * u.get(k - d, 0.0) + gamma2 * u.get(k - d - 1, 0.0)
    return np.array(xs), np.array([u[k] for k in range(n_steps)])


def numpy_fixed_delay_rls(phi, gamma1, gamma2, d, d_hat, x0, n_steps, *, phi_min, gamma_min, P0=5.0, k0=0):
    """Textbook RLS on [phi, g1, g2] with a fixed delay guess, the numpy_oracle law on the estimates."""
    theta = np.array([max(0.1, phi_min), 0.4, 0.4])
    P = P0 * np.eye(3)
    u, xs, x, z_prev = {}, [], float(x0), np.zeros(3)
    for k in range(n_steps):
        if k > k0:
            gain = P @ z_prev / (1.0 + z_prev @ P @ z_prev)
            theta = theta + gain * (x - z_prev @ theta)
            P = P - np.outer(gain, z_prev @ P)
            theta[0] = max(theta[0], phi_min)
        ph, g1, g2 = theta
        z = x
        for j in range(k, k + d_hat + 1):
            z = (
                ph * z
                + g1 * u.get(j - d_hat, 0.0) * (j - d_hat < k)
                + g2 * u.get(j - d_hat - 1, 0.0) * (j - d_hat - 1 < k)
            )
        u[k] = -ph * z / max(ph * g1 + g2, min(phi_min, 1.0) * gamma_min)
        z_prev = np.array([x, u.get(k - d_hat, 0.0), u.get(k - d_hat - 1, 0.0)])
        xs.append(x)
        x = phi * x + gamma1 * u.get(k - d, 0.0) + gamma2 * u.get(k - d - 1, 0.0)
    return np.array(xs), np.array([u[k] for k in range(n_steps)])


@pytest.mark.parametrize("p, d", jd.paper.CASES)
def test_oracle_settles_the_paper_cases_in_d_plus_2_steps(p, d):
    # From a zero input history the oracle applies one input u_0 = -phi^{d+2} x0 / (phi g1 + g2); u_0 reaches
    # x_{d+1} through gamma1 and x_{d+2} through gamma2, and x_{d+2} = 0: the deadbeat number is d + 2 steps.
    traj = jd.simulate(jd.paper.plant(d), jd.paper.config(p), jd.paper.X0, 40, controller="oracle")
    x = np.abs(traj.x)
    assert np.all(x[d + 2 :] < 1e-12 * jd.paper.X0)
    assert x[d + 1] > 1e-3  # not one step earlier: gamma2 u_0 still has to arrive
    phi, g1, g2 = jd.paper.PHI, jd.paper.GAMMA1, jd.paper.GAMMA2
    assert traj.u[0] == pytest.approx(-(phi ** (d + 2)) * jd.paper.X0 / (phi * g1 + g2), rel=1e-14)
    assert np.all(np.abs(traj.u[1:]) < 1e-14)  # no zero cancellation: the input does not grow like 1.1^k
    xs, us = numpy_oracle(phi, g1, g2, d, jd.paper.X0, 40)
    np.testing.assert_allclose(traj.x, xs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj.u, us, rtol=0, atol=1e-12)


def test_oracle_matches_numpy_on_random_plants():
    rng = np.random.default_rng(8)
    for _ in range(20):
        a, b, tau, x0 = rng.uniform(-1, 1), rng.uniform(1, 20), rng.uniform(0, 0.6), rng.uniform(-5, 5)
        plant = jd.discretize(a, b, tau, 0.1)
        traj = jd.simulate(plant, jd.RegulatorConfig(p=6, phi_min=0.5, gamma_min=0.01), x0, 30, controller="oracle")
        xs, us = numpy_oracle(float(plant.phi), float(plant.gamma1), float(plant.gamma2), int(plant.d), x0, 30)
        np.testing.assert_allclose(traj.x, xs, rtol=1e-10, atol=1e-12 * abs(x0))
        np.testing.assert_allclose(traj.u, us, rtol=1e-10, atol=1e-12 * abs(x0))
        assert np.all(np.abs(traj.x[int(plant.d) + 2 :]) < 1e-10 * abs(x0))


@pytest.mark.parametrize("rls", ["covariance", "ud"])
@pytest.mark.parametrize("p, d", [(5, 0), (5, 2), (5, 5), (10, 7)])
def test_fixed_delay_rls_with_the_true_delay_matches_a_numpy_loop(p, d, rls):
    """Either form of (18) (rls = "ud" carries Bierman's factors of the 3 x 3 covariance, equal in exact
    arithmetic) against the textbook covariance loop."""
    # Well conditioned: the paper's plant, its initial state, 60 steps (the estimates converge, nothing overflows).
    config = jd.RegulatorConfig(p, jd.paper.PHI_MIN, jd.paper.GAMMA_MIN, rls=rls)
    traj = jd.simulate(jd.paper.plant(d), config, jd.paper.X0, 60, controller="fixed_delay_rls", d_hat=d)
    xs, us = numpy_fixed_delay_rls(
        jd.paper.PHI,
        jd.paper.GAMMA1,
        jd.paper.GAMMA2,
        d,
        d,
        jd.paper.X0,
        60,
        phi_min=jd.paper.PHI_MIN,
        gamma_min=jd.paper.GAMMA_MIN,
    )
    scale = np.maximum(1.0, np.abs(xs))
    np.testing.assert_allclose(traj.x / scale, xs / scale, rtol=0, atol=1e-10)
    np.testing.assert_allclose(
        traj.u / np.maximum(1.0, np.abs(us)), us / np.maximum(1.0, np.abs(us)), rtol=0, atol=1e-10
    )
    # Its 3 estimates sit at phi, psi_d_hat, psi_{d_hat+1} of (6) (regulation excites too little for them to
    # converge to the plant's, so only their place is checked).
    support = np.flatnonzero(np.any(traj.theta_hat != 0, axis=0))
    assert set(support) <= {0, 1 + d, 2 + d}


def test_fixed_delay_rls_in_ud_form_runs_its_own_arithmetic():
    runs = [
        jd.simulate(
            jd.paper.plant(3),
            jd.RegulatorConfig(5, 0.5, 0.01, rls=rls),
            jd.paper.X0,
            60,
            controller="fixed_delay_rls",
            d_hat=3,
        )
        for rls in ("covariance", "ud")
    ]
    assert not np.array_equal(runs[0].x, runs[1].x), "the U-D form must actually run (it rounds differently)"


def test_fixed_delay_rls_with_a_wrong_guess_matches_numpy_too():
    traj = jd.simulate(jd.paper.plant(3), jd.paper.config(5), jd.paper.X0, 40, controller="fixed_delay_rls", d_hat=0)
    xs, us = numpy_fixed_delay_rls(
        jd.paper.PHI,
        jd.paper.GAMMA1,
        jd.paper.GAMMA2,
        3,
        0,
        jd.paper.X0,
        40,
        phi_min=jd.paper.PHI_MIN,
        gamma_min=jd.paper.GAMMA_MIN,
    )
    finite = np.abs(xs) < 1e6
    np.testing.assert_allclose(traj.x[finite], xs[finite], rtol=1e-9, atol=1e-10)


def small_spec(**changes):
    base = dict(
        seed=5,
        n_draws=30,
        n_steps=150,
        T=0.1,
        x0={"uniform": [-5.0, 5.0]},
        plant={
            "a": {"uniform": [0.0, 1.0]},
            "b": {"uniform": [5.0, 25.0]},
            "d": {"integers": [0, 3]},
            "delay_fraction": {"uniform": [0.0, 1.0]},
        },
        regulator={"p": 4},
    )
    return jd.SweepSpec.from_dict({**base, **changes})


def test_sweep_controllers_share_the_draws_and_the_oracle_settles_every_one():
    paper = jd.run_sweep(small_spec(), chunk_size=8, devices=1, progress=False).columns
    oracle = jd.run_sweep(small_spec(controller="oracle"), chunk_size=8, devices=1, progress=False).columns
    for name in ("phi", "gamma1", "gamma2", "d", "x0"):
        assert np.array_equal(paper[name], oracle[name])
    assert np.all(oracle["outcome"] == 0) and np.all(oracle["settle_step"] <= oracle["d"] + 2)
    assert np.all(oracle["n_lyapunov_increase"] == -1) and np.all(oracle["final_theta_error"] == 0)
    assert not oracle["assumption_broken"].any()


@pytest.mark.parametrize("controller", ["oracle", "fixed_delay_rls"])
def test_sweep_controllers_are_chunk_size_invariant(controller):
    runs = [
        jd.run_sweep(small_spec(controller=controller), chunk_size=c, devices=1, progress=False).columns
        for c in (1, 7, 256)
    ]
    for other in runs[1:]:
        assert other.keys() == runs[0].keys()
        for name in runs[0]:
            assert np.array_equal(other[name], runs[0][name]), name


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(controller="pid"), r"controller 'pid' is not a built-in \('paper', 'oracle'"),
        (dict(d_hat=0), r"d_hat applies to a controller told an assumed delay \(fixed_delay_rls, adaptive_predictor\)"),
        (
            dict(controller="fixed_delay_rls", d_hat=5),
            r"d_hat must be \"p\", \"d\" or a whole number in \[0, smallest p = 4\]",
        ),
        (dict(controller="fixed_delay_rls", d_hat="q"), "d_hat must be"),
        (dict(controller="fixed_delay_rls", d_hat=-1), "d_hat must be a whole number >= 0"),
    ],
)
def test_bad_controller_keys_are_named(changes, match):
    with pytest.raises(ValueError, match=match):
        small_spec(**changes)


def test_the_default_controller_keeps_the_fingerprint():
    assert small_spec(controller="paper").fingerprint() == small_spec().fingerprint()
    assert small_spec(controller="oracle").fingerprint() != small_spec().fingerprint()
    assert small_spec(controller="fixed_delay_rls").to_dict()["d_hat"] == "p"
