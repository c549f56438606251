"""The switching controller against a plain numpy loop written here from its documented rules."""

import numpy as np
import pytest

import jaxdelay as jd

PHI_MIN, GAMMA_MIN, P0 = 0.5, 0.01, 5.0


def numpy_switching(phi, g1, g2, d, p, x0, n_steps, *, lam=0.9, h=0.1, dwell=5, initial="zero", normalise=True):
    """p + 1 three-parameter RLS estimators (d_hat = j), each from the paper's theta0 entries; the index
    J_j = lam J_j + e_j^2 / (1 + |r_j|^2) of each model's a priori error e_j and regressor r_j; a switch to the
    best model only after the active one has been applied ``dwell`` steps and when (1 + h) J_best < J_active;
    the deadbeat certainty-equivalent law of the active model."""
    models = range(p + 1)
    theta = [np.array([max(0.1, PHI_MIN), 0.4, 0.4]) for _ in models]
    P = [P0 * np.eye(3) for _ in models]
    reg = [np.zeros(3) for _ in models]
    J = np.zeros(p + 1)
    active = {"p": p, "zero": 0}.get(initial, initial if isinstance(initial, int) else None)
    active = min(active, p)
    held = 0
    u, xs, us, chosen = {}, [], [], []
    x = float(x0)

    def past(j):
        return u.get(j, 0.0)

    for k in range(n_steps):
        for j in models:
            e = x - theta[j] @ reg[j]
            norm = 1.0 + reg[j] @ reg[j] if normalise else 1.0
            if k > 0:  # k0 = 0
                Pz = P[j] @ reg[j]
                P[j] = P[j] - np.outer(Pz, Pz) / (1.0 + reg[j] @ Pz)
                theta[j] = theta[j] + P[j] @ reg[j] * e
                theta[j][0] = max(theta[j][0], PHI_MIN)
            J[j] = lam * J[j] + e * e / norm
        best = int(np.argmin(J))
        if held >= dwell and (1.0 + h) * J[best] < J[active]:
            active, held = best, 0
        held += 1
        ph, a1, a2 = theta[active]
        z = x  # x_{k+active+1} of the model with u_k = 0 and later inputs 0
        for i in range(k, k + active + 1):
            z = ph * z + a1 * (past(i - active) if i - active < k else 0.0)
            z += a2 * (past(i - active - 1) if i - active - 1 < k else 0.0)
        u[k] = -ph * z / max(ph * a1 + a2, min(PHI_MIN, 1.0) * GAMMA_MIN)
        xs.append(x)
        us.append(u[k])
        chosen.append(active)
        for j in models:
            reg[j] = np.array([x, past(k - j), past(k - j - 1)])
        x = phi * x + g1 * past(k - d) + g2 * past(k - d - 1)
    return np.array(xs), np.array(us), np.array(chosen)


def run(plant, p, x0, n_steps, **options):
    config = jd.RegulatorConfig(p=p, phi_min=PHI_MIN, gamma_min=GAMMA_MIN, P0=P0)
    return jd.simulate(plant, config, x0, n_steps, controller="switching", controller_options=options)


def close(got, want, tol=1e-12):
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol * max(1.0, np.abs(want).max()))


def chosen_model(traj):
    """The active model's delay, from where its estimate sits in the coordinates of (6) (psi_{d_hat} = g1)."""
    return np.array([int(np.flatnonzero(row[1:])[0]) if np.any(row[1:]) else -1 for row in traj.theta_hat])


#: (p, d, options): defaults, a d = p cell, other tunings and initial models. (A delay beyond the bound
#: diverges on this unstable plant, whatever the model: compared on stable plants below.)
PAPER_CASES = [
    (3, 0, {}),
    (5, 2, {}),
    (5, 5, {}),
    (5, 3, {"dwell": 1, "hysteresis": 0.0}),
    (5, 1, {"dwell": 12, "forgetting": 0.7}),
    (5, 4, {"initial": "p"}),
    (5, 3, {"initial": 2, "forgetting": 1.0, "hysteresis": 0.5}),
    (3, 2, {"initial": 7}),  # beyond the bound: d_hat = min(7, p)
]


@pytest.mark.parametrize("p, d, options", PAPER_CASES)
def test_matches_the_numpy_loop_on_the_paper_plant(p, d, options):
    plant = jd.paper.plant(d)
    traj = run(plant, p, 2.0, 80, **options)
    names = {"forgetting": "lam", "hysteresis": "h", "dwell": "dwell", "initial": "initial"}
    want_x, want_u, chosen = numpy_switching(
        plant.phi, plant.gamma1, plant.gamma2, d, p, 2.0, 80, **{names[k]: v for k, v in options.items()}
    )
    # A transient of 10^3 x0 with the wrong model amplifies rounding: agreement to 1e-10 of the largest value.
    close(traj.x, want_x, 1e-10)
    close(traj.u, want_u, 1e-10)
    assert np.array_equal(chosen_model(traj), chosen)


