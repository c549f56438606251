"""The P^-1-metric projection of issue 7 against brute force, KKT, (27), padding and batch layouts."""

import itertools
from functools import partial

import jax
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import jaxdelay as jd
from jaxdelay.loop import kernel
from jaxdelay.loop.inputs import build_draws
from jaxdelay.model import metric_projection as mp
from jaxdelay.options import Scenario

N_MAX = 13  # p = 10
PHI_MIN = 0.05
# KKT residuals relative to the problem's scale; cond(P) up to 1e8 costs ~8 of the 16 digits.
KKT_RTOL = 1e-8

solve = jax.jit(mp.solve_metric_projection)
project = jax.jit(mp.project_metric)


def random_spd(rng, n, log10_cond):
    v, _ = np.linalg.qr(rng.normal(size=(n, n)))
    P = (v * 10.0 ** rng.uniform(0.0, log10_cond, n)) @ v.T
    return (P + P.T) / 2


def random_case(seed, p, log10_cond, n=N_MAX):
    """An infeasible-or-not ``t`` and an SPD P for delay bound p, padded to n with an identity block."""
    rng = np.random.default_rng(seed)
    own = p + 3
    P = np.eye(n)
    P[:own, :own] = random_spd(rng, own, log10_cond)
    t = np.zeros(n)
    t[:own] = np.r_[rng.normal(0.3, 0.5), rng.normal(0.0, 0.5, own - 1)]
    mask = np.r_[np.ones(own), np.zeros(n - own)]
    return t, P, rng.uniform(0.05, 1.0), mask


def constraint_matrix(n, mask):
    """A and its enabled rows: ``e_0 .. e_{n-1}``, then ``s``."""
    A = np.vstack([np.eye(n), np.r_[0.0, mask[1:]]])
    enabled = np.r_[True, mask[1:] > 0, True]
    return A, enabled


def brute_force(t, P, phi_min, gamma_min):
    """Every working set's equality-constrained minimiser; the feasible one of least objective (unpadded)."""
    n = t.size
    A, _ = constraint_matrix(n, np.ones(n))
    c = np.r_[phi_min, np.zeros(n - 1), gamma_min]
    best = (np.inf, None)
    for size in range(n + 1):
        for W in map(list, itertools.combinations(range(n + 1), size)):
            if set(range(1, n + 1)) <= set(W):
                continue  # linearly dependent, and infeasible
            lam = np.linalg.solve(A[W] @ P @ A[W].T, c[W] - A[W] @ t) if W else np.zeros(0)
            x = t + P @ A[W].T @ lam
            objective = lam @ (c[W] - A[W] @ t)  # = (x - t)' P^-1 (x - t)
            if np.all(A @ x - c >= -1e-10 * (1 + np.abs(c))) and objective < best[0]:
                best = (objective, x)
    return best[1]


def metric_norm(v, P):
    return np.sqrt(v @ np.linalg.solve(P, v))


