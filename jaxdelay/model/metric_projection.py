"""The projection L of (17) in the ``P_k^-1`` metric, so that (27) holds (issue 7).

The paper's L, (19), (21), (22), clips each component of ``theta_hat``. Clipping is the Euclidean
projection onto a box, so it satisfies (26), but Lemma 1 uses (27), the same inequality in the
``P_k^-1`` metric, and clipping does not give that: with a non-diagonal ``P_k`` the clipped point can be
farther from the true ``theta`` in that metric than the unprojected one, and V (24) can rise.
``project_metric`` instead returns

    argmin_th (th - t)' P^-1 (th - t)   over   K = {phi >= phi_min, psi_j >= 0, sum_j psi_j >= gamma_min},

the projection onto a closed convex set in the ``P^-1`` inner product. K contains the true ``theta``
under Assumptions 2 and 3 (``psi`` of (7) is ``gamma1, gamma2`` and zeros, and ``gamma1, gamma2 >= 0``
is what "psi_j >= 0" asks for), and a projection onto a convex set is non-expansive in its own
metric, which is (27) with ``theta`` in K; so V is non-increasing by (28)-(32).

Method. Written ``A th >= c`` (rows ``e_0``, ``e_1 .. e_{n-1}`` for the psi bounds, and ``s = [0, 1 .. 1]``
for the sum), the minimiser is ``th = t + P A' lambda`` with ``lambda >= 0`` solving the dual QP with
matrix ``Q = A P A'`` (P itself: no inverse). This module runs the dual active-set method of
Goldfarb and Idnani (1983) on it: start from ``t``, add the most violated constraint (slack divided by
its metric norm ``sqrt(Q_ii)``), take the full or partial step that keeps the multipliers
non-negative, drop a constraint when a partial step zeroes its multiplier. Every step solves the
working-set system ``Q_WW`` afresh by unrolled Gaussian elimination (``Q_WW`` is SPD on a linearly
independent working set, so no pivoting is needed; elimination without pivoting on an SPD matrix is
as stable as Cholesky). The only linearly dependent working set possible here is "the sum and every
psi bound", and it is detected from the working-set pattern instead of a numerical rank test, which
ill-conditioned P would make unreliable. After a fixed number of steps, the point is recomputed from
the final working set in one exact solve ("polish"), and the bounds in the working set are set
exactly to their values, so the primal equality constraints hold to the last bit.

Chosen over dual coordinate descent (Hildreth's method, whose sweeps cost only ``m^2`` each) because
its accuracy does not depend on the conditioning of P. Measured by ``benchmarks/metric_projection.py``
(table in ``benchmarks/metric_projection.md``) on 2000 random infeasible cases per p, half with
cond(P) up to 1e8 and half RLS covariances, against brute-force enumeration; error in the ``P^-1``
norm relative to the projection distance; microseconds per projection batch-last, B = 2000:

    p    active-set 2n steps            dual-CD 300 sweeps       dual-CD 3000 sweeps
    2    max err 2e-10, 0 wrong, 2 us   166 wrong (>1e-6), 7 us   68 wrong, 63 us
    5    max err 2e-10, 0 wrong, 15 us  243 wrong, 10 us          115 wrong, 99 us
    10   max err 4e-11, 0 wrong, 64 us  339 wrong, 37 us          153 wrong, 656 us

Recomputing ``Q_WW^-1`` by rank-one updates instead of a fresh elimination per step was as accurate
but slower batch-last (173 vs 76 us at p = 10): it carries an ``(m, m, B)`` matrix through the loop.

Array conventions (those of ``regulator``): every function acts on one draw, ``theta (n,)``,
``P (n, n)``, scalars ``()``, and runs unchanged with extra trailing batch axes, ``theta (n, B)``,
``P (n, n, B)``, ``phi_min (B,)``, ``mask (n, B)``. Only leading axes are indexed, sums are unrolled
left-to-right chains of ``+`` (fixed association; but XLA's CPU backend contracts ``a * b + c`` into
FMAs in vectorised loops and not in scalar code, so a draw can still differ in the last bits between
a single call and a batch lane: see ``tests/test_rls_factored.py::test_batch_layouts_agree``), no
LAPACK (it deadlocks OpenBLAS under two XLA CPU devices), and every loop has a fixed trip count except
the active-set loop, which stops once every draw of the batch has finished (a finished draw's steps are
exact no-ops, so its result does not depend on the batch).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import lax

from jaxdelay.model.regulator import ordered_sum

__all__ = [
    "STEPS_PER_ENTRY",
    "VIOLATION_RTOL",
    "Constraints",
    "apply_A",
    "constraints",
    "feasible",
    "matvec",
    "polish",
    "project_metric",
    "solve_metric_projection",
    "solve_spd",
    "working_set_matrix",
]

# Steps needed on the benchmark's cases (benchmarks/metric_projection.py): at most 8 of 10 at n = 5,
# 12 of 16 at n = 8, 19 of 26 at n = 13. Every step adds or drops one constraint.
STEPS_PER_ENTRY = 2
# A constraint counts as violated only past this relative slack: below it the violation is rounding
# in ``x`` itself, and adding such a constraint would only make the working set degenerate.
VIOLATION_RTOL = 1e-13


def matvec(M, v):
    """``M v`` over the leading axes of ``M (r, k, ...)`` and ``v (k, ...)``, summed in fixed order."""
    return ordered_sum(jnp.stack([M[:, j] * v[j][None] for j in range(v.shape[0])]))


def _eye(m, batch_ndim):
    return jnp.eye(m).reshape((m, m) + (1,) * batch_ndim)


def _one_hot(index, m, batch_ndim):
    return (jnp.arange(m).reshape((m,) + (1,) * batch_ndim) == index[None]).astype(jnp.float64)


def solve_spd(M, b):
    """``M^-1 b`` by Gaussian elimination without pivoting, unrolled over the static size.

    ``M`` is SPD (or has identity rows and columns outside an SPD block, which elimination leaves
    untouched exactly), so the pivots are positive and no row exchange is needed.
    """
    m = b.shape[0]
    for k in range(m - 1):
        factors = M[k + 1 :, k] / M[k, k][None]
        M = M.at[k + 1 :].add(-factors[:, None] * M[k][None])
        b = b.at[k + 1 :].add(-factors * b[k][None])
    x = [None] * m
    for i in range(m - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, m):
            acc = acc - M[i, j] * x[j]
        x[i] = acc / M[i, i]
    return jnp.stack(x)


class Constraints(NamedTuple):
    """``A th >= c`` for one draw, as the dual needs it; ``m = n + 1`` rows, the last one the sum."""

    Q: object  # (m, m, ...): A P A' with P restricted to the draw's own entries
    c: object  # (m, ...)
    enabled: object  # (m, ...) bool: the padding's psi bounds take no part
    sum_row: object  # (n, ...): s, the normal of the sum constraint


def constraints(P, phi_min, gamma_min, mask):
    """The data of the dual QP; ``A`` itself is never formed (``A x`` and ``A' v`` are cheap)."""
    n = mask.shape[0]
    batch_shape = mask.shape[1:]
    P_own = P * mask[:, None] * mask[None, :]
    sum_row = jnp.concatenate([jnp.zeros((1,) + batch_shape), mask[1:]])
    P_s = matvec(P_own, sum_row)
    s_P_s = ordered_sum(sum_row * P_s)
    Q = jnp.concatenate(
        [jnp.concatenate([P_own, P_s[:, None]], axis=1), jnp.concatenate([P_s, s_P_s[None]])[None]], axis=0
    )
    c = jnp.concatenate(
        [
            jnp.broadcast_to(phi_min, batch_shape)[None],
            jnp.zeros((n - 1,) + batch_shape),
            jnp.broadcast_to(gamma_min, batch_shape)[None],
        ]
    )
    enabled = jnp.concatenate([jnp.ones((1,) + batch_shape, bool), mask[1:] > 0, jnp.ones((1,) + batch_shape, bool)])
    return Constraints(Q, c, enabled, sum_row)


def apply_A(x, cons):
    """``A x``: the components themselves, then ``s' x``."""
    return jnp.concatenate([x, ordered_sum(cons.sum_row * x)[None]])


def working_set_matrix(Q, working):
    """``Q_WW`` with identity rows and columns outside W, so the unrolled solve has a static size."""
    w = working.astype(Q.dtype)
    return Q * w[:, None] * w[None] + _eye(Q.shape[0], Q.ndim - 2) * (1.0 - w)[None]


def polish(theta, cons, working, mask):
    """The minimiser with exactly the constraints in ``working`` held as equalities; ``(th, lambda)``.

    ``Q_WW lambda_W = c_W - A_W t`` and ``th = t + P A' lambda``; the bounds in W are then set to
    their values so they hold exactly, and the padding to exactly zero.
    """
    n = theta.shape[0]
    w = working.astype(theta.dtype)
    lam = solve_spd(working_set_matrix(cons.Q, working), w * (cons.c - apply_A(theta, cons)))
    x = theta + matvec(cons.Q[:n], lam)
    x = jnp.where(working[:n], cons.c[:n], x)
    return jnp.where(mask > 0, x, 0.0), lam


def _violation_tolerance(x, cons):
    return VIOLATION_RTOL * (jnp.abs(cons.c) + apply_A(jnp.abs(x), cons))


def _active_set_step(carry, cons, n):
    """One Goldfarb-Idnani step: a full step adds the current constraint, a partial one drops another."""
    x, u, working, current = carry
    m = n + 1
    batch_ndim = x.ndim - 1
    inf = jnp.inf
    slack = apply_A(x, cons) - cons.c
    has_current = ordered_sum(current) > 0.0
    violated = cons.enabled & ~working & (slack < -_violation_tolerance(x, cons))
    q_diag = jnp.stack([cons.Q[i, i] for i in range(m)])
    score = jnp.where(violated, slack / jnp.sqrt(jnp.where(cons.enabled, q_diag, 1.0)), inf)
    picked = _one_hot(jnp.argmin(score, axis=0), m, batch_ndim) * jnp.any(violated, axis=0)[None]
    current = jnp.where(has_current[None], current, picked)
    running = ordered_sum(current) > 0.0

    w = working.astype(x.dtype)
    q_p = matvec(cons.Q, current)  # Q e_p, exact: one non-zero term
    r = solve_spd(working_set_matrix(cons.Q, working), w * q_p)  # N* n_p: the multipliers' rate
    z = q_p[:n] - matvec(cons.Q[:n], r)  # H n_p: the primal direction
    curvature = ordered_sum(current * apply_A(z, cons))  # n_p' H n_p, the Schur complement of Q_WW
    slack_p = ordered_sum(current * slack)
    with_p = working | (current > 0.0)
    dependent = with_p[n] & jnp.all(with_p[1:n] | ~cons.enabled[1:n], axis=0)
    full_possible = ~dependent & (curvature > 0.0)
    t_full = jnp.where(full_possible, -slack_p / jnp.where(full_possible, curvature, 1.0), inf)
    blocking = working & (r > 0.0)
    ratios = jnp.where(blocking, u / jnp.where(blocking, r, 1.0), inf)
    t_partial = jnp.min(ratios, axis=0)
    dropped = _one_hot(jnp.argmin(ratios, axis=0), m, batch_ndim)
    step = jnp.minimum(t_full, t_partial)
    moving = running & jnp.isfinite(step)
    full = moving & (t_full <= t_partial)
    partial = moving & ~full

    x = jnp.where(moving[None], x + jnp.where(full_possible, step, 0.0)[None] * z, x)
    u = jnp.where(moving[None], u - step[None] * r + step[None] * current, u)
    u = jnp.where(partial[None] & (dropped > 0.0), 0.0, u)
    working = jnp.where(full[None], with_p, working & ~(partial[None] & (dropped > 0.0)))
    current = jnp.where(full[None], 0.0, current)
    return x, u, working, current


def solve_metric_projection(theta, P, phi_min, gamma_min, mask, *, max_steps=None):
    """The projection with its certificate: ``(th, lambda, working, converged)``.

    ``lambda`` (shape ``(n + 1, ...)``, the last entry the sum constraint's) satisfies
    ``th = theta + P A' lambda`` with ``lambda >= 0`` zero outside the working set; ``converged`` is
    False only if ``max_steps`` (default ``2 n``) ran out with a constraint still violated. No skip
    for feasible ``theta`` here; see ``project_metric``.
    """
    n = theta.shape[0]
    max_steps = STEPS_PER_ENTRY * n if max_steps is None else max_steps
    cons = constraints(P, phi_min, gamma_min, mask)
    carry = (theta, jnp.zeros_like(cons.c), jnp.zeros(cons.c.shape, bool), jnp.zeros_like(cons.c))

    def unfinished(carry):
        x, _, working, current = carry
        slack = apply_A(x, cons) - cons.c
        still_violated = cons.enabled & ~working & (slack < -_violation_tolerance(x, cons))
        return (ordered_sum(current) != 0.0) | jnp.any(still_violated, axis=0)

    # Most projections need one to three steps of the 2 n allowed; a step on a finished draw changes
    # nothing (no constraint picked, no move), so stopping once every draw of the batch has finished gives
    # each draw exactly the result of the fixed 2 n steps (issue 7: 10x faster in the closed loop at p = 12).
    _, (x, _, working, current) = lax.while_loop(
        lambda state: (state[0] < max_steps) & jnp.any(unfinished(state[1])),
        lambda state: (state[0] + 1, _active_set_step(state[1], cons, n)),
        (0, carry),
    )
    th, lam = polish(theta, cons, working, mask)
    converged = ~unfinished((x, None, working, current))
    return th, lam, working, converged


def feasible(theta, phi_min, gamma_min, mask):
    """Whether ``theta`` is in K, tested exactly (the sum in the same order as ``apply_A``)."""
    psi_ok = jnp.all((theta[1:] >= 0.0) | (mask[1:] == 0.0), axis=0)
    return (theta[0] >= phi_min) & psi_ok & (ordered_sum(mask[1:] * theta[1:]) >= gamma_min)


def project_metric(theta, P, phi_min, gamma_min, mask, *, max_steps=None):
    """L of (17) as the ``P^-1``-metric projection onto K; returns ``(L[theta], whether L changed theta)``.

    A drop-in for ``regulator.project`` that needs ``P = P_k`` of (18) as well. ``theta`` in K is
    returned bitwise unchanged; when the whole batch is in K (always, for a single draw) the solve
    is skipped by ``lax.cond``. Under ``jax.vmap`` the cond becomes a select and both sides run.
    """
    inside = feasible(theta, phi_min, gamma_min, mask)

    def solve():
        return solve_metric_projection(theta, P, phi_min, gamma_min, mask, max_steps=max_steps)[0]

    projected = lax.cond(jnp.all(inside), lambda: theta, solve)
    projected = jnp.where(inside[None], theta, projected)
    return projected, jnp.any(projected != theta, axis=0)
