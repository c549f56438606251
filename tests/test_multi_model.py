"""The multi_model controller against a plain numpy loop written here from its documented rules."""

import jax
import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay.loop import kernel
from jaxdelay.loop.inputs import build_draws
from jaxdelay.options import MULTI_MODEL_FORGETTING, MULTI_MODEL_HYSTERESIS

PHI_MIN, GAMMA_MIN, P0 = 0.5, 0.01, 5.0


def numpy_multi_model(phi, g1, g2, d, p, x0, n_steps, lam=MULTI_MODEL_FORGETTING, h=MULTI_MODEL_HYSTERESIS):
    """p + 1 three-parameter RLS estimators (d_hat = j), each from the paper's theta0 entries, the applied law
    that of the model with the smallest lam-weighted squared prediction error, switching with hysteresis h."""
    models = range(p + 1)
    theta = [np.array([max(0.1, PHI_MIN), 0.4, 0.4]) for _ in models]
    P = [P0 * np.eye(3) for _ in models]
    reg = [np.zeros(3) for _ in models]
    J = np.zeros(p + 1)
    active = p
    u, xs, us, chosen = {}, [], [], []
    x = float(x0)

    def past(j):
        return u.get(j, 0.0)

    for k in range(n_steps):
        for j in models:
            e = x - theta[j] @ reg[j]
            if k > 0:  # k0 = 0
                Pz = P[j] @ reg[j]
                P[j] = P[j] - np.outer(Pz, Pz) / (1.0 + reg[j] @ Pz)
                theta[j] = theta[j] + P[j] @ reg[j] * e
                theta[j][0] = max(theta[j][0], PHI_MIN)
            J[j] = lam * J[j] + e * e
        best = int(np.argmin(J))
        if (1.0 + h) * J[best] < J[active]:
            active = best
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


def kernel_run(plant, p, x0, n_steps, **options):
    config = jd.RegulatorConfig(p=p, phi_min=PHI_MIN, gamma_min=GAMMA_MIN, P0=P0)
    params, start, history, _ = build_draws(plant, config, np.atleast_1d(x0))
    scenario = jd.Scenario(controller="multi_model", options=jd.Options(**options))
    info = kernel.rollout_batch(params, start, None, n_steps=n_steps, history_length=history, scenario=scenario)
    info = jax.device_get(info)
    return info.x[0], info.u[0], info.theta_hat[0]


@pytest.mark.parametrize("p, d", [(0, 0), (3, 0), (3, 2), (5, 5), (6, 3)])
def test_matches_the_numpy_loop_on_the_paper_plant(p, d):
    plant = jd.paper.plant(d)
    x, u, theta = kernel_run(plant, p, 2.0, 80)
    want_x, want_u, chosen = numpy_multi_model(plant.phi, plant.gamma1, plant.gamma2, d, p, 2.0, 80)
    np.testing.assert_allclose(x, want_x, rtol=1e-9, atol=1e-12 * np.abs(want_x).max())
    np.testing.assert_allclose(u, want_u, rtol=1e-9, atol=1e-12 * np.abs(want_u).max())
    # The estimate in the coordinates of (6) sits at the chosen model's delay.
    nonzero = np.abs(theta[:, 1:]) > 0
    assert all(set(np.flatnonzero(row)) <= {c, c + 1} for row, c in zip(nonzero, chosen, strict=True))


def test_matches_the_numpy_loop_on_random_plants():
    rng = np.random.default_rng(7)
    compared = switched = 0
    for _ in range(12):
        p = int(rng.integers(1, 6))
        plant = jd.discretize(rng.uniform(-0.5, 1.0), rng.uniform(2, 20), rng.uniform(0, p * 0.1), 0.1)
        x, _, _ = kernel_run(plant, p, 1.5, 60)
        phi, g1, g2 = (float(v) for v in (plant.phi, plant.gamma1, plant.gamma2))
        want_x, _, chosen = numpy_multi_model(phi, g1, g2, int(plant.d), p, 1.5, 60)
        if np.abs(want_x).max() > 1e6:
            continue  # a large transient amplifies rounding; these plants are compared on the paper's above
        np.testing.assert_allclose(x, want_x, rtol=1e-8, atol=1e-11 * np.abs(want_x).max())
        compared += 1
        switched += len(set(chosen)) > 1
    assert compared >= 8 and switched >= 3, (compared, switched)