@pytest.mark.parametrize("p", [0, 1, 2, 3])
def test_matches_brute_force_enumeration(p):
    n = p + 3
    worst = 0.0
    for seed in range(60):
        t, P, gamma_min, mask = random_case(seed, p, log10_cond=8.0 * seed / 60, n=N_MAX)
        th = np.asarray(solve(t, P, PHI_MIN, gamma_min, mask)[0])
        assert np.all(th[n:] == 0.0)
        ref = brute_force(t[:n], P[:n, :n], PHI_MIN, gamma_min)
        distance = metric_norm(t[:n] - ref, P[:n, :n])
        worst = max(worst, metric_norm(th[:n] - ref, P[:n, :n]) / max(distance, 1e-300))
    assert worst < 1e-7


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 10), log10_cond=st.floats(0.0, 8.0))
def test_kkt_conditions(seed, p, log10_cond):
    t, P, gamma_min, mask = random_case(seed, p, log10_cond)
    th, lam, working, converged = map(np.asarray, solve(t, P, PHI_MIN, gamma_min, mask))
    assert converged
    A, enabled = constraint_matrix(N_MAX, mask)
    c = np.r_[PHI_MIN, np.zeros(N_MAX - 1), gamma_min]
    slack = A @ th - c
    scale = 1.0 + np.abs(t).max() + np.abs(c).max()
    assert np.all(slack[enabled] >= -KKT_RTOL * scale), "primal feasibility"
    assert np.all(lam >= 0.0) and np.all(lam[~enabled] == 0.0), "dual feasibility"
    assert np.all(np.abs(lam * slack) <= KKT_RTOL * scale * (1.0 + np.abs(lam))), "complementary slackness"
    # P^-1 (th - t) = A' lambda, multiplied through by P so that no inverse is needed
    residual = th - t - P @ (A.T @ lam) * mask
    assert np.abs(residual).max() <= KKT_RTOL * scale * (1.0 + np.abs(P @ (A.T @ lam)).max()), "stationarity"
    assert np.all(th[mask == 0] == 0.0)


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 10), log10_cond=st.floats(0.0, 8.0), on_boundary=st.booleans())
def test_feasible_theta_is_returned_bitwise(seed, p, log10_cond, on_boundary):
    _, P, gamma_min, mask = random_case(seed, p, log10_cond)
    rng = np.random.default_rng(seed + 1)
    own = p + 3
    t = np.zeros(N_MAX)
    t[0] = PHI_MIN + (0.0 if on_boundary else rng.exponential())
    psi = rng.exponential(size=own - 1) * (rng.uniform(size=own - 1) < 0.5)
    psi[rng.integers(own - 1)] += gamma_min if on_boundary else 2 * gamma_min
    t[1:own] = psi
    out, changed, _ = project(t, P, PHI_MIN, gamma_min, mask)
    assert not changed
    np.testing.assert_array_equal(np.asarray(out), t)
    assert np.asarray(out).tobytes() == t.tobytes()  # signs of zeros included


def test_padding_equals_unpadded_and_stays_zero():
    for seed in range(20):
        p = 3 * (seed % 2)
        n = p + 3
        t, P, gamma_min, mask = random_case(seed, p, log10_cond=6.0)
        padded = np.asarray(solve(t, P, PHI_MIN, gamma_min, mask)[0])
        own = np.asarray(solve(t[:n], P[:n, :n], PHI_MIN, gamma_min, mask[:n])[0])
        assert np.all(padded[n:] == 0.0) and not np.any(np.signbit(padded[n:]))
        np.testing.assert_allclose(padded[:n], own, rtol=1e-10, atol=1e-12)


def batch(seeds, feasible_share=0.3):
    """A batch of mixed p <= 5 (masks) and conditioning, some of it feasible, batch-first; n = 8 compiles faster."""
    cases = []
    for seed in seeds:
        t, P, gamma_min, mask = random_case(seed, seed % 6, log10_cond=seed % 9, n=8)
        if (seed * 0.618) % 1.0 < feasible_share:
            t = np.where(mask > 0, np.abs(t) + 1.0, 0.0)
        cases.append((t, P, PHI_MIN + 0.01 * (seed % 3), gamma_min, mask))
    return [np.array(column) for column in zip(*cases, strict=True)]


def test_batch_last_equals_per_draw_bitwise():
    """A loop of single calls, ``jax.vmap`` over the last axis and the trailing-batch call agree bitwise."""

    def fn(*args):
        return mp.project_metric(*args)[0]

    t, P, phi_min, gamma_min, mask = batch(range(23))
    single = jax.jit(fn)
    loop = np.stack([np.asarray(single(t[b], P[b], phi_min[b], gamma_min[b], mask[b])) for b in range(len(t))], -1)
    last = (t.T, np.moveaxis(P, 0, -1), phi_min, gamma_min, mask.T)
    vmapped = np.asarray(jax.jit(jax.vmap(fn, in_axes=-1, out_axes=-1))(*last))
    trailing = np.asarray(jax.jit(fn)(*last))
    assert loop.tobytes() == vmapped.tobytes()
    assert loop.tobytes() == trailing.tobytes()
    # and a different batch size around the same draws
    trailing_5 = np.asarray(jax.jit(fn)(*(a[..., :5] for a in last)))
    assert loop[..., :5].tobytes() == trailing_5.tobytes()


