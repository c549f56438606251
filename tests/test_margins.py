"""The frozen-loop margins (jaxdelay.frozen_loop_margins) against an independent state-space model of the same
loop (numpy.linalg.eigvals of its matrix, beta from jaxdelay.reference's closed form (13)) and against plain
simulations of the loop with the input gain or the delay moved just past the margins."""

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import reference


def state_matrix(phi, gamma1, gamma2, d, theta, gain=1.0, extra=0):
    """The loop as x_{k+1} = M s_k on s_k = [x_k, u_{k-1} .. u_{k-L}]: u_k from (15) with (9) on beta (13),
    then the plant (5) with its gains scaled by ``gain`` and ``extra`` more steps of delay."""
    p = theta.size - 3
    beta = reference.betas(theta)  # closed form (13), powers of phi_hat
    delay = d + extra
    L = max(p + 1, delay + 1) + 1
    u_row = np.zeros(L + 1)  # u_k = u_row . s_k
    u_row[0] = -theta[0] / beta[0]
    u_row[1 : p + 2] = -theta[0] * beta[1 : p + 2] / beta[0]

    def past_u(j):  # u_{k-j} as a row over s_k
        if j == 0:
            return u_row
        row = np.zeros(L + 1)
        row[j] = 1.0
        return row

    M = np.zeros((L + 1, L + 1))
    M[0] = gain * (gamma1 * past_u(delay) + gamma2 * past_u(delay + 1))
    M[0, 0] += phi
    M[1] = u_row
    for j in range(2, L + 1):
        M[j, j - 1] = 1.0
    return M


def radius(M):
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def simulate(phi, gamma1, gamma2, d, theta, gain, extra, n_steps):
    """The frozen loop step by step from x_0 = 1 and no past input: |x| over the run."""
    beta = reference.betas(theta)
    p = theta.size - 3
    u, x = [], [1.0]
    for k in range(n_steps):
        eta_hat = x[k] + sum(beta[i] * (u[k - i] if k - i >= 0 else 0.0) for i in range(1, p + 2))  # (9)
        u.append(-theta[0] * eta_hat / beta[0])  # (15)
        delayed = [u[k - j] if k - j >= 0 else 0.0 for j in (d + extra, d + extra + 1)]
        x.append(phi * x[k] + gain * (gamma1 * delayed[0] + gamma2 * delayed[1]))  # (5)
    return np.abs(np.array(x))


def grows(x):
    """Whether the run's envelope over its last fifth is above that over its second fifth."""
    n = x.size // 5
    return x[-n:].max() > x[n : 2 * n].max()


@pytest.fixture(scope="module")
def loops():
    """Random plants near the paper's scale and estimates near them, kept where the frozen loop is stable."""
    rng = np.random.default_rng(2019)
    out = []
    while len(out) < 25:
        p = int(rng.integers(0, 7))
        d = int(rng.integers(0, p + 1))
        phi, g1, g2 = rng.uniform(0.6, 1.3), rng.uniform(0.2, 2.0), rng.uniform(0.0, 2.0)
        theta = np.concatenate([[phi * rng.uniform(0.8, 1.2)], rng.uniform(0.0, 0.3, p + 2)])
        theta[1 + d] += g1 * rng.uniform(0.7, 1.3)
        theta[2 + d] += g2 * rng.uniform(0.7, 1.3)
        if radius(state_matrix(phi, g1, g2, d, theta)) < 0.97:
            out.append((phi, g1, g2, d, theta))
    return out


