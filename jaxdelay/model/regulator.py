"""The paper's regulator, one equation group per function.

Every function acts on one draw, and the same code acts on a whole batch laid out *batch-last*: a
vector of shape ``(n,)`` becomes ``(n, B)``, a matrix ``(n, n, B)``, a scalar ``(B,)``. The functions
therefore only index leading axes (``theta[0]``, ``P[:, None]``) and sum with ``ordered_sum`` / ``ordered_dot``, and
NumPy broadcasting (which aligns trailing axes) pairs each draw's scalars with its own vectors. In that
layout every arithmetic operation is one vector operation over the draws, which is what XLA:CPU
vectorizes well (see ``kernel``). Vectors are padded to a common
length ``n = p_max + 3`` so that draws with different delay bounds ``p`` share one compiled kernel:
``theta = [phi, psi_0 .. psi_{p_max+1}]`` and ``zeta = [x, u_k, u_{k-1} .. u_{k-p_max-1}]``, with the
entries past a draw's own ``p + 2`` masked to zero. Zero entries stay zero through every function here,
which is why a padded run equals the unpadded one.
"""

from __future__ import annotations

import functools
import operator

import jax
import jax.numpy as jnp

__all__ = [
    "betas",
    "control",
    "lyapunov",
    "materialize",
    "ordered_dot",
    "ordered_sum",
    "outer",
    "project",
    "regressor",
    "representable",
    "rls_update",
    "state_substitution",
    "true_theta",
]


def ordered_sum(v):
    """Sum over the first axis strictly left to right.

    ``jnp.sum`` lowers to an XLA reduce whose association depends on how XLA vectorizes it, and that
    depends on the batch size: one ulp of difference at step 3 grows to 1e-9 by step 100 in this closed
    loop. An unrolled chain of adds is evaluated the same way for every batch size, chunk and device,
    which is what makes a draw's result independent of how the sweep was cut up.
    """
    return functools.reduce(operator.add, [v[j] for j in range(v.shape[0])])


def ordered_dot(a, b):
    """``sum_j a[j] * b[j]`` over the first axis, left to right as ``ordered_sum``.

    ``b[j]`` broadcasts against ``a[j]``: ``ordered_dot(P, z)`` is ``sum_j P[j] z_j``, a vector. Each
    product is formed on its own, not as one array ``a * b`` that is then sliced: XLA fuses a product
    with one consumer into the chain of adds, while the sliced array, with n consumers, is written out
    to memory (measured: that alone was a large part of a step's time).
    """
    return functools.reduce(operator.add, [a[j] * b[j] for j in range(a.shape[0])])


def materialize(value):
    """``value``, computed once and stored (``jax.lax.optimization_barrier``), not recomputed by consumers.

    XLA sees ``ordered_dot`` as cheap elementwise arithmetic and fuses it into every consumer, recomputing
    it there: the ``(n, n)`` update that reads ``P zeta`` would recompute it for each of its n^2 entries
    (O(n^3) per step). Measured at p = 5: 3.3e6 draw-steps/s per device without, 6.5e6 with.
    """
    return jax.lax.optimization_barrier(value)


def outer(a, b):
    """``a b'`` for vectors of shape ``(n, ...)``: ``(n, n, ...)`` (``jnp.outer`` would flatten a batch)."""
    return a[:, None] * b[None]


def true_theta(phi, gamma1, gamma2, d, n):
    """The true parameter vector of (6)-(7), padded to length ``n`` (one draw; built on the host side).

    ``theta = [phi, psi_0 .. psi_{n-2}]`` with ``psi_d = gamma1``, ``psi_{d+1} = gamma2`` and every
    other ``psi`` zero. Entries that fall past the end (``d > n - 3``) are dropped: such a plant is not
    of the form (6) and the caller must not use the result (see ``representable``).
    """
    psi_index = jnp.arange(n - 1)
    psi = jnp.where(psi_index == d, gamma1, 0.0) + jnp.where(psi_index == d + 1, gamma2, 0.0)
    return jnp.concatenate([jnp.asarray(phi)[None], psi])


def representable(gamma2, d, p):
    """Whether the plant (5) has the form (6) for delay bound ``p``: every nonzero ``psi_i`` has ``i <= p + 1``."""
    return (d <= p) | ((d == p + 1) & (gamma2 == 0.0))


