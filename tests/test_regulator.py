"""The paper's equations one at a time: (13) against its closed form and (12), L of (19)-(22), RLS (18)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from jaxdelay import reference
from jaxdelay.model import regulator as reg


def random_theta(rng, p, phi_low=0.05):
    """A feasible-or-not estimate [phi, psi_0 .. psi_{p+1}] with some exact zeros among the psi."""
    psi = rng.normal(size=p + 2) * rng.choice([0.0, 1.0], size=p + 2, p=[0.3, 0.7])
    return np.concatenate([[rng.uniform(phi_low, 3.0)], psi])


def mask_for(p, n):
    return (np.arange(n) < p + 3).astype(float)


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 20))
def test_beta_recurrence_equals_closed_form_13_term_by_term(seed, p):
    theta = random_theta(np.random.default_rng(seed), p)
    beta = np.asarray(reg.betas(jnp.asarray(theta)))
    expected = reference.betas(theta)
    scale = np.abs(theta[1:]).sum() * np.max(theta[0] ** -np.arange(p + 3.0))  # largest term in any sum of (13)
    np.testing.assert_allclose(beta, expected, rtol=1e-12, atol=1e-14 * scale)


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 20))
def test_beta_inverts_12(seed, p):
    theta = random_theta(np.random.default_rng(seed), p)
    beta = np.asarray(reg.betas(jnp.asarray(theta)))
    psi_back = reference.psis(theta[0], beta)
    np.testing.assert_allclose(psi_back, theta[1:], rtol=1e-12, atol=1e-12 * np.abs(beta).max())


def test_beta_on_padded_theta_is_exact_and_zero_past_p():
    rng = np.random.default_rng(0)
    theta = random_theta(rng, 3)
    padded = np.concatenate([theta, np.zeros(6)])
    beta, beta_padded = np.asarray(reg.betas(jnp.asarray(theta))), np.asarray(reg.betas(jnp.asarray(padded)))
    assert np.array_equal(beta_padded[: beta.size], beta)
    assert np.all(beta_padded[beta.size :] == 0.0)


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 12), pad=st.integers(0, 4))
def test_projection_matches_reference_and_is_feasible_and_idempotent(seed, p, pad):
    rng = np.random.default_rng(seed)
    phi_min, gamma_min = rng.uniform(0.01, 1.0), rng.uniform(0.001, 1.0)
    theta = random_theta(rng, p, phi_low=-1.0)
    if rng.random() < 0.3:  # exercise the reset (22): every psi non-positive
        theta[1:] = -np.abs(theta[1:])
    n = p + 3 + pad
    mask = mask_for(p, n)
    padded = np.concatenate([theta, np.zeros(pad)])
    out, changed = reg.project(jnp.asarray(padded), phi_min, gamma_min, jnp.asarray(mask))
    out = np.asarray(out)
    expected = reference.project(theta, phi_min, gamma_min)
    assert np.array_equal(out[: p + 3], expected)
    assert np.all(out[p + 3 :] == 0.0), "padding must stay zero"
    assert bool(changed) == (not np.array_equal(expected, theta))
    psi = out[1 : p + 3]
    assert out[0] >= phi_min and np.all(psi >= 0.0) and np.any(psi > 0.0)
    again, changed_again = reg.project(jnp.asarray(out), phi_min, gamma_min, jnp.asarray(mask))
    assert np.array_equal(np.asarray(again), out) and not bool(changed_again)


def test_projection_reset_22_spreads_gamma_min_over_own_p():
    p, n, gamma_min = 2, 9, 0.4
    theta = np.zeros(n)
    theta[:5] = [2.0, -1.0, 0.0, -3.0, -0.5]
    out, changed = reg.project(jnp.asarray(theta), 0.5, gamma_min, jnp.asarray(mask_for(p, n)))
    np.testing.assert_array_equal(np.asarray(out), [2.0, 0.1, 0.1, 0.1, 0.1, 0, 0, 0, 0])
    assert bool(changed)


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 10))
def test_projection_satisfies_26_for_true_thetas_in_the_assumptions(seed, p):
    """(26): L does not move the estimate further (Euclidean) from any theta meeting Assumptions 2-3."""
    rng = np.random.default_rng(seed)
    phi_min, gamma_min = 0.5, 0.1
    d = rng.integers(0, p + 1)
    truth = np.zeros(p + 3)
    truth[0] = rng.uniform(phi_min, 2.0)
    truth[1 + d], truth[2 + d] = rng.uniform(0.0, 2.0), rng.uniform(0.0, 2.0)
    truth[1 + d] += gamma_min  # gamma1 + gamma2 >= gamma_min
    theta = random_theta(rng, p, phi_low=-1.0)
    out, _ = reg.project(jnp.asarray(theta), phi_min, gamma_min, jnp.ones(p + 3))
    assert np.sum((truth - np.asarray(out)) ** 2) <= np.sum((truth - theta) ** 2) * (1 + 1e-15)


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 10))
def test_rls_18_keeps_P_symmetric_and_adds_zeta_zeta_to_its_inverse(seed, p):
    rng = np.random.default_rng(seed)
    n = p + 3
    A = rng.normal(size=(n, n))
    P = A @ A.T + 0.5 * np.eye(n)
    zeta, theta, eta = rng.normal(size=n) * 3, rng.normal(size=n), rng.normal()
    theta_next, P_next = (
        np.asarray(v) for v in reg.rls_update(jnp.asarray(theta), jnp.asarray(P), jnp.asarray(zeta), eta)
    )
    assert np.array_equal(P_next, P_next.T)
    np.linalg.cholesky(P_next)  # positive definite
    np.testing.assert_allclose(np.linalg.inv(P_next), np.linalg.inv(P) + np.outer(zeta, zeta), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(theta_next, theta + P_next @ zeta * eta, rtol=1e-11, atol=1e-12)  # (17) as written


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 8))
def test_control_15_and_the_substitutions_8_9(seed, p):
    """(9): eta_hat = x + sum_{i=1}^{p+1} beta_i u_{k-i}; (15): u = -phi_hat eta_hat / beta_0; and the
    closed-loop identity (14) with (15): the delay-free state becomes theta~' zeta, i.e. the next eta_hat with
    the same beta is exactly theta_hat' zeta_k short of x_{k+1}."""
    rng = np.random.default_rng(seed)
    theta = np.r_[rng.uniform(0.3, 3.0), np.abs(rng.normal(size=p + 2)) + 0.01]  # L's set: beta_0 > 0
    beta = reference.betas(theta)
    x, u_past = rng.normal(), rng.normal(size=p + 2)  # u_past[i - 1] = u_{k-i}
    zeta_prev = np.r_[rng.normal(), u_past, 0.0]  # zeta_{k-1} = [x_{k-1}, u_{k-1}, ..., u_{k-p-2}]
    eta_hat = float(reg.state_substitution(jnp.asarray(x), jnp.asarray(beta), jnp.asarray(zeta_prev)))
    assert eta_hat == pytest.approx(x + sum(beta[i] * u_past[i - 1] for i in range(1, p + 2)), rel=1e-13, abs=1e-13)
    u = float(reg.control(jnp.asarray(theta), jnp.asarray(beta), jnp.asarray(eta_hat)))
    assert u == pytest.approx(-theta[0] * eta_hat / beta[0], rel=1e-14)
    # (11)-(14) with (15): theta_hat' zeta_k = phi_hat x + sum_i psi_hat_i u_{k-i} equals
    # phi_hat eta_hat + beta_0 u - sum_{i=1}^{p+1} beta_i u_{k-i+1} = -sum_{i=1}^{p+1} beta_i u_{k-i+1}.
    zeta = np.r_[x, u, u_past[:-1]]
    lhs = theta @ zeta
    rhs = -sum(beta[i] * zeta[i] for i in range(1, p + 2))
    assert lhs == pytest.approx(rhs, rel=1e-9, abs=1e-9 * (np.abs(theta) @ np.abs(zeta)))


def test_true_theta_and_representable_follow_7():
    theta = np.asarray(reg.true_theta(1.2, 0.7, 0.3, 2, 8))
    np.testing.assert_array_equal(theta, [1.2, 0, 0, 0.7, 0.3, 0, 0, 0])
    assert bool(reg.representable(0.3, 5, 5)) and not bool(reg.representable(0.3, 6, 5))
    assert bool(reg.representable(0.0, 6, 5)), "d = p + 1 with gamma2 = 0 still has the form (6)"


def test_functions_are_pure_under_jit_and_vmap():
    thetas = jnp.asarray(np.random.default_rng(1).uniform(0.5, 2.0, size=(4, 6)))
    direct = np.stack([np.asarray(reg.betas(t)) for t in thetas])
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(reg.betas))(thetas)), direct)


@pytest.mark.parametrize("p", [0, 1])
def test_small_p_shapes(p):
    theta = jnp.asarray(np.r_[1.1, np.arange(1.0, p + 3.0)])
    assert reg.betas(theta).shape == (p + 2,)