@pytest.mark.parametrize("lam, h", [(0.6, 0.5), (1.0, 0.0)])
def test_a_forgetting_factor_and_hysteresis_of_ones_own_match_the_numpy_loop(lam, h):
    rng = np.random.default_rng(11)
    compared = other_switching = 0
    for _ in range(12):
        p = int(rng.integers(1, 6))
        plant = jd.discretize(rng.uniform(-0.5, 1.0), rng.uniform(2, 20), rng.uniform(0, p * 0.1), 0.1)
        phi, g1, g2 = (float(v) for v in (plant.phi, plant.gamma1, plant.gamma2))
        want_x, _, chosen = numpy_multi_model(phi, g1, g2, int(plant.d), p, 1.5, 60, lam=lam, h=h)
        if np.abs(want_x).max() > 1e6:
            continue  # as above
        x, _, _ = kernel_run(plant, p, 1.5, 60, forgetting=lam, hysteresis=h)
        np.testing.assert_allclose(x, want_x, rtol=1e-8, atol=1e-11 * np.abs(want_x).max())
        compared += 1
        other_switching += not np.array_equal(chosen, numpy_multi_model(phi, g1, g2, int(plant.d), p, 1.5, 60)[2])
    assert compared >= 8 and other_switching >= 1, (compared, other_switching)


SPEC = """
n_draws = 8
n_steps = 60
controller = "multi_model"
x0 = 1.5
[plant]
a = { uniform = [0.0, 1.0] }
b = { uniform = [5.0, 25.0] }
tau = { uniform = [0.0, 0.3] }
[regulator]
p = 4
"""


def test_a_spec_sets_them_and_the_defaults_keep_the_fingerprint():
    own = jd.SweepSpec.from_toml_text(SPEC + "forgetting = 0.6\nhysteresis = 0\n")
    assert (own.options.forgetting, own.options.hysteresis) == (0.6, 0.0)
    assert own.regulator["forgetting"] == 0.6 and jd.SweepSpec.from_dict(own.to_dict()) == own
    default = jd.SweepSpec.from_toml_text(SPEC)
    explicit = jd.SweepSpec.from_toml_text(SPEC + f"forgetting = {MULTI_MODEL_FORGETTING}\nhysteresis = 0.1\n")
    assert explicit.fingerprint() == default.fingerprint() and "forgetting" not in default.regulator
    a, b = (jd.run_sweep(s, chunk_size=8, devices=1, progress=False) for s in (own, default))
    assert not np.array_equal(a.columns["control_effort"], b.columns["control_effort"])


@pytest.mark.parametrize(
    "line, match",
    [
        ("forgetting = 0.0", r"regulator.forgetting must be a number in \(0, 1\], got 0.0"),
        ("forgetting = 1.5", r"regulator.forgetting must be a number in \(0, 1\]"),
        ("hysteresis = -0.1", r"regulator.hysteresis must be a finite number >= 0, got -0.1"),
        ("hysteresis = true", r"regulator.hysteresis must be a finite number >= 0, got True"),
    ],
)
def test_bad_values_are_errors_naming_the_key_and_range(line, match):
    with pytest.raises(ValueError, match=match):
        jd.SweepSpec.from_toml_text(SPEC + line + "\n")


def test_they_are_multi_models_alone():
    with pytest.raises(ValueError, match=r"regulator.forgetting = 0.5 has no meaning with controller = 'paper'"):
        jd.SweepSpec.from_toml_text(SPEC.replace('controller = "multi_model"', "") + "forgetting = 0.5\n")
    with pytest.raises(ValueError, match=r"variants\[0\]: regulator.hysteresis = 0.3 has no meaning"):
        jd.SweepSpec.from_toml_text(SPEC + '[[variants]]\nname = "o"\ncontroller = "oracle"\nhysteresis = 0.3\n')
    with pytest.raises(ValueError, match=r"hysteresis must be a finite number >= 0"):
        jd.Options(hysteresis=float("inf"))
