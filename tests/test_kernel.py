"""The JAX kernel against the numpy loop reference, padding, vmap, retracing, and the paper's 12 cases.

The comparisons with the reference run for every combination of the regulator's options (issue 7):
the reference implements the metric projection and the U-D form of (18) independently of the kernel.
"""

from functools import partial

import jax
import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import paper, reference
from jaxdelay.loop import batching, kernel
from jaxdelay.loop.batching import BLOCK
from jaxdelay.study.engine import Engine

from truth import true_theta

# Past a large transient this regulator's outcome can hinge on rounding (issue 2: one float64 draw
# converged in one evaluation order and diverged in another). Kernel and reference are therefore
# compared only while |x| < TRANSIENT_CUTOFF * |x0|; the analyses measure what happens beyond.
TRANSIENT_CUTOFF = 1e6
RTOL = 1e-10


def reference_horizon(ref, x0):
    """Steps before |x| first reaches the cutoff, or the reference's estimate stops being finite (its
    metric projection is NaN where the covariance form has lost definiteness, see ``reference``)."""
    small = (np.abs(ref["x"]) < TRANSIENT_CUTOFF * abs(x0)) & np.all(np.isfinite(ref["theta_hat"]), axis=1)
    return small.size if small.all() else int(np.argmin(small))


def reference_V(ref, truth, k0=0):
    """V (24) along a reference run, ``(theta - theta_hat_k)' P_k^-1 (theta - theta_hat_k)`` with
    ``P_k^-1 = P_0^-1 + sum zeta_{j-1} zeta_{j-1}'`` over the adapting steps 0 < j <= k, j > k0 (the inverse
    of (18); inverting the reference's P_k itself loses digits once P_k is small); and a scale for its
    rounding: the same form with every entry's magnitude and the estimate's largest entry added."""
    zeta = ref["zeta"]
    n_steps, n = zeta.shape
    steps = np.arange(n_steps)
    adapting = ((steps >= 1) & (steps > k0)).astype(float)
    shifted = np.concatenate([np.zeros((1, n)), zeta[:-1]]) * adapting[:, None]
    # Step 0 never adapts (17)-(18) act for k > k0 >= 0), so the reference's P at step 0 is P_0.
    P_inv = np.linalg.inv(ref["P"][0]) + np.cumsum(np.einsum("ki,kj->kij", shifted, shifted), axis=0)
    error = truth - ref["theta_hat"]
    V = np.einsum("ki,kij,kj->k", error, P_inv, error)
    big = np.abs(error) + np.abs(ref["theta_hat"]).max()
    return V, np.einsum("ki,kij,kj->k", big, np.abs(P_inv), big)


def compare_with_reference(traj, ref, x0, n_max=None, projection="paper", truth=None, k0=0):
    """Compare at rtol 1e-10 on the first ``n_max`` steps before |x| first reaches the cutoff.

    Each quantity's absolute tolerance is 1e-10 times its largest magnitude before the cutoff; V (24) is
    compared with the reference's V (from ``truth``, the true theta of (7)) to 1e-9 of its rounding scale, or
    must be NaN where the plant is not representable (``truth`` None). Whether L
    acted must agree exactly, except, for the metric projection, on steps where it moves the estimate by
    rounding only: once the sum constraint is active, the next estimate sits on the boundary and whether
    it is 1e-13 inside or outside is rounding, which kernel and reference do differently.
    Returns how many steps were compared.
    """
    horizon = reference_horizon(ref, x0)
    n_compare = horizon if n_max is None else min(horizon, n_max)
    p3 = ref["theta_hat"].shape[1]
    mine = {"x": traj.x, "u": traj.u, "eta": traj.eta, "eta_hat": traj.eta_hat, "theta_hat": traj.theta_hat[:, :p3]}
    for name, value in mine.items():
        scale = np.abs(ref[name][:horizon]).max(initial=0.0)
        np.testing.assert_allclose(value[:n_compare], ref[name][:n_compare], rtol=RTOL, atol=RTOL * scale, err_msg=name)
    # Padding stays exactly zero while the run is finite; once a value overflows, 0 * inf is NaN there too.
    finite = np.isfinite(traj.x) & np.isfinite(traj.u) & np.all(np.isfinite(traj.theta_hat[:, :p3]), axis=1)
    finite_steps = finite.size if finite.all() else int(np.argmin(finite))
    assert finite_steps >= n_compare
    assert np.all(traj.theta_hat[:finite_steps, p3:] == 0.0), "padding of theta_hat must stay zero"
    flags_differ = traj.projected[:n_compare] != ref["projected"][:n_compare]
    if projection == "metric":
        moved = np.abs(ref["theta_hat"] - ref["estimate"]).max(axis=1)[:n_compare]
        flags_differ &= moved > RTOL * np.abs(ref["theta_hat"][:horizon]).max(initial=0.0)
    assert not flags_differ.any(), f"L acted in one and not the other at steps {np.flatnonzero(flags_differ)[:10]}"
    if truth is None:  # the plant is not of the form (6): V has no meaning
        assert np.all(np.isnan(traj.V)), "V (24) must be NaN where the plant is not representable"
    else:
        V, scale = reference_V(ref, truth, k0)
        off = np.abs(traj.V[:n_compare] - V[:n_compare]) > 1e-9 * scale[:n_compare]
        assert not off.any(), f"V (24) differs from the reference's at steps {np.flatnonzero(off)[:10]}"
    return n_compare


