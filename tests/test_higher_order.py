"""Plants of higher order than (4): their exact sampling, the kernel against the reference, and the spec keys.

The sampling is checked against independent computations: the closed form of the actuator lag's exponential,
scipy's matrix exponential with an adaptive quadrature of the hold integrals, the transfer function the
cascade must realise, and (4)'s own zero-order hold at order 1. The kernel runs against
``jaxdelay.reference``, which builds and samples the plant its own way.
"""

import math

import jax
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from jaxdelay import cli, reference
from jaxdelay.falsify.worst import worst_case
from jaxdelay.model.plant import cascade, state_space_zoh, zoh
from jaxdelay.study.engine import Engine
from jaxdelay.study.results import load_results
from jaxdelay.study.spec import SweepSpec

T = 0.1


def sample(a, b, tau, poles=(), zeros=None):
    """The package's sampled plant of one draw as numpy: ``(Phi, gamma1, gamma2, c, d)``."""
    poles = np.asarray(poles, dtype=np.float64)
    inverse = np.array([0.0 if z is None else 1.0 / z for z in (zeros or [None] * len(poles))])
    plant, d = state_space_zoh(a, b, tau, T, poles, inverse)
    return (*(np.asarray(v) for v in plant), int(d))


@pytest.mark.parametrize(
    "a,b,tau", [(-0.7, 1.3, 0.27), (0.4, -2.0, 0.0), (0.0, 1.0, 0.35), (2.5, 0.3, 0.1), (1e-9, 1.0, 0.05)]
)
def test_order_one_reproduces_the_first_order_zoh(a, b, tau):
    Phi, g1, g2, c, d = sample(a, b, tau)
    first = zoh(a, b, tau, T)
    assert d == int(first.d)
    assert c.tolist() == [1.0]
    np.testing.assert_allclose(Phi[0, 0], float(first.phi), rtol=1e-14)
    np.testing.assert_allclose(g1[0], float(first.gamma1), rtol=1e-14, atol=1e-14 * abs(b) * T)
    np.testing.assert_allclose(g2[0], float(first.gamma2), rtol=1e-14, atol=1e-14 * abs(b) * T)


def actuator_lag_closed_form(a, b, t_a, tau):
    """x' = a x + b v, t_a v' = -v + u(t - tau): exp(A h) and int_0^h exp(A s) ds B by hand (state [x, v])."""
    lam = 1.0 / t_a
    d = math.floor(tau / T)
    eps = tau - d * T

    def exp_A(h):
        return np.array(
            [[math.exp(a * h), b * (math.exp(a * h) - math.exp(-lam * h)) / (a + lam)], [0.0, math.exp(-lam * h)]]
        )

    def hold(h):
        x_part = b * lam / (a + lam) * ((math.exp(a * h) - 1.0) / a - (1.0 - math.exp(-lam * h)) / lam)
        return np.array([x_part, 1.0 - math.exp(-lam * h)])

    return exp_A(T), hold(T - eps), exp_A(T - eps) @ hold(eps), d