def random_feasible(rng, own, gamma_min):
    """A point of K, often on its boundary (the true theta of (7) with gamma1 + gamma2 = gamma_min)."""
    theta = np.zeros(own)
    theta[0] = PHI_MIN + rng.exponential() * (rng.uniform() < 0.7)
    d = rng.integers(own - 2)
    split = rng.uniform()
    total = gamma_min * (1.0 + rng.exponential() * (rng.uniform() < 0.5))
    theta[1 + d], theta[2 + d] = split * total, (1 - split) * total
    return theta


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 10), log10_cond=st.floats(0.0, 8.0))
def test_non_expansive_in_P_inv_metric(seed, p, log10_cond):
    """(27): (theta - L[t])' P^-1 (theta - L[t]) <= (theta - t)' P^-1 (theta - t) for theta in K."""
    t, P, gamma_min, mask = random_case(seed, p, log10_cond)
    own = p + 3
    L_t = np.asarray(project(t, P, PHI_MIN, gamma_min, mask)[0])[:own]
    rng = np.random.default_rng(seed + 2)
    for _ in range(5):
        theta = random_feasible(rng, own, gamma_min)
        after = metric_norm(theta - L_t, P[:own, :own]) ** 2
        before = metric_norm(theta - t[:own], P[:own, :own]) ** 2
        assert after <= before * (1.0 + 1e-9) + 1e-12


def test_paper_clipping_breaks_27():
    """The reason for issue 7: the paper's L expands distances in the P^-1 metric for some P."""
    P = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.99], [0.0, 0.99, 1.0]])
    t = np.array([0.5, 1.0, -0.5])  # psi_1 < 0: (21) clips it to 0
    theta = np.array([0.5, 1.5, 0.0])  # in K with gamma_min <= 1.5
    clipped = np.array([0.5, 1.0, 0.0])
    assert metric_norm(theta - clipped, P) > metric_norm(theta - t, P)
    metric = np.asarray(project(t, P, PHI_MIN, 0.5, np.ones(3))[0])
    assert metric_norm(theta - metric, P) <= metric_norm(theta - t, P)


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 6))
def test_lyapunov_function_never_rises(seed, p):
    """V (24) along RLS (17)-(18) with the metric L, against a true theta in K: (28)-(32) say it falls."""
    rng = np.random.default_rng(seed)
    own = p + 3
    gamma_min = rng.uniform(0.05, 1.0)
    theta = random_feasible(rng, own, gamma_min)
    theta_hat = np.r_[1.0, np.full(own - 1, 0.1)]
    P, P_inv = 5.0 * np.eye(own), np.eye(own) / 5.0
    V = (theta - theta_hat) @ P_inv @ (theta - theta_hat)
    mask = np.r_[np.ones(own), np.zeros(N_MAX - own)]
    P_padded = np.eye(N_MAX)
    for k in range(60):
        zeta = rng.normal(size=own) * 10.0 ** rng.uniform(-1, 2)
        eta = (theta - theta_hat) @ zeta  # (16)
        Pz = P @ zeta
        P = P - np.outer(Pz, Pz) / (1.0 + zeta @ Pz)
        P_inv = P_inv + np.outer(zeta, zeta)
        P_padded[:own, :own] = P
        t = np.r_[theta_hat + P @ zeta * eta, np.zeros(N_MAX - own)]
        theta_hat = np.asarray(project(t, P_padded, PHI_MIN, gamma_min, mask)[0])[:own]
        V_next = (theta - theta_hat) @ P_inv @ (theta - theta_hat)
        assert V_next <= V * (1.0 + 1e-9) + 1e-12, f"V rose at step {k}: {V} -> {V_next}"
        V = V_next


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 10), log10_cond=st.floats(0.0, 8.0))
def test_warm_start_gives_the_same_projection(seed, p, log10_cond):
    """Any guess of the working set (issue 17: the previous step's) gives the cold start's projection, to
    rounding, with a KKT certificate; the set it returns, fed back, is taken as it is."""
    t, P, gamma_min, mask = random_case(seed, p, log10_cond)
    cold, _, found, converged = map(np.asarray, solve(t, P, PHI_MIN, gamma_min, mask))
    assert converged
    rng = np.random.default_rng(seed + 3)
    guess = (rng.uniform(size=N_MAX + 1) < 0.4) & constraint_matrix(N_MAX, mask)[1]
    if guess[1 : p + 3].all() and guess[N_MAX]:
        guess[N_MAX] = False  # the sum and every psi bound are linearly dependent: never a working set
    for working in (guess, found):
        th, lam, _, ok = map(np.asarray, solve(t, P, PHI_MIN, gamma_min, mask, working=working))
        assert ok and np.all(lam >= 0.0)
        own = p + 3
        distance = metric_norm(t[:own] - cold[:own], P[:own, :own])
        assert metric_norm(th[:own] - cold[:own], P[:own, :own]) <= 1e-7 * max(distance, 1e-300)
        assert np.all(th[own:] == 0.0)


