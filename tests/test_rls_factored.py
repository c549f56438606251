"""Bierman's U-D form of the RLS update (18) against the covariance form, padding, batch layouts and rounding."""

import jax
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from jaxdelay.model import rls_ud as rf

N_MAX = 8
RTOL = 1e-12

update = jax.jit(rf.ud_update)
rls_update = jax.jit(rf.rls_update)
covariance = jax.jit(rf.covariance)


def random_spd(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def assert_valid_factors(U, d):
    U, d = np.asarray(U), np.asarray(d)
    n = d.shape[0]
    assert np.all(np.diagonal(U) == 1.0), "unit diagonal"
    assert np.all(U[np.tril_indices(n, -1)] == 0.0), "upper triangular"
    assert np.all(d > 0.0), "positive diagonal"


def test_factors_from_covariance_reassemble():
    rng = np.random.default_rng(0)
    for n in (1, 3, 8):
        P0 = random_spd(rng, n)
        U, d = rf.factors_from_covariance(P0)
        assert_valid_factors(U, d)
        np.testing.assert_allclose(np.asarray(covariance(U, d)), P0, rtol=RTOL, atol=RTOL * np.abs(P0).max())
    U, d = rf.factors_from_diagonal(np.array([5.0, 5.0, 1.0]))
    np.testing.assert_array_equal(np.asarray(covariance(U, d)), np.diag([5.0, 5.0, 1.0]))


def test_factors_from_covariance_rejects_indefinite():
    try:
        rf.factors_from_covariance(np.array([[1.0, 2.0], [2.0, 1.0]]))
    except ValueError:
        return
    raise AssertionError("an indefinite P0 was factorised")


@given(seed=st.integers(0, 2**32 - 1), p=st.integers(0, 5), general_P0=st.booleans())
def test_matches_covariance_form_over_hundreds_of_updates(seed, p, general_P0):
    """Same P (reassembled), same gain and same theta as (17)-(18) in covariance form, to 1e-12 relative."""
    rng = np.random.default_rng(seed)
    own = p + 3
    P = np.eye(N_MAX)
    P[:own, :own] = random_spd(rng, own) if general_P0 else 5.0 * np.eye(own)
    U, d = rf.factors_from_covariance(P)
    theta_cov = theta_ud = np.zeros(N_MAX)
    for _ in range(300):
        z = np.r_[rng.normal(size=own), np.zeros(N_MAX - own)]
        eta = rng.normal()
        Pz = P @ z
        gain_cov = Pz / (1.0 + z @ Pz)
        P = P - np.outer(Pz, Pz) / (1.0 + z @ Pz)
        theta_cov = theta_cov + gain_cov * eta
        gain, U_new, d_new = update(U, d, z)
        theta_ud, U, d = rls_update(theta_ud, U, d, z, eta)
        np.testing.assert_array_equal(np.asarray(U_new), np.asarray(U))
        np.testing.assert_allclose(np.asarray(gain), gain_cov, rtol=0, atol=RTOL * np.abs(gain_cov).max())
    assert_valid_factors(U, d)
    np.testing.assert_allclose(np.asarray(covariance(U, d)), P, rtol=0, atol=RTOL * np.abs(P).max())
    np.testing.assert_allclose(np.asarray(theta_ud), theta_cov, rtol=0, atol=RTOL * np.abs(theta_cov).max())


def test_padding_keeps_the_identity_block():
    rng = np.random.default_rng(1)
    own = 5
    U, d = rf.factors_from_diagonal(np.r_[np.full(own, 5.0), np.ones(N_MAX - own)])
    for _ in range(100):
        z = np.r_[rng.normal(size=own) * 10.0 ** rng.uniform(-2, 3), np.zeros(N_MAX - own)]
        gain, U, d = update(U, d, z)
        assert np.all(np.asarray(gain)[own:] == 0.0)
    P = np.asarray(covariance(U, d))
    np.testing.assert_array_equal(P[own:, own:], np.eye(N_MAX - own))
    np.testing.assert_array_equal(P[:own, own:], 0.0)
    np.testing.assert_array_equal(P[own:, :own], 0.0)


def test_batch_layouts_agree():
    """vmap over the last axis and the trailing-batch call agree bitwise; single calls and other batch sizes to ulps.

    XLA's CPU backend contracts ``a * b + c`` into an FMA in its vectorised loops but not in scalar
    code, including the scalar remainder of a batch whose size is not a multiple of the vector width:
    a draw's last bits depend on its lane (measured: with ``XLA_FLAGS=--xla_cpu_max_isa=SSE4_2``, no
    FMA, the single-call loop agrees bitwise).
    """
    rng = np.random.default_rng(2)
    B = 11
    Us, ds = zip(*(rf.factors_from_covariance(random_spd(rng, N_MAX)) for _ in range(B)), strict=True)
    U, d, z = np.array(Us), np.array(ds), rng.normal(size=(B, N_MAX)) * 100.0
    per_draw = (update(U[b], d[b], z[b]) for b in range(B))
    loop = [np.stack([np.asarray(x) for x in out], -1) for out in zip(*per_draw, strict=True)]
    last = (np.moveaxis(U, 0, -1), d.T, z.T)
    vmapped = jax.jit(jax.vmap(rf.ud_update, in_axes=-1, out_axes=-1))(*last)
    trailing = update(*last)
    trailing_4 = update(*(a[..., :4] for a in last))
    for a, b, c, c4 in zip(loop, vmapped, trailing, trailing_4, strict=True):
        assert np.asarray(b).tobytes() == np.asarray(c).tobytes()
        np.testing.assert_array_max_ulp(np.asarray(c)[..., :4], np.asarray(c4), maxulp=4)
        np.testing.assert_array_max_ulp(a, np.asarray(c), maxulp=4)
    P_loop = np.stack([np.asarray(covariance(U[b], d[b])) for b in range(B)], -1)
    # covariance is a rolled loop of outer products (a vector loop over an entry's row even for one draw, so partly
    # contracted into FMAs there too): single calls and the batch differed by 11 ulps here when it became one,
    # where the unrolled chain (scalar code for one draw) stayed within 4.
    np.testing.assert_array_max_ulp(P_loop, np.asarray(covariance(*last[:2])), maxulp=16)


def test_covariance_form_loses_definiteness_where_ud_does_not():
    """z' P z ~ 1e18 > 1/eps: (18) in covariance form returns an indefinite P, U-D stays exact.

    Exactly, det(P_k) = det(P_{k-1}) / (1 + z' P_{k-1} z) > 0 (matrix determinant lemma), and the
    U-D update's prod(d) telescopes to precisely that.
    """
    P = np.array([[2.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    z = np.array([1e7, -1.97e9, 0.0])
    Pz = P @ z
    covariance_form = P - np.outer(Pz, Pz) / (1.0 + z @ Pz)
    assert np.linalg.eigvalsh(covariance_form).min() < 0.0
    U, d = rf.factors_from_covariance(P)
    _, U, d = update(U, d, z)
    assert_valid_factors(U, d)
    exact_det = np.linalg.det(P) / (1.0 + z @ Pz)
    np.testing.assert_allclose(np.prod(np.asarray(d)), exact_det, rtol=1e-13)