def test_matches_the_numpy_loop_on_random_plants_and_switches():
    rng = np.random.default_rng(17)
    compared = switched = 0
    for _ in range(16):
        p = int(rng.integers(1, 6))
        plant = jd.discretize(rng.uniform(-0.5, 1.0), rng.uniform(2, 20), rng.uniform(0, (p + 2) * 0.1), 0.1)
        dwell = int(rng.choice([1, 3, 5]))
        phi, g1, g2 = (float(v) for v in (plant.phi, plant.gamma1, plant.gamma2))
        want_x, _, chosen = numpy_switching(phi, g1, g2, int(plant.d), p, 1.5, 60, dwell=dwell)
        if not np.all(np.abs(want_x) < 1e6):
            continue  # a large transient amplifies rounding; the paper's plant is compared above
        x = run(plant, p, 1.5, 60, dwell=dwell).x
        close(x, want_x)
        compared += 1
        switched += len(set(chosen)) > 1
    assert compared >= 8 and switched >= 3, (compared, switched)


def test_matches_the_numpy_loop_with_a_delay_beyond_the_bound():
    """d > p: every model is too short, and the loop diverges on most plants, stable ones too (a diverging
    loop amplifies rounding): compared over the first 20 steps where they stay below 10^4, to 1e-10."""
    rng = np.random.default_rng(23)
    compared = switched = 0
    for initial in ("zero", "p", 1):
        for _ in range(3):
            p = int(rng.integers(1, 4))
            plant = jd.discretize(rng.uniform(-1.5, -0.2), rng.uniform(2, 20), rng.uniform(p + 1, p + 3) * 0.1, 0.1)
            assert int(plant.d) > p
            args = (float(plant.phi), float(plant.gamma1), float(plant.gamma2), int(plant.d), p, 1.5, 20)
            want_x, want_u, chosen = numpy_switching(*args, initial=initial)
            if not np.all(np.abs(want_x) < 1e4):
                continue
            traj = run(plant, p, 1.5, 20, initial=initial)
            close(traj.x, want_x, 1e-10)
            close(traj.u, want_u, 1e-10)
            assert np.array_equal(chosen_model(traj), chosen)
            compared += 1
            switched += len(set(chosen)) > 1
    assert compared >= 4 and switched >= 2, (compared, switched)


def test_the_dwell_time_holds_a_model_and_the_normalisation_matters():
    plant = jd.paper.plant(3)
    for dwell in (1, 4, 9):
        chosen = chosen_model(run(plant, 5, 2.0, 80, dwell=dwell))
        changes = np.flatnonzero(np.diff(chosen)) + 1  # the steps a new model is first applied
        runs = np.diff(np.concatenate([[0], changes]))
        assert np.all(runs >= dwell), (dwell, runs)
    # Unnormalised errors choose otherwise somewhere over random plants (the normalisation is not a no-op).
    rng = np.random.default_rng(3)
    differs = 0
    for _ in range(8):
        plant = jd.discretize(rng.uniform(0.0, 1.0), rng.uniform(2, 20), rng.uniform(0, 0.5), 0.1)
        args = (float(plant.phi), float(plant.gamma1), float(plant.gamma2), int(plant.d), 4, 1.5, 60)
        differs += not np.array_equal(numpy_switching(*args)[2], numpy_switching(*args, normalise=False)[2])
    assert differs >= 1


def test_it_starts_with_the_initial_model():
    plant = jd.paper.plant(2)
    for initial, first in (("zero", 0), ("p", 5), (3, 3), (9, 5)):
        assert chosen_model(run(plant, 5, 2.0, 3, initial=initial))[0] == first, initial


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
            controller={"name": "switching", **controller},
        )
    )


def test_a_spec_runs_it_with_its_options():
    spec = _spec(dwell=3, initial="p", hysteresis=0.2, forgetting=0.8)
    assert spec.scenario.bound_options.initial == "p" and jd.SweepSpec.from_toml_text(spec.to_toml()) == spec
    cols = jd.run_sweep(spec, chunk_size=8, devices=1, progress=False).columns
    for name in ("settle_step", "peak_abs_u", "final_abs_x", "control_effort"):
        assert np.all(np.isfinite(cols[name])), name
    numbered = _spec(initial=2)
    assert jd.SweepSpec.from_toml_text(numbered.to_toml()) == numbered
    other = jd.run_sweep(numbered, chunk_size=8, devices=1, progress=False).columns
    assert not np.array_equal(cols["control_effort"], other["control_effort"])


@pytest.mark.parametrize(
    "options, match",
    [
        ({"dwell": 0}, r"controller\.dwell must be a whole number >= 1"),
        ({"dwell": 2.5}, r"controller\.dwell must be a int"),
        ({"forgetting": 0.0}, r"controller\.forgetting must be a number in \(0, 1\]"),
        ({"hysteresis": -0.5}, r"controller\.hysteresis must be a finite number >= 0"),
        ({"initial": "middle"}, r'controller\.initial must be "p", "zero" or a whole number >= 0'),
        ({"initial": -1}, r'controller\.initial must be "p", "zero" or a whole number >= 0'),
        ({"initial": 1.5}, r"controller\.initial must be a str"),
        ({"pole": 0.5}, r"controller\.pole is not an option of controller 'switching'"),
    ],
)
def test_a_bad_option_is_a_value_error_naming_it(options, match):
    with pytest.raises(ValueError, match=match):
        _spec(**options)