#: Every combination of RegulatorConfig's projection and rls, the default first.
OPTIONS = [dict(projection=projection, rls=rls) for projection in ("paper", "metric") for rls in ("covariance", "ud")]
OPTION_IDS = [f"{o['projection']}-{o['rls']}" for o in OPTIONS]


@pytest.fixture(scope="module")
def paper_runs():
    """``paper_runs(options)[(p, d)]``: the 12 cases, simulated once per options."""
    cache = {}

    def runs(options):
        key = tuple(sorted(options.items()))
        if key not in cache:
            cache[key] = {}
            for p, ds in ((5, np.arange(0, 6)), (10, np.arange(5, 11))):
                config = jd.RegulatorConfig(p, paper.PHI_MIN, paper.GAMMA_MIN, **options)
                traj = jd.simulate(paper.plant(ds), config, paper.X0, 400)
                for i, d in enumerate(ds):
                    cache[key][(p, int(d))] = jd.Trajectory(*(field[i] for field in traj))
        return cache[key]

    return runs


@pytest.mark.parametrize("options", OPTIONS, ids=OPTION_IDS)
@pytest.mark.parametrize("p,d", paper.CASES)
def test_paper_cases_match_reference(paper_runs, p, d, options):
    ref = reference.simulate(
        paper.PHI,
        paper.GAMMA1,
        paper.GAMMA2,
        d,
        p,
        paper.X0,
        400,
        phi_min=paper.PHI_MIN,
        gamma_min=paper.GAMMA_MIN,
        **options,
    )
    truth = true_theta(paper.PHI, paper.GAMMA1, paper.GAMMA2, d, p)
    assert (
        compare_with_reference(
            paper_runs(options)[(p, d)], ref, paper.X0, projection=options["projection"], truth=truth
        )
        == 400
    )


@pytest.mark.parametrize("options", OPTIONS, ids=OPTION_IDS)
@pytest.mark.parametrize("p,d", paper.CASES)
def test_paper_cases_reach_1e_minus_8_by_step_400(paper_runs, p, d, options):
    """The paper's own 12 cases converge under every option, the metric projection included."""
    x, u = paper_runs(options)[(p, d)].x, paper_runs(options)[(p, d)].u
    assert abs(x[-1]) < 1e-8 and abs(u[-1]) < 1e-8
    assert np.all(np.isfinite(x))


NAMES = ("x", "u", "eta", "eta_hat", "theta_hat")


def relative_deviation(a, b, horizon):
    """|a - b| per step (max over trailing axes), relative to the largest |b| over the horizon."""
    a, b = np.asarray(a)[:horizon], np.asarray(b)[:horizon]
    deviation = np.abs(a - b).reshape(horizon, -1).max(axis=1)
    return deviation / max(np.abs(b).max(), np.finfo(float).tiny)


def random_draws(n, seed, **options):
    """Random plants and settings over a wide range, including d > p, b < 0 and k0 > 0; ``options`` are
    RegulatorConfig's projection and rls."""
    rng = np.random.default_rng(seed)
    T = rng.uniform(0.05, 0.5, n)
    plant = jd.discretize(rng.uniform(-2, 2, n), rng.uniform(-1, 3, n), rng.uniform(0, 12, n) * T, T)
    config = jd.RegulatorConfig(
        p=rng.integers(0, 9, n),
        phi_min=rng.uniform(0.05, 1.0, n),
        gamma_min=rng.uniform(0.001, 0.5, n),
        P0=10 ** rng.uniform(-1, 2, n),
        k0=rng.integers(0, 6, n),
        **options,
    )
    return plant, config, rng.uniform(-5, 5, n)


