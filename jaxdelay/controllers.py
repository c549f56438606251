"""Controllers for the plant (5), each a pure step function the closed-loop harness (``harness``) scans.

A controller is a ``Controller(name, init, step)``:

* ``init(params, start, scenario, memory) -> state``: its state before step 0 (a pytree of arrays);
  ``memory`` is a static length that holds every past input it may need (``>= d_max + 2`` and ``>= n``).
* ``step(params, scenario, state, x_seen, k) -> (state, u, ControlInfo)``: at step ``k`` it sees
  ``x_seen`` (the true ``x_k`` plus any measurement noise) and commands ``u_k``. It keeps its own record
  of what it commanded; an actuator that saturates does not tell it (``harness``).

``params`` is ``kernel.DrawParams``, ``start`` ``kernel.Start``, ``scenario`` ``harness.ScenarioParams``
(per-draw stress settings and ``d_hat``). Every function is written for one draw and runs batch-last like
``regulator`` (index leading axes only, sum with ``ordered_dot``; no ``jnp.linalg``). To add a controller,
write the two functions and add a ``Controller`` to ``CONTROLLERS``: the spec's ``controller`` key, the
sweep engine and ``harness.simulate`` pick it up by name.

The three here:

``paper``
    The paper's regulator, ``kernel.regulator_step`` unchanged ((8), (17)-(18) with L, (13), (9), (15)).
``oracle``
    Knows ``phi, gamma1, gamma2, d`` at step 0. Artstein's reduction (1)-(3) for the discrete plant:
    ``z_k = x_{k+d+1}`` predicted from ``x_k`` and the past inputs with ``u_k = 0``, and
    ``u_k = -phi z_k / (phi gamma1 + gamma2)``, which is (15) with the true beta_0 of (20): deadbeat on
    the delay-free state eta of (8), eta_{k+1} = 0. From a zero input history it applies one nonzero
    input ``u_0`` and ``x_k = 0`` for every ``k >= d + 2`` (exact arithmetic). It does not cancel the
    sampled zero ``-gamma2 / gamma1`` (a deadbeat law on ``x_{k+d+1}`` alone would, and its input grows
    like ``(-gamma2/gamma1)^k`` on the paper's plant (45)). It is the lower bound on settling time; it
    tracks neither drift nor a delay change.
``fixed_delay_rls``
    Certainty equivalence with a guessed delay ``d_hat``: RLS (17)-(18) without L on the 3 parameters of
    ``x_{k+1} = phi x_k + gamma1 u_{k-d_hat} + gamma2 u_{k-d_hat-1}``, and the oracle's law with the
    estimates. Its guards use only what the paper's regulator is told: ``phi_hat >= phi_min`` ((19),
    Assumption 2) and a denominator ``phi_hat gamma1_hat + gamma2_hat >= min(phi_min, 1) gamma_min``,
    the smallest value Assumptions 2-3 allow for nonnegative gains (the sign knowledge L (21) uses).
    ``projected`` in its output means a guard acted. Its initial estimate is the paper's theta0
    entries ``[phi, psi_{d_hat}, psi_{d_hat+1}]``, its covariance ``P0 I_3``, and it adapts for
    ``k > k0``, as the paper's regulator does.

``ControlInfo`` feeds the metrics: ``eta``/``eta_hat`` are (8)/(9) for ``paper`` and the predicted state
``z_k`` for the others; ``theta_hat`` is an estimate in the coordinates of (6) (the oracle's is the true
theta; ``fixed_delay_rls`` places its 3 estimates at ``phi``, ``psi_{d_hat}``, ``psi_{d_hat+1}``), so
``final_theta_error`` compares like with like; ``V`` (24) is defined for ``paper`` only: the others emit
0 and their Lyapunov metrics are -1 / 0 (``harness``).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from jaxdelay import kernel
from jaxdelay import regulator as reg


class ControlInfo(NamedTuple):
    """What a controller reports at step k, besides ``u_k`` (the ``StepInfo`` fields it decides)."""

    eta: jax.Array  # shape=()
    eta_hat: jax.Array  # shape=()
    theta_hat: jax.Array  # shape=(n,): an estimate in the coordinates of (6)
    V: jax.Array  # shape=(): V (24) for the paper's regulator, 0 otherwise
    projected: jax.Array  # shape=(), bool: a safeguard (L, or a guard) changed the estimate at step k


class Controller(NamedTuple):
    """A controller: its name (the spec's ``controller``), ``init`` and ``step`` (module docstring)."""

    name: str
    init: Callable
    step: Callable


# --- paper ---------------------------------------------------------------------------------------------


def _paper_init(params, start, scenario, memory):
    del scenario, memory  # the regulator's zeta holds its own p + 2 past inputs
    return kernel.initial_state(params, start, 1).regulator


def _paper_step(params, scenario, state, x_seen, k):
    del scenario
    state, u, eta, eta_hat, V, projected = kernel.regulator_step(params, state, x_seen, k)
    return state, u, ControlInfo(eta=eta, eta_hat=eta_hat, theta_hat=state.theta_hat, V=V, projected=projected)


# --- the predictor shared by oracle and fixed_delay_rls ------------------------------------------------


def predict(phi, gamma1, gamma2, d, x, u_past):
    """``z_k``: ``x_{k+d+1}`` of (5) with delay ``d`` if ``u_k = 0``, from ``x_k`` and ``u_past = [u_{k-1}, ...]``.

    Unrolling (5) d + 1 steps: ``z_k = phi^{d+1} x_k + sum_{i >= 1} c_i u_{k-i}`` with
    ``c_i = phi^i gamma1 [i <= d] + phi^{i-1} gamma2 [i <= d + 1]`` (and ``x_{k+d+1} = z_k + gamma1 u_k``).
    ``z_k = phi^{d+1} eta_k`` of (8) with the true beta of (13); written this way it divides by nothing.
    """
    power = jnp.ones_like(x)  # phi^{i-1} in the loop
    lead = jnp.zeros_like(x)  # phi^{d+1}
    terms = []
    for i in range(1, u_past.shape[0] + 1):
        c = jnp.where(i <= d + 1, power * gamma2, 0.0)
        power = power * phi
        terms.append(jnp.where(i <= d, power * gamma1, 0.0) + c)
        lead = jnp.where(i == d + 1, power, lead)
    return lead * x + reg.ordered_dot(jnp.stack(terms), u_past)


def _shift(u, u_past):
    """``[u_k, u_{k-1}, ...]`` from ``u_k`` and ``[u_{k-1}, ...]``, keeping the length."""
    return jnp.concatenate([u[None], u_past[:-1]])


def _theta_coordinates(phi, gamma1, gamma2, d, mask):
    """``[phi, psi_0, ...]`` of (6)-(7) for a model with delay ``d``, batch-last, masked to the draw's p + 3."""
    index = jnp.arange(mask.shape[0] - 1).reshape(-1, *([1] * jnp.ndim(d)))
    psi = jnp.where(index == d, gamma1, 0.0) + jnp.where(index == d + 1, gamma2, 0.0)
    return mask * jnp.concatenate([jnp.asarray(phi)[None], psi])


# --- oracle --------------------------------------------------------------------------------------------


class OracleState(NamedTuple):
    u_past: jax.Array  # shape=(memory,): [u_{k-1}, u_{k-2}, ...] as commanded


def _oracle_init(params, start, scenario, memory):
    del scenario
    x0 = jnp.asarray(start.x0, start.theta0.dtype)
    return OracleState(u_past=jnp.zeros((memory, *x0.shape), x0.dtype))


def _oracle_step(params, scenario, state, x_seen, k):
    del scenario, k
    z = predict(params.phi, params.gamma1, params.gamma2, params.d, x_seen, state.u_past)
    u = -params.phi * z / (params.phi * params.gamma1 + params.gamma2)  # (15) with the true beta_0 (20)
    zero = jnp.zeros_like(z)
    info = ControlInfo(eta=z, eta_hat=z, theta_hat=params.theta_true, V=zero, projected=zero != 0)
    return OracleState(u_past=_shift(u, state.u_past)), u, info


# --- fixed_delay_rls -----------------------------------------------------------------------------------


class FixedDelayState(NamedTuple):
    theta: jax.Array  # shape=(3,): [phi_hat, gamma1_hat, gamma2_hat]_{k-1}, phi_hat guarded
    P: jax.Array  # shape=(3, 3): P_{k-1} of (18) for the 3-parameter model
    regressor: jax.Array  # shape=(3,): [x_{k-1}, u_{k-1-d_hat}, u_{k-2-d_hat}] (0 before step 1)
    u_past: jax.Array  # shape=(memory,): [u_{k-1}, u_{k-2}, ...] as commanded


def _fixed_init(params, start, scenario, memory):
    x0 = jnp.asarray(start.x0, start.theta0.dtype)
    theta0 = start.theta0
    guess = jnp.stack([theta0[0], kernel._at(theta0, scenario.d_hat + 1), kernel._at(theta0, scenario.d_hat + 2)])
    theta = guess.at[0].set(jnp.maximum(guess[0], params.phi_min))  # (19), as L acts on the paper's theta0
    # A scalar P0 (every sweep's) is P0 I on the draw's block; of a matrix P0 only the (0, 0) entry is used.
    P = start.P0[0, 0] * jnp.eye(3).reshape(3, 3, *([1] * x0.ndim))
    return FixedDelayState(theta=theta, P=P, regressor=jnp.zeros_like(guess), u_past=jnp.zeros((memory, *x0.shape), x0.dtype))


def _fixed_step(params, scenario, state, x_seen, k):
    error = x_seen - reg.ordered_dot(state.theta, state.regressor)  # prediction error of the 3-parameter model
    theta_rls, P_rls = reg.rls_update(state.theta, state.P, state.regressor, error)  # (17) without L, (18)
    adapt = k > params.k0
    phi_hat = jnp.maximum(theta_rls[0], params.phi_min)
    guarded_phi = phi_hat != theta_rls[0]
    theta = jnp.where(adapt, jnp.concatenate([phi_hat[None], theta_rls[1:]]), state.theta)
    P = jnp.where(adapt, P_rls, state.P)
    phi_hat, g1_hat, g2_hat = theta[0], theta[1], theta[2]
    floor = jnp.minimum(params.phi_min, 1.0) * params.gamma_min
    denominator = phi_hat * g1_hat + g2_hat
    guarded_den = denominator < floor
    z = predict(phi_hat, g1_hat, g2_hat, scenario.d_hat, x_seen, state.u_past)
    u = -phi_hat * z / jnp.maximum(denominator, floor)
    history = _shift(u, state.u_past)
    regressor = jnp.stack([x_seen, kernel._at(history, scenario.d_hat), kernel._at(history, scenario.d_hat + 1)])
    info = ControlInfo(eta=z, eta_hat=z, theta_hat=_theta_coordinates(phi_hat, g1_hat, g2_hat, scenario.d_hat, params.mask),
                       V=jnp.zeros_like(z), projected=(adapt & guarded_phi) | guarded_den)
    return FixedDelayState(theta=theta, P=P, regressor=regressor, u_past=history), u, info


#: Every controller by name; the first is the default.
CONTROLLERS = {
    c.name: c
    for c in (
        Controller("paper", _paper_init, _paper_step),
        Controller("oracle", _oracle_init, _oracle_step),
        Controller("fixed_delay_rls", _fixed_init, _fixed_step),
    )
}