def test_the_spectral_radius_is_that_of_the_state_space_matrix():
    rng = np.random.default_rng(5)
    seen = {True: 0, False: 0}
    for _ in range(40):
        p = int(rng.integers(0, 8))
        d = int(rng.integers(0, 9))
        phi, g1, g2 = rng.uniform(0.3, 1.5), rng.uniform(0.0, 3.0), rng.uniform(0.0, 3.0)
        theta = np.concatenate([[rng.uniform(0.5, 1.5)], rng.uniform(0.0, 1.0, p + 2)])
        want = radius(state_matrix(phi, g1, g2, d, theta))
        got = jd.frozen_loop_margins(phi, g1, g2, d, theta)
        np.testing.assert_allclose(got.spectral_radius, want, rtol=1e-8)
        assert got.stable == (want < 1)
        seen[want < 1] += 1
    assert min(seen.values()) >= 5, seen


def test_the_gain_margins_are_where_the_state_space_loop_crosses_the_unit_circle(loops):
    with_lower = 0
    for phi, g1, g2, d, theta in loops:
        m = jd.frozen_loop_margins(phi, g1, g2, d, theta)
        assert m.stable and np.isfinite(m.gain_margin_upper) and m.gain_margin_upper > 1
        for kappa, inside in ((m.gain_margin_upper * (1 - 1e-6), True), (m.gain_margin_upper * (1 + 1e-6), False)):
            assert (radius(state_matrix(phi, g1, g2, d, theta, kappa)) < 1) == inside, (phi, g1, g2, d, theta)
        # Stable on the whole interval between the margins (a grid of it).
        kappas = np.linspace(m.gain_margin_lower, m.gain_margin_upper, 41)[1:-1]
        assert all(radius(state_matrix(phi, g1, g2, d, theta, k)) < 1 for k in kappas)
        if m.gain_margin_lower > 0:
            with_lower += 1
            below = radius(state_matrix(phi, g1, g2, d, theta, m.gain_margin_lower * (1 - 1e-6)))
            above = radius(state_matrix(phi, g1, g2, d, theta, m.gain_margin_lower * (1 + 1e-6)))
            assert below > 1 > above
    assert with_lower >= 10, with_lower


def test_the_loop_with_the_gain_just_inside_the_margins_decays_and_just_outside_grows(loops):
    for phi, g1, g2, d, theta in loops[:8]:
        m = jd.frozen_loop_margins(phi, g1, g2, d, theta)
        assert not grows(simulate(phi, g1, g2, d, theta, 0.97 * m.gain_margin_upper, 0, 4000))
        assert grows(simulate(phi, g1, g2, d, theta, 1.03 * m.gain_margin_upper, 0, 4000))
        if m.gain_margin_lower > 0:
            assert not grows(simulate(phi, g1, g2, d, theta, 1.03 * m.gain_margin_lower, 0, 4000))
            assert grows(simulate(phi, g1, g2, d, theta, 0.97 * m.gain_margin_lower, 0, 4000))


def test_the_delay_margin_is_the_last_extra_delay_the_loop_survives(loops):
    margins = []
    for phi, g1, g2, d, theta in loops:
        m = jd.frozen_loop_margins(phi, g1, g2, d, theta, max_extra_delay=30)
        stable = [radius(state_matrix(phi, g1, g2, d, theta, 1.0, extra)) < 1 for extra in range(32)]
        want = stable.index(False) - 1 if False in stable else 30
        assert m.delay_margin == min(want, 30)
        margins.append(m.delay_margin)
        if m.delay_margin < 30:  # the plain loop with one more step of delay grows; with the margin it decays
            assert grows(simulate(phi, g1, g2, d, theta, 1.0, m.delay_margin + 1, 3000))
            assert not grows(simulate(phi, g1, g2, d, theta, 1.0, m.delay_margin, 3000))
    assert len(set(margins)) >= 2, margins


def test_the_exact_estimate_makes_the_loop_deadbeat_and_padding_changes_nothing():
    """With theta_hat the true theta (6), (15) cancels the plant: every pole at 0 (to rounding)."""
    p, d = 5, 3
    theta = np.zeros(p + 3)
    theta[[0, 1 + d, 2 + d]] = 1.05, 1.0, 1.1
    m = jd.frozen_loop_margins(1.05, 1.0, 1.1, d, theta)
    assert m.spectral_radius < 1e-3
    padded = jd.frozen_loop_margins(1.05, 1.0, 1.1, d, np.concatenate([theta, np.zeros(4)]))
    assert padded == m


