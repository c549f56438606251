"""Stresses: each changes only what it claims, and stays reproducible per draw."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import reference
from jaxdelay.loop import kernel, stresses
from jaxdelay.loop.inputs import build_draws
from jaxdelay.study.engine import assumption_broken
from jaxdelay.study.schema import QUANTITY_ID

P, D, X0 = 5, 3, jd.paper.X0


def paper_run(n_steps=120, **stress):
    return jd.simulate(jd.paper.plant(D), jd.paper.config(P), X0, n_steps, **stress)


def same(a, b, upto=None):
    return all(np.array_equal(getattr(a, f)[:upto], getattr(b, f)[:upto], equal_nan=True) for f in a._fields)


@pytest.mark.parametrize(
    "scenario",
    [
        jd.Scenario(saturation=True),
        jd.Scenario(noise=True),
        jd.Scenario(delay_change=True),
        jd.Scenario(drift=True),
        jd.Scenario(jitter=True),
        jd.Scenario(delay_ramp=True),
        jd.Scenario(disturbance=True),
    ],
)
def test_a_stress_compiled_in_but_off_for_the_draw_is_bitwise_the_unstressed_run(scenario):
    # u_max = inf, noise_std = 0, no delay change within the horizon, drift = 0, every packet with the draw's own
    # delay, zero disturbance amplitudes: the stressed value is selected with where (or is the same index), so
    # the arithmetic is the kernel's.
    d = np.array([0, 3, 5])
    params, start, history, _ = build_draws(jd.paper.plant(d), jd.paper.config(P), X0)
    key = np.array([[1, 2]] * 3, np.uint32)
    sp = stresses.stress_params(
        3, noise_key=key, a=0.49, b=20.5, tau=0.3, T=0.1, d_after=1, jitter_lo=d, jitter_hi=d, jitter_key=key
    )
    sp = sp._replace(ramp_from=d, ramp_to=d, disturbance_freq=np.full(3, 2.0), disturbance_key=key)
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
        (dict(jitter_lo=1), "stress.jitter_lo needs stress.jitter_hi"),
        (dict(ramp_to=2), "stress.ramp_to needs stress.ramp_from"),
        (dict(jitter_lo=0, jitter_hi=5), r"stress.jitter_hi must be a whole number of steps in \[0, p\]"),
        (dict(ramp_from=5, ramp_to=0), r"stress.ramp_from must be a whole number of steps in \[0, p\]"),
        (dict(jitter_lo={"integers": [0, 3]}, jitter_hi=2), "stress.jitter_lo must be <= stress.jitter_hi"),
        (dict(jitter_lo=-1, jitter_hi=2), "stress.jitter_lo must be >= 0"),
        (dict(jitter_lo=0, jitter_hi=2, delay_change_step=5, d_after=1), "give at most one"),
        (dict(disturbance_sine=-0.5), "stress.disturbance_sine must be >= 0"),
        (dict(disturbance_random={"uniform": [-1.0, 1.0]}), "stress.disturbance_random must be >= 0"),
        (dict(disturbance_freq=1.0), "stress.disturbance_freq needs stress.disturbance_sine"),
        (dict(disturbance_const=1.0, disturbance_kind="output"), "stress.disturbance_kind must be one of"),
        (dict(disturbance_kind="state"), "stress.disturbance_kind needs a disturbance"),
        (dict(noise_draw=3), "stress.noise_draw needs stress.noise_std, jitter_lo"),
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


# --- a delay that varies, and a disturbance: the kernel against the plain-numpy reference ----------------------


def reference_run(n_steps, **stress):
    return reference.simulate(
        jd.paper.PHI,
        jd.paper.GAMMA1,
        jd.paper.GAMMA2,
        D,
        P,
        X0,
        n_steps,
        phi_min=jd.paper.PHI_MIN,
        gamma_min=jd.paper.GAMMA_MIN,
        **stress,
    )


def kernel_run(n_steps, scenario, **values):
    params, start, history, _ = build_draws(jd.paper.plant(D), jd.paper.config(P), X0)
    return kernel.rollout_batch(
        params,
        start,
        stresses.stress_params(1, **values),
        n_steps=n_steps,
        history_length=max(history, P + 2),
        scenario=scenario,
    )


def restated_stream(seed, draw, stream_id, n_steps, draw_one):
    """The documented per-step stream, written out here: fold_in(fold_in(fold_in(key(seed), draw), id), k)."""
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), draw), stream_id)
    return np.array([draw_one(jax.random.fold_in(key, k)) for k in range(n_steps)])


def test_the_receiver_holds_the_newest_packet_and_drops_an_older_one():
    # Packet 0 takes 3 steps, packet 1 none: packet 1 is held from step 1 and packet 0, landing at step 3, is
    # dropped; packets 2 and 3 both land at step 4 (3 wins, 2 is dropped), packets 4 and 5 at step 5 (5 wins).
    delays = jnp.asarray([3, 0, 2, 1, 1, 0], jnp.int64)
    lag, previous = stresses.packet_lags(delays, history_length=5)
    # v_k = u_{k - lag_k}: v_0 = u_{-1} = 0 (nothing arrived), v_1 = v_2 = v_3 = u_1, v_4 = u_3, v_5 = u_5.
    assert np.asarray(lag).tolist() == [1, 0, 1, 2, 1, 0]
    assert np.asarray(previous).tolist() == [1, 2, 1, 2, 3, 2]  # v_{k-1}, one entry further back
    ref = reference_run(6, packet_delays=np.array([3, 0, 2, 1, 1, 0]))
    assert ref["dropped"].tolist() == [0, 2, 4]
    u = ref["u"]
    np.testing.assert_array_equal(ref["applied"], [0.0, u[1], u[1], u[1], u[3], u[5]])


def test_jitter_runs_as_the_reference_receiver_and_drops_out_of_order_packets():
    n_steps, seed, draw, lo, hi = 160, 7, 3, 0, P
    key = stresses.noise_keys(seed, QUANTITY_ID["jitter_stream"], [draw])
    traj = kernel_run(n_steps, jd.Scenario(jitter=True), jitter_lo=lo, jitter_hi=hi, jitter_key=key)
    delays = restated_stream(
        seed, draw, QUANTITY_ID["jitter_stream"], n_steps, lambda k: int(jax.random.randint(k, (), lo, hi + 1))
    )
    assert delays.min() == lo and delays.max() == hi
    ref = reference_run(n_steps, packet_delays=delays)
    assert len(ref["dropped"]) > 10  # out-of-order packets are part of this run
    np.testing.assert_allclose(traj.x[0], ref["x"], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(traj.u[0], ref["u"], rtol=1e-12, atol=1e-14)
    plain = kernel_run(n_steps, jd.Scenario())
    assert not np.allclose(traj.x[0], plain.x[0])


@pytest.mark.parametrize("ramp", [(1, 5), (5, 0)])
def test_the_delay_ramp_runs_as_the_reference(ramp):
    n_steps = 150
    traj = kernel_run(n_steps, jd.Scenario(delay_ramp=True), ramp_from=ramp[0], ramp_to=ramp[1])
    delays = reference.ramp_delays(*ramp, n_steps)
    lo, hi = sorted(ramp)
    assert delays[0] == ramp[0] and delays[-1] == ramp[1] and sorted(set(delays)) == list(range(lo, hi + 1))
    assert np.all(np.diff(delays) * np.sign(ramp[1] - ramp[0]) >= 0)  # a straight line: one way only
    ref = reference_run(n_steps, packet_delays=np.array(delays))
    assert (len(ref["dropped"]) > 0) == (ramp[1] < ramp[0])  # a falling delay overtakes older packets
    np.testing.assert_allclose(traj.x[0], ref["x"], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(traj.u[0], ref["u"], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("on", ["input", "state"])
def test_the_disturbance_runs_as_the_reference(on):
    n_steps, seed, draw, T = 200, 5, 11, 0.1
    const, sine, freq, random = 0.02, 0.05, 3.0, 0.01
    key = stresses.noise_keys(seed, QUANTITY_ID["disturbance_stream"], [draw])
    values = dict(disturbance_const=const, disturbance_sine=sine, disturbance_freq=freq, disturbance_random=random)
    traj = kernel_run(
        n_steps, jd.Scenario(disturbance=True), T=T, disturbance_key=key, disturbance_state=on == "state", **values
    )
    r = restated_stream(
        seed, draw, QUANTITY_ID["disturbance_stream"], n_steps, lambda k: float(jax.random.uniform(k, (), minval=-1.0))
    )
    assert -1.0 <= r.min() < -0.5 and 0.5 < r.max() < 1.0
    ref = reference_run(n_steps, disturbance=(const, sine, freq, random, T), disturbance_r=r, disturbance_on=on)
    np.testing.assert_allclose(traj.x[0], ref["x"], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(traj.u[0], ref["u"], rtol=1e-12, atol=1e-14)
    # the plant is not regulated to 0: the disturbance keeps |x| away from it
    assert np.max(np.abs(ref["x"][-50:])) > 1e-4


# --- the new stresses in a sweep -----------------------------------------------------------------------------


def fixed_delay_spec(n_draws=16, metrics=None, **stress):
    return jd.SweepSpec.from_dict(
        dict(
            seed=3,
            n_draws=n_draws,
            n_steps=160,
            T=0.1,
            x0={"uniform": [-5.0, 5.0]},
            plant={"a": {"uniform": [0.0, 1.0]}, "b": {"uniform": [5.0, 25.0]}, "d": 2, "delay_fraction": 0.4},
            regulator={"p": 4},
            metrics=metrics,
            stress=stress or None,
        )
    )


@pytest.mark.parametrize(
    "off",
    [
        dict(jitter_lo=2, jitter_hi=2),
        dict(ramp_from=2, ramp_to=2),
        dict(disturbance_const=0.0, disturbance_sine=0.0, disturbance_freq=4.0, disturbance_random=0.0),
    ],
)
def test_an_off_value_in_a_sweep_is_bitwise_the_unstressed_sweep(off):
    plain = jd.run_sweep(fixed_delay_spec(), chunk_size=8, devices=1, progress=False).columns
    stressed = jd.run_sweep(fixed_delay_spec(**off), chunk_size=8, devices=1, progress=False).columns
    for name in plain:
        assert np.array_equal(plain[name], stressed[name]), name
    assert not stressed["assumption_broken"].any()
    extra = {"assumption_broken", *off} | ({"residual_x"} if "disturbance_sine" in off else set())
    assert set(stressed) - set(plain) == extra


def test_jitter_and_disturbance_in_a_sweep_are_chunk_invariant_reproducible_and_labelled():
    spec = fixed_delay_spec(
        n_draws=24,
        jitter_lo={"integers": [0, 1]},
        jitter_hi={"integers": [2, 4]},
        disturbance_const={"uniform": [-0.05, 0.05]},
        disturbance_random=0.02,
    )
    runs = [jd.run_sweep(spec, chunk_size=c, devices=1, progress=False).columns for c in (1, 7, 64)]
    for other in runs[1:]:
        for name in runs[0]:
            assert np.array_equal(other[name], runs[0][name]), name
    c = runs[0]
    assert c["assumption_broken"].all() and np.all(c["residual_x"] > 0)
    bigger = jd.run_sweep(spec.replace(n_draws=40), chunk_size=16, devices=1, progress=False).columns
    for name in c:
        assert np.array_equal(bigger[name][:24], c[name]), name
    # the sweep's draw is the kernel's run with the documented streams
    row = 5
    keys = {
        f"{name}_key": stresses.noise_keys(spec.seed, QUANTITY_ID[f"{name}_stream"], [row])
        for name in ("jitter", "disturbance")
    }
    values = {n: c[n][row] for n in ("jitter_lo", "jitter_hi", "disturbance_const", "disturbance_random")}
    plant = jd.discretize(c["a"][row], c["b"][row], c["tau"][row], 0.1)
    params, start, history, _ = build_draws(plant, jd.paper.config(4), c["x0"][row])
    traj = kernel.rollout_batch(
        params,
        start,
        stresses.stress_params(1, T=0.1, **keys, **values),
        n_steps=160,
        history_length=max(history, 6),
        scenario=jd.Scenario(jitter=True, disturbance=True),
    )
    assert np.abs(traj.x[0, -1]) == c["final_abs_x"][row]
    assert np.max(np.abs(traj.x[0, 120:])) == c["residual_x"][row]  # the last quarter: steps 120 .. 159


def test_the_band_settling_rule_settles_a_disturbed_draw_into_its_absolute_band():
    disturbed = dict(disturbance_const=0.05, disturbance_sine=0.05, disturbance_freq=2.0)
    relative = jd.run_sweep(fixed_delay_spec(**disturbed), chunk_size=16, devices=1, progress=False).columns
    # |x| <= 1e-3 |x0| is below what the disturbance leaves: no draw settles, though none diverges
    assert np.all(relative["outcome"] == 1) and np.all(relative["residual_x"] > 1e-3 * np.abs(relative["x0"]))
    band = float(np.max(relative["residual_x"]))
    absolute = jd.run_sweep(
        fixed_delay_spec(metrics={"settle_abs": band}, **disturbed), chunk_size=16, devices=1, progress=False
    ).columns
    assert np.array_equal(absolute["residual_x"], relative["residual_x"])
    assert "disturbance_band" in [w.code for w in jd.study_warnings(fixed_delay_spec(**disturbed))]
    banded = fixed_delay_spec(metrics={"settle_abs": band}, **disturbed)
    assert "disturbance_band" not in [w.code for w in jd.study_warnings(banded)]
    settle = absolute["settle_step"]
    assert np.all(absolute["outcome"] == 0) and np.all((settle >= 0) & (settle <= 120))


def test_the_ramp_runs_in_a_sweep_and_a_variant_keeps_inside_its_p():
    spec = fixed_delay_spec(ramp_from=0, ramp_to={"integers": [1, 4]})
    c = jd.run_sweep(spec, chunk_size=16, devices=1, progress=False).columns
    assert np.all(c["assumption_broken"]) and np.all(c["diverge_step"] == -1)
    with pytest.raises(ValueError, match=r"stress.ramp_to must be a whole number of steps in \[0, p\]"):
        spec.evolve({"variants": [{"name": "short", "p": 2}]})


def test_worst_case_refuses_the_random_stresses_by_name():
    from jaxdelay.falsify.worst import worst_case

    for stress, name in (
        (dict(jitter_lo=0, jitter_hi=2), "jitter_lo"),
        (dict(disturbance_random=0.1), "disturbance_random"),
    ):
        with pytest.raises(ValueError, match=f"stress.{name}: worst_case searches deterministic loops"):
            worst_case(fixed_delay_spec(**stress), "final_abs_x", budget=4)
    # the ramp and a sinusoidal disturbance are deterministic: searched around, held at each start's values
    spec = fixed_delay_spec(n_draws=4, ramp_from=1, ramp_to=4, disturbance_sine=0.05, disturbance_freq=2.0)
    result = worst_case(spec, "final_abs_x", budget=6, n_starts=2, n_random=4)
    assert result.searched == ("a", "b") and result.plants[0].confirmed
    assert result.plants[0].parameters["ramp_to"] == 4 and result.plants[0].engine["residual_x"] > 0


def test_a_scenario_has_at_most_one_stress_that_sets_the_delay():
    with pytest.raises(ValueError, match="jitter and delay_ramp: each sets the plant's delay"):
        jd.Scenario(jitter=True, delay_ramp=True)


def test_assumption_broken_with_packet_delays_and_a_disturbance():
    cols = dict(
        d=np.array([6, 6, 1, 1]),
        p=np.array([4, 4, 4, 4]),
        phi=np.ones(4),
        phi_min=np.full(4, 0.5),
        gamma1=np.ones(4),
        gamma2=np.zeros(4),
        gamma_min=np.full(4, 0.01),
        jitter_lo=np.array([3, 2, 1, 1]),
        jitter_hi=np.array([3, 4, 1, 1]),
        disturbance_const=np.array([0.0, 0.0, 0.0, -0.1]),
    )
    broken = assumption_broken(cols, {}, n_steps=100)
    # every packet at delay 3 <= p (d is not the plant's then); a varying delay; none broken; a disturbance
    assert broken.tolist() == [False, True, False, True]


def test_simulate_runs_the_new_stresses_as_the_kernel_with_its_documented_streams():
    n_steps, lo, hi = 120, 1, 5
    traj = paper_run(n_steps, jitter=(lo, hi), jitter_seed=9, disturbance=(0.01, 0.0, 0.0, 0.02), disturbance_seed=4)
    key = np.asarray(jax.random.key_data(jax.random.fold_in(jax.random.key(9), 0)))[None]
    r_key = np.asarray(jax.random.key_data(jax.random.fold_in(jax.random.key(4), 0)))[None]
    delays = np.array(
        [
            int(jax.random.randint(jax.random.fold_in(jax.random.wrap_key_data(key[0]), k), (), lo, hi + 1))
            for k in range(n_steps)
        ]
    )
    r = np.array(
        [
            float(jax.random.uniform(jax.random.fold_in(jax.random.wrap_key_data(r_key[0]), k), (), minval=-1.0))
            for k in range(n_steps)
        ]
    )
    ref = reference_run(n_steps, packet_delays=delays, disturbance=(0.01, 0.0, 0.0, 0.02, 1.0), disturbance_r=r)
    np.testing.assert_allclose(traj.x, ref["x"], rtol=1e-12, atol=1e-14)
    ramp = paper_run(n_steps, delay_ramp=(5, 2))
    ref = reference_run(n_steps, packet_delays=np.array(reference.ramp_delays(5, 2, n_steps)))
    np.testing.assert_allclose(ramp.x, ref["x"], rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match=r"jitter must be whole packet delays in \[0, p\]"):
        paper_run(10, jitter=(0, P + 1))
    with pytest.raises(ValueError, match="disturbance sine must be >= 0"):
        paper_run(10, disturbance=(0.0, -1.0, 1.0, 0.0), T=0.1)


def test_falsify_replays_a_jittered_and_disturbed_draw_through_noise_draw():
    from jaxdelay import falsify

    spec = fixed_delay_spec(n_draws=8, jitter_lo=0, jitter_hi=4, disturbance_random=0.05)
    result = falsify.falsify(spec, "final_abs_x < 1e-3", shrink=False)
    first = result.first_failure
    assert result.reproduced and result.counterexample_spec.noise_draw == first["draw"]
    for name in ("peak_abs_x", "final_abs_x", "residual_x"):
        np.testing.assert_allclose(result.replay[name], first[name], rtol=1e-9, err_msg=name)
    # the same single-draw spec with another draw's packet delays and disturbance is another run
    other = result.counterexample_spec.evolve({"stress.noise_draw": first["draw"] + 1})
    own = jd.run_sweep(other, None, progress=False).columns
    assert abs(own["residual_x"][0] / first["residual_x"] - 1) > 1e-6
