"""The closed loop as a pure ``jax.lax.scan`` kernel: one step of plant and regulator, rolled out in time.

Data layout: one draw per call of ``step``; ``jax.vmap`` maps it over a batch. Everything that varies
per draw is an array leaf of ``DrawParams`` (so it can be mapped); the only static quantities are the
padded length ``n = p_max + 3``, the plant's input-history length and the horizon, all read from shapes.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdelay import regulator as reg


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


class RegulatorState(NamedTuple):
    """What the regulator carries from step k-1 into step k."""

    theta_hat: jax.Array  # shape=(n,): theta_hat_{k-1}
    beta: jax.Array  # shape=(n-1,): beta_hat_{k-1}, from theta_hat_{k-1} by (13)
    P: jax.Array  # shape=(n, n): P_{k-1} of (18)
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


def initial_state(params: DrawParams, start: Start, history_length: int) -> LoopState:
    """The state before step 0: theta_hat_0 = L[theta0] (the initial estimate obeys L too), zero input history."""
    theta_hat, _ = reg.project(start.theta0, params.phi_min, params.gamma_min, params.mask)
    dtype = start.theta0.dtype
    regulator = RegulatorState(
        theta_hat=theta_hat,
        beta=reg.betas(theta_hat),
        P=start.P0,
        P_inv=start.P0_inv,
        zeta=jnp.zeros(start.theta0.shape[0], dtype=dtype),
    )
    plant = PlantState(x=jnp.asarray(start.x0, dtype=dtype), u_history=jnp.zeros(history_length, dtype=dtype))
    return LoopState(k=jnp.zeros((), dtype=jnp.int64), regulator=regulator, plant=plant)


def plant_step(params: DrawParams, plant: PlantState, u) -> PlantState:
    """The plant (5): ``x_{k+1} = phi x_k + gamma1 u_{k-d} + gamma2 u_{k-d-1}``."""
    history = jnp.concatenate([u[None], plant.u_history[:-1]])  # [u_k, u_{k-1}, ...]
    x_next = params.phi * plant.x + params.gamma1 * history[params.d] + params.gamma2 * history[params.d + 1]
    return PlantState(x=x_next, u_history=history)


def regulator_step(params: DrawParams, state: RegulatorState, x, k):
    """Steps 1-4 of the loop at step k: adapt (17)-(18) with eta (8), then beta (13), eta_hat (9) and u (15)."""
    eta = reg.state_substitution(x, state.beta, state.zeta)  # (8), with beta_hat_{k-1}
    theta_rls, P_rls = reg.rls_update(state.theta_hat, state.P, state.zeta, eta)
    theta_projected, projected = reg.project(theta_rls, params.phi_min, params.gamma_min, params.mask)
    adapt = k > params.k0  # (17)-(18): estimates are held for k <= k0
    theta_hat = jnp.where(adapt, theta_projected, state.theta_hat)
    P = jnp.where(adapt, P_rls, state.P)
    P_inv = jnp.where(adapt, state.P_inv + jnp.outer(state.zeta, state.zeta), state.P_inv)  # (18) inverted
    beta = reg.betas(theta_hat)
    eta_hat = reg.state_substitution(x, beta, state.zeta)  # (9), with beta_hat_k
    u = reg.control(theta_hat, beta, eta_hat)
    zeta = reg.regressor(x, u, state.zeta, params.mask)
    new_state = RegulatorState(theta_hat=theta_hat, beta=beta, P=P, P_inv=P_inv, zeta=zeta)
    return new_state, u, eta, eta_hat, projected & adapt


def step(params: DrawParams, state: LoopState) -> tuple[LoopState, StepInfo]:
    """One closed-loop step k, the regulator acts on x_k, then the plant moves to x_{k+1}."""
    x = state.plant.x
    regulator, u, eta, eta_hat, projected = regulator_step(params, state.regulator, x, state.k)
    plant = plant_step(params, state.plant, u)
    V = jnp.where(
        params.representable, reg.lyapunov(params.theta_true, regulator.theta_hat, regulator.P_inv), jnp.nan
    )
    info = StepInfo(x=x, u=u, eta=eta, eta_hat=eta_hat, theta_hat=regulator.theta_hat, V=V, projected=projected)
    return LoopState(k=state.k + 1, regulator=regulator, plant=plant), info


def rollout(params: DrawParams, start: Start, n_steps: int, history_length: int) -> StepInfo:
    """Run ``n_steps`` closed-loop steps of one draw; every ``StepInfo`` field gains a leading step axis."""
    init = initial_state(params, start, history_length)
    _, info = jax.lax.scan(lambda state, _: step(params, state), init, None, length=n_steps)
    return info


def vmap_draws(fn):
    """``jax.vmap(fn)`` over a leading draw axis, run with at least two draws.

    XLA compiles a batch of one to scalar code that contracts multiplies and adds into FMAs differently
    from the vector code of any larger batch; one ulp of difference becomes 1e-9 within 100 steps of
    this closed loop. A lone draw is therefore run beside a copy of itself, so that a draw's result does
    not depend on how many draws share its kernel call.
    """
    batched = jax.vmap(fn)

    def run(*args):
        if jax.tree.leaves(args)[0].shape[0] != 1:
            return batched(*args)
        pair = jax.tree.map(lambda leaf: jnp.concatenate([leaf, leaf]), args)
        return jax.tree.map(lambda leaf: leaf[:1], batched(*pair))

    return run


@partial(jax.jit, static_argnames=("n_steps", "history_length"))
def rollout_batch(params: DrawParams, start: Start, *, n_steps: int, history_length: int) -> StepInfo:
    """``rollout`` over a leading draw axis of every argument, compiled once per shape."""
    return vmap_draws(partial(rollout, n_steps=n_steps, history_length=history_length))(params, start)
