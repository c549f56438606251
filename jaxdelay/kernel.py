"""The closed loop as a pure ``jax.lax.scan`` kernel: one step of plant and regulator, rolled out in time.

Data layout. ``step`` is written for one draw, and the same code runs a whole batch laid out
*batch-last*: every leaf gains a trailing draw axis (``x`` of shape ``(B,)``, ``P`` of ``(n, n, B)``;
see ``regulator``). ``batched`` cuts a batch-first pytree into blocks of ``BLOCK`` draws, moves each
block's draw axis to the end, runs the blocks one after another and moves the axis back. This is not
``jax.vmap``: under vmap the draw axis of the scan carry comes first, so the innermost, contiguous axis
of every array is an equation index of length ``n = p_max + 3`` (8 at p = 5) and XLA's loops run over a
handful of elements; batch-last, the innermost axis holds the draws and every operation of the step is
one long vector operation (``benchmarks/throughput.py`` measures the difference). The static quantities
are ``n``, the plant's input-history length and the horizon, all read from shapes, and ``Options``
(which projection L and which form of RLS (18)): each combination is its own compiled kernel.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdelay import regulator as reg
from jaxdelay import rls_factored
from jaxdelay.metric_projection import project_metric


class Options(NamedTuple):
    """The regulator's static choices (issue 7); they select code at trace time, so each is its own kernel.

    projection: ``"paper"`` is L of (19), (21), (22), which clips component by component (the Euclidean
        projection, so (26) holds, but not (27)); ``"metric"`` is the projection onto the same feasible set
        in the ``P_k^-1`` metric (``metric_projection``), for which (27) and so Lemma 1 hold.
    rls: ``"covariance"`` runs (18) as written; ``"ud"`` carries Bierman's factors ``P = U diag(d) U'``
        instead (``rls_factored``), equal in exact arithmetic and positive definite by construction.
    """

    projection: str = "paper"
    rls: str = "covariance"


def _project_paper(theta, P, params):
    del P  # the paper's L looks at theta only (and jit drops an unused P_k, as for rls="ud")
    return reg.project(theta, params.phi_min, params.gamma_min, params.mask)


def _project_metric(theta, P, params):
    return project_metric(theta, P, params.phi_min, params.gamma_min, params.mask)


#: ``Options.projection`` -> ``(theta, P_k, params) -> (L[theta], whether L changed theta)``.
PROJECTIONS = {"paper": _project_paper, "metric": _project_metric}


class RLSForm(NamedTuple):
    """One way to carry (18): its state from ``Start``, its update, and ``P_k`` from its state."""

    initial: object  # Start -> state
    update: object  # (theta_hat_{k-1}, state_{k-1}, zeta_{k-1}, eta_k) -> (theta_hat_{k-1} + P_k zeta eta, state_k)
    covariance: object  # state_k -> P_k


def _covariance_update(theta, P, zeta_prev, eta):
    return reg.rls_update(theta, P, zeta_prev, eta)  # looked up per call, so a patched regulator takes effect


def _ud_update(theta, factors, zeta_prev, eta):
    theta, U, d = rls_factored.rls_update(theta, *factors, zeta_prev, eta)
    return theta, (U, d)


#: ``Options.rls`` -> its ``RLSForm``. The U-D state is the pair ``(U, d)``; ``P_k`` is reassembled from it
#: only where something reads it (the metric projection; jit drops it otherwise).
RLS_FORMS = {
    "covariance": RLSForm(initial=lambda start: start.P0, update=_covariance_update, covariance=lambda P: P),
    "ud": RLSForm(initial=lambda start: start.factors0, update=_ud_update,
                  covariance=lambda factors: rls_factored.covariance(*factors)),
}


class DrawParams(NamedTuple):
    """One draw's plant and regulator settings (a pytree of arrays; add a leading axis for a batch)."""

    phi: jax.Array  # shape=(), float: plant (5)
    gamma1: jax.Array  # shape=(), float
    gamma2: jax.Array  # shape=(), float
    d: jax.Array  # shape=(), int: plant delay, may exceed p
    mask: jax.Array  # shape=(n,), float: 1 on this draw's p + 3 entries, 0 on the padding
    phi_min: jax.Array  # shape=(), float: L (19)
    gamma_min: jax.Array  # shape=(), float: L (22)
    k0: jax.Array  # shape=(), int: adaptation starts after step k0 (17)-(18)
    theta_true: jax.Array  # shape=(n,), float: (6)-(7), meaningful only where representable
    representable: jax.Array  # shape=(), bool: the plant has the form (6) for this p