@pytest.mark.parametrize("a,b,t_a,tau", [(-0.5, 1.0, 0.2, 0.25), (0.8, 2.0, 0.05, 0.03), (-3.0, -1.5, 1.0, 0.4)])
def test_actuator_lag_matches_its_closed_form(a, b, t_a, tau):
    Phi, g1, g2, c, d = sample(a, b, tau, [-1.0 / t_a])
    Phi_, g1_, g2_, d_ = actuator_lag_closed_form(a, b, t_a, tau)
    assert d == d_
    np.testing.assert_allclose(Phi, Phi_, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(g1, g1_, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(g2, g2_, rtol=1e-12, atol=1e-15)
    assert c.tolist() == [1.0, 0.0]


PLANTS = [
    # (a, b, tau, poles, zeros): an extra real pole and a right-half-plane zero; LHP zero; order 6
    (-0.3, 1.2, 0.17, [-6.0], [3.0]),
    (0.5, 0.8, 0.32, [-4.0, -15.0], [-9.0, None]),
    (-0.2, 1.0, 0.05, [-2.0, -5.0, -11.0, -23.0, -40.0], [None, 7.0, None, -30.0, None]),
]


@pytest.mark.parametrize("a,b,tau,poles,zeros", PLANTS)
def test_cascade_realises_the_transfer_function(a, b, tau, poles, zeros):
    A, B, c = (
        np.asarray(v) for v in cascade(a, b, np.array(poles), np.array([0.0 if z is None else 1 / z for z in zeros]))
    )
    for s in (0.0, 0.7j, 3.0 + 1.0j, 25.0j):
        G = c @ np.linalg.solve(s * np.eye(len(B)) - A, B)
        expected = (
            b
            / (s - a)
            * np.prod([(1 - s / z if z is not None else 1.0) / (1 - s / p) for p, z in zip(poles, zeros, strict=True)])
        )
        np.testing.assert_allclose(G, expected, rtol=1e-12)


@pytest.mark.parametrize("a,b,tau,poles,zeros", PLANTS)
def test_van_loan_matches_scipy_expm_and_quadrature(a, b, tau, poles, zeros):
    A, B, _ = (
        np.asarray(v) for v in cascade(a, b, np.array(poles), np.array([0.0 if z is None else 1 / z for z in zeros]))
    )
    Phi, g1, g2, _, d = sample(a, b, tau, poles, zeros)
    eps = tau - d * T

    def hold(h):
        return scipy.integrate.quad_vec(lambda s: scipy.linalg.expm(A * s) @ B, 0.0, h, epsabs=1e-15, epsrel=1e-13)[0]

    np.testing.assert_allclose(Phi, scipy.linalg.expm(A * T), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(g1, hold(T - eps), rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(g2, scipy.linalg.expm(A * (T - eps)) @ hold(eps), rtol=1e-11, atol=1e-14)


@pytest.mark.parametrize("a,b,tau,poles,zeros", PLANTS)
def test_reference_samples_the_same_plant(a, b, tau, poles, zeros):
    Phi, g1, g2, c, d = sample(a, b, tau, poles, zeros)
    (Phi_, g1_, g2_, c_), d_ = reference.sample_plant(a, b, tau, T, poles, zeros)
    assert d == d_
    for mine, theirs in ((Phi, Phi_), (g1, g1_), (g2, g2_), (c, c_)):
        np.testing.assert_allclose(mine, theirs, rtol=1e-12, atol=1e-14 * np.abs(theirs).max())


def test_exact_multiple_of_T_has_no_gamma2():
    _, _, g2, _, d = sample(-0.4, 1.0, 0.3, [-8.0], [5.0])
    assert d == 3 and np.all(g2 == 0.0)


# --- the kernel against the reference -------------------------------------------------------------------

BASE = dict(
    seed=3,
    n_steps=300,
    T=T,
    n_draws=3,
    x0=1.0,
    plant=dict(a={"uniform": [-0.5, 0.5]}, b={"uniform": [0.5, 2.0]}, tau={"uniform": [0.0, 0.3]}),
    regulator=dict(p=3),
)
MODELS = {
    "actuator_lag": dict(model="actuator_lag", t_a={"uniform": [0.05, 0.3]}),
    "second_order_rhp_zero": dict(
        model="state_space", pole_1={"uniform": [-8.0, -3.0]}, zero_1={"uniform": [4.0, 8.0]}
    ),
    "order_6": dict(
        model="state_space", pole_1=-3.0, pole_2=-7.0, zero_2=-12.0, pole_3=-15.0, pole_4=-35.0, pole_5=-60.0
    ),
}


def spec_of(model, **changes):
    return SweepSpec(**{**BASE, "plant": {**BASE["plant"], **MODELS[model]}, **changes})


@pytest.mark.parametrize("model", list(MODELS))
def test_kernel_matches_reference(model):
    spec = spec_of(model)
    engine = Engine(spec, 3, jax.local_devices()[:1])
    columns = engine.sample(np.arange(3))
    traj = engine.trajectories(np.arange(3))
    for i in range(3):
        if "t_a" in columns:
            poles, zeros = [-1.0 / columns["t_a"][i]], [None]
        else:
            poles = [columns[f"pole_{j}"][i] for j in range(1, 6) if f"pole_{j}" in columns]
            zeros = [columns[f"zero_{j}"][i] if f"zero_{j}" in columns else None for j in range(1, len(poles) + 1)]
        plant, d = reference.sample_plant(columns["a"][i], columns["b"][i], columns["tau"][i], T, poles, zeros)
        ref = reference.simulate(
            None, None, None, d, int(columns["p"][i]), 1.0, spec.n_steps,
            phi_min=float(columns["phi_min"][i]), gamma_min=float(columns["gamma_min"][i]),
            P0=float(columns["P0"][i]), k0=int(columns["k0"][i]), plant=plant,
        )  # fmt: skip
        # No large transient, so rounding stays rounding (past one, kernel and reference may part: test_kernel).
        assert np.abs(ref["x"]).max() < 10.0
        for name in ("x", "u", "eta", "eta_hat"):
            np.testing.assert_allclose(
                traj[name][i], ref[name], rtol=1e-12, atol=1e-12 * np.abs(ref[name]).max(), err_msg=name
            )
        np.testing.assert_allclose(
            traj["theta_hat"][i][:, : ref["theta_hat"].shape[1]], ref["theta_hat"], rtol=1e-11, atol=1e-12
        )
        assert np.all(np.isnan(traj["V"][i])), "V (24) needs the true theta, which a higher-order plant has not"


def test_higher_order_draws_are_not_representable():
    spec = spec_of("actuator_lag")
    engine = Engine(spec, 3, jax.local_devices()[:1])
    cols = engine.run(np.arange(engine.call_size))
    assert not cols["representable"].any()
    assert np.all(cols["final_theta_error"] == -1.0) and np.all(cols["n_lyapunov_increase"] == -1)
    assert cols["assumption_broken"].all()


def test_state_space_of_order_one_runs_as_the_first_order_plant():
    """No extra pole: the vector path runs (4) itself, metrics and the true theta included, to rounding."""
    first = SweepSpec(**{**BASE, "n_draws": 8})
    vector = SweepSpec(**{**BASE, "n_draws": 8, "plant": {**BASE["plant"], "model": "state_space"}})
    runs = [Engine(spec, 8, jax.local_devices()[:1]) for spec in (first, vector)]
    mine, theirs = (engine.run(np.arange(engine.call_size)) for engine in runs)
    assert mine["representable"].all() and theirs["representable"].all()
    for name in ("outcome", "settle_step", "n_projection"):
        np.testing.assert_array_equal(theirs[name], mine[name], err_msg=name)
    for name in ("peak_ratio", "final_theta_error", "control_effort"):
        np.testing.assert_allclose(theirs[name], mine[name], rtol=1e-10, err_msg=name)


def test_a_slow_actuator_changes_the_loop_and_a_fast_one_hardly():
    """The unmodelled lag matters in proportion to t_a: the first-order loop is its limit as t_a -> 0."""
    fixed = dict(a=0.2, b=1.0, tau=0.15)
    first = SweepSpec(**{**BASE, "n_draws": 1, "plant": fixed})
    x_first = Engine(first, 1, jax.local_devices()[:1]).trajectories(np.arange(1))["x"][0]
    gaps = []
    for t_a in (1e-4, 0.3):
        spec = SweepSpec(**{**BASE, "n_draws": 1, "plant": {**fixed, "model": "actuator_lag", "t_a": t_a}})
        x = Engine(spec, 1, jax.local_devices()[:1]).trajectories(np.arange(1))["x"][0]
        gaps.append(np.abs(x - x_first).max())
    assert gaps[0] < 1e-2 < gaps[1]


# --- the spec -------------------------------------------------------------------------------------------


def test_first_order_model_is_the_default_and_keeps_the_fingerprint():
    spec = SweepSpec(**{**BASE, "plant": dict(BASE["plant"])})
    explicit = SweepSpec(**{**BASE, "plant": {**BASE["plant"], "model": "first_order"}})
    assert spec == explicit and "model" not in spec.to_dict()["plant"] and spec.plant_model == "first_order"
    lagged = spec_of("actuator_lag")
    assert lagged.to_dict()["plant"]["model"] == "actuator_lag"
    assert SweepSpec.from_toml_text(lagged.to_toml()) == lagged


@pytest.mark.parametrize(
    "plant,message",
    [
        (dict(model="second_order"), "plant.model must be one of"),
        (dict(model="actuator_lag"), "plant.t_a is required"),
        (dict(model="actuator_lag", t_a=0.0), "plant.t_a must be > 0"),
        (dict(model="actuator_lag", t_a={"uniform": [-0.1, 0.2]}), "plant.t_a must be > 0"),
        (dict(model="actuator_lag", t_a=1e-9), "plant.t_a must be >= T / 1e+06"),
        (dict(t_a=0.1), "plant.t_a belongs to plant.model = 'actuator_lag'"),
        (dict(model="actuator_lag", t_a=0.1, pole_1=-3.0), "plant.pole_1 belongs to plant.model = 'state_space'"),
        (dict(model="state_space", pole_1=1.0), "plant.pole_1 must be < 0"),
        (dict(model="state_space", pole_2=-1.0), "plant.pole_2 needs plant.pole_1"),
        (dict(model="state_space", zero_1=2.0), "plant.zero_1 needs plant.pole_1"),
        (dict(model="state_space", pole_1=-1.0, zero_1=0.0), "plant.zero_1 must be non-zero"),
        (dict(model="state_space", pole_1=-1.0, zero_1={"uniform": [-1.0, 1.0]}), "plant.zero_1 must be non-zero"),
        (dict(model="state_space", pole_1=-1e9), "plant.pole_1 must be >= -1e+06 / T"),
        (
            dict(model="state_space", **{f"pole_{i}": -float(i) for i in range(1, 7)}),
            "plant.pole_6: a state_space plant has order <= 6",
        ),
    ],
)
def test_bad_plant_models_name_the_key(plant, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace("+", r"\+").replace(".", r"\.")):
        SweepSpec(**{**BASE, "plant": {**BASE["plant"], **plant}})


def test_discrete_form_drift_and_oracle_are_refused_by_name():
    with pytest.raises(ValueError, match="plant.model = 'actuator_lag' needs the continuous plant form"):
        SweepSpec(**{**BASE, "plant": dict(phi=1.0, gamma1=0.1, gamma2=0.0, d=1, model="actuator_lag", t_a=0.1)})
    with pytest.raises(ValueError, match="stress.drift re-samples the first-order plant"):
        spec_of("actuator_lag", stress={"drift": 0.1})
    with pytest.raises(ValueError, match="controller = 'oracle' is told the true plant"):
        spec_of("actuator_lag", controller="oracle")
    with pytest.raises(ValueError, match=r"variants\[1\].controller = 'oracle' is told the true plant"):
        spec_of("actuator_lag", variants=[{"name": "paper"}, {"name": "known", "controller": "oracle"}])


@pytest.mark.parametrize(
    "stress, key",
    [
        ({"jitter_lo": 0, "jitter_hi": 1}, "stress.jitter_lo"),
        ({"ramp_from": 0, "ramp_to": 1}, "stress.ramp_from"),
        ({"disturbance_const": 0.1}, "stress.disturbance_const"),
        ({"disturbance_sine": 0.1, "disturbance_freq": 1.0}, "stress.disturbance_sine"),
    ],
)
def test_packet_delays_and_disturbances_are_refused_with_a_higher_order_plant(stress, key):
    with pytest.raises(ValueError, match=rf"{key} runs on the first-order plant \(4\) only"):
        spec_of("actuator_lag", stress=stress)
    SweepSpec(**{**BASE, "stress": stress})  # the same stress on (4) is a valid spec


def test_grid_axis_over_the_actuator_lag():
    plant = {**BASE["plant"], "model": "actuator_lag"}
    spec = SweepSpec(**{**BASE, "n_draws": None, "plant": plant, "grid": {"replicates": 1, "t_a": [0.05, 0.2]}})
    assert np.asarray(spec.sample(np.arange(2))["t_a"]).tolist() == [0.05, 0.2]


# --- the commands ---------------------------------------------------------------------------------------


def test_commands_run_or_refuse_a_higher_order_spec(tmp_path):
    spec = spec_of("actuator_lag", n_steps=60, n_draws=4)
    path = tmp_path / "lag.toml"
    path.write_text(spec.to_toml())
    quiet = ["--devices", "2", "--quiet"]
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "sweep"), *quiet]) == 0
    results = load_results(tmp_path / "sweep" / "results.npz")
    assert len(results) == 4 and not results.columns["representable"].any()
    assert cli.main(["report", str(tmp_path / "sweep")]) == 0
    assert cli.main(["falsify", str(path), "--require", "d >= 0", "--out", str(tmp_path / "f"), *quiet]) == 0
    assert cli.main(["sobol", str(path), "--n", "4", "--out", str(tmp_path / "sobol"), *quiet]) == 0
    assert cli.main(["worst", str(path), *quiet]) == 2
    with pytest.raises(ValueError, match="plant.model = 'actuator_lag': the worst-case search"):
        worst_case(spec)


@pytest.mark.parametrize("controller", ["paper", "multi_model"])
def test_stresses_that_are_off_leave_a_higher_order_draw_bitwise_unchanged(controller):
    """Noise, saturation and a delay change run with a higher-order plant; off, they change nothing."""
    off = {"noise_std": 0.0, "u_max": 1e300, "delay_change_step": 10**6, "d_after": 1}
    plain, stressed = (spec_of("order_6", controller=controller, n_steps=80, stress=stress) for stress in (None, off))
    results = []
    for spec in (plain, stressed):
        engine = Engine(spec, 3, jax.local_devices()[:1])
        results.append(engine.run(np.arange(engine.call_size)))
    for name in ("outcome", "settle_step", "peak_ratio", "control_effort"):
        np.testing.assert_array_equal(results[1][name], results[0][name], err_msg=name)
    on = spec_of("order_6", controller=controller, n_steps=80, stress={**off, "noise_std": 1e-3, "u_max": 0.5})
    engine = Engine(on, 3, jax.local_devices()[:1])
    assert engine.run(np.arange(engine.call_size))["n_saturated"].max() > 0
