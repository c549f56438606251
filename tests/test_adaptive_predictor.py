"""The adaptive_predictor controller against a plain numpy loop written here from its documented law."""

import numpy as np
import pytest

import jaxdelay as jd

PHI_MIN, GAMMA_MIN, P0 = 0.5, 0.01, 5.0


def numpy_adaptive_predictor(phi, g1, g2, d, d_hat, x0, n_steps, *, pole, lam, theta0=(0.1, 0.4, 0.4), k0=0):
    """RLS with forgetting factor lam on [phi, g1, g2] of the model with delay d_hat (a priori error, phi_hat >=
    phi_min), x_{k+d_hat+1} of that model predicted with u_k = 0 by running it forward, and the law that puts
    the predicted loop's pole at ``pole``: u_k = (pole - phi_hat) z_k / max(phi_hat g1_hat + g2_hat, floor)."""
    theta = np.array([max(theta0[0], PHI_MIN), theta0[1], theta0[2]], dtype=float)
    P = P0 * np.eye(3)
    u, xs, zs, x, r = {}, [], [], float(x0), np.zeros(3)
    for k in range(n_steps):
        if k > k0:
            e = x - theta @ r
            Pr = P @ r
            den = lam + r @ Pr
            theta = theta + Pr * e / den
            P = (P - np.outer(Pr, Pr) / den) / lam
            theta[0] = max(theta[0], PHI_MIN)
        ph, a1, a2 = theta
        z = x
        for i in range(k, k + d_hat + 1):  # x_{i+1} of the model, inputs from step k on taken as 0
            z = ph * z + a1 * (u.get(i - d_hat, 0.0) if i - d_hat < k else 0.0)
            z += a2 * (u.get(i - d_hat - 1, 0.0) if i - d_hat - 1 < k else 0.0)
        u[k] = (pole - ph) * z / max(ph * a1 + a2, min(PHI_MIN, 1.0) * GAMMA_MIN)
        r = np.array([x, u.get(k - d_hat, 0.0), u.get(k - d_hat - 1, 0.0)])
        xs.append(x)
        zs.append(z)
        x = phi * x + g1 * u.get(k - d, 0.0) + g2 * u.get(k - d - 1, 0.0)
    return np.array(xs), np.array([u[k] for k in range(n_steps)]), np.array(zs)


def run(plant, p, x0, n_steps, d_hat, **options):
    config = jd.RegulatorConfig(p=p, phi_min=PHI_MIN, gamma_min=GAMMA_MIN, P0=P0)
    return jd.simulate(
        plant, config, x0, n_steps, controller="adaptive_predictor", controller_options=options, d_hat=d_hat
    )


def close(got, want, tol=1e-12):
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol * max(1.0, np.abs(want).max()))


#: (p, d, d_hat, pole, forgetting): the true delay, a guess too long, one beyond the bound (d > p), on the paper's
#: plant where each stays bounded (a guess too short with a fast pole diverges there, as fixed_delay_rls does).
PAPER_CASES = [
    (5, 3, 3, 0.5, 1.0),
    (5, 3, 3, 0.3, 0.95),
    (5, 3, 3, 0.0, 0.9),
    (5, 2, 4, 0.5, 1.0),
    (5, 2, 4, 0.0, 0.9),
    (5, 3, 5, 0.3, 0.95),
    (3, 1, 2, 0.8, 0.9),
    (4, 5, 4, 0.8, 1.0),
    (5, 6, 5, 0.8, 1.0),
]


@pytest.mark.parametrize("p, d, d_hat, pole, lam", PAPER_CASES)
def test_matches_the_numpy_loop_on_the_paper_plant(p, d, d_hat, pole, lam):
    plant = jd.paper.plant(d)
    traj = run(plant, p, jd.paper.X0, 70, d_hat, pole=pole, forgetting=lam)
    x, u, z = numpy_adaptive_predictor(
        plant.phi, plant.gamma1, plant.gamma2, d, d_hat, jd.paper.X0, 70, pole=pole, lam=lam
    )
    close(traj.x, x)
    close(traj.u, u)
    close(traj.eta, z)  # the report's predicted state
    # The estimate sits at psi_{d_hat}, psi_{d_hat+1} in the coordinates of (6).
    assert np.all(traj.theta_hat[:, 1:][:, [i for i in range(p + 2) if i not in (d_hat, d_hat + 1)]] == 0)


def test_matches_the_numpy_loop_on_random_plants_and_guesses():
    rng = np.random.default_rng(21)
    compared = mismatched = 0
    for _ in range(24):
        p = int(rng.integers(1, 6))
        plant = jd.discretize(rng.uniform(-0.5, 1.0), rng.uniform(2, 20), rng.uniform(0, (p + 2) * 0.1), 0.1)
        d = int(plant.d)
        d_hat = int(rng.integers(0, p + 1))
        pole, lam = float(rng.choice([0.2, 0.5, 0.8])), float(rng.choice([1.0, 0.95]))  # each pair compiles
        phi, g1, g2 = (float(v) for v in (plant.phi, plant.gamma1, plant.gamma2))
        x, u, _ = numpy_adaptive_predictor(phi, g1, g2, d, d_hat, 1.5, 60, pole=pole, lam=lam)
        if not np.all(np.abs(x) < 1e6):
            continue  # a large transient (or a diverging guess) amplifies rounding; the paper's plant is compared above
        traj = run(plant, p, 1.5, 60, d_hat, pole=pole, forgetting=lam)
        close(traj.x, x)
        close(traj.u, u)
        compared += 1
        mismatched += d != d_hat
    assert compared >= 10 and mismatched >= 4, (compared, mismatched)