def test_a_widened_guess_drops_negative_multipliers_adds_violated_constraints_and_never_gets_dependent():
    """``next_guess`` on three lanes of p = 2 (rows phi, psi_0 .. psi_3, sum): a negative multiplier is dropped and
    the violated constraints are added; a widening that would hold the sum with every psi bound (linearly
    dependent) is not taken, only the drop; on a lane not allowed to widen, only the drop."""
    n = 5
    P = np.stack([np.eye(n)] * 3, axis=-1)
    cons = mp.constraints(P, np.full(3, PHI_MIN), np.full(3, 0.01), np.ones((n, 3)))
    rows = np.eye(n + 1, dtype=bool)
    working = np.stack([rows[3] | rows[4], rows[2], rows[2]], axis=-1)
    lam = np.stack([np.r_[0, 0, 0, -1.0, 2.0, 0], np.r_[0, 0, 0.5, 0, 0, 0], np.r_[0, 0, -1.0, 0, 0, 0]], axis=-1)
    violated = np.stack([rows[0] | rows[1], rows[1] | rows[3] | rows[4] | rows[5], rows[0]], axis=-1)
    guess, widened = map(np.asarray, mp.next_guess(working, lam, violated, cons, np.array([True, True, False])))
    np.testing.assert_array_equal(widened, [True, False, False])
    np.testing.assert_array_equal(guess[:, 0], rows[0] | rows[1] | rows[4])  # psi_2 (lambda < 0) out, phi, psi_0 in
    np.testing.assert_array_equal(guess[:, 1], rows[2])  # psi_0..psi_3 and the sum: dependent, so not widened
    np.testing.assert_array_equal(guess[:, 2], np.zeros(n + 1, bool))  # not allowed to widen: the drop only


def test_widened_guesses_end_on_the_goldfarb_idnani_working_set_to_the_bit(monkeypatch):
    """Growing a guess by every violated constraint (``WIDEN_ROUNDS``) changes how the working set is found, not
    which: on random cases (p 0 to 10, cond(P) up to 1e8, cold starts and random guesses, some with every psi bound
    violated, where widening would reach the dependent set) it ends on the working set the Goldfarb-Idnani steps
    alone find, so the projection and its multipliers, recomputed on that set, are the same to the bit."""
    cases, guesses = [], []
    rng = np.random.default_rng(5)
    for seed in range(60):
        p = seed % 11
        t, P, gamma_min, mask = random_case(seed, p, log10_cond=seed % 9)
        if seed % 4 == 0:
            t[1 : p + 3] = -np.abs(t[1 : p + 3])  # every psi bound and the sum violated
        enabled = constraint_matrix(N_MAX, mask)[1]
        guess = (rng.uniform(size=N_MAX + 1) < 0.3 * (seed % 3)) & enabled
        if guess[1 : p + 3].all():
            guess[N_MAX] = False
        cases.append((t, P, gamma_min, mask))
        guesses.append(guess)
    t, P, gamma_min, mask = (np.stack(column, axis=-1) for column in zip(*cases, strict=True))
    args = (t, P, PHI_MIN, gamma_min, mask)
    guesses = np.stack(guesses, axis=-1)
    assert mp.WIDEN_ROUNDS > 0

    def run():  # a new function to jit each time, so that it is traced again with the module's constant
        solved = jax.jit(lambda *a, w: mp.solve_metric_projection(*a, working=w))(*args, w=guesses)
        return [np.asarray(a) for a in solved]

    widened = run()
    monkeypatch.setattr(mp, "WIDEN_ROUNDS", 0)
    plain = run()
    assert widened[3].all() and plain[3].all()
    for a, b in zip(widened, plain, strict=True):
        assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize(
    ("m", "sizes"),
    [(8, [0, 1, 1, 2, 2, 3, 4, 5, 6, 7, 8, 2]), (24, [0, 1, 1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 15, 16, 17, 19, 23, 24, 2])],
)
def test_solve_working_set_is_the_working_set_system_and_lane_independent(m, sizes):
    """``Q_WW^-1 b`` against numpy on random SPD ``Q`` and working sets (empty, one, several, all), and each lane's
    result bitwise that of the lane solved alone: below ``BLOCKS_FROM`` a pivot another lane needs is an exact no-op
    on a lane that does not have it; from it on, a lane alone is solved on the smallest block that holds its working
    set (8, 16 or all 24 rows), in the batch on the 24 x 24 one."""
    assert (m < mp.BLOCKS_FROM) == (m == 8)
    rng = np.random.default_rng(3)
    lanes = len(sizes)
    Q = np.stack([random_spd(rng, m, 6.0) for _ in range(lanes)], axis=-1)
    working = np.zeros((m, lanes), bool)
    for lane, size in enumerate(sizes):
        working[rng.choice(m, size, replace=False), lane] = True
    b = np.where(working, rng.normal(size=(m, lanes)), 0.0)
    solve_ws = jax.jit(mp.solve_working_set)
    x = np.asarray(solve_ws(Q, working, b))
    for lane in range(lanes):
        W = np.flatnonzero(working[:, lane])
        expected = np.zeros(m)
        if W.size:
            expected[W] = np.linalg.solve(Q[np.ix_(W, W, [lane])][..., 0], b[W, lane])
        np.testing.assert_allclose(x[:, lane], expected, rtol=1e-9, atol=1e-12)
        alone = np.asarray(solve_ws(Q[..., lane : lane + 1], working[:, lane : lane + 1], b[:, lane : lane + 1]))
        assert alone.tobytes() == x[:, lane : lane + 1].tobytes(), f"lane {lane} depends on the others"