class Start(NamedTuple):
    """A draw's initial conditions (a pytree of arrays; add a leading axis for a batch)."""

    x0: jax.Array  # shape=(): initial state
    P0: jax.Array  # shape=(n, n): initial covariance of (18), padded with an identity block
    P0_inv: jax.Array  # shape=(n, n): its inverse, for V (24); computed on the host, so the kernel calls no LAPACK
    theta0: jax.Array  # shape=(n,): initial estimate before L, padded with zeros
    factors0: tuple = ()  # (U0 (n, n), d0 (n,)) with P0 = U0 diag(d0) U0' for rls="ud"; () otherwise


class RegulatorState(NamedTuple):
    """What the regulator carries from step k-1 into step k."""

    theta_hat: jax.Array  # shape=(n,): theta_hat_{k-1}
    beta: jax.Array  # shape=(n-1,): beta_hat_{k-1}, from theta_hat_{k-1} by (13)
    P: object  # P_{k-1} of (18), shape (n, n); for rls="ud" its factors (U (n, n), d (n,))
    P_inv: jax.Array  # shape=(n, n): P_{k-1}^-1, accumulated for V (24) only
    zeta: jax.Array  # shape=(n,): zeta_{k-1} of (6)


class PlantState(NamedTuple):
    """The plant's own state: its input history is separate from zeta, so d > p runs."""

    x: jax.Array  # shape=(): x_k
    u_history: jax.Array  # shape=(d_max+2,): [u_{k-1}, u_{k-2}, ...]


class LoopState(NamedTuple):
    """The scan carry."""

    k: jax.Array  # shape=(), int: the step about to run
    regulator: RegulatorState
    plant: PlantState


class StepInfo(NamedTuple):
    """What one step emits (the scan's output, not its carry); every field is indexed by step k."""

    x: jax.Array  # shape=(): x_k
    u: jax.Array  # shape=(): u_k, the input applied at step k
    eta: jax.Array  # shape=(): eta_k of (8)
    eta_hat: jax.Array  # shape=(): eta_hat_k of (9)
    theta_hat: jax.Array  # shape=(n,): theta_hat_k after L
    V: jax.Array  # shape=(): V_k of (24); NaN where the plant is not representable
    projected: jax.Array  # shape=(), bool: L changed the RLS estimate at step k


def initial_state(params: DrawParams, start: Start, history_length: int, options: Options = Options()) -> LoopState:
    """The state before step 0: theta_hat_0 = L[theta0] (the initial estimate obeys L too, in P0's metric
    for projection="metric"), zero input history."""
    theta_hat, _ = PROJECTIONS[options.projection](start.theta0, start.P0, params)
    x0 = jnp.asarray(start.x0, dtype=start.theta0.dtype)
    regulator = RegulatorState(
        theta_hat=theta_hat,
        beta=reg.betas(theta_hat),
        P=RLS_FORMS[options.rls].initial(start),
        P_inv=start.P0_inv,
        zeta=jnp.zeros_like(start.theta0),
    )
    plant = PlantState(x=x0, u_history=jnp.zeros((history_length, *x0.shape), dtype=x0.dtype))
    # k is the same for every draw of a batch: one scalar, not one per draw.
    return LoopState(k=jnp.zeros((), dtype=jnp.int64), regulator=regulator, plant=plant)