def test_pole_zero_and_no_forgetting_is_fixed_delay_rls_exactly():
    rng = np.random.default_rng(5)
    a, b, tau = rng.uniform(-0.5, 1.0, 16), rng.uniform(2.0, 20.0, 16), rng.uniform(0.0, 0.7, 16)
    plant = jd.discretize(a, b, tau, 0.1)
    config = jd.RegulatorConfig(p=5, phi_min=PHI_MIN, gamma_min=GAMMA_MIN)
    x0 = rng.uniform(-2.0, 2.0, 16)
    for d_hat in (0, 3, 5):
        fixed = jd.simulate(plant, config, x0, 50, controller="fixed_delay_rls", d_hat=d_hat)
        mine = jd.simulate(
            plant, config, x0, 50, controller="adaptive_predictor", controller_options={"pole": 0.0}, d_hat=d_hat
        )
        for name in ("x", "u", "eta", "theta_hat", "projected"):
            assert np.array_equal(getattr(mine, name), getattr(fixed, name), equal_nan=True), (d_hat, name)
    # The default pole is another controller.
    default = jd.simulate(plant, config, x0, 50, controller="adaptive_predictor", d_hat=3)
    assert not np.allclose(default.u, jd.simulate(plant, config, x0, 50, controller="fixed_delay_rls", d_hat=3).u)


@pytest.mark.parametrize("pole", [0.0, 0.4, 0.9])
def test_with_the_true_model_the_predicted_state_decays_by_the_pole(pole):
    """Told the true delay and started at the true parameters, never adapting: z_{k+1} = pole z_k."""
    d, p = 3, 5
    plant = jd.paper.plant(d)
    theta0 = np.zeros(p + 3)
    theta0[0], theta0[1 + d], theta0[2 + d] = plant.phi, plant.gamma1, plant.gamma2
    config = jd.RegulatorConfig(p=p, phi_min=0.5, gamma_min=GAMMA_MIN, theta0=theta0, k0=1000)
    traj = jd.simulate(
        plant, config, 2.0, 30, controller="adaptive_predictor", controller_options={"pole": pole}, d_hat=d
    )
    z = traj.eta
    np.testing.assert_allclose(z[1:], pole * z[:-1], rtol=0, atol=1e-13 * abs(z[0]))
    # and x_{k+d+1} = z_k + gamma1 u_k: the state follows the prediction after the delay
    np.testing.assert_allclose(traj.x[d + 1 :], z[: -d - 1] + plant.gamma1 * traj.u[: -d - 1], atol=1e-13)


def test_a_slower_pole_regulates_a_delay_beyond_the_bound_where_deadbeat_diverges():
    """What the pole buys (the paper's plant, d = 5 > p = 4, d_hat = p): deadbeat (fixed_delay_rls's law)
    diverges, pole = 0.8 regulates."""
    plant = jd.paper.plant(5)
    slow = run(plant, 4, jd.paper.X0, 150, 4, pole=0.8)
    deadbeat = run(plant, 4, jd.paper.X0, 150, 4, pole=0.0)
    assert np.abs(slow.x[-20:]).max() < 1e-3 * jd.paper.X0
    assert np.abs(deadbeat.x[-20:]).max() > 1e3 * jd.paper.X0


def _spec(**controller):
    return jd.SweepSpec.from_dict(
        dict(
            seed=4,
            n_draws=24,
            n_steps=60,
            T=0.1,
            x0={"uniform": [-2.0, 2.0]},
            plant={"a": {"uniform": [0.0, 0.8]}, "b": {"uniform": [5.0, 20.0]}, "tau": {"uniform": [0.0, 0.4]}},
            regulator={"p": 4},
            controller={"name": "adaptive_predictor", **controller},
            d_hat="d",
        )
    )


def test_a_spec_runs_it_with_its_options():
    spec = _spec(pole=0.3, forgetting=0.98)
    assert spec.scenario.bound_options.pole == 0.3 and jd.SweepSpec.from_toml_text(spec.to_toml()) == spec
    cols = jd.run_sweep(spec, chunk_size=8, devices=1, progress=False).columns
    for name in ("settle_step", "peak_abs_u", "final_abs_x", "control_effort"):
        assert np.all(np.isfinite(cols[name])), name
    other = jd.run_sweep(_spec(), chunk_size=8, devices=1, progress=False).columns
    assert not np.array_equal(cols["control_effort"], other["control_effort"])


@pytest.mark.parametrize(
    "options, match",
    [
        ({"pole": 1.0}, r"controller\.pole must be a number in \[0, 1\)"),
        ({"pole": -0.1}, r"controller\.pole must be a number in \[0, 1\)"),
        ({"forgetting": 0.0}, r"controller\.forgetting must be a number in \(0, 1\]"),
        ({"forgetting": 1.2}, r"controller\.forgetting must be a number in \(0, 1\]"),
        ({"pole": "high"}, r"controller\.pole must be a float"),
        ({"gain": 1.0}, r"controller\.gain is not an option of controller 'adaptive_predictor'"),
    ],
)
def test_a_bad_option_is_a_value_error_naming_it(options, match):
    with pytest.raises(ValueError, match=match):
        _spec(**options)
