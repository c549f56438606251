"""Stresses (issue 8): each changes only what it claims, and stays reproducible per draw."""

from __future__ import annotations

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay.loop import kernel, stresses
from jaxdelay.loop.inputs import build_draws
from jaxdelay.study.engine import assumption_broken

P, D, X0 = 5, 3, jd.paper.X0


def paper_run(n_steps=120, **stress):
    return jd.simulate(jd.paper.plant(D), jd.paper.config(P), X0, n_steps, **stress)


def same(a, b, upto=None):
    return all(np.array_equal(getattr(a, f)[:upto], getattr(b, f)[:upto], equal_nan=True) for f in a._fields)


@pytest.mark.parametrize(
    "scenario",
    [jd.Scenario(saturation=True), jd.Scenario(noise=True), jd.Scenario(delay_change=True), jd.Scenario(drift=True)],
)
def test_a_stress_compiled_in_but_off_for_the_draw_is_bitwise_the_unstressed_run(scenario):
    # u_max = inf, noise_std = 0, no delay change within the horizon, drift = 0: the stressed value is selected
    # with where, so the arithmetic is the kernel's.
    params, start, history, _ = build_draws(jd.paper.plant(np.array([0, 3, 5])), jd.paper.config(P), X0)
    sp = stresses.stress_params(
        3, noise_key=np.array([[1, 2]] * 3, np.uint32), a=0.49, b=20.5, tau=0.3, T=0.1, d_after=1
    )
    stressed = kernel.rollout_batch(params, start, sp, n_steps=150, history_length=history, scenario=scenario)
    plain = kernel.rollout_batch(params, start, None, n_steps=150, history_length=history, scenario=jd.Scenario())
    for name in plain._fields:
        assert np.array_equal(getattr(stressed, name), getattr(plain, name), equal_nan=True), name


def test_saturation_bounds_the_applied_input_and_the_plant_gets_it():
    traj = paper_run(u_max=0.5)
    assert np.max(np.abs(traj.u)) <= 0.5 and np.any(np.abs(traj.u) == 0.5)
    x, u = traj.x, np.concatenate([np.zeros(D + 1), traj.u])  # u[j + D + 1] = u_j, zero before step 0
    k = np.arange(len(x) - 1)
    model = jd.paper.PHI * x[k] + jd.paper.GAMMA1 * u[k + 1] + jd.paper.GAMMA2 * u[k]
    np.testing.assert_allclose(x[1:], model, rtol=1e-12, atol=1e-300)


def test_noise_changes_what_the_controller_sees_but_the_trajectory_is_the_true_x():
    clean, noisy = paper_run(), paper_run(noise_std=1e-3, noise_seed=4)
    assert noisy.x[0] == X0 and not np.array_equal(noisy.u, clean.u)
    # x is the plant's own state: the recursion (5) holds on it with the applied u.
    x, u = noisy.x, np.concatenate([np.zeros(D + 1), noisy.u])
    k = np.arange(len(x) - 1)
    np.testing.assert_allclose(
        x[1:], jd.paper.PHI * x[k] + jd.paper.GAMMA1 * u[k + 1] + jd.paper.GAMMA2 * u[k], rtol=1e-12, atol=1e-14
    )
    # Under (9) with the true x, eta_hat - x would be sum beta u; with noise it is off by the noise.
    again = paper_run(noise_std=1e-3, noise_seed=4)
    assert same(noisy, again)
    w = np.asarray(stresses.standard_normals(np.asarray(stresses.noise_keys(4, 20, [0]))[0], 10))
    assert np.all(np.isfinite(w)) and np.std(w) > 0.1


def test_a_delay_change_leaves_the_steps_before_it_bitwise_unchanged():
    K = 40
    base, changed = paper_run(), paper_run(delay_change_step=K, d_after=6)
    assert same(base, changed, upto=K + 1)  # x_K was made at step K - 1 with the old delay
    assert not np.array_equal(base.x[K + 1 :], changed.x[K + 1 :])
    u = np.concatenate([np.zeros(8), changed.u])  # u[j + 8] = u_j
    k = np.arange(K, 119)
    np.testing.assert_allclose(
        changed.x[k + 1],
        jd.paper.PHI * changed.x[k] + jd.paper.GAMMA1 * u[k - 6 + 8] + jd.paper.GAMMA2 * u[k - 7 + 8],
        rtol=1e-12,
        atol=1e-300,
    )