def plant_step(params: DrawParams, plant: PlantState, u) -> PlantState:
    """The plant (5): ``x_{k+1} = phi x_k + gamma1 u_{k-d} + gamma2 u_{k-d-1}``."""
    history = jnp.concatenate([u[None], plant.u_history[:-1]])  # [u_k, u_{k-1}, ...]
    x_next = params.phi * plant.x + params.gamma1 * _at(history, params.d) + params.gamma2 * _at(history, params.d + 1)
    return PlantState(x=x_next, u_history=history)


def _at(history, index):
    """``history[index]`` with a per-draw index (a gather along the first axis, batch axes trailing)."""
    return jnp.take_along_axis(history, index[None], axis=0)[0]


def _once(value, one):
    """``value / one`` for ``one == 1`` known only at run time: exactly ``value``, computed once.

    XLA fuses a cheap-looking producer into each of its consumers and recomputes it there; the scan's
    metrics read V (24) in three places, and each recomputed its n^2 quadratic form. A division is not
    duplicated that way (``jax.lax.optimization_barrier``, as ``regulator.materialize`` uses, did not stop
    it here). Measured at p = 5, 256 draws: about 15 % more draw-steps per second.
    """
    return value / one


def regulator_step(params: DrawParams, state: RegulatorState, x, k, options: Options = Options()):
    """Steps 1-4 of the loop at step k: adapt (17)-(18) with eta (8), then beta (13), eta_hat (9) and u (15).

    Also returns V_k of (24) (NaN where the plant is not representable)."""
    eta = reg.state_substitution(x, state.beta, state.zeta)  # (8), with beta_hat_{k-1}
    rls = RLS_FORMS[options.rls]
    theta_rls, P_rls = rls.update(state.theta_hat, state.P, state.zeta, eta)
    # L of (17) acts after (18): the metric projection measures distance in P_k^-1, as (27) does.
    theta_projected, projected = PROJECTIONS[options.projection](theta_rls, rls.covariance(P_rls), params)
    adapt = k > params.k0  # (17)-(18): estimates are held for k <= k0
    theta_hat = jnp.where(adapt, theta_projected, state.theta_hat)
    P = jax.tree.map(lambda new, old: jnp.where(adapt, new, old), P_rls, state.P)
    # (18) inverted: P_k^-1 = P_{k-1}^-1 + zeta zeta' when adapting (adding 0 leaves it exactly as it was).
    zeta_adapt = jnp.where(adapt, state.zeta, 0.0)
    P_inv = state.P_inv + reg.outer(zeta_adapt, zeta_adapt)
    # V from P_k^-1 just written, so the old P_{k-1}^-1 has one reader and is updated in place (reading
    # the old one for V made the scan copy it every step: measured 1.13-1.28x at p = 5-20).
    V = _once(reg.lyapunov(params.theta_true, theta_hat, P_inv), params.mask[0])
    V = jnp.where(params.representable, V, jnp.nan)
    beta = reg.betas(theta_hat)
    eta_hat = reg.state_substitution(x, beta, state.zeta)  # (9), with beta_hat_k
    u = reg.control(theta_hat, beta, eta_hat)
    zeta = reg.regressor(x, u, state.zeta, params.mask)
    new_state = RegulatorState(theta_hat=theta_hat, beta=beta, P=P, P_inv=P_inv, zeta=zeta)
    return new_state, u, eta, eta_hat, V, projected & adapt


def step(params: DrawParams, state: LoopState, options: Options = Options()) -> tuple[LoopState, StepInfo]:
    """One closed-loop step k, the regulator acts on x_k, then the plant moves to x_{k+1}."""
    x = state.plant.x
    regulator, u, eta, eta_hat, V, projected = regulator_step(params, state.regulator, x, state.k, options)
    plant = plant_step(params, state.plant, u)
    info = StepInfo(x=x, u=u, eta=eta, eta_hat=eta_hat, theta_hat=regulator.theta_hat, V=V, projected=projected)
    return LoopState(k=state.k + 1, regulator=regulator, plant=plant), info