@pytest.mark.parametrize("options", OPTIONS, ids=OPTION_IDS)
def test_random_draws_match_reference(options):
    """200 wide random draws (d > p, b < 0, k0 > 0 included) against the loop reference.

    Some of these draws are ill-conditioned: moving x0 by one ulp moves the reference's own x by 1e-6
    relative within 100 steps while |x| stays far below the cutoff. No implementation can match another
    to 1e-10 there, so each draw is compared at rtol 1e-10 up to the step where its own sensitivity (the
    reference against itself with x0, P0 or phi_min one ulp off, the largest relative change in x, u, eta_hat or
    theta_hat) passes 1e-12, and over the rest of its pre-cutoff horizon the kernel must stay within
    1000 times that sensitivity (measured when this test was written: at most 32 times, median 0.8):
    its error is rounding, amplified by the closed loop as the reference's own is, and nothing more.
    """
    n, steps = 200, 150
    plant, config, x0 = random_draws(n, seed=7, **options)
    traj = jd.simulate(plant, config, x0, steps)
    compared, beyond_p = [], 0
    for i in range(n):
        d, p = int(plant.d[i]), int(config.p[i])
        beyond_p += d > p
        args = (float(plant.phi[i]), float(plant.gamma1[i]), float(plant.gamma2[i]), d, p)
        settings = dict(
            phi_min=config.phi_min[i], gamma_min=config.gamma_min[i], P0=config.P0[i], k0=int(config.k0[i]), **options
        )
        ref = reference.simulate(*args, x0[i], steps, **settings)
        nudged = [  # the reference against itself, with one input one ulp off
            reference.simulate(*args, np.nextafter(x0[i], np.inf), steps, **settings),
            reference.simulate(*args, x0[i], steps, **{**settings, "P0": np.nextafter(settings["P0"], np.inf)}),
            reference.simulate(*args, x0[i], steps, **{**settings, "phi_min": np.nextafter(settings["phi_min"], 1)}),
        ]
        horizon = reference_horizon(ref, x0[i])
        sensitivity = np.maximum.accumulate(
            np.max([relative_deviation(run[name], ref[name], horizon) for run in nudged for name in NAMES], axis=0)
        )
        well_conditioned = int(np.searchsorted(sensitivity, 1e-12, side="right"))
        mine = jd.Trajectory(*(f[i] for f in traj))
        compared.append(
            compare_with_reference(
                mine, ref, x0[i], well_conditioned, options["projection"], truth=true_theta(*args), k0=int(config.k0[i])
            )
        )
        own = {
            "x": mine.x,
            "u": mine.u,
            "eta": mine.eta,
            "eta_hat": mine.eta_hat,
            "theta_hat": mine.theta_hat[:, : p + 3],
        }
        error = np.max([relative_deviation(own[name], ref[name], horizon) for name in NAMES], axis=0)
        assert np.all(error <= 1e3 * sensitivity + 1e-10), f"draw {i}: kernel error beyond rounding amplification"
    assert beyond_p >= 20, "the sample must exercise d > p"
    # The strict comparison is not vacuous: most draws are well conditioned over the whole horizon.
    compared = np.array(compared)
    assert np.median(compared) >= 100 and np.mean(compared >= 10) > 0.9, np.percentile(compared, [10, 50])


