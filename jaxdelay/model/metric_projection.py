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
Goldfarb and Idnani (1983) on it: add the most violated constraint (slack divided by its metric norm
``sqrt(Q_ii)``), take the full or partial step that keeps the multipliers non-negative, drop a
constraint when a partial step zeroes its multiplier. Every iteration solves the working-set system
``Q_WW`` afresh, for the minimiser on the working set and the step's rate together, by Gauss-Jordan
elimination on the working set's pivots only (``solve_working_set``: ``Q_WW`` is SPD on a linearly
independent working set, so no pivoting is needed; from ``BLOCKS_FROM`` constraints on, each draw's working
set is gathered into the leading rows and columns, and the batch eliminates on the smallest of a few block
sizes that holds its largest working set). The only linearly dependent working set possible here is "the
sum and every psi bound", and it is detected from the working-set pattern instead of a numerical rank test,
which ill-conditioned P would make unreliable. A draw's result is the minimiser on its final working set
recomputed in one exact solve ("polish"), with the bounds in the working set set exactly to their values, so
the primal equality constraints hold to the last bit.

Warm start (issue 17). In the closed loop the active set rarely changes from one step to the next
(measured on the benchmark study, numpy reference: the same set on 98 % of consecutive steps at p = 10,
95 % at p = 20), so ``project_metric`` takes and returns the working set, which the regulator carries in
its state. The minimiser on the previous set is computed first; if its multipliers are non-negative it
is a dual-feasible start for the Goldfarb-Idnani steps (constraints with negative multipliers are dropped
until they are), and when nothing is violated there it is the projection: one elimination, no step.
Measured on 64 draws of the benchmark study at p = 10 (300 steps): 1.7 iterations per projection of the
batch against 5.9 from an empty set. A guess that fails is first widened, up to ``WIDEN_ROUNDS`` times, by
every constraint its minimiser violates, as its negative multipliers are dropped (a primal-dual active-set
step, Hintermueller, Ito and Kunisch 2002), before the Goldfarb-Idnani steps add one constraint at a time: on
the benchmark study at p = 20 (256 draws x 500 steps) a search group's loop ran 1.9 iterations instead of 4.0.
Widening changes how the final working set is found, not which one where the projection is well posed, and a
draw's result is the minimiser recomputed on that set, so it does not move by a bit (metric sweeps of the
benchmark study at p = 3, 10 and 20, covariance and U-D forms: every column bitwise the same;
``tests/test_metric_projection.py`` checks it on random cases). Where P has lost definiteness in a diverging
draw, the two searches can end on different sets.

Only the draws that need it (issue 17). A batch's loop runs until its slowest draw has finished, and on a
block of 64 draws that was every step's cost; but few draws are outside K at a step, and fewer still need more
than the warm-start check (benchmark study, 256 draws x 500 steps: at p = 10 a median of 9 of a block's 64
draws outside K and 0.7 not settled by the check, at p = 20 11.2 and 2.6). ``project_metric`` therefore
gathers the draws outside K into groups of 16 lanes for the check and the draws it leaves into groups of 4 for
the Goldfarb-Idnani steps (``GROUPS``; 8 when this was measured). Measured (``benchmarks/metric_projection.py
--closed-loop``, same run, CPU time): metric / paper per draw-step 13.1x -> 6.7x at p = 10, 36.6x -> 13.5x at
p = 20 against solving all 64 lanes (later runs: 6.9x -> 5.9x and 17.8x -> 14.4x with ``solve_working_set``;
6.7-6.8x -> 3.7-5.0x and 16.0-16.5x -> 12.6-13.8x with the Goldfarb-Idnani steps starting from the check's
result and the lane moves marked in bounds; and 5.3-5.7x -> 4.0-4.8x, 11.1-14.9x -> 9.7x with groups of 4 for
those steps; benchmarks/metric_projection.md). A draw's arithmetic is the same whichever group it lands in,
but not the same as in a 64-lane loop: results moved in the last bits against the 64-lane solve (outcomes and
settling steps unchanged on 1024 draws at p = 3 and 10).