def rollout(params: DrawParams, start: Start, n_steps: int, history_length: int,
            options: Options = Options()) -> StepInfo:
    """Run ``n_steps`` closed-loop steps of one draw; every ``StepInfo`` field gains a leading step axis."""
    init = initial_state(params, start, history_length, options)
    _, info = jax.lax.scan(lambda state, _: step(params, state, options), init, None, length=n_steps)
    return info


#: Draws per block: a batch runs as consecutive blocks of this many draws (the last one padded).
BLOCK = 64


def batched(fn):
    """Run ``fn``, written for one draw, on batch-first pytrees, in blocks of ``BLOCK`` draws laid out batch-last.

    ``fn``'s outputs must each carry the draw axis last (any leaf computed from the draws does). The
    batch is padded to a whole number of blocks (copies of its last draw, dropped afterwards), and the
    blocks run one after another (``jax.lax.map``), each with its draw axis moved last.

    Why blocks: with the whole scan compiled into one function (``jaxdelay._xla``), a step's cost is
    its passes over the ``(n, n, B)`` matrices P and P^-1; 64 draws keep them in this machine's L2 cache
    at every p up to 20 (``python benchmarks/xla_settings.py``, per device, draw-steps/s at p = 5 / 20:
    1.43e7 / 1.77e6 in blocks of 32, 1.35e7 / 2.27e6 of 64, 1.23e7 / 1.73e6 of 128, 9.9e6 / 1.31e6 of
    256; below 32 draws XLA's loops stop vectorizing well). Why always whole blocks: a draw past the last
    whole vector is computed by scalar code that contracts multiplies and adds into FMAs differently, and
    one ulp of difference becomes 1e-9 within 100 steps of this closed loop. Every draw running in a
    block of exactly ``BLOCK`` lanes, whose result does not depend on its lane
    (tests/test_kernel.py), is what makes it independent of how many draws share its kernel call
    (tests/test_sweep.py checks chunk sizes 1 to 256).
    """

    def run(*args):
        size = jax.tree.leaves(args)[0].shape[0]
        padding = -size % BLOCK
        if padding:
            args = jax.tree.map(lambda leaf: jnp.concatenate([leaf, jnp.repeat(leaf[-1:], padding, axis=0)]), args)
        n_blocks = (size + padding) // BLOCK

        def one_block(block):
            # Batch-last code pairs a draw's scalars (B,) with its vectors (n, B) by broadcasting trailing
            # axes, which is rank promotion: allowed here whatever the caller's setting.
            with jax.numpy_rank_promotion("allow"):
                out = fn(*jax.tree.map(lambda leaf: jnp.moveaxis(leaf, 0, -1), block))
            return jax.tree.map(lambda leaf: jnp.moveaxis(leaf, -1, 0), out)

        blocks = jax.tree.map(lambda leaf: leaf.reshape(n_blocks, BLOCK, *leaf.shape[1:]), args)
        out = jax.lax.map(one_block, blocks)
        return jax.tree.map(lambda leaf: leaf.reshape(n_blocks * BLOCK, *leaf.shape[2:])[:size], out)

    return run


@partial(jax.jit, static_argnames=("n_steps", "history_length", "options"))
def rollout_batch(params: DrawParams, start: Start, *, n_steps: int, history_length: int,
                  options: Options = Options()) -> StepInfo:
    """``rollout`` over a leading draw axis of every argument, compiled once per shape and ``Options``;
    outputs are ``(draws, steps, ...)``."""
    return batched(partial(rollout, n_steps=n_steps, history_length=history_length, options=options))(params, start)