def regressor(x, u, zeta_prev, mask):
    """The signal vector of (6): ``zeta_k = [x_k, u_k, u_{k-1} .. u_{k-p-1}]`` from ``zeta_{k-1}``."""
    return mask * jnp.concatenate([jnp.stack([x, u]), zeta_prev[1:-1]])


def project(theta, phi_min, gamma_min, mask):
    """The operator L of (19), (21) and (22); returns ``(L[theta], whether L changed theta)``.

    (19) lifts ``phi_hat`` to ``phi_min``. If every ``psi_hat_j <= 0`` (22) sets all of them to
    ``gamma_min / (p + 2)`` (Remark 3: the delay is unknown, so the bound is spread evenly); otherwise
    (21) clips each negative one to zero. ``mask`` marks this draw's own ``p + 3`` entries.
    """
    phi = jnp.maximum(theta[0], phi_min)
    psi, psi_mask = theta[1:], mask[1:]
    all_non_positive = jnp.all((psi <= 0.0) | (psi_mask == 0.0), axis=0)
    spread = gamma_min / ordered_sum(psi_mask) * psi_mask
    psi = jnp.where(all_non_positive, spread, jnp.maximum(psi, 0.0))
    projected = jnp.concatenate([phi[None], psi])
    return projected, jnp.any(projected != theta, axis=0)


def betas(theta):
    """``beta_hat_0 .. beta_hat_{p+1}`` of (13), by the recurrence that inverts (12).

    (12) reads ``psi_{p+1} = phi beta_{p+1}``, ``psi_i = phi beta_i - beta_{i+1}`` and
    ``psi_0 = beta_0 - beta_1``; solved from the top down it needs no powers of ``phi`` (which
    overflow for small ``phi_min`` and long ``p``) and costs O(p). Padding (``psi = 0`` past the draw's
    ``p + 1``) gives ``beta = 0`` there, exactly.
    """
    phi, psi = theta[0], theta[1:]
    top = psi.shape[0] - 1
    beta = [None] * (top + 1)
    beta[top] = psi[top] / phi
    for i in range(top - 1, 0, -1):
        beta[i] = (psi[i] + beta[i + 1]) / phi
    beta[0] = psi[0] + beta[1]  # top >= 1: theta has p + 3 >= 3 entries
    return jnp.stack(beta)


def state_substitution(x, beta, zeta_prev):
    """``x_k + sum_{i=1}^{p+1} beta_i u_{k-i}``: eta_k of (8) with ``beta_hat_{k-1}``, eta_hat_k of (9) with
    ``beta_hat_k``.

    ``zeta_prev = zeta_{k-1} = [x_{k-1}, u_{k-1}, u_{k-2}, ...]`` holds ``u_{k-i}`` at index ``i``.
    """
    return x + ordered_dot(beta[1:], zeta_prev[1:-1])


def control(theta, beta, eta_hat):
    """The control law (15): ``u_k = -phi_hat_k eta_hat_k / beta_hat_{0,k}``."""
    return -theta[0] * eta_hat / beta[0]


def rls_update(theta, P, zeta_prev, eta):
    """Recursive least squares, (17) before L and (18): returns ``(theta_hat_{k-1} + P_k zeta eta, P_k)``.

    Uses ``P_k zeta = P_{k-1} zeta / (1 + zeta' P_{k-1} zeta)``, which follows from (18), so the gain
    costs a vector division instead of a second matrix-vector product. ``P_k`` stays exactly symmetric:
    the correction is an outer product of one vector with itself.
    """
    # P is symmetric, so (P zeta)_i = sum_j P_ji zeta_j = (sum_j P[j] zeta_j)_i: rows are leading slices.
    P_zeta = materialize(ordered_dot(P, zeta_prev))
    denominator = materialize(1.0 + ordered_dot(zeta_prev, P_zeta))
    # (P zeta)(P zeta)' / d as s s' with s = P zeta / sqrt(d): n divisions instead of n^2, and still
    # exactly symmetric (a divide per entry of P was a large part of a step's time).
    scaled = P_zeta / jnp.sqrt(denominator)
    P_next = P - outer(scaled, scaled)
    return theta + (P_zeta / denominator) * eta, P_next


def lyapunov(theta_true, theta_hat, P_inv):
    """The Lyapunov function (24): ``V_k = (theta - theta_hat_k)' P_k^-1 (theta - theta_hat_k)``."""
    error = theta_true - theta_hat
    return ordered_dot(error, ordered_dot(P_inv, error))  # P_inv is symmetric: its rows are its columns