Chosen over dual coordinate descent (Hildreth's method, whose sweeps cost only ``m^2`` each) because
its accuracy does not depend on the conditioning of P. Measured by ``benchmarks/metric_projection.py``
(table in ``benchmarks/metric_projection.md``) on 2000 random infeasible cases per p, half with
cond(P) up to 1e8 and half RLS covariances, against brute-force enumeration; error in the ``P^-1``
norm relative to the projection distance; microseconds per projection batch-last, B = 2000:

    p    active-set 2n steps            dual-CD 300 sweeps       dual-CD 3000 sweeps
    2    max err 2e-10, 0 wrong, 2 us   166 wrong (>1e-6), 7 us   68 wrong, 63 us
    5    max err 2e-10, 0 wrong, 15 us  243 wrong, 10 us          115 wrong, 99 us
    10   max err 4e-11, 0 wrong, 64 us  339 wrong, 37 us          153 wrong, 656 us

(those timings are of the cold start and the unrolled elimination before issue 17; with the Gauss-Jordan solve
of ``solve_working_set`` the max errors are 2e-10, 1e-10 and 7e-11, still 0 wrong.) Recomputing ``Q_WW^-1`` by
rank-one updates instead of a fresh elimination per step was as accurate but slower batch-last (173 vs
76 us at p = 10): it carries an ``(m, m, B)`` matrix through the loop.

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

from functools import partial
from typing import NamedTuple

import jax.numpy as jnp
from jax import lax

from jaxdelay.model.regulator import ordered_sum

__all__ = [
    "BLOCKS_FROM",
    "GROUPS",
    "STEPS_PER_ENTRY",
    "VIOLATION_RTOL",
    "Constraints",
    "apply_A",
    "constraints",
    "feasible",
    "matvec",
    "next_guess",
    "no_working_set",
    "polish",
    "project_metric",
    "solve_metric_projection",
    "solve_working_set",
]

# Steps needed on the benchmark's cases (benchmarks/metric_projection.py): at most 8 of 10 at n = 5,
# 12 of 16 at n = 8, 19 of 26 at n = 13. Every step adds or drops one constraint.
STEPS_PER_ENTRY = 2
# A constraint counts as violated only past this relative slack: below it the violation is rounding
# in ``x`` itself, and adding such a constraint would only make the working set degenerate.
VIOLATION_RTOL = 1e-13
#: At most this many times a draw's working-set guess grows by every constraint its minimiser violates before the
#: Goldfarb-Idnani steps take over (``_search``). Counted on the benchmark study at p = 20 (256 draws x 500 steps):
#: a search group's loop ran 4.0 iterations on average with none, 3.0 with one, 2.3 with two, 1.9 with four or eight.
WIDEN_ROUNDS = 4


def matvec(M, v):
    """``M v`` over the leading axes of ``M (r, k, ...)`` and ``v (k, ...)``, summed left to right.

    A rolled loop over the ``k`` columns, not ``ordered_sum``'s unrolled chain: the same additions in the same
    order (the final |x| of 1024 closed-loop draws at p = 10 and 20 came out bitwise that of the chain), and the
    kernel, which forms seven of these per Goldfarb-Idnani iteration, compiles in about 1.3 s less at p = 10.
    """

    def add_column(j, acc):
        column = lax.dynamic_index_in_dim(M, j, 1, keepdims=False)
        return acc + column * lax.dynamic_index_in_dim(v, j, 0, keepdims=False)[None]

    return lax.fori_loop(1, v.shape[0], add_column, M[:, 0] * v[0][None])


def _eye(m, batch_ndim):
    return jnp.eye(m).reshape((m, m) + (1,) * batch_ndim)


def _one_hot(index, m, batch_ndim):
    return (jnp.arange(m).reshape((m,) + (1,) * batch_ndim) == index[None]).astype(jnp.float64)


#: From this many constraints (``m = n + 1``, ``p >= 13``) on, ``solve_working_set`` gathers each draw's working set
#: into a small block; below, it eliminates the identity-padded matrix. Measured on the benchmark study (CPU time,
#: rounds alternating with the padded elimination; ``benchmarks/metric_projection.md``): at p = 5 and 10 the blocks
#: ran the metric sweep no faster beyond noise, while its kernel compiled about 1.6 s longer; at p = 20 the sweep was
#: 1.3-1.5x as fast, at p = 50 2.1x, compiling about 2-3 s and 9 s longer (at p = 20 that is the ``lax.switch`` over
#: block sizes: with two sizes it compiled as long as with three, with one as long as the padded elimination).
BLOCKS_FROM = 17


def solve_working_set(Q, working, b):
    """``Q_WW^-1 b`` for ``b`` zero outside W: Gauss-Jordan elimination on ``[Q_WW | b]``, pivoting only on the
    constraints in W.

    ``Q_WW`` is SPD on a linearly independent working set, so the pivots are positive and no row exchange is
    needed. ``b`` is ``(m, ...)`` or, for several right-hand sides eliminated together, ``(m, r, ...)``. Each pivot
    is a rank-one update of the augmented matrix, and a row with no part in a draw's W is one of the identity with a
    zero right-hand side, so eliminating it changes nothing there, to the bit: a draw's result does not depend on
    the other draws, and it is the same arithmetic, in the same order, whichever of the two layouts solves it.

    * ``m < BLOCKS_FROM``: ``Q_WW`` padded with identity rows and columns to ``m x m``, eliminated on the pivots
      some draw of the batch has in W, in increasing order (``m (m + r)`` multiply-adds per pivot).
    * ``m >= BLOCKS_FROM``: each draw's constraints in W are gathered, in order, into the first ``w`` rows and
      columns (``_stable_partition`` per draw), so the batch eliminates ``max w`` pivots, not as many as the union
      of its working sets, on the leading ``s x s`` block only, ``s`` the smallest of ``_block_sizes(m)`` that
      holds ``max w`` (``lax.switch``; ``s (s + r)`` multiply-adds per pivot).
    """
    several = b.ndim == Q.ndim
    b = b if several else b[:, None]
    if Q.shape[0] < BLOCKS_FROM:
        A = jnp.concatenate([_padded(Q, working), b], axis=1)
        _, pivots, count = _stable_partition(jnp.any(working, axis=tuple(range(1, working.ndim))))
        x = _gauss_jordan(A, pivots, count)[:, Q.shape[0] :]
    else:
        x = _solve_on_blocks(Q, working, b)
    return x if several else x[:, 0]


def _solve_on_blocks(Q, working, b):
    """``solve_working_set`` from ``BLOCKS_FROM`` on, for ``b (m, r, ...)``: each draw's W gathered into the leading
    rows and columns, eliminated on the smallest block of ``_block_sizes`` that holds the batch's largest W."""
    batch_ndim = Q.ndim - 2
    place, order, w = _stable_partition(working)
    w_max = jnp.max(w)

    def on_block(s):
        rows = order[:s]
        own = jnp.arange(s).reshape((s,) + (1,) * batch_ndim) < w[None]
        A = jnp.concatenate([_padded(_gather(_gather(Q, rows, 0), rows, 1), own), _gather(b, rows, 0)], axis=1)
        x = _gauss_jordan(A, jnp.arange(s), w_max)[:, s:]
        # Constraint i's value sits at row place[i] of the block if i is in W; every other one is zero.
        return jnp.where(working[:, None], _gather(x, jnp.minimum(place, s - 1), 0), 0.0)

    sizes = _block_sizes(Q.shape[0])
    return lax.switch(jnp.searchsorted(jnp.asarray(sizes), w_max), [partial(on_block, s) for s in sizes])


def _block_sizes(m):
    """The block sizes ``solve_working_set`` chooses from: the powers of two from 8 up to three quarters of ``m``
    (a pivot on a block costs about ``s^2``), and ``m``.

    Each size is a copy of the elimination in the compiled program, so there are few. Measured on the benchmark
    study at p = 20 (m = 24; 1024 draws x 500 steps, CPU time, two rounds each): the metric sweep took 1.36-1.51 s
    with these sizes, 1.28-1.57 s with 4 as well, 1.67-1.93 s with 12 and 24 only and 2.12-2.17 s with 16 and 24.
    There the largest working set of a 16-lane check group is 10 or 11 on 87 % of its eliminations, that of a
    4-lane Goldfarb-Idnani group at most 8 on 71 % (at most 4 on 20 %).
    """
    return tuple(2**k for k in range(3, m.bit_length()) if 4 * 2**k <= 3 * m) + (m,)


def _padded(Q, working):
    """``Q_WW`` with identity rows and columns outside W (``working``, per draw), so the solve has a static size."""
    w = working.astype(Q.dtype)
    return Q * w[:, None] * w[None] + _eye(Q.shape[0], Q.ndim - 2) * (1.0 - w)[None]


def _gather(x, rows, axis):
    """``x`` at ``rows`` along ``axis`` (0 or 1), per draw: ``rows (k, *batch)``, ``x (a, b, ..., *batch)``."""
    middle = x.ndim - rows.ndim
    shape = (1,) * axis + rows.shape[:1] + (1,) * (middle - axis) + rows.shape[1:]
    index = jnp.broadcast_to(rows.reshape(shape), x.shape[:axis] + rows.shape[:1] + x.shape[axis + 1 :])
    return jnp.take_along_axis(x, index, axis=axis, mode="promise_in_bounds")


def _gauss_jordan(A, pivots, count):
    """Gauss-Jordan elimination of ``A = [M | b]`` on the rows ``pivots[:count]``, in order, without row exchange.

    A rolled loop (a small compile whatever the size). A ``lax.cond`` per possible pivot instead cost a copy of the
    whole augmented matrix for every pivot taken (the conditional's result buffer)."""
    rows = jnp.arange(A.shape[0]).reshape((A.shape[0],) + (1,) * (A.ndim - 2))

    def pivot(j, A):
        k = pivots[j]
        row = lax.dynamic_index_in_dim(A, k, 0, keepdims=False)
        row = row / lax.dynamic_index_in_dim(row, k, 0, keepdims=False)[None]
        column = jnp.where(rows == k, 0.0, lax.dynamic_index_in_dim(A, k, 1, keepdims=False))
        return lax.dynamic_update_index_in_dim(A - column[:, None] * row[None], row, k, 0)

    return lax.fori_loop(0, count, pivot, A)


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
    c = _bounds(phi_min, gamma_min, n, batch_shape)
    enabled = jnp.concatenate([jnp.ones((1,) + batch_shape, bool), mask[1:] > 0, jnp.ones((1,) + batch_shape, bool)])
    return Constraints(Q, c, enabled, sum_row)


def _bounds(phi_min, gamma_min, n, batch_shape):
    """``c`` of ``A th >= c``: ``phi_min``, a zero per psi bound, ``gamma_min``."""
    return jnp.concatenate(
        [
            jnp.broadcast_to(phi_min, batch_shape)[None],
            jnp.zeros((n - 1,) + batch_shape),
            jnp.broadcast_to(gamma_min, batch_shape)[None],
        ]
    )


def apply_A(x, cons):
    """``A x``: the components themselves, then ``s' x``."""
    return jnp.concatenate([x, ordered_sum(cons.sum_row * x)[None]])


def polish(theta, cons, working, mask):
    """The minimiser with exactly the constraints in ``working`` held as equalities; ``(th, lambda)``.

    ``Q_WW lambda_W = c_W - A_W t`` and ``th = t + P A' lambda``; the bounds in W are then set to
    their values so they hold exactly, and the padding to exactly zero.
    """
    x, lam = _on_working_set(theta, cons, working)
    return _snap(x, cons.c, working, mask), lam


def _on_working_set(theta, cons, working):
    """The minimiser with the constraints in ``working`` as equalities, and its multipliers."""
    lam = solve_working_set(cons.Q, working, _rhs(theta, cons, working))
    return _minimiser(theta, cons, lam), lam


def _minimiser(theta, cons, lam):
    """``th = t + P A' lambda`` (the first ``n`` rows of ``Q`` are ``P A'``)."""
    return theta + matvec(cons.Q[: theta.shape[0]], lam)


def _rhs(theta, cons, working):
    return working.astype(theta.dtype) * (cons.c - apply_A(theta, cons))


def _snap(x, c, working, mask):
    """``x`` with the bounds in W set exactly to their values ``c`` and the padding to exactly zero."""
    n = x.shape[0]
    return jnp.where(mask > 0, jnp.where(working[:n], c[:n], x), 0.0)


def _violated(x, cons, working):
    slack = apply_A(x, cons) - cons.c
    return cons.enabled & ~working & (slack < -VIOLATION_RTOL * (jnp.abs(cons.c) + apply_A(jnp.abs(x), cons)))


def _metric_norms(cons):
    """Each constraint normal's length in the metric, ``sqrt(Q_ii)`` (1 for a disabled one)."""
    q_diag = jnp.stack([cons.Q[i, i] for i in range(cons.c.shape[0])])
    return jnp.sqrt(jnp.where(cons.enabled, q_diag, 1.0))


def _pick(x, cons, norms, working, current, active):
    """The constraint a Goldfarb-Idnani step adds: the one being added, else the most violated at ``x``
    (slack over its metric norm, ``norms``), else none (zero) on the lanes ``active``."""
    m = cons.c.shape[0]
    violated = _violated(x, cons, working) & active[None]
    slack = apply_A(x, cons) - cons.c
    score = jnp.where(violated, slack / norms, jnp.inf)
    picked = _one_hot(jnp.argmin(score, axis=0), m, x.ndim - 1) * jnp.any(violated, axis=0)[None]
    return jnp.where((ordered_sum(current) > 0.0)[None], current, picked)


def _move(x, u, working, current, q_current, r, cons, running):
    """One Goldfarb-Idnani step on the lanes ``running`` toward adding ``current``, given ``q_current = Q e_p``
    and its multipliers' rate ``r = Q_WW^-1 Q e_p``: a full step adds it, a partial one drops the constraint that
    blocks."""
    n = x.shape[0]
    m = n + 1
    inf = jnp.inf
    slack = apply_A(x, cons) - cons.c
    z = q_current[:n] - matvec(cons.Q[:n], r)  # H n_p: the primal direction (the first n rows of Q are P A')
    curvature = ordered_sum(current * apply_A(z, cons))  # n_p' H n_p, the Schur complement of Q_WW
    slack_p = ordered_sum(current * slack)
    with_p = working | (current > 0.0)
    full_possible = ~_dependent(with_p, cons) & (curvature > 0.0)
    t_full = jnp.where(full_possible, -slack_p / jnp.where(full_possible, curvature, 1.0), inf)
    blocking = working & (r > 0.0)
    ratios = jnp.where(blocking, u / jnp.where(blocking, r, 1.0), inf)
    t_partial = jnp.min(ratios, axis=0)
    dropped = _one_hot(jnp.argmin(ratios, axis=0), m, x.ndim - 1)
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


def _dependent(working, cons):
    """Whether ``working`` is the one linearly dependent set possible: the sum and every enabled psi bound."""
    n = cons.sum_row.shape[0]
    return working[n] & jnp.all(working[1:n] | ~cons.enabled[1:n], axis=0)


def next_guess(working, lam, violated, cons, widen):
    """The next working-set guess when the minimiser on ``working`` (multipliers ``lam``, violating ``violated``)
    is not the projection: the constraints with a negative multiplier dropped and, on the lanes ``widen``, every
    violated one added (a primal-dual active-set step), unless that makes the set dependent.

    ``working``, ``violated`` ``(m, ...)`` bool (``violated`` outside ``working``, as ``_violated`` gives it),
    ``lam`` ``(m, ...)``, ``cons`` the draw's ``Constraints``, ``widen`` ``(...)`` bool; returns the guess
    ``(m, ...)`` and on which lanes it added constraints ``(...)``. The guess differs from ``working`` exactly where
    it dropped or added one.
    """
    kept = working & ~(lam < 0.0)
    widened = kept | violated
    widen = widen & jnp.any(violated, axis=0) & ~_dependent(widened, cons)
    return jnp.where(widen[None], widened, kept), widen


class _WarmStart(NamedTuple):
    """The warm-start check of a working-set guess for one draw (``_warm_start``)."""

    x: object  # (n, ...): the minimiser with the constraints in ``working`` as equalities
    lam: object  # (m, ...): its multipliers
    working: object  # (m, ...) bool: the guess, on the enabled constraints of a draw outside K
    outside: object  # (...) bool: theta violates a constraint past rounding
    holds: object  # (...) bool: x is the projection (the guess is dual feasible and x violates nothing)


def _warm_start(theta, cons, working):
    """The warm-start check of the guess ``working``: one elimination, the minimiser on the guess.

    ``theta`` that violates nothing past rounding is its own projection, whatever the guess: its guess is
    emptied (``outside`` False). The guessed constraints with a negative multiplier make the guess not dual
    feasible until they are dropped (``_search``). ``project_metric`` runs this on its own first and hands what
    it leaves to ``_search``; ``solve_metric_projection`` runs both, so a draw's result is the same arithmetic
    whichever settles it.
    """
    outside = jnp.any(_violated(theta, cons, jnp.zeros_like(working)), axis=0)
    working = working & cons.enabled & outside[None]
    x, lam = _on_working_set(theta, cons, working)
    negative = working & (lam < 0.0)
    holds = outside & ~jnp.any(negative, axis=0) & ~jnp.any(_violated(x, cons, working), axis=0)
    return _WarmStart(x, lam, working, outside, holds)


class _Search(NamedTuple):
    """The loop state of ``_search``; every field per draw."""

    x: object  # (n, ...): the Goldfarb-Idnani iterate
    u: object  # (m, ...): its multipliers
    working: object  # (m, ...) bool
    current: object  # (m, ...): one-hot, the constraint being added (0: none)
    warm: object  # (...) bool: still checking a guess (the warm start's, what is left of it, or it widened)
    rounds: object  # (...) int: the guesses widened so far (at most ``WIDEN_ROUNDS``)
    done: object  # (...) bool
    th: object  # (n, ...): the result of a finished draw
    lam: object  # (m, ...): its multipliers


def solve_metric_projection(theta, P, phi_min, gamma_min, mask, *, working=None, max_steps=None):
    """The projection with its certificate: ``(th, lambda, working, converged)``.

    ``lambda`` (shape ``(n + 1, ...)``, the last entry the sum constraint's) satisfies
    ``th = theta + P A' lambda`` with ``lambda >= 0`` zero outside the working set; ``converged`` is
    False only if ``max_steps`` (default ``2 n``) Goldfarb-Idnani steps ran out with a constraint still
    violated. ``working`` (default empty) is a guess of the active set, for example the previous step's
    in the closed loop: the minimiser on it is computed first and, when its multipliers are non-negative,
    it is the starting point of the Goldfarb-Idnani steps (dual feasible, as that method needs); the
    constraints with negative multipliers are dropped until they are. A right guess costs one
    elimination and no step. The guess changes the result only by rounding. No skip for feasible
    ``theta`` here; see ``project_metric``.
    """
    cons = constraints(P, phi_min, gamma_min, mask)
    working = no_working_set(theta) if working is None else working
    return _search(theta, cons, mask, _warm_start(theta, cons, working), max_steps)


def _search(theta, cons, mask, warm, max_steps):
    """The Goldfarb-Idnani steps from the warm-start check ``warm``, its guess widened first (``next_guess``);
    returns what ``solve_metric_projection`` does."""
    n = theta.shape[0]
    m = n + 1
    max_steps = STEPS_PER_ENTRY * n if max_steps is None else max_steps
    guess, widened = next_guess(
        warm.working, warm.lam, _violated(warm.x, cons, warm.working), cons, warm.outside & (WIDEN_ROUNDS > 0)
    )
    again = jnp.any(guess != warm.working, axis=0)  # keep checking the new guess
    enter = warm.outside & ~again  # the guess is dual feasible: the Goldfarb-Idnani steps start from it
    zeros = jnp.zeros_like(cons.c)
    search = _Search(
        x=jnp.where(enter[None], warm.x, theta),
        u=jnp.where(enter[None], warm.lam, zeros),
        working=jnp.where(again[None], guess, warm.working),
        current=zeros,
        warm=again,
        rounds=widened.astype(jnp.int32),
        done=~warm.outside | warm.holds,
        th=jnp.where(warm.holds[None], warm.x, theta),
        lam=jnp.where(warm.holds[None], warm.lam, zeros),
    )

    norms = _metric_norms(cons)  # loop-invariant: formed once, not per iteration (m slices of Q each)

    def iteration(s):
        stepping = ~s.warm & ~s.done
        current = _pick(s.x, cons, norms, s.working, s.current, stepping)
        # One elimination on the working set, with two right-hand sides, gives both the minimiser on it (the
        # warm-start check of what is left of a guess, and the result of a draw that has finished) and the
        # step's rate r.
        q_current = matvec(cons.Q, current)
        rate_rhs = s.working.astype(theta.dtype) * q_current
        both = solve_working_set(cons.Q, s.working, jnp.stack([_rhs(theta, cons, s.working), rate_rhs], axis=1))
        lam, r = both[:, 0], both[:, 1]
        x_w = _minimiser(theta, cons, lam)
        # Nothing to add at the iterate: it is the minimiser on the working set, which is the projection; its
        # result is that minimiser recomputed in one exact solve (polished), not the iterate.
        finished = stepping & (ordered_sum(current) == 0.0)
        x, u, working, current = _move(s.x, s.u, s.working, current, q_current, r, cons, stepping & ~finished)
        violated = _violated(x_w, cons, s.working)
        guess, widened = next_guess(s.working, lam, violated, cons, s.warm & (s.rounds < WIDEN_ROUNDS))
        again = s.warm & jnp.any(guess != s.working, axis=0)
        enter = s.warm & ~again  # the guess is dual feasible: the Goldfarb-Idnani steps start from it
        finished |= enter & ~jnp.any(violated, axis=0)
        x = jnp.where(enter[None], x_w, x)
        u = jnp.where(enter[None], lam, u)
        working = jnp.where(again[None], guess, working)
        th = jnp.where(finished[None], x_w, s.th)
        lam_out = jnp.where(finished[None], lam, s.lam)
        return _Search(x, u, working, current, again, s.rounds + widened, s.done | finished, th, lam_out)

    # Warm-start drops shrink the guess (at most m of them), at most WIDEN_ROUNDS widen it and each step adds or
    # drops one constraint; the loop stops once every draw of the batch has finished, and a finished draw's
    # iterations change nothing it returns, so its result does not depend on the batch.
    _, search = lax.while_loop(
        lambda state: (state[0] < max_steps + m + 1 + WIDEN_ROUNDS) & ~jnp.all(state[1].done),
        lambda state: (state[0] + 1, iteration(state[1])),
        (0, search),
    )
    th = jnp.where(search.done[None], search.th, search.x)
    lam = jnp.where(search.done[None], search.lam, search.u)
    return _snap(th, cons.c, search.working, mask), lam, search.working, search.done


def feasible(theta, phi_min, gamma_min, mask):
    """Whether ``theta`` is in K, tested exactly (the sum in the same order as ``apply_A``)."""
    psi_ok = jnp.all((theta[1:] >= 0.0) | (mask[1:] == 0.0), axis=0)
    return (theta[0] >= phi_min) & psi_ok & (ordered_sum(mask[1:] * theta[1:]) >= gamma_min)


def no_working_set(theta):
    """The empty working set for ``project_metric``'s ``working``: ``(n + 1, ...)`` bool, all False."""
    return jnp.zeros((theta.shape[0] + 1, *theta.shape[1:]), bool)


#: Lanes solved together in ``project_metric``: a batch's lanes that need a solve are gathered into groups of
#: this many and only those groups are solved (see there); the first number for the warm-start check, the
#: second for the Goldfarb-Idnani steps, which fewer lanes need (a median of 0.7 and 2.6 a block-step at p = 10
#: and 20: groups of 4 ran the p = 20 metric sweep about 1.4x as fast as groups of 8, with the same bits).
#: Multiples of the CPU's vector width (4 doubles with AVX2), so a lane's arithmetic is the same vector code
#: whichever group and place it lands in.
GROUPS = (16, 4)


def project_metric(theta, P, phi_min, gamma_min, mask, working=None, *, max_steps=None):
    """L of (17) as the ``P^-1``-metric projection onto K: ``(L[theta], whether L changed theta, working set)``.

    A drop-in for ``regulator.project`` that needs ``P = P_k`` of (18) as well, and takes and returns
    a working set: pass the one it returned at the previous step (``no_working_set`` at the first) and a
    step whose active constraints did not change costs one factorization (``solve_metric_projection``).
    ``theta`` in K is returned bitwise unchanged with the working set it was given.

    Batched, only the draws that need it are solved. In the closed loop few draws are outside K (measured on
    the benchmark study, ``benchmarks/metric_projection.py --closed-loop``: 14 % of draw-steps at p = 10, 16 %
    at p = 20; a median of 9 of a block's 64 draws, at most 25 and 31), and most of those keep the previous
    step's working set. So the draws outside K are gathered, in lane order, into groups of ``GROUPS[0]`` lanes
    for the warm-start check (one elimination: the minimiser on the previous working set, which is the
    projection when its multipliers are non-negative and it violates nothing), and the draws that check does
    not settle into groups of ``GROUPS[1]`` for the Goldfarb-Idnani steps, which start from the minimiser and
    multipliers the check computed (``solve_metric_projection`` is the two stages on one group); each group's
    loop runs until that group's slowest draw has finished, and a group's spare lanes hold draws the solve
    leaves at once. A single draw is solved or not by ``lax.cond``. Either way a draw's result does not depend
    on the others.
    """
    working = no_working_set(theta) if working is None else working
    inside = feasible(theta, phi_min, gamma_min, mask)

    def warm_check(theta, P, phi_min, gamma_min, mask, working):
        return _warm_start(theta, constraints(P, phi_min, gamma_min, mask), working)

    def search(theta, P, phi_min, gamma_min, mask, x, lam, working, outside):
        # The draws the check did not settle (holds is False on them): the steps start from what it computed.
        warm = _WarmStart(x, lam, working, outside, jnp.zeros_like(outside))
        th, _, found, _ = _search(theta, constraints(P, phi_min, gamma_min, mask), mask, warm, max_steps)
        return th, found

    if theta.ndim == 1:

        def solve():
            th, _, found, _ = solve_metric_projection(
                theta, P, phi_min, gamma_min, mask, working=working, max_steps=max_steps
            )
            return th, found

        projected, found = lax.cond(inside, lambda: (theta, working), solve)
    else:
        settings = (theta, P, phi_min, gamma_min, mask)
        unset = jnp.zeros_like(inside)
        lam = jnp.zeros(working.shape[:1] + theta.shape[1:])
        x, lam, found, outside, holds = _solve_lanes(
            ~inside, warm_check, (*settings, working), (theta, lam, working, unset, unset), GROUPS[0]
        )
        # The check's result, for the draws it settled.
        checked = _snap(x, _bounds(phi_min, gamma_min, theta.shape[0], inside.shape), found, mask)
        projected, found = _solve_lanes(
            ~inside & ~holds, search, (*settings, x, lam, found, outside), (checked, found), GROUPS[1]
        )
    projected = jnp.where(inside[None], theta, projected)
    return projected, jnp.any(projected != theta, axis=0), jnp.where(inside[None], working, found)


def _stable_partition(chosen):
    """The entries of the mask ``chosen`` that are set first, then the others, each in order, along its first axis
    (for each index of the others): ``(place, order, count)``, with ``place[i]`` entry i's position, ``order[j]``
    the entry at position j and ``count`` how many are set. By running counts and a comparison, not a sort (five
    times as costly here) or a scatter: a loop holding either is not compiled into one function (``_solve_lanes``)."""
    taken = jnp.cumsum(chosen.astype(jnp.int32), axis=0)
    count = taken[-1]
    index = jnp.arange(chosen.shape[0], dtype=jnp.int32).reshape((chosen.shape[0],) + (1,) * (chosen.ndim - 1))
    place = jnp.where(chosen, taken - 1, count[None] + index - taken)
    return place, jnp.argmax(place[None] == index[:, None], axis=1).astype(jnp.int32), count


def _solve_lanes(chosen, solve, operands, results, group):
    """``solve(*operands)`` on the lanes ``chosen`` (the last axis), ``group`` lanes at a time; ``results`` elsewhere.

    ``solve`` acts lane by lane on batch-last operands. The chosen lanes are taken in lane order, so the groups
    and each lane's place in its group are fixed by the batch alone; a group's spare lanes are unchosen lanes,
    solved and not written back.

    Gathers only, no scatter: XLA:CPU compiles a while loop that holds a scatter (or a sort) as a sequence of
    separately dispatched kernels instead of one function (its small-loop setting, ``jaxdelay._xla``, skips such a
    loop), and that was the whole scan over time of a metric kernel. Data movement either way: the same values land
    in the same lanes.
    """
    lanes = chosen.shape[-1]
    group = min(group, lanes)
    # Scalar settings (phi_min, gamma_min shared by the batch) become one value per lane, to be gathered.
    operands = [jnp.broadcast_to(op, (lanes,)) if jnp.ndim(op) == 0 else op for op in operands]
    # The chosen lanes first, then the others, each in lane order.
    place, order, count = _stable_partition(chosen)

    def one_group(g, results):
        index = lax.dynamic_slice_in_dim(order, g * group, group)
        # index is a slice of a permutation, so in bounds; said so, the gathers get no out-of-bounds handling
        # (benchmarks/metric_projection.md).
        solved = solve(*(op.at[..., index].get(mode="promise_in_bounds") for op in operands))
        # Lane i of the batch sits at place[i] - g * group of this group, if that is in [0, group): its result is
        # gathered from there.
        slot = place - g * group
        mine = chosen & (slot >= 0) & (slot < group)
        slot = jnp.clip(slot, 0, group - 1)
        return tuple(
            jnp.where(mine, s.at[..., slot].get(mode="promise_in_bounds"), r)
            for r, s in zip(results, solved, strict=True)
        )

    return lax.fori_loop(0, (count + group - 1) // group, one_group, results)