def test_a_batch_is_its_rows_and_an_unstable_loop_has_no_margins(loops):
    phi, g1, g2, d, theta = loops[0]
    unstable = np.concatenate([[1.0], np.full(theta.size - 1, 1e-3)])  # far too little input for phi > 1
    rows = [(phi, g1, g2, d, theta), (1.2, 1.0, 0.0, 0, unstable)]
    batch = jd.frozen_loop_margins(
        *(np.array(v) for v in zip(*[r[:4] for r in rows], strict=True)), np.stack([theta, unstable])
    )
    for b, row in enumerate(rows):
        one = jd.frozen_loop_margins(*row)
        assert [np.asarray(f)[b] for f in batch[:1]] == [one.spectral_radius]
    assert not batch.stable[1] and np.isnan(batch.gain_margin_upper[1]) and batch.delay_margin[1] == -1
    assert batch.stable[0] and batch.delay_margin[0] == jd.frozen_loop_margins(*rows[0]).delay_margin


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"phi": np.nan}, "phi"),
        ({"gamma1": "a"}, "gamma1"),
        ({"gamma2": np.inf}, "gamma2"),
        ({"d": -1}, "d"),
        ({"d": 1.5}, "d"),
        ({"theta_hat": [1.0, 0.5]}, "theta_hat"),
        ({"theta_hat": [0.0, 0.5, 0.5]}, "phi_hat"),
        ({"theta_hat": [1.0, np.nan, 0.5]}, "theta_hat"),
        ({"theta_hat": [1.0, 0.0, 0.0]}, "beta_hat_0"),
        ({"max_extra_delay": -1}, "max_extra_delay"),
    ],
)
def test_bad_input_is_a_value_error_naming_the_field(kwargs, field):
    args = {"phi": 1.05, "gamma1": 1.0, "gamma2": 1.1, "d": 0, "theta_hat": [1.0, 1.0, 1.0]}
    extra = {k: kwargs.pop(k) for k in list(kwargs) if k == "max_extra_delay"}
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        jd.frozen_loop_margins(**args, **extra)


def test_margins_of_a_sweeps_kept_trajectories_are_those_of_the_reference_runs(tmp_path):
    """README: a sweep keeps no final estimate; its kept trajectories do, and give each draw's margins."""
    spec = jd.SweepSpec.from_toml_text(
        """
seed = 11
n_draws = 6
n_steps = 120
T = 0.1
x0 = { uniform = [-5.0, 5.0] }
[plant]
a = { uniform = [0.0, 1.0] }
b = { uniform = [5.0, 25.0] }
tau = { uniform = [0.0, 0.45] }
[regulator]
p = 4
"""
    )
    results = jd.run_sweep(spec, tmp_path / "out", progress=False, keep_trajectories=[0, 3, 5])
    c, kept = results.columns, results.trajectories
    draws = kept["draw"]
    got = jd.frozen_loop_margins(
        c["phi"][draws], c["gamma1"][draws], c["gamma2"][draws], c["d"][draws], kept["theta_hat"][:, -1]
    )
    for i, draw in enumerate(draws):
        run = reference.simulate(
            c["phi"][draw],
            c["gamma1"][draw],
            c["gamma2"][draw],
            int(c["d"][draw]),
            4,
            c["x0"][draw],
            120,
            phi_min=c["phi_min"][draw],
            gamma_min=c["gamma_min"][draw],
            P0=c["P0"][draw],
        )
        theta = run["theta_hat"][-1]
        want = radius(state_matrix(c["phi"][draw], c["gamma1"][draw], c["gamma2"][draw], int(c["d"][draw]), theta))
        np.testing.assert_allclose(got.spectral_radius[i], want, rtol=1e-6)