def test_drift_moves_phi_as_zoh_of_a_plus_drift_t():
    a, b, tau, T, drift = 0.49, 20.5, 0.35, 0.1, 0.2
    plant = jd.discretize(a, b, tau, T)
    traj = jd.simulate(plant, jd.paper.config(P), X0, 60, drift=drift, continuous=(a, b, tau, T))
    base = jd.simulate(plant, jd.paper.config(P), X0, 60)
    assert traj.x[1] == pytest.approx(base.x[1], rel=1e-14)  # t_0 = 0: the first step's plant is the sampled one
    d = int(plant.d)
    u = np.concatenate([np.zeros(d + 1), traj.u])
    for k in (10, 30, 59 - 1):
        moved = jd.discretize(a + drift * k * T, b, tau, T)
        expect = float(moved.phi) * traj.x[k] + float(moved.gamma1) * u[k + 1] + float(moved.gamma2) * u[k]
        assert traj.x[k + 1] == pytest.approx(expect, rel=1e-12, abs=1e-300)


def stress_spec(**stress):
    return jd.SweepSpec.from_dict(
        dict(
            seed=2,
            n_draws=24,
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
            stress=stress or None,
        )
    )


def test_noise_zero_in_a_sweep_is_bitwise_the_unstressed_sweep():
    plain = jd.run_sweep(stress_spec(), chunk_size=8, devices=1, progress=False).columns
    zero = jd.run_sweep(stress_spec(noise_std=0.0), chunk_size=8, devices=1, progress=False).columns
    for name in plain:
        assert np.array_equal(plain[name], zero[name]), name
    assert set(zero) - set(plain) == {"noise_std", "assumption_broken"} and not zero["assumption_broken"].any()


def test_every_stress_is_chunk_size_invariant_and_labelled():
    spec = stress_spec(
        noise_std={"uniform": [0.0, 0.01]},
        u_max={"uniform": [0.05, 2.0]},
        drift={"uniform": [-0.2, 0.2]},
        delay_change_step={"integers": [50, 200]},
        d_after={"integers": [0, 6]},
    )
    runs = [jd.run_sweep(spec, chunk_size=c, devices=1, progress=False).columns for c in (1, 7, 256)]
    for other in runs[1:]:
        for name in runs[0]:
            assert np.array_equal(other[name], runs[0][name]), name
    c = runs[0]
    assert np.all(c["assumption_broken"]) and np.any(c["n_saturated"] > 0)
    # a draw's noise stream depends on its key only: the first draws of a larger sweep are the same draws
    bigger = jd.run_sweep(spec.replace(n_draws=40), chunk_size=16, devices=1, progress=False).columns
    for name in c:
        assert np.array_equal(bigger[name][:24], c[name]), name


def test_assumption_broken_rule():
    cols = dict(
        d=np.array([1, 5, 1, 1]),
        p=np.array([4, 4, 4, 4]),
        phi=np.array([1.0, 1.0, 0.2, 1.0]),
        phi_min=np.full(4, 0.5),
        gamma1=np.ones(4),
        gamma2=np.zeros(4),
        gamma_min=np.full(4, 0.01),
        delay_change_step=np.array([10, 10, 10, 500]),
        d_after=np.array([1, 5, 1, 3]),
    )
    broken = assumption_broken(cols, {"n_saturated": np.zeros(4, int)}, n_steps=100)
    assert broken.tolist() == [False, True, True, False]  # d > p; phi < phi_min; the change comes after the horizon


@pytest.mark.parametrize(
    "stress, match",
    [
        (dict(noise_std=-0.1), "stress.noise_std must be >= 0"),
        (dict(u_max=0.0), "stress.u_max must be > 0"),
        (dict(delay_change_step=10), "stress.delay_change_step needs stress.d_after"),
        (dict(d_after={"integers": [0, 2]}), "stress.d_after needs stress.delay_change_step"),
        (dict(noise=1.0), "stress.noise is not a known key"),
    ],
)
def test_bad_stress_keys_are_named(stress, match):
    with pytest.raises(ValueError, match=match):
        stress_spec(**stress)


def test_drift_needs_the_continuous_form():
    with pytest.raises(ValueError, match="stress.drift needs the continuous plant form"):
        jd.SweepSpec.from_dict(
            dict(
                n_draws=2,
                x0=1.0,
                plant=dict(phi=1.05, gamma1=1.0, gamma2=1.1, d=2),
                regulator=dict(p=3),
                stress=dict(drift=0.1),
            )
        )