def test_solve_working_set_blocks_are_the_padded_elimination_to_the_bit(monkeypatch):
    """From ``BLOCKS_FROM`` on, the gathered blocks make the same updates in the same order as the identity-padded
    elimination below it: the two layouts agree bitwise, on lanes of every block size, two right-hand sides, and a
    ``Q`` that is not exactly symmetric (``P`` reassembled from U-D factors is not: its gather must not transpose)."""
    rng = np.random.default_rng(11)
    m, sizes = 24, [0, 1, 2, 3, 5, 8, 11, 16, 17, 23, 24, 4]
    lanes = len(sizes)
    Q = np.stack([random_spd(rng, m, 5.0) for _ in range(lanes)], axis=-1)
    Q = Q * (1.0 + 1e-14 * rng.normal(size=Q.shape))  # Q_ij and Q_ji differ in the last bits
    working = np.zeros((m, lanes), bool)
    for lane, size in enumerate(sizes):
        working[rng.choice(m, size, replace=False), lane] = True
    b = np.where(working[:, None], rng.normal(size=(m, 2, lanes)), 0.0)
    assert m >= mp.BLOCKS_FROM
    blocks = np.asarray(jax.jit(mp.solve_working_set)(Q, working, b))
    monkeypatch.setattr(mp, "BLOCKS_FROM", m + 1)
    # A new function to jit, so that it is traced again (jit caches the trace of mp.solve_working_set itself).
    padded = np.asarray(jax.jit(lambda *a: mp.solve_working_set(*a))(Q, working, b))
    assert blocks.tobytes() == padded.tobytes()


def _while_loops_in_kernel(project_theta0):
    """The ``while`` loops in the jaxpr of a metric-projection kernel (the scans over time and blocks are not)."""
    config = jd.RegulatorConfig(p=3, phi_min=0.5, gamma_min=0.01, projection="metric", project_theta0=project_theta0)
    plant = jd.discretize(np.full(8, 0.5), np.full(8, 1.0), np.full(8, 0.1), 0.1)
    params, start, history_length, _ = build_draws(plant, config, np.ones(8))
    rollout = partial(
        kernel.batch_rollout, n_steps=5, history_length=history_length, scenario=Scenario(options=config.options)
    )
    return str(jax.make_jaxpr(rollout)(params, start, None)).count("while[")


def test_projecting_theta0_adds_no_copy_of_the_projection():
    """theta_hat_0 = L[theta0] comes from step 0's own call of L (``controllers._theta0_in_step``), so a kernel
    that projects theta0 holds the projection's data-dependent loops (its two lane stages and the Goldfarb-Idnani
    loop) as often as one that does not: once. Each copy is compiled on its own (about 2 s at p = 10)."""
    with_theta0 = _while_loops_in_kernel(project_theta0=True)
    assert with_theta0 > 0, "the metric projection's loops should be in the kernel"
    assert with_theta0 == _while_loops_in_kernel(project_theta0=False)