# Each of 8 draws at BLOCK / 8 lanes of one block: once in every 8-lane vector, at a different position in each.
LANE_OF = np.array([(lane + lane // 8) % 8 for lane in range(BLOCK)])


@pytest.mark.parametrize(
    "controller, options",
    [("paper", o) for o in OPTIONS] + [("oracle", OPTIONS[0]), ("fixed_delay_rls", OPTIONS[0])],
    ids=[f"paper-{i}" for i in OPTION_IDS] + ["oracle", "fixed_delay_rls"],
)
def test_a_draws_result_does_not_depend_on_its_lane(controller, options):
    """Bitwise: the same draw in different lanes (SIMD vectors, positions in a vector) of one block.

    This is what makes a sweep's results independent of its chunk size (tests/test_sweep.py). It fails
    with XLA's ``--xla_cpu_prefer_vector_width=512`` (jaxdelay._xla), where some lanes round differently.
    """
    plant, config, x0 = random_draws(8, seed=5, **options)
    lanes = jd.DiscretePlant(*(np.asarray(f)[LANE_OF] for f in plant))
    lane_config = jd.RegulatorConfig(
        p=config.p[LANE_OF],
        phi_min=config.phi_min[LANE_OF],
        gamma_min=config.gamma_min[LANE_OF],
        P0=config.P0[LANE_OF],
        k0=config.k0[LANE_OF],
        **options,
    )
    traj = jd.simulate(lanes, lane_config, x0[LANE_OF], 150, controller=controller)
    for draw in range(8):
        same = np.flatnonzero(LANE_OF == draw)
        for name in ("x", "u", "theta_hat"):
            runs = getattr(traj, name)[same]
            for lane, run in zip(same[1:], runs[1:], strict=True):
                np.testing.assert_array_equal(run, runs[0], err_msg=f"draw {draw}, {name}: lane {lane} vs {same[0]}")


def test_blocks_of_32_give_the_bits_of_blocks_of_64():
    """Bitwise: a long regressor (n >= LONG_N) runs in blocks of LONG_BLOCK = 32 draws (``block_size``); every
    draw's metrics are those it gets in blocks of 64, so the block rule changes the speed, never a result."""
    spec = jd.SweepSpec.from_dict(
        {
            "seed": 3,
            "n_draws": 64,
            "n_steps": 60,
            "T": 0.1,
            "x0": {"uniform": [-5.0, 5.0]},
            "plant": {"a": {"uniform": [-1.0, 1.0]}, "b": {"uniform": [0.5, 20.0]}, "tau": {"uniform": [0.0, 3.0]}},
            "regulator": {"p": batching.LONG_N - 3},
        }
    )
    engine = Engine(spec, 64, jax.local_devices()[:1])
    assert batching.block_size(engine.n) == batching.LONG_BLOCK == 32
    _, inputs = engine.draws(np.arange(64))
    per_draw = partial(
        kernel.rollout_metrics,
        n_steps=spec.n_steps,
        history_length=engine.history_length,
        settings=engine.settings,
        scenario=engine.scenario,
    )
    in_32, in_64 = (jax.device_get(jax.jit(batching.batched(per_draw, lanes))(*inputs)) for lanes in (32, 64))
    # 64 different draws whose estimates moved (not one trivial case 64 times)
    assert np.unique(in_32["peak_abs_x"]).size == 64 and np.any(in_32["n_projection"] > 0)
    for name, column in in_32.items():
        np.testing.assert_array_equal(column, in_64[name], err_msg=name)


def test_padded_run_equals_unpadded():
    plant = jd.DiscretePlant(np.array([1.05, 0.9]), np.array([1.0, 0.4]), np.array([1.1, 0.2]), np.array([2, 6]))
    config = jd.RegulatorConfig(p=np.array([2, 7]), phi_min=0.5, gamma_min=0.01)
    batch = jd.simulate(plant, config, np.array([2.0, -1.0]), 120)
    for i, p in enumerate((2, 7)):
        single = jd.simulate(
            jd.DiscretePlant(*(f[i] for f in plant)), jd.RegulatorConfig(p, 0.5, 0.01), [2.0, -1.0][i], 120
        )
        # Equal to rounding: vectors of another length are vectorized, and so rounded, differently.
        for name in ("x", "u", "eta", "eta_hat", "V"):
            expected = getattr(single, name)
            np.testing.assert_allclose(
                getattr(batch, name)[i], expected, rtol=1e-13, atol=1e-13 * np.abs(expected).max(), err_msg=name
            )
        np.testing.assert_allclose(batch.theta_hat[i, :, : p + 3], single.theta_hat, rtol=1e-13, atol=1e-15)
        assert np.all(batch.theta_hat[i, :, p + 3 :] == 0.0)


def test_vmap_equals_loop_of_single_runs():
    plant, config, x0 = random_draws(6, seed=3)
    batch = jd.simulate(plant, jd.RegulatorConfig(4, 0.3, 0.05, P0=config.P0), x0, 80)
    for i in range(6):
        single = jd.simulate(
            jd.DiscretePlant(*(f[i] for f in plant)), jd.RegulatorConfig(4, 0.3, 0.05, P0=config.P0[i]), x0[i], 80
        )
        for name in ("x", "u", "eta", "theta_hat"):
            np.testing.assert_allclose(getattr(batch, name)[i], getattr(single, name), rtol=1e-13, atol=1e-300)


def test_second_call_with_same_shapes_does_not_retrace():
    plant, config, x0 = random_draws(8, seed=11)
    jd.simulate(plant, config, x0, 50)
    compiled = kernel.rollout_batch._cache_size()
    plant2, config2, x02 = random_draws(8, seed=11)  # same shapes, same d_max and p_max
    jd.simulate(plant2, config2, x02 * 0.5, 50)
    assert kernel.rollout_batch._cache_size() == compiled


def test_eta_8_is_the_prediction_error_16():
    """Under (15), eta_k of (8) equals x_k - theta_hat_{k-1} . zeta_{k-1}, whatever d is."""
    for d in (1, 7):  # d = 7 > p: the identity is algebraic and holds for any plant
        traj = jd.simulate(paper.plant(d), paper.config(4), paper.X0, 60)
        p = 4
        u = np.concatenate([np.zeros(p + 2), traj.u])  # u[k + p + 2] = u_k, zeros before step 0
        for k in range(1, 60):
            zeta = np.r_[traj.x[k - 1], [u[k - 1 - i + p + 2] for i in range(p + 2)]]
            expected = traj.x[k] - traj.theta_hat[k - 1] @ zeta
            assert traj.eta[k] == pytest.approx(expected, rel=1e-9, abs=1e-12 * np.abs(traj.x[: k + 1]).max())


def test_bound_violated_runs_and_diverges_without_raising():
    traj = jd.simulate(jd.DiscretePlant(1.2, 1.0, 0.5, 9), jd.RegulatorConfig(2, 0.5, 0.01), 1.0, 2000)
    assert np.all(np.isnan(traj.V)), "V needs the true theta, which p = 2 cannot hold for d = 9"
    assert not np.all(np.isfinite(traj.x)) or np.abs(traj.x).max() > 1e12


def test_single_draw_shapes_and_step_indexing():
    traj = jd.simulate(paper.plant(3), paper.config(5), 2.0, 30)
    assert traj.x.shape == (30,) and traj.theta_hat.shape == (30, 8)
    assert traj.x[0] == 2.0 and traj.eta[0] == 2.0
    # u[k] is applied at step k: x_{k+1} = 1.05 x_k + u_{k-3} + 1.1 u_{k-4}
    u = np.r_[np.zeros(4), traj.u]
    np.testing.assert_allclose(traj.x[1:], 1.05 * traj.x[:-1] + u[1:-4] + 1.1 * u[:-5], rtol=1e-14)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(p=-1, phi_min=0.5, gamma_min=0.1), "p must be a whole number >= 0"),
        (dict(p=2.5, phi_min=0.5, gamma_min=0.1), "p must be a whole number"),
        (dict(p=3, phi_min=0.0, gamma_min=0.1), "phi_min must be > 0"),
        (dict(p=3, phi_min=0.5, gamma_min=-1.0), "gamma_min must be > 0"),
        (dict(p=3, phi_min=0.5, gamma_min=0.1, P0=-1.0), "P0 must be > 0"),
        (dict(p=1, phi_min=0.5, gamma_min=0.1, P0=np.diag([1.0, 1.0, -1.0, 1.0])), "P0 must be positive definite"),
        (dict(p=1, phi_min=0.5, gamma_min=0.1, P0=np.eye(3)), r"P0 must be a scalar or a \(4, 4\) matrix"),
        (dict(p=1, phi_min=0.5, gamma_min=0.1, P0=np.triu(np.ones((4, 4)))), "P0 must be symmetric"),
        (dict(p=1, phi_min=0.5, gamma_min=0.1, theta0=[1.0, 0.1, 0.1]), "theta0 must have length p \\+ 3 = 4"),
        (dict(p=1, phi_min=0.5, gamma_min=0.1, theta0=[1.0, 0.1, np.nan, 0.1]), "theta0 must be finite"),
        (dict(p=1, phi_min=0.5, gamma_min=0.1, k0=-2), "k0 must be a whole number >= 0"),
        (dict(p=[1, 2], phi_min=[0.5, 0.5, 0.5], gamma_min=0.1), "draws"),
    ],
)
def test_config_rejects_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jd.RegulatorConfig(**kwargs)


@pytest.mark.parametrize(
    "plant,x0,n_steps,match",
    [
        (jd.DiscretePlant(1.0, 1.0, 0.0, 0), np.inf, 10, "x0 must be finite"),
        (jd.DiscretePlant(1.0, 1.0, 0.0, 0), 1.0, 0, "n_steps must be a whole number >= 1"),
        (jd.DiscretePlant(1.0, 1.0, 0.0, -1), 1.0, 10, "plant.d must be a whole number >= 0"),
        (jd.DiscretePlant(np.nan, 1.0, 0.0, 0), 1.0, 10, "plant.phi must be finite"),
        (jd.DiscretePlant([1.0, 1.1], 1.0, 0.0, 0), [1.0, 2.0, 3.0], 10, "draws"),
        ((1.0, 1.0, 0.0, 0), 1.0, 10, "plant must be a DiscretePlant"),
    ],
)
def test_simulate_rejects_bad_input(plant, x0, n_steps, match):
    with pytest.raises(ValueError, match=match):
        jd.simulate(plant, jd.RegulatorConfig(2, 0.5, 0.01), x0, n_steps)
