"""The RLS covariance update (18) in Bierman's U-D factorised form.

``P = U diag(d) U'`` with ``U`` unit upper triangular and ``d > 0``. Bierman's measurement update
(Bierman 1977, "Factorization Methods for Discrete Sequential Estimation", ch. V) with unit
measurement weight maps the factors of ``P_{k-1}`` to those of

    P_k = P_{k-1} - P_{k-1} z z' P_{k-1} / (1 + z' P_{k-1} z)                                    (18)

and yields the gain ``P_{k-1} z / (1 + z' P_{k-1} z) = P_k z`` of (17) on the way; in exact
arithmetic it equals the covariance form. U-D rather than a square-root (Cholesky) form because it
needs no square roots, only the divisions the covariance form already has, costs about the same
``~1.5 n^2`` multiplications per update, and every line of it is elementwise, so it runs batch-last.

Where the two forms differ. The covariance form subtracts two nearly equal matrices when
``z' P z`` is large: the exact ``P_k`` has an eigenvalue ``~ lambda / (1 + z' P z)`` along ``z``, but the
subtraction has an absolute error of ``~ eps * ||P_{k-1}||`` in every entry, so once ``z' P z`` exceeds
about ``1 / eps = 4.5e15`` that eigenvalue is lost in rounding and the computed ``P_k`` can be singular
or indefinite (``tests/test_rls_factored.py`` has an instance with a negative diagonal entry after
one update). The regulator gets there in any draw whose transient grows past ``|x| ~ 1e8`` (with
``P0 = 5 I``), and diverging draws reach 1e100. An indefinite ``P`` breaks (27)-(32) and the metric
projection, which needs ``P`` SPD. The U-D update keeps ``d_j' = d_j beta_{j-1} / beta_j`` with
``beta_j = 1 + sum_{i<=j} d_i f_i^2 >= beta_{j-1} > 0``, so ``d`` stays positive by construction and
the reassembled ``P`` is SPD up to the rounding of the reassembly itself. On well-conditioned runs
the two agree to ~1e-13 relative after hundreds of updates (the test checks 1e-12).

Array conventions (those of ``regulator``): one draw is ``U (n, n)``, ``d (n,)``, ``z (n,)``; the same
code runs with extra trailing batch axes (``U (n, n, B)`` ...). Sums run left to right in a fixed order
(unrolled, or a rolled loop in ``covariance``), so a draw's result does not depend on the batch it is in.
Entries with ``z = 0`` and no coupling in ``U`` (the padding of ``regulator``) keep ``U`` zero off the diagonal
and ``d`` unchanged, so ``P`` keeps its identity block exactly.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["covariance", "factors_from_covariance", "factors_from_diagonal", "rls_update", "ud_update"]


def factors_from_diagonal(p0_diagonal):
    """``(U, d)`` of ``diag(p0_diagonal)``: the identity and the diagonal; ``p0_diagonal (n, ...)``."""
    n = p0_diagonal.shape[0]
    batch_ndim = p0_diagonal.ndim - 1
    U = jnp.broadcast_to(jnp.eye(n).reshape((n, n) + (1,) * batch_ndim), (n, n) + p0_diagonal.shape[1:])
    return U, jnp.asarray(p0_diagonal, dtype=jnp.float64)


def factors_from_covariance(P0):
    """``(U, d)`` with ``P0 = U diag(d) U'`` for one SPD ``P0 (n, n)``, in numpy on the host.

    The U-D analogue of Cholesky, eliminating from the last column backwards. Raises on a
    non-positive pivot: ``P0`` is not positive definite.
    """
    P0 = np.asarray(P0, dtype=np.float64)
    n = P0.shape[0]
    U, d = np.eye(n), np.zeros(n)
    for j in range(n - 1, -1, -1):
        d[j] = P0[j, j] - np.sum(d[j + 1 :] * U[j, j + 1 :] ** 2)
        if not d[j] > 0.0:
            raise ValueError(f"P0 is not positive definite (pivot {j} is {d[j]})")
        for i in range(j):
            U[i, j] = (P0[i, j] - np.sum(d[j + 1 :] * U[i, j + 1 :] * U[j, j + 1 :])) / d[j]
    return U, d


def covariance(U, d):
    """``P = U diag(d) U'``, entry by entry; ``P_ij`` sums ``U_ik d_k U_jk`` over ``k >= max(i, j)`` in order.

    A rolled loop over ``k`` (each pass one outer product ``(U_:k d_k) U_:k'``, added where ``k`` is past the entry's
    first term), not an unrolled chain of about ``n^3 / 3`` products: the same products and additions in the same
    order, and a much smaller program to compile.
    """
    n = d.shape[0]
    first = np.maximum.outer(np.arange(n), np.arange(n)).reshape((n, n) + (1,) * (d.ndim - 1))

    def add(k, acc):
        u = lax.dynamic_index_in_dim(U, k, 1, keepdims=False)
        term = (u * lax.dynamic_index_in_dim(d, k, 0, keepdims=False)[None])[:, None] * u[None, :]
        return jnp.where(first == k, term, jnp.where(first < k, acc + term, acc))

    return lax.fori_loop(0, n, add, jnp.zeros(U.shape, U.dtype))


def ud_update(U, d, z):
    """Bierman's update of the factors by (18) with regressor ``z``; returns ``(gain, U_k, d_k)``.

    ``gain = P_{k-1} z / (1 + z' P_{k-1} z) = P_k z``, the vector (17) multiplies by ``eta_k``.
    """
    n = d.shape[0]
    f = []  # f = U' z; U is upper triangular, so f_j needs rows i <= j only
    for j in range(n):
        acc = U[0, j] * z[0]
        for i in range(1, j + 1):
            acc = acc + U[i, j] * z[i]
        f.append(acc)
    v = [d[j] * f[j] for j in range(n)]
    U_new = [[U[i, j] for j in range(n)] for i in range(n)]
    d_new = [None] * n
    b = [None] * n  # accumulates P_{k-1} z
    alpha = jnp.ones_like(d[0])  # 1 + z' P z over the first j entries; the 1 is the unit weight
    for j in range(n):
        beta = alpha
        alpha = beta + f[j] * v[j]
        d_new[j] = d[j] * (beta / alpha)
        lam = -f[j] / beta
        for i in range(j):
            U_new[i][j] = U[i, j] + b[i] * lam
            b[i] = b[i] + U[i, j] * v[j]
        b[j] = v[j]
    gain = jnp.stack([b_i / alpha for b_i in b])
    return gain, jnp.stack([jnp.stack(row) for row in U_new]), jnp.stack(d_new)


def rls_update(theta, U, d, zeta_prev, eta):
    """``regulator.rls_update`` on factors: ``(theta_hat_{k-1} + P_k zeta eta, U_k, d_k)``, (17) before L and (18)."""
    gain, U, d = ud_update(U, d, zeta_prev)
    return theta + gain * eta, U, d
